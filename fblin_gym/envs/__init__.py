"""Gymnasium environments; importing this package registers them.

See :mod:`fblin_gym.envs.core` for the observation layout and timing, and
:mod:`fblin_gym.envs.duffing` for the Duffing environments.
"""

from .registration import BENCHMARK_ENVS, ENVS, env_spec, register_all

register_all()

__all__ = ["BENCHMARK_ENVS", "ENVS", "env_spec", "register_all"]
