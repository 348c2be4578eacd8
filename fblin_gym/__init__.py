"""fblin_gym: a Gymnasium benchmark for feedback linearisation of Lur'e systems.

Importing the package registers the environments with Gymnasium
(``gym.make("fblin_gym/Duffing-v0")``).
"""

__version__ = "0.1.0"

from . import envs as _envs  # noqa: F401  (registers the environments)
