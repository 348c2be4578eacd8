"""Duffing oscillator environments (thesis chapter 3).

Plant (Table 3.1): ``m ÿ + c ẏ + k y + kq y² + kc y³ = u`` with m = 1 kg, c = 1 N s/m,
k = 500 N/m, kq = 5e4 N/m², kc = 1e8 N/m³; input force u [N], output displacement y [m].

=========================  ===========================================================
``fblin_gym/Duffing-v0``    realistic (thesis 3.2): only the noisy displacement is
                            measured, white Gaussian noise σ = 3.8e-6 m (≈ 40 dB SNR)
``fblin_gym/DuffingIdeal-v0``  no noise; the true state [y, ẏ] is observed (thesis 3.1)
``fblin_gym/DuffingFeedthrough-v0``  Ideal with direct feedthrough D = 2e-4 m/N
                            (thesis 3.1.2); the target excludes D
=========================  ===========================================================

Rates: agent 1000 Hz, outer input held for 10 samples (100 Hz).  Action: plant input
u [N] in [-20, 20] (clipped beyond, counted in ``info``).  Reward
``-((y - y_ref)/1e-4 m)²``.  Safe range |y| ≤ 0.02 m.  Default task: odd random-phase
multisine, 4000 points per period at 100 Hz (f_res = 0.025 Hz), RMS 0.12 N, all odd lines
up to 50 Hz, one of every 4 rejected; one period per episode (``n_periods=`` to change).

Version history: v0 — initial release.
"""

from __future__ import annotations

import dataclasses

from ..systems import duffing
from .core import EnvSpec, LureEnv, LureVectorEnv
from .tasks import TaskDefaults

DUFFING_TASK = TaskDefaults(fs_outer=100.0, n_points=4000, rms=0.12, f_max=None, n_f=4,
                            n_periods=1, lines_seed=0, sine_amplitude=0.5, sine_frequency=2.0)

DUFFING = EnvSpec(plant=duffing(), dt=1e-3, np_max=10, noise_std=3.8e-6, ideal=False,
                  u_max=20.0, y_max=0.02, y_scale=1e-4, task=DUFFING_TASK,
                  name="Duffing-v0")
DUFFING_IDEAL = dataclasses.replace(DUFFING, noise_std=0.0, ideal=True, name="DuffingIdeal-v0")
DUFFING_FEEDTHROUGH = dataclasses.replace(DUFFING_IDEAL, plant=duffing(D=2e-4),
                                          name="DuffingFeedthrough-v0")


class DuffingEnv(LureEnv):
    """``fblin_gym/Duffing-v0``: noisy displacement measurement only."""

    SPEC = DUFFING


class DuffingVectorEnv(LureVectorEnv):
    """Native vector version of :class:`DuffingEnv`."""

    SPEC = DUFFING


class DuffingIdealEnv(LureEnv):
    """``fblin_gym/DuffingIdeal-v0``: noiseless, true state observed."""

    SPEC = DUFFING_IDEAL


class DuffingIdealVectorEnv(LureVectorEnv):
    """Native vector version of :class:`DuffingIdealEnv`."""

    SPEC = DUFFING_IDEAL


class DuffingFeedthroughEnv(LureEnv):
    """``fblin_gym/DuffingFeedthrough-v0``: Ideal with D = 2e-4 m/N."""

    SPEC = DUFFING_FEEDTHROUGH


class DuffingFeedthroughVectorEnv(LureVectorEnv):
    """Native vector version of :class:`DuffingFeedthroughEnv`."""

    SPEC = DUFFING_FEEDTHROUGH
