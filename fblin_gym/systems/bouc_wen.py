"""The Duffing mass on a hysteretic (Bouc–Wen) spring: a restoring force with memory.

Model (the Bouc–Wen model in the form of Ismail, Ikhouane & Rodellar, "The hysteresis
Bouc–Wen model, a survey", Arch. Comput. Methods Eng. 16 (2009) 161–188, eqs. (1)–(2);
after Wen, J. Eng. Mech. Div. ASCE 102 (1976) 249–263)::

    m ÿ + c ẏ + α k y + (1 − α) k z + kq y² + kc y³ = u
    ż = A_bw ẏ − β |ẏ| |z|^(n−1) z − γ ẏ |z|^n

State ``x = [y, ẏ, z]``, input force u [N], output displacement y [m]; ``z`` [m] is the
hysteretic displacement.  For ``β + γ > 0`` and ``β − γ ≥ 0`` (Ikhouane's class of
dissipative, bounded models) ``|z|`` stays below ``z_max = (A_bw/(β + γ))^(1/n)``: the
hysteretic part of the spring behaves as a stiffness ``(1 − α) k A_bw`` for displacements
well below ``z_max`` and as a friction-like force of amplitude ``(1 − α) k z_max`` well
above it, with a loop of positive area (dissipated energy) in between.

The force depends on the displacement's *history*, not on its current value: no static
output nonlinearity ``ζ(y)`` (the PNLSS model class of the benchmark) represents it.

Defaults: the Duffing oscillator of thesis Table 3.1 (m = 1 kg, c = 1 N s/m, k = 500 N/m,
kq = 5e4 N/m², kc = 1e8 N/m³) with half of its linear stiffness hysteretic (α = 0.5), A_bw = 1,
n = 1 and β = γ = 1000 1/m, so ``z_max = 0.5 mm``: the Duffing task's displacement has an
RMS of ≈ 0.37 mm and peaks of ≈ 1.2 mm on the Duffing plant (≈ 0.25 mm and 0.8 mm on this
one, whose loops dissipate), so the loops open across the whole range the task covers
(at 1 mm the hysteretic force saturates at 0.125 N, the size of the input's RMS).  With
β = γ the spring unloads elastically (stiffness k A_bw) and yields on loading.

The *linear part* (the target) is the small-amplitude spring, ``z = A_bw y``:
``m ÿ + c ẏ + (α + (1 − α) A_bw) k y = u`` (k for A_bw = 1, the Duffing target).  In the
state ``[y, ẏ, z]`` its matrix holds ``ż = A_bw ẏ`` and has an eigenvalue 0 whose mode
(``z − A_bw y``) the input does not reach; from rest the target is the Duffing target.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np
from numba import njit

from .._validate import as_float
from .lure import LureSystem

__all__ = ["BoucWenPlant", "BoucWenRK4", "bouc_wen", "bouc_wen_rk4", "rk4_bouc_wen_soa",
           "simulate_bouc_wen"]


@dataclass(frozen=True, eq=False)
class BoucWenPlant:
    """Duffing mass with a Bouc–Wen spring (module doc); implements the plant protocol.

    Parameters
    ----------
    m, c, k, kq, kc : float
        Mass [kg], damping [N s/m], small-amplitude stiffness scale [N/m], quadratic
        [N/m²] and cubic [N/m³] stiffness.
    alpha : float
        Share of ``k`` that is elastic, in [0, 1].
    A_bw : float
        Bouc–Wen ``A`` (> 0): small-amplitude slope of z against y.
    beta, gamma : float
        Bouc–Wen shape parameters [1/m^n]; ``beta + gamma > 0`` and ``beta >= gamma``.
    n : float
        Bouc–Wen exponent (>= 1; 1: sharpest bounded loops, the fastest kernel).
    """

    m: float = 1.0
    c: float = 1.0
    k: float = 500.0
    kq: float = 5e4
    kc: float = 1e8
    alpha: float = 0.5
    A_bw: float = 1.0
    beta: float = 1000.0
    gamma: float = 1000.0
    n: float = 1.0
    name: str = "duffing-bouc-wen"
    input_unit: str = "N"
    output_unit: str = "m"

    integrated: ClassVar[bool] = True
    exact_lure: ClassVar[bool] = False
    D: ClassVar[float] = 0.0

    def __post_init__(self):
        for f, kw in (("m", {"gt": 0}), ("c", {"ge": 0}), ("k", {"gt": 0}), ("kq", {}),
                      ("kc", {}), ("alpha", {"ge": 0, "le": 1}), ("A_bw", {"gt": 0}),
                      ("beta", {}), ("gamma", {}), ("n", {"ge": 1})):
            object.__setattr__(self, f, as_float(f, getattr(self, f), **kw))
        if not (self.beta + self.gamma > 0 and self.beta >= self.gamma):
            raise ValueError(f"beta and gamma must satisfy beta + gamma > 0 and beta >= gamma "
                             f"(bounded, dissipative loops), got beta = {self.beta:g}, "
                             f"gamma = {self.gamma:g}")

    @property
    def order(self) -> int:
        """State dimension (3: y, ẏ, z)."""
        return 3

    @property
    def z_max(self) -> float:
        """Bound of the hysteretic displacement, ``(A_bw/(β + γ))^(1/n)`` [m]."""
        return (self.A_bw / (self.beta + self.gamma)) ** (1.0 / self.n)

    @property
    def k0(self) -> float:
        """Small-amplitude stiffness ``(α + (1 − α) A_bw) k`` [N/m]."""
        return (self.alpha + (1.0 - self.alpha) * self.A_bw) * self.k

    @property
    def A(self) -> np.ndarray:
        """Linear part in ``[y, ẏ, z]`` (``ż = A_bw ẏ``)."""
        m = self.m
        return np.array([[0.0, 1.0, 0.0],
                         [-self.alpha * self.k / m, -self.c / m, -(1.0 - self.alpha) * self.k / m],
                         [0.0, self.A_bw, 0.0]])

    @property
    def B(self) -> np.ndarray:
        """Input vector."""
        return np.array([0.0, 1.0 / self.m, 0.0])

    @property
    def C(self) -> np.ndarray:
        """Output vector (the displacement)."""
        return np.array([1.0, 0.0, 0.0])

    def linear_part(self) -> LureSystem:
        """The small-amplitude plant ``(A, B, C, 0)`` in ``[y, ẏ, z]``."""
        return LureSystem(self.A, self.B, self.C, 0.0, name=self.name + "-linear")

    def continuous_lure(self) -> LureSystem:
        """Approximation: the Duffing oscillator with the small-amplitude stiffness ``k0``.

        Order 2, ``ζ = [y², y³]`` (the model basis of an identification); it leaves the
        hysteresis out, so it is not the plant (``exact_lure`` is False).
        """
        m = self.m
        return LureSystem([[0.0, 1.0], [-self.k0 / m, -self.c / m]], [0.0, 1.0 / m],
                          [1.0, 0.0], 0.0, [[0.0, 0.0], [-self.kq / m, -self.kc / m]], (2, 3),
                          self.name + "-lure", self.input_unit, self.output_unit)

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """RK4 substeps per sample: the rule of :mod:`fblin_gym.systems.simulate`.

        Applied to the linear part and to the fastest rate of the hysteretic state,
        ``n (β + γ) z_max^(n−1) |ẏ|`` at the speed of the linear part's resonance swinging at
        ``z_max`` (its Jacobian in z).
        """
        from .simulate import OMEGA_H_MAX, rk4_substeps

        n_lin = rk4_substeps(self.linear_part(), dt, max_substeps=max_substeps)
        w0 = math.sqrt(self.k0 / self.m)
        rate = self.n * (abs(self.beta) + abs(self.gamma)) * self.z_max ** (self.n - 1) \
            * w0 * self.z_max
        n_z = max(1, math.ceil(rate * dt / OMEGA_H_MAX - 1e-12))
        if max_substeps is not None and n_z > max_substeps:
            raise ValueError(f"the plant {self.name!r} is too stiff for the sample time "
                             f"dt = {dt:g} s: its hysteretic state needs {n_z} RK4 substeps "
                             f"per sample (at most {max_substeps})")
        return max(n_lin, n_z)

    def describe(self) -> dict:
        """JSON-ready description (the physical parameters)."""
        return {"type": "BoucWenPlant", "name": self.name, "order": 3,
                **{f: getattr(self, f) for f in ("m", "c", "k", "kq", "kc", "alpha", "A_bw",
                                                 "beta", "gamma", "n")}}

    def replace(self, **changes):
        """A copy with fields replaced (validated)."""
        return dataclasses.replace(self, **changes)


def bouc_wen(m: float = 1.0, c: float = 1.0, k: float = 500.0, kq: float = 5e4,
             kc: float = 1e8, alpha: float = 0.5, A_bw: float = 1.0, beta: float = 1000.0,
             gamma: float = 1000.0, n: float = 1.0) -> BoucWenPlant:
    """The Duffing mass on a Bouc–Wen spring (defaults: module doc)."""
    return BoucWenPlant(m, c, k, kq, kc, alpha, A_bw, beta, gamma, n)


class BoucWenRK4(NamedTuple):
    """A :class:`BoucWenPlant` as the compiled RK4 kernel takes it (floats, then rates)."""

    inv_m: float
    c: float
    k_el: float
    """Elastic stiffness α k."""
    k_hys: float
    """Hysteretic stiffness (1 − α) k."""
    kq: float
    kc: float
    A_bw: float
    beta: float
    gamma: float
    n: float
    dt: float
    n_sub: int


def bouc_wen_rk4(p: BoucWenPlant, dt: float, n_sub: int) -> BoucWenRK4:
    """:class:`BoucWenRK4` of ``p`` sampled at ``dt`` with ``n_sub`` RK4 substeps."""
    return BoucWenRK4(1.0 / p.m, p.c, p.alpha * p.k, (1.0 - p.alpha) * p.k, p.kq, p.kc,
                      p.A_bw, p.beta, p.gamma, p.n, float(dt), int(n_sub))


@njit(cache=True, inline="always")
def _rhs_bw(pl, y, v, z, u):
    """``(ẏ, v̇, ż)`` of the module's equations."""
    f = u - pl.c * v - pl.k_el * y - pl.k_hys * z - pl.kq * y * y - pl.kc * y * y * y
    az = abs(z)
    if pl.n == 1.0:
        zn1 = 1.0
        zn = az
    else:
        zn1 = az ** (pl.n - 1.0)
        zn = zn1 * az
    dz = pl.A_bw * v - pl.beta * abs(v) * zn1 * z - pl.gamma * v * zn
    return v, f * pl.inv_m, dz


