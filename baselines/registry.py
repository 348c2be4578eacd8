"""The reference agents of this repository, registered with fblin_gym's agent registry.

``pyproject.toml`` lists each :class:`~fblin_gym.agents.AgentEntry` below in the
``fblin_gym.agents`` entry-point group, so ``fblin-gym evaluate --agent NAME`` finds them
without fblin_gym importing ``baselines``.  Factories are import strings: optional
dependencies (torch for RL agents) load only when the agent is used.  A factory is
``make(spec, n_envs, model=None, **config)`` (see :mod:`fblin_gym.agents`).
"""

from __future__ import annotations

from fblin_gym.agents import AgentEntry

# the package this module is imported from: ``baselines`` in a checkout,
# ``fblin_gym_baselines`` once installed (pyproject.toml maps the folder to that name)
_PKG = __package__

__all__ = ["ALL", "FL_INVERSE", "FL_IO", "FL_PHYSICS", "FL_PHYSICS_UKF", "MPC_ORACLE",
           "MPC_UKF", "MPC_UKF_ROBUST", "NMPC", "NMPC_ORACLE", "SB3"]

MPC_UKF = AgentEntry(
    "mpc-ukf", f"{_PKG}.mpc_ukf:make_mpc_ukf",
    "linearising MPC + UKF on an identified PNLSS model (thesis baseline; default model: "
    "the task's)")
MPC_UKF_ROBUST = AgentEntry(
    "mpc-ukf-robust", f"{_PKG}.mpc_ukf_robust:make_mpc_ukf_robust",
    "MPC + joint UKF estimating online the scale of each nonlinearity column and matched "
    "corrections of the linear part (noise levels from the model's identification record; "
    "default model: the task's)")
MPC_ORACLE = AgentEntry(
    "mpc-oracle", f"{_PKG}.mpc_ukf:make_oracle",
    "MPC on the exact ZOH model with the true state (Ideal envs, thesis 3.1)")
NMPC = AgentEntry(
    "nmpc", f"{_PKG}.nmpc:make_nmpc",
    "nonlinear MPC (CasADi, one Gauss-Newton step per sample) + UKF on an identified PNLSS "
    "model, the peer of mpc-ukf (default model: the task's; pip install \"fblin-gym[nmpc]\")")
NMPC_ORACLE = AgentEntry(
    "nmpc-oracle", f"{_PKG}.nmpc:make_nmpc_oracle",
    "nonlinear MPC on the exact ZOH model with the true state (Ideal envs), the peer of "
    "mpc-oracle")
SB3 = AgentEntry(
    "sb3", f"{_PKG}.rl.policy:make_sb3",
    "stable-baselines3 policy (PPO/SAC/TD3; residual on a base law, observer-fed) trained by "
    "baselines/rl (docs/rl.md)",
    needs_model=True)
FL_PHYSICS = AgentEntry(
    "fl-physics", f"{_PKG}.fl_agents:make_fl_physics",
    "physics-based cancellation u = v + kq y² + kc y³ on the measured output (no integral "
    "action)")
FL_PHYSICS_UKF = AgentEntry(
    "fl-physics-ukf", f"{_PKG}.fl_agents:make_fl_physics_ukf",
    "physics-based cancellation on the UKF's filtered output (exact-ZOH observer model, or "
    "--model FILE)")
FL_IO = AgentEntry(
    "fl-io", f"{_PKG}.fl_agents:make_fl_io",
    "textbook input-output linearisation, rho = 2, outer law = target poles (true state on "
    "Ideal envs, UKF otherwise)")
FL_INVERSE = AgentEntry(
    "fl-inverse", f"{_PKG}.fl_agents:make_fl_inverse",
    "data-driven one-step inverse of the identified PNLSS model (relative degree 1, "
    "deadbeat; exact-ZOH model + true state on Ideal envs)")

ALL = (MPC_UKF, MPC_UKF_ROBUST, MPC_ORACLE, NMPC, NMPC_ORACLE, SB3, FL_PHYSICS, FL_PHYSICS_UKF,
       FL_IO, FL_INVERSE)
