"""A continuous Lur'e plant behind an actuator with backlash: an input hysteresis before B.

The actuator transmits the command through a play (backlash) of half-width ``b``: the
transmitted force stays put until the command has moved ``2b`` the other way, then follows
it ``b`` behind::

    u_act[k] = play(u[k], u_act[k−1]) = min(u[k] + b, max(u[k] − b, u_act[k−1]))
    ẋ = A x + B u_act + E ζ(y)

(the backlash (play) operator of Tao & Kokotović, "Adaptive control of systems with
backlash", Automatica 29 (1993) 323–335, with slope 1 and a symmetric gap; the "backlash
inverse" problem of the survey by Nordin & Gutman, "Controlling mechanical systems with
backlash — a survey", Automatica 38 (2002) 1633–1649).  Physically: the play of the gear
train or lead screw in the actuator's transmission; on a reversal the driving side crosses
the gap before it pushes the load again.

**Sampling.**  The agent's command is held over each agent sample (ZOH); the operator is
applied once per held sample, on the held command, and its output is held over the same
sample (a play operator is rate independent, so a constant input over the sample leaves its
output constant).  The transmitted force ``u_act`` is the plant's extra state: the last row
of the state ``[x (n); u_act]``, so a plant of order ``n + 1``, zero at a reset (the gap
centred on a zero command).

**Why it is hard.**  The force depends on the command's *history*: the same command carries
``u − b`` while it rises and ``u + b`` while it falls.  A PNLSS model (a *static* output
nonlinearity ``E ζ(y)``) cannot represent an input hysteresis.  And unlike a dead zone, whose
error ``−w sign(u)`` is a function of the command and flips only where the command crosses
zero, the error of a play (``∓b`` once the gap is crossed) is set by the direction in which
the command last moved: it jumps by ``2b`` at every reversal of the command, which an
input-disturbance estimate (a slowly varying offset) cannot absorb.  The agent observes its
command (``u_prev``, ``info["u"]``), not the transmitted force.

The *linear part* (the target) is the plant's own linear part, without the backlash: in the
state ``[x; u_act]`` its matrices are the inner plant's padded with a zero row and column
(the force has no continuous dynamics), so from rest the target is the inner plant's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from .._validate import as_float
from .actuator import ActuatorPlant
from .lure import LureSystem, duffing
from .simulate import RK4Plant, rk4_plant, simulate

__all__ = ["BacklashPlant", "BacklashRK4", "backlash_duffing", "backlash_rk4", "play",
           "play_operator", "simulate_backlash"]


@njit(cache=True, inline="always")
def play(u, b, u_prev):
    """``min(u + b, max(u − b, u_prev))``: the play operator's output after ``u_prev``."""
    lo = u - b
    v = u_prev if u_prev > lo else lo
    hi = u + b
    return v if v < hi else hi


@njit(cache=True)
def _play_rows(U, b, u0, out):
    for r in range(U.shape[0]):
        v = u0[r]
        for k in range(U.shape[1]):
            v = play(U[r, k], b, v)
            out[r, k] = v


def play_operator(u, width: float, u0=0.0) -> np.ndarray:
    """The transmitted force of a play of half-width ``width`` on the commands ``u``.

    Parameters
    ----------
    u : array_like, shape (N,) or (n_plants, N)
        Commands, one per held sample.
    width : float
        Half-width ``b`` of the play (>= 0; 0 transmits the command).
    u0 : float or array_like, shape (n_plants,)
        Transmitted force before the first command (0: the gap centred on rest).

    Returns
    -------
    ndarray, the shape of ``u``
        ``u_act[k] = min(u[k] + b, max(u[k] − b, u_act[k−1]))``.
    """
    b = as_float("width", width, ge=0)
    u = np.asarray(u, dtype=np.float64)
    if u.ndim not in (1, 2) or not np.all(np.isfinite(u)):
        raise ValueError(f"u must be finite with shape (N,) or (n_plants, N), got shape "
                         f"{u.shape}")
    U = np.ascontiguousarray(np.atleast_2d(u))
    start = np.ascontiguousarray(np.broadcast_to(np.asarray(u0, dtype=np.float64),
                                                 (U.shape[0],)))
    out = np.empty_like(U)
    _play_rows(U, b, start, out)
    return out[0] if u.ndim == 1 else out


