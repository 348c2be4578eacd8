"""Gymnasium environments of the fblin_gym tasks; importing this package registers them.

See :mod:`fblin_gym.envs.spec` for the task spec, :mod:`fblin_gym.envs.core` for the
observation layout and timing, :mod:`fblin_gym.envs.duffing` and :mod:`fblin_gym.envs.beam`
for the built-in tasks.
"""

from ._kernels import lure_kernel, register_plant_kernel, register_row_kernel
from .core import LureEnv, LureVectorEnv
from .registration import (
    benchmark_ids,
    env_spec,
    register_all,
    register_env,
    register_spec,
    registered_ids,
)
from .spec import BaselineTuning, IdentProtocol, Protocol, TaskSpec

register_all()

__all__ = ["BaselineTuning", "IdentProtocol", "LureEnv", "LureVectorEnv", "Protocol",
           "TaskSpec", "benchmark_ids", "env_spec", "lure_kernel", "register_all", "register_env",
           "register_plant_kernel", "register_row_kernel", "register_spec", "registered_ids"]