@njit(cache=True)
def rk4_bouc_wen_soa(plant, X, U, update, finite):
    """Advance a structure-of-arrays batch of Bouc–Wen plants over one held sample.

    ``plant`` is a :class:`BoucWenRK4`, ``X`` (3, n_plants) the states ``[y, ẏ, z]``
    (modified in place), ``U`` (n_plants,) the held inputs, ``update`` (bool) the plants to
    advance; ``finite`` (bool, output) whether each new state is finite.  A plant whose new
    state is not finite keeps its previous one (as :func:`~fblin_gym.systems.rk4_hold_soa`).
    """
    h = plant.dt / plant.n_sub
    c = 0.5 * h
    h6 = h / 6.0
    for b in range(X.shape[1]):
        x0 = X[0, b]
        x1 = X[1, b]
        x2 = X[2, b]
        u = U[b]
        for _ in range(plant.n_sub):
            a0, a1, a2 = _rhs_bw(plant, x0, x1, x2, u)
            b0, b1, b2 = _rhs_bw(plant, x0 + c * a0, x1 + c * a1, x2 + c * a2, u)
            c0, c1, c2 = _rhs_bw(plant, x0 + c * b0, x1 + c * b1, x2 + c * b2, u)
            d0, d1, d2 = _rhs_bw(plant, x0 + h * c0, x1 + h * c1, x2 + h * c2, u)
            x0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            x2 = x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
        ok = np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)
        finite[b] = ok
        if ok and update[b]:
            X[0, b] = x0
            X[1, b] = x1
            X[2, b] = x2


