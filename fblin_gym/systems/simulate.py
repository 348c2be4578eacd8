"""Compiled simulation kernels for continuous Lur'e plants under ZOH input.

Conventions (used by every caller in the package)
-------------------------------------------------
* Batches: arrays carry a leading axis of independent plants, ``x`` has shape
  ``(n_plants, n)`` and input records ``u`` have shape ``(n_plants, n_samples)``.
* The input ``u[k]`` is held constant over ``[t_k, t_k + dt)``.
* The output at sample ``k`` is sampled just before the input update at ``t_k``:
  ``y[k] = C x(t_k) + D u[k-1]`` (``u[-1]`` is the previous input, 0 by default).
  With ``D = 0`` this is the ordinary ``y[k] = C x(t_k)``.

Integration is classical fixed-step RK4 with ``n_sub`` substeps per sample.  The
rule for ``n_sub`` (:func:`rk4_substeps`) keeps ``ω·h`` at or below 0.006, where
``ω`` is the spectral radius of the Jacobian of the right-hand side at a given
output amplitude and ``h = dt / n_sub``.  RK4's global error scales as ``(ω h)^4``.
Measured on the Duffing plant of Table 3.1 at 1 kHz against DOP853 at rtol 1e-12
(max error / output RMS, 10 s multisines, 4 seeds): at 0.12 N RMS 3 substeps give
1.6–2.4e-9 and 4 give 5–8e-10; at 0.22 N RMS 3 substeps reach 1.3e-8 (over the 1e-8
requirement) and 4 stay within 1.1–4.2e-9.  The rule gives 4 there.

Two layouts of the same arithmetic: :func:`rk4_hold` advances one state vector
(used by :func:`simulate`); :func:`rk4_hold_soa` advances a batch stored
structure-of-arrays, ``X`` of shape (n, n_plants), with the plant index innermost so
that LLVM vectorises across plants (measured 8x faster at 1000 plants), and
:func:`rk4_hold_soa_n2` is its fused form for second-order plants (2.4x faster again
when inlined with constant exponents).  All do the floating-point operations in the
same order and agree bitwise.

The kernels take the plant as one named tuple, :class:`RK4Plant` (its arrays and the
discretisation ``dt``, ``n_sub``), built by :func:`rk4_plant`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .basis import Basis, dzeta1, ipow, zeta1  # noqa: F401  (ipow re-exported)
from .lure import LureSystem

__all__ = [
    "RK4Plant",
    "basis_arrays",
    "plant_arrays",
    "rk4_hold",
    "rk4_hold_batch",
    "rk4_hold_soa",
    "rk4_hold_soa_n2",
    "rk4_hold_soa_rows",
    "rk4_plant",
    "rk4_substeps",
    "rk4_work",
    "simulate",
    "user_kernels",
]

OMEGA_H_MAX = 0.006


class RK4Plant(NamedTuple):
    """A continuous Lur'e plant as the RK4 kernels take it: arrays and discretisation.

    ``A`` (n, n), ``B``/``C`` (n,), ``D`` float, ``E`` (n, s) (:func:`plant_arrays`).  For
    :func:`rk4_hold_soa_rows` (a plant per column) ``A`` (B, n, n), ``B``/``C`` (B, n),
    ``D`` (B,), ``E`` (B, n, s).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: object
    E: np.ndarray
    exps: np.ndarray
    """Basis codes (:func:`basis_arrays`)."""
    zsc: np.ndarray
    dt: float
    """Sample time [s]; the input is held over it."""
    n_sub: int
    """RK4 substeps per sample."""


def rk4_plant(sys: LureSystem, dt: float, n_sub: int) -> RK4Plant:
    """:class:`RK4Plant` of ``sys`` sampled at ``dt`` with ``n_sub`` substeps."""
    return RK4Plant(*plant_arrays(sys), float(dt), int(n_sub))


def rk4_work(n: int) -> tuple:
    """Work arrays ``(k1, k2, k3, k4, tmp)`` of :func:`rk4_hold` for order ``n``."""
    return tuple(np.empty(n) for _ in range(5))


def basis_arrays(basis: Basis):
    """``(exps, zsc)``: the built-in terms of a basis for the compiled kernels.

    A user term has the code ``(0, 0.0)``; the kernels of a plant with user terms come from
    :func:`user_kernels`, which close over the user functions.
    """
    return basis.codes()


