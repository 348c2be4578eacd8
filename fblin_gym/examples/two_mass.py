"""A two-mass Lur'e plant registered as ``user/TwoMass-v0`` (the README's worked example).

Two masses on springs, the force ``u`` acting on mass 1, whose displacement is measured;
mass 1 has a hardening spring ``kc·y³`` to ground::

    m1 ÿ1 + (c1 + c2) ẏ1 − c2 ẏ2 + (k1 + k2) y1 − k2 y2 + kc y1³ = u
    m2 ÿ2 + c2 (ẏ2 − ẏ1) + k2 (y2 − y1) = 0,          y = y1

State ``x = [y1, ẏ1, y2, ẏ2]``; Lur'e form with ``ζ(y) = [y³]`` and ``E = −kc/m1 · e2``.
Importing this module registers the task with rates, noise, task and protocols copied from
``fblin_gym/Duffing-v0``; the command line reaches it as
``fblin_gym.examples.two_mass:user/TwoMass-v0``.
"""

from __future__ import annotations

import numpy as np

from fblin_gym import register_env
from fblin_gym.systems import LureSystem

__all__ = ["ENV_ID", "two_mass"]

ENV_ID = "user/TwoMass-v0"


def two_mass(m1: float = 1.0, m2: float = 0.5, k1: float = 400.0, k2: float = 300.0,
             c1: float = 1.0, c2: float = 0.6, kc: float = 8e7) -> LureSystem:
    """The two-mass plant (parameters in kg, N/m, N s/m, N/m³)."""
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [-(k1 + k2) / m1, -(c1 + c2) / m1, k2 / m1, c2 / m1],
                  [0.0, 0.0, 0.0, 1.0],
                  [k2 / m2, c2 / m2, -k2 / m2, -c2 / m2]])
    B = np.array([0.0, 1.0 / m1, 0.0, 0.0])
    C = np.array([1.0, 0.0, 0.0, 0.0])
    E = np.array([[0.0], [-kc / m1], [0.0], [0.0]])
    return LureSystem(A, B, C, 0.0, E, (3,), name="two-mass")


SPEC = register_env(ENV_ID, two_mass(), like="fblin_gym/Duffing-v0", overwrite=True,
                    description="two-mass Lur'e plant, cubic spring on the driven mass "
                                "(README example)")
