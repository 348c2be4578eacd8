"""fblin_gym: a Gymnasium benchmark for feedback linearisation of Lur'e systems.

Importing the package registers the environments with Gymnasium
(``gym.make("fblin_gym/Duffing-v0")``).  :func:`env_spec` gives the task spec of any
registered id; :func:`register_env` registers a task for your own plant.
"""

__version__ = "0.2.0"

from .envs import TaskSpec, benchmark_ids, env_spec, register_env, registered_ids

__all__ = ["TaskSpec", "__version__", "benchmark_ids", "env_spec", "register_env",
           "registered_ids"]