def plant_arrays(sys: LureSystem):
    """Contiguous, writeable copies ``(A, B, C, D, E, exps, zsc)`` for the kernels.

    ``exps, zsc`` encode the basis (:func:`basis_arrays`).  Writeable copies on purpose:
    numba types read-only arrays differently, so passing the dataclass' frozen arrays would
    compile a second specialisation after a pickle round trip (which restores writeable
    arrays).
    """
    return (np.array(sys.A, order="C"), np.array(sys.B, order="C"),
            np.array(sys.C, order="C"), float(sys.D), np.array(sys.E, order="C"),
            *basis_arrays(sys.basis))


def rk4_substeps(sys: LureSystem, dt: float, amplitude: float = 0.0,
                 omega_h: float = OMEGA_H_MAX, max_substeps: int | None = None) -> int:
    """Number of RK4 substeps per sample of length ``dt`` (the rule of the module doc).

    Parameters
    ----------
    sys : LureSystem
    dt : float
        Sample time [s].
    amplitude : float
        Output amplitude at which the Jacobian is evaluated (0 → linear part).
    omega_h : float
        Largest admitted ``ω·h``.
    max_substeps : int, optional
        Refuse a plant that needs more substeps than this.

    Returns
    -------
    int
        At least 1.

    Raises
    ------
    ValueError
        The plant's eigenvalues are not finite (overflowing parameters), or it needs more
        than ``max_substeps`` substeps (too stiff for ``dt``).
    """
    J = sys.A.copy()
    if len(sys.basis) and amplitude:
        J = J + np.outer(sys.E @ sys.basis.deriv(amplitude), sys.C)
    with np.errstate(over="ignore", invalid="ignore"):
        omega = float(np.max(np.abs(np.linalg.eigvals(J)))) if np.all(np.isfinite(J)) \
            else math.inf
    steps = omega * dt / omega_h - 1e-12
    if not math.isfinite(steps) or (max_substeps is not None and steps > max_substeps):
        raise ValueError(f"the plant {sys.name!r} is too stiff for the sample time dt = {dt:g} s: "
                         f"its fastest eigenvalue |λ| = {omega:.3g} rad/s needs "
                         f"{'infinitely many' if not math.isfinite(steps) else f'{steps:.3g}'}"
                         f" RK4 substeps per sample"
                         + (f" (at most {max_substeps})" if max_substeps is not None else "")
                         + "; check the plant parameters or lower dt")
    return max(1, math.ceil(steps))


@njit(cache=True, fastmath=False)
def _rhs(A, B, C, D, E, exps, zsc, x, u, out):
    n = x.shape[0]
    y = D * u
    for j in range(n):
        y += C[j] * x[j]
    for i in range(n):
        acc = B[i] * u
        for j in range(n):
            acc += A[i, j] * x[j]
        out[i] = acc
    for m in range(exps.shape[0]):
        if exps[m] > 0:
            z = ipow(y, exps[m])
        else:
            z = zeta1(exps[m], zsc[m], y)
        for i in range(n):
            out[i] += E[i, m] * z


@njit(cache=True, fastmath=False)
def rk4_hold(plant, x, u, work):
    """Advance one state ``x`` (shape (n,)) in place over one held sample ``u``.

    ``plant`` is an :class:`RK4Plant`, ``work`` :func:`rk4_work`.
    """
    A, B, C, D, E, exps, zsc, dt, n_sub = plant
    k1, k2, k3, k4, tmp = work
    n = x.shape[0]
    h = dt / n_sub
    for _ in range(n_sub):
        _rhs(A, B, C, D, E, exps, zsc, x, u, k1)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * h * k1[i]
        _rhs(A, B, C, D, E, exps, zsc, tmp, u, k2)
        for i in range(n):
            tmp[i] = x[i] + 0.5 * h * k2[i]
        _rhs(A, B, C, D, E, exps, zsc, tmp, u, k3)
        for i in range(n):
            tmp[i] = x[i] + h * k3[i]
        _rhs(A, B, C, D, E, exps, zsc, tmp, u, k4)
        for i in range(n):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def rk4_hold_batch(plant, X, U):
    """Advance a batch of states ``X`` (shape (n_plants, n)) in place over one sample.

    ``plant`` is an :class:`RK4Plant`; ``U`` has shape (n_plants,) and is held over the
    sample.
    """
    n = X.shape[1]
    work = (np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n))
    for b in range(X.shape[0]):
        rk4_hold(plant, X[b], U[b], work)


