"""The one place where fblin_gym environments are registered with Gymnasium.

``BENCHMARK_ENVS`` is the benchmark suite (the ids the leaderboards cover).
"""

from __future__ import annotations

import gymnasium as gym

_M = "fblin_gym.envs"
ENVS = {
    "fblin_gym/Duffing-v0": ("duffing:DuffingEnv", "duffing:DuffingVectorEnv"),
    "fblin_gym/DuffingIdeal-v0": ("duffing:DuffingIdealEnv", "duffing:DuffingIdealVectorEnv"),
    "fblin_gym/DuffingFeedthrough-v0": ("duffing:DuffingFeedthroughEnv",
                                        "duffing:DuffingFeedthroughVectorEnv"),
    "fblin_gym/Beam-v0": ("beam:BeamEnv", "beam:BeamVectorEnv"),
    "fblin_gym/BeamIdeal-v0": ("beam:BeamIdealEnv", "beam:BeamIdealVectorEnv"),
}
BENCHMARK_ENVS = ("fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0", "fblin_gym/Beam-v0")


def register_all() -> None:
    """Register every environment id (idempotent)."""
    for env_id, (entry, vec_entry) in ENVS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=f"{_M}.{entry}",
                     vector_entry_point=f"{_M}.{vec_entry}", disable_env_checker=False)


def env_spec(env_id: str):
    """The :class:`~fblin_gym.envs.core.EnvSpec` of a registered id (clear error if unknown)."""
    import importlib

    if env_id not in ENVS:
        raise ValueError(f"unknown environment id {env_id!r}; registered: {sorted(ENVS)}")
    mod, cls = ENVS[env_id][0].split(":")
    return getattr(importlib.import_module(f"{_M}.{mod}"), cls).SPEC
