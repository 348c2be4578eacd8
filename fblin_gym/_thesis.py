"""The thesis' tuning of the reference MPC + UKF baseline, written once.

Plain numbers, importable from every layer without importing numerics: the task specs
(:attr:`fblin_gym.envs.spec.TaskSpec.tuning`) and the MPC's named tunings
(:data:`fblin_gym.control.DUFFING_TUNING`, :data:`fblin_gym.control.BEAM_TUNING`) both read
them.  ``Q`` weighs the tracking error (Ω = Q I), ``R_delta`` the input increments
(Ψ = R_Δ I), ``q_ratio`` sets the UKF process noise ``Q_UKF = q_ratio · R_UKF · I``.
"""

from __future__ import annotations

__all__ = ["BEAM_TUNING", "DUFFING_TUNING"]

DUFFING_TUNING = {"Q": 1e12, "R_delta": 1.0, "q_ratio": 0.05}
"""Duffing oscillator, thesis Table 3.2."""

BEAM_TUNING = {"Q": 3e8, "R_delta": 1.0, "q_ratio": 10.0}
"""Flexible beam, thesis Table 4.1."""
