"""Agents without a model: open loop."""

from __future__ import annotations

from fblin_gym.benchmark.agents import OpenLoopAgent
from fblin_gym.envs import env_spec


def make_open_loop(env_id: str, n_envs: int, model=None, **config) -> OpenLoopAgent:
    """U = v."""
    if config:
        raise ValueError(f"open-loop takes no configuration, got {sorted(config)}")
    return OpenLoopAgent(env_spec(env_id).observation_layout)