def _pad(inner: LureSystem):
    n = inner.order
    A = np.zeros((n + 1, n + 1))
    A[:n, :n] = inner.A
    B = np.zeros(n + 1)
    B[:n] = inner.B
    C = np.zeros(n + 1)
    C[:n] = inner.C
    for a in (A, B, C):
        a.setflags(write=False)
    return A, B, C


@dataclass(frozen=True, eq=False)
class BacklashPlant(ActuatorPlant):
    """A :class:`~fblin_gym.systems.LureSystem` behind a play of half-width ``width``.

    Implements the plant protocol.  The state is ``[x; u_act]``: the inner plant's state and
    the transmitted force (module doc), so ``order`` is the inner order + 1 and ``A``,
    ``B``, ``C`` are the inner plant's padded with zeros for the force; ``D`` (acting on the
    transmitted force), units and RK4 substeps are the inner plant's.
    ``continuous_lure()`` is the inner plant (without the backlash, so ``exact_lure`` is
    False).

    Attributes
    ----------
    lure : LureSystem
        The plant behind the actuator.
    width : float
        Half-width ``b`` of the play [input unit], >= 0.
    """

    suffix: ClassVar[str] = "-backlash"

    def __post_init__(self):
        super().__post_init__()
        A, B, C = _pad(self.lure)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)

    @property
    def order(self) -> int:
        """State size: the inner plant's states and the transmitted force."""
        return self.lure.order + 1

    def linear_part(self) -> LureSystem:
        """``(A, B, C, D)`` (the padded inner plant, without the backlash) as a Lur'e system."""
        return LureSystem(self.A, self.B, self.C, self.D, np.zeros((self.order, 0)), (),
                          self.name + "-linear", self.input_unit, self.output_unit)


def backlash_duffing(m: float = 1.0, c: float = 1.0, k: float = 500.0, kq: float = 5e4,
                     kc: float = 1e8, width: float = 0.05) -> BacklashPlant:
    """The Duffing oscillator of thesis Table 3.1 behind a play of half-width ``width`` [N]."""
    return BacklashPlant(duffing(m, c, k, kq, kc), width)


class BacklashRK4(NamedTuple):
    """A :class:`BacklashPlant` for the compiled kernels."""

    plant: RK4Plant
    """The inner plant's RK4 bundle (:func:`~fblin_gym.systems.simulate.rk4_plant`)."""
    width: float
    """Half-width of the play."""
    n_inner: int
    """The inner plant's order: row ``n_inner`` of a state holds the transmitted force."""


def backlash_rk4(p: BacklashPlant, dt: float, n_sub: int) -> BacklashRK4:
    """:class:`BacklashRK4` of ``p`` sampled at ``dt`` with ``n_sub`` RK4 substeps."""
    return BacklashRK4(rk4_plant(p.lure, dt, n_sub), float(p.width), int(p.lure.order))


def simulate_backlash(p: BacklashPlant, u, dt: float, n_sub: int | None = None,
                      u_act0=0.0, **kw):
    """:func:`~fblin_gym.systems.simulate` of the inner plant on the transmitted force.

    ``u`` (n_plants, N) or (N,): the commands; the inner plant receives
    :func:`play_operator` of them, starting from ``u_act0``.  Keywords as
    :func:`~fblin_gym.systems.simulate` (``x0`` is the inner plant's state).  The same
    floating-point operations as the environments' kernel.
    """
    if not isinstance(p, BacklashPlant):
        raise TypeError(f"p must be a BacklashPlant, got {type(p).__name__}")
    return simulate(p.lure, play_operator(u, p.width, u_act0), dt, n_sub=n_sub, **kw)
