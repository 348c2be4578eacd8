"""A continuous Lur'e plant behind an actuator dead zone: an input nonlinearity before B.

The actuator passes nothing of a command ``|u| ≤ w`` and the excess beyond it::

    u_act = dz(u) = sign(u) · max(|u| − w, 0),     ẋ = A x + B u_act + E ζ(y)

(the dead-zone model of Tao & Kokotović, "Adaptive control of plants with unknown
dead-zones", IEEE Trans. Autom. Control 39 (1994) 59–68, with equal slopes 1 and a symmetric
width).  Physically: the break-away force of a stuck actuator (static friction in a
gearbox or a valve, the dead band of an amplifier).  The plant's nonlinearity now also acts
*before* the linear dynamics, on the input; a PNLSS model's output nonlinearity ``E ζ(y)``
cannot represent it, and small commands (most of a multisine's samples) are lost.

The *linear part* (the target) is the plant's own linear part, without the dead zone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from .actuator import ActuatorPlant
from .lure import LureSystem, duffing
from .simulate import RK4Plant, rk4_plant, simulate

__all__ = ["DeadZonePlant", "DeadZoneRK4", "dead_zone", "dead_zone_duffing", "dead_zone_rk4",
           "simulate_dead_zone"]


@njit(cache=True, inline="always")
def dead_zone(u, w):
    """``sign(u) · max(|u| − w, 0)``."""
    if u > w:
        return u - w
    if u < -w:
        return u + w
    return 0.0


@dataclass(frozen=True, eq=False)
class DeadZonePlant(ActuatorPlant):
    """A :class:`~fblin_gym.systems.LureSystem` behind a dead zone of half-width ``width``.

    Implements the plant protocol: the linear part, units and RK4 substeps are the inner
    plant's; ``continuous_lure()`` is the inner plant (without the dead zone, so
    ``exact_lure`` is False).
    """

    suffix: ClassVar[str] = "-deadzone"

    A = property(lambda self: self.lure.A)
    B = property(lambda self: self.lure.B)
    C = property(lambda self: self.lure.C)
    order = property(lambda self: self.lure.order)

    def linear_part(self) -> LureSystem:
        """The inner plant's linear part (the target)."""
        return self.lure.linear_part()


def dead_zone_duffing(m: float = 1.0, c: float = 1.0, k: float = 500.0, kq: float = 5e4,
                      kc: float = 1e8, width: float = 0.05) -> DeadZonePlant:
    """The Duffing oscillator of thesis Table 3.1 behind a dead zone of ``width`` [N]."""
    return DeadZonePlant(duffing(m, c, k, kq, kc), width)


class DeadZoneRK4(NamedTuple):
    """A :class:`DeadZonePlant` for the compiled kernels: the inner plant and the width."""

    plant: RK4Plant
    width: float


def dead_zone_rk4(p: DeadZonePlant, dt: float, n_sub: int) -> DeadZoneRK4:
    """:class:`DeadZoneRK4` of ``p`` sampled at ``dt`` with ``n_sub`` RK4 substeps."""
    return DeadZoneRK4(rk4_plant(p.lure, dt, n_sub), float(p.width))


def simulate_dead_zone(p: DeadZonePlant, u, dt: float, n_sub: int | None = None, **kw):
    """:func:`~fblin_gym.systems.simulate` of the inner plant on the dead-zoned input.

    The same floating-point operations as the environments' kernel.
    """
    u = np.asarray(u, dtype=np.float64)
    w = p.width
    ua = np.where(u > w, u - w, np.where(u < -w, u + w, 0.0))
    return simulate(p.lure, ua, dt, n_sub=n_sub, **kw)
