"""Agent names → factories, for ``fblin-gym evaluate --agent NAME``.

A factory is ``make(env_id, n_envs, model=None, **config) -> agent``.  Entries are
import strings so that optional dependencies (torch for RL agents) load only when used.
"""

from __future__ import annotations

import importlib

__all__ = ["AGENTS", "agent_names", "make_agent"]

# name: (import string of the factory, one-line description, needs a model file)
AGENTS: dict[str, tuple[str, str, bool]] = {
    "open-loop": ("baselines.simple:make_open_loop", "u = v (no control)", False),
    "mpc-ukf": ("baselines.mpc_ukf:make_mpc_ukf",
                "linearising MPC + UKF on an identified PNLSS model (thesis baseline)", False),
    "mpc-oracle": ("baselines.mpc_ukf:make_oracle",
                   "MPC on the exact ZOH model with the true state (Ideal envs, thesis 3.1)",
                   False),
    "sb3": ("baselines.rl.common:make_sb3",
            "stable-baselines3 policy (PPO/SAC/TD3) trained by baselines/rl (docs/rl.md)", True),
    "fl-physics": ("baselines.fl_agents:make_fl_physics",
                   "physics-based cancellation u = v + kq y² + kc y³ on the measured output "
                   "(no integral action; --config observer=ukf|true-state, kq_scale, kc_scale)",
                   False),
    "fl-physics-ukf": ("baselines.fl_agents:make_fl_physics_ukf",
                       "physics-based cancellation on the UKF's filtered output (exact-ZOH "
                       "observer model, or --model FILE)", False),
    "fl-io": ("baselines.fl_agents:make_fl_io",
              "textbook input-output linearisation, rho = 2, outer law = target poles (true "
              "state on Ideal envs, UKF otherwise)", False),
    "fl-inverse": ("baselines.fl_agents:make_fl_inverse",
                   "data-driven one-step inverse of the identified PNLSS model (relative "
                   "degree 1, deadbeat; exact-ZOH model + true state on Ideal envs)", False),
}


def agent_names() -> list[str]:
    """Registered agent names."""
    return sorted(AGENTS)


def make_agent(name: str, env_id: str, n_envs: int, model=None, **config):
    """Build agent ``name`` for ``n_envs`` sub-environments of ``env_id``."""
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; available: {agent_names()}")
    target, _, needs_model = AGENTS[name]
    if needs_model and model is None:
        raise ValueError(f"agent {name!r} needs a model (--model FILE)")
    mod, fn = target.split(":")
    factory = getattr(importlib.import_module(mod), fn)
    return factory(env_id, n_envs, model=model, **config)