# Layout-independent parts of the structure-of-arrays RK4 step, shared by rk4_hold_soa and
# rk4_hold_soa_rows (inlined: the loops compile as if written in place).

@njit(cache=True, inline="always")
def _soa_pow(z, y, p):
    """``z = y**p`` column-wise as :func:`ipow` (``1.0*y == y`` exactly, then p − 1 products)."""
    for b in range(y.shape[0]):
        z[b] = y[b]
    for _r in range(p - 1):
        for b in range(y.shape[0]):
            z[b] *= y[b]


@njit(cache=True, inline="always")
def _soa_stage_end(st, h, x, tmp, K):
    """The next stage's argument ``tmp = x + c·K[st]`` after stage ``st`` < 3."""
    if st < 3:
        c = 0.5 * h if st < 2 else h
        for i in range(x.shape[0]):
            for b in range(x.shape[1]):
                tmp[i, b] = x[i, b] + c * K[st, i, b]


@njit(cache=True, inline="always")
def _soa_combine(h, x, K):
    """``x += h/6·(K1 + 2 K2 + 2 K3 + K4)``."""
    h6 = h / 6.0
    for i in range(x.shape[0]):
        for b in range(x.shape[1]):
            x[i, b] += h6 * (K[0, i, b] + 2.0 * K[1, i, b] + 2.0 * K[2, i, b] + K[3, i, b])


@njit(cache=True, inline="always")
def _soa_load(X, U, lo, x, u):
    """Copy columns ``lo…`` of the states ``X`` and inputs ``U`` into the work arrays."""
    for b in range(x.shape[1]):
        u[b] = U[lo + b]
        for i in range(x.shape[0]):
            x[i, b] = X[i, lo + b]


@njit(cache=True, inline="always")
def _soa_store(x, X, lo, update, finite):
    """Write the finite new states back to columns ``lo…`` of ``X``; flag the others."""
    for b in range(x.shape[1]):
        ok = True
        for i in range(x.shape[0]):
            if not np.isfinite(x[i, b]):
                ok = False
        finite[lo + b] = ok
        if ok and update[lo + b]:
            for i in range(x.shape[0]):
                X[i, lo + b] = x[i, b]


@njit(cache=True, inline="always")
def _soa_linear(A, B, C, D, src, u, y, K, st):
    """Stage ``st``'s linear part: ``y = D u + C src`` and ``K[st] = B u + A src``.

    Plant index innermost everywhere (stride-1, vectorisable); per plant the additions
    happen in the same order as in :func:`_rhs`, so results are bitwise equal.
    """
    n = src.shape[0]
    m = src.shape[1]
    for b in range(m):
        y[b] = D * u[b]
    for j in range(n):
        cj = C[j]
        for b in range(m):
            y[b] += cj * src[j, b]
    for i in range(n):
        bi = B[i]
        for b in range(m):
            K[st, i, b] = bi * u[b]
        for j in range(n):
            aij = A[i, j]
            for b in range(m):
                K[st, i, b] += aij * src[j, b]