def simulate_bouc_wen(p: BoucWenPlant, u, dt: float, x0=None, n_sub: int | None = None,
                      return_state: bool = False):
    """Simulate a batch of Bouc–Wen plants under ZOH input (the environments' kernel).

    ``u`` (n_plants, N) or (N,); ``x0`` (n_plants, 3) or (3,), rest by default; ``n_sub``
    by default :meth:`BoucWenPlant.substeps`.  Returns ``y[k] = y(t_k)`` (the output before
    the input ``u[k]`` acts), and the final states if ``return_state``.
    """
    u = np.asarray(u, dtype=np.float64)
    squeeze = u.ndim == 1
    U = np.ascontiguousarray(np.atleast_2d(u))
    if U.ndim != 2 or not np.all(np.isfinite(U)):
        raise ValueError(f"u must be finite with shape (n_plants, N) or (N,), got {u.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    n_pl, N = U.shape
    X = np.zeros((3, n_pl))
    if x0 is not None:
        X[:] = np.broadcast_to(np.asarray(x0, dtype=np.float64), (n_pl, 3)).T
    n_sub = p.substeps(dt) if n_sub is None else int(n_sub)
    if n_sub < 1:
        raise ValueError(f"n_sub must be an integer >= 1, got {n_sub!r}")
    plant = bouc_wen_rk4(p, dt, n_sub)
    Y = np.empty((n_pl, N))
    upd = np.ones(n_pl, dtype=np.bool_)
    fin = np.ones(n_pl, dtype=np.bool_)
    for kk in range(N):
        Y[:, kk] = X[0]
        rk4_bouc_wen_soa(plant, X, np.ascontiguousarray(U[:, kk]), upd, fin)
    y = Y[0] if squeeze else Y
    if return_state:
        return y, (X[:, 0].copy() if squeeze else X.T.copy())
    return y