def _make_rk4_soa(user=None):
    """:func:`rk4_hold_soa`, or its variant for a plant with user basis terms.

    ``user`` is ``None`` (built-in terms only: the module-level :func:`rk4_hold_soa`,
    cached on disk) or ``(call, slots)`` with ``call(slot, y)`` a compiled dispatcher of the
    user functions and ``slots[q]`` the user slot of term ``q`` (−1: built-in).  The user
    variant closes over ``call``, so numba cannot cache it on disk: it compiles once per
    process.  Passing the user function as an argument instead (a first-class function
    type) was measured to cost 5–10 µs of argument typing per kernel call, more than a
    whole 10-plant environment step.
    """
    USER = user is not None
    call, SLOTS = user if USER else (None, (-1,))

    @njit(cache=not USER)
    def rk4_hold_soa(plant, X, U, lo, hi, update, finite):
        """Advance columns ``lo:hi`` of a structure-of-arrays batch over one held sample.

        Parameters
        ----------
        plant : RK4Plant
            The plant and its discretisation (:func:`rk4_plant`).
        X : ndarray, shape (n, n_plants)
            States, modified in place.
        U : ndarray, shape (n_plants,)
            Held inputs.
        lo, hi : int
            Column range.
        update : ndarray of bool, shape (n_plants,)
            Plants to advance; the others keep their state.
        finite : ndarray of bool, shape (n_plants,)
            Output: whether the advanced state is finite.  A plant whose new state is not
            finite keeps its previous state (the caller decides what that means, e.g. the
            environment terminates the episode), so no state is ever overwritten by NaN.

        Notes
        -----
        The work arrays are allocated here, not passed in: LLVM then knows they do not
        alias ``X`` and vectorises the plant loops (measured 1.5x faster than with
        caller-provided work arrays).
        """
        A, B, C, D, E, exps, zsc, dt, n_sub = plant
        n = X.shape[0]
        s = exps.shape[0]
        m = hi - lo
        h = dt / n_sub
        x = np.empty((n, m))
        u = np.empty(m)
        _soa_load(X, U, lo, x, u)
        K = np.empty((4, n, m))
        tmp = np.empty((n, m))
        y = np.empty(m)
        z = np.empty(m)
        for _ in range(n_sub):
            for st in range(4):
                src = x if st == 0 else tmp
                _soa_linear(A, B, C, D, src, u, y, K, st)
                for q in range(s):
                    if USER and SLOTS[q] >= 0:  # a user function
                        for b in range(m):
                            z[b] = call(SLOTS[q], y[b])
                    elif exps[q] > 0:
                        _soa_pow(z, y, exps[q])
                    else:
                        for b in range(m):
                            z[b] = zeta1(exps[q], zsc[q], y[b])
                    for i in range(n):
                        eiq = E[i, q]
                        for b in range(m):
                            K[st, i, b] += eiq * z[b]
                _soa_stage_end(st, h, x, tmp, K)
            _soa_combine(h, x, K)
        _soa_store(x, X, lo, update, finite)

    return rk4_hold_soa


rk4_hold_soa = _make_rk4_soa(None)


@njit(cache=True)
def rk4_hold_soa_rows(plant, X, U, update, finite):
    """:func:`rk4_hold_soa` over all columns with a plant per column (perturbed tasks).

    ``plant`` (:class:`RK4Plant`) holds plant ``b``'s arrays at index ``b``, ``A`` (B, n, n),
    ``B``/``C`` (B, n), ``D`` (B,), ``E`` (B, n, s); built-in basis terms only.  Per plant
    the operations are those of :func:`rk4_hold` in the same order, so the states are
    bitwise the same as plant-by-plant :func:`rk4_hold` calls (tested).  Measured at 10 and
    1000 plants: 6–11× faster than those calls, whose per-call overhead dominated a 2-state
    plant.
    """
    PA, PB, PC, PD, PE, exps, zsc, dt, n_sub = plant
    n = X.shape[0]
    s = exps.shape[0]
    m = X.shape[1]
    h = dt / n_sub
    x = np.empty((n, m))
    u = np.empty(m)
    _soa_load(X, U, 0, x, u)
    K = np.empty((4, n, m))
    tmp = np.empty((n, m))
    y = np.empty(m)
    z = np.empty(m)
    for _ in range(n_sub):
        for st in range(4):
            src = x if st == 0 else tmp
            for b in range(m):
                y[b] = PD[b] * u[b]
            for j in range(n):
                for b in range(m):
                    y[b] += PC[b, j] * src[j, b]
            for i in range(n):
                for b in range(m):
                    K[st, i, b] = PB[b, i] * u[b]
                for j in range(n):
                    for b in range(m):
                        K[st, i, b] += PA[b, i, j] * src[j, b]
            for q in range(s):
                if exps[q] > 0:
                    _soa_pow(z, y, exps[q])
                else:
                    for b in range(m):
                        z[b] = zeta1(exps[q], zsc[q], y[b])
                for i in range(n):
                    for b in range(m):
                        K[st, i, b] += PE[b, i, q] * z[b]
            _soa_stage_end(st, h, x, tmp, K)
        _soa_combine(h, x, K)
    _soa_store(x, X, 0, update, finite)

_USER_KERNELS: dict = {}


def _chain(funcs):
    """Compiled ``call(slot, y)``: user function number ``slot`` at ``y``."""
    f0 = funcs[0]
    if len(funcs) == 1:
        @njit
        def call(slot, y):
            return f0(y)
        return call
    rest = _chain(funcs[1:])

    @njit
    def call(slot, y):
        if slot == 0:
            return f0(y)
        return rest(slot - 1, y)
    return call


def user_kernels(basis: Basis):
    """``(rk4_hold_soa, simulate_kernel)`` for a basis with user terms (kept per process).

    Both close over the user functions (see :func:`_make_rk4_soa`); the simulation kernel
    steps every plant of the batch at once with the structure-of-arrays RK4, which does
    the floating-point operations of :func:`rk4_hold` in the same order.
    """
    key = tuple(basis.user_funcs)
    if key not in _USER_KERNELS:
        slots, k = [], 0
        for t in basis:
            slots.append(k if t.kind == "user" else -1)
            k += t.kind == "user"
        rk4 = _make_rk4_soa((_chain(key), tuple(slots)))

        @njit
        def sim_kernel(plant, X, U, u_prev, Y):
            C, D = plant.C, plant.D
            n_pl, N = U.shape
            n = X.shape[1]
            XS = np.empty((n, n_pl))
            for b in range(n_pl):
                for j in range(n):
                    XS[j, b] = X[b, j]
            up = u_prev.copy()
            ones = np.ones(n_pl, dtype=np.bool_)
            fin = np.ones(n_pl, dtype=np.bool_)
            u = np.empty(n_pl)
            for k in range(N):
                for b in range(n_pl):
                    y = D * up[b]
                    for j in range(n):
                        y += C[j] * XS[j, b]
                    Y[b, k] = y
                    u[b] = U[b, k]
                rk4(plant, XS, u, 0, n_pl, ones, fin)
                for b in range(n_pl):
                    if not fin[b]:
                        for j in range(n):
                            XS[j, b] = np.nan
                    up[b] = U[b, k]
            for b in range(n_pl):
                for j in range(n):
                    X[b, j] = XS[j, b]

        _USER_KERNELS[key] = (rk4, sim_kernel)
    return _USER_KERNELS[key]


# Largest exponent and number of monomials for which the fused second-order kernel is
# used; beyond them the unrolled code would grow without measured benefit.
N2_MAX_EXPONENT = 9
N2_MAX_MONOMIALS = 8


@njit(cache=True, inline="always")
def _rhs_n2(A, B, C, D, E, exps, x0, x1, u):
    """Right-hand side of a second-order plant in scalars, in :func:`_rhs`'s order."""
    y = D * u
    y += C[0] * x0
    y += C[1] * x1
    k0 = B[0] * u
    k0 += A[0, 0] * x0
    k0 += A[0, 1] * x1
    k1 = B[1] * u
    k1 += A[1, 0] * x0
    k1 += A[1, 1] * x1
    for q in range(len(exps)):
        z = y  # == ipow(y, p): 1.0 * y is y exactly, then p - 1 products
        for _ in range(exps[q] - 1):
            z *= y
        k0 += E[0, q] * z
        k1 += E[1, q] * z
    return k0, k1


@njit(cache=True, inline="always")
def rk4_hold_soa_n2(plant, exps, X, U, lo, hi, update, finite):
    """:func:`rk4_hold_soa` for second-order plants, fused into one pass per substep.

    Same arguments and results as :func:`rk4_hold_soa` (bitwise: per plant the
    floating-point operations are in :func:`_rhs`'s order), except that the exponents are
    passed as ``exps``, a tuple of ints (``plant.exps`` is not read), and ``X`` has exactly
    two rows.

    Notes
    -----
    Meant to be inlined into a kernel in which ``exps`` is a compile-time constant (a
    closure variable, see ``fblin_gym/envs/_kernels.py``).  LLVM then unrolls the
    monomial loops, the derivative of a plant stays in registers and the plant loop
    vectorises.  Measured at 1000 Duffing plants, 4 substeps: 20 µs per sample against
    49 µs for :func:`rk4_hold_soa`, whose separate loops per stage pay for loads and
    stores of every intermediate.  With a run-time ``exps`` tuple the same code takes
    75 µs, so do not call it that way on a hot path.
    """
    A, B, C, D, E = plant.A, plant.B, plant.C, plant.D, plant.E
    dt, n_sub = plant.dt, plant.n_sub
    h = dt / n_sub
    c = 0.5 * h
    h6 = h / 6.0
    m = hi - lo
    xa = np.empty(m)
    xb = np.empty(m)
    uu = np.empty(m)
    for b in range(m):
        xa[b] = X[0, lo + b]
        xb[b] = X[1, lo + b]
        uu[b] = U[lo + b]
    for _ in range(n_sub):
        for b in range(m):
            u = uu[b]
            x0 = xa[b]
            x1 = xb[b]
            a0, a1 = _rhs_n2(A, B, C, D, E, exps, x0, x1, u)
            b0, b1 = _rhs_n2(A, B, C, D, E, exps, x0 + c * a0, x1 + c * a1, u)
            c0, c1 = _rhs_n2(A, B, C, D, E, exps, x0 + c * b0, x1 + c * b1, u)
            d0, d1 = _rhs_n2(A, B, C, D, E, exps, x0 + h * c0, x1 + h * c1, u)
            xa[b] = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            xb[b] = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
    for b in range(m):
        x0 = xa[b]
        x1 = xb[b]
        ok = np.isfinite(x0) and np.isfinite(x1)
        finite[lo + b] = ok
        if ok and update[lo + b]:
            X[0, lo + b] = x0
            X[1, lo + b] = x1


@njit(cache=True)
def _simulate(plant, X, U, u_prev, Y):
    C, D = plant.C, plant.D
    n_pl, N = U.shape
    n = X.shape[1]
    work = (np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n))
    for b in range(n_pl):
        x = X[b]
        up = u_prev[b]
        for k in range(N):
            y = D * up
            for j in range(n):
                y += C[j] * x[j]
            Y[b, k] = y
            rk4_hold(plant, x, U[b, k], work)
            up = U[b, k]


def _broadcast(name: str, value, shape: tuple[int, ...], accepted: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    try:
        a = np.array(np.broadcast_to(a, shape))
    except ValueError:
        raise ValueError(f"{name} must have shape {accepted}, got {a.shape}") from None
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


def simulate(sys: LureSystem, u, dt: float, x0=None, n_sub: int | None = None,
             u_prev=None, return_state: bool = False):
    """Simulate a batch of plants under piecewise-constant input.

    Parameters
    ----------
    sys : LureSystem
    u : ndarray, shape (n_plants, N) or (N,)
        Input samples, each held for ``dt``.
    dt : float
        Sample time [s].
    x0 : ndarray, shape (n_plants, n) or (n,), optional
        Initial states (zeros by default).
    n_sub : int, optional
        RK4 substeps per sample; by default :func:`rk4_substeps` at zero amplitude
        (the linear part), since the response amplitude is not known beforehand.
    u_prev : ndarray, shape (n_plants,), optional
        Input before the first sample (enters ``y[0]`` through ``D``).
    return_state : bool
        Also return the final states.

    Returns
    -------
    y : ndarray, same leading shape as ``u``
        Output samples ``y[k] = C x(t_k) + D u[k-1]``.
    x_end : ndarray, shape (n_plants, n)
        Final states, only if ``return_state``.
    """
    u = np.asarray(u, dtype=np.float64)
    squeeze = u.ndim == 1
    U = np.ascontiguousarray(np.atleast_2d(u))
    if U.ndim != 2:
        raise ValueError(f"u must have shape (n_plants, N) or (N,), got {u.shape}")
    if not np.all(np.isfinite(U)):
        raise ValueError("u must be finite")
    n_pl = U.shape[0]
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    X = np.zeros((n_pl, sys.order)) if x0 is None else _broadcast(
        "x0", x0, (n_pl, sys.order), f"({sys.order},) or ({n_pl}, {sys.order})")
    up = np.zeros(n_pl) if u_prev is None else _broadcast(
        "u_prev", u_prev, (n_pl,), f"() or ({n_pl},)")
    if n_sub is None:
        n_sub = rk4_substeps(sys, dt)
    if isinstance(n_sub, bool) or int(n_sub) != n_sub or int(n_sub) < 1:
        raise ValueError(f"n_sub must be an integer >= 1, got {n_sub!r}")
    Y = np.empty_like(U)
    kernel = user_kernels(sys.basis)[1] if sys.basis.has_user else _simulate
    kernel(rk4_plant(sys, dt, n_sub), X, U, up, Y)
    y = Y[0] if squeeze else Y
    if return_state:
        return y, (X[0] if squeeze else X)
    return y
