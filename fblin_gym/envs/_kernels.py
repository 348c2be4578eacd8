"""Compiled per-sample kernels that wire plant, reference, noise, reward and observation.

The physics lives in :mod:`fblin_gym.systems`; these kernels only sequence one agent
sample for a batch of independent environments so that the single and the vector
environment run the very same code (and therefore agree bitwise).

State arrays
------------
``XS`` float64 (n, B): plant states, structure-of-arrays (plant index innermost).
``XR`` float64 (B, n): reference states.
``ST`` float64 (B, 3): ``[u_prev, y_meas, y_fb]`` (``y_fb``: the last sensor sample fed
back by a digital plant nonlinearity; unused by continuous plants).
``IT`` int64 (B, 6): ``[t, K, noise_index, n_clipped, i, k]`` with ``t`` the agent-sample
index, ``K`` the number of outer samples in the episode, and ``t = k·np_max + i``.
``YR`` float64 (B, np_max): ``y_ref(1 … np_max | k)`` of the current outer period.
``V`` float64 (K_max, B): outer-rate task samples.
``NB`` float64 (chunk, B): pre-drawn standard normal noise.

Time-major ``V`` and ``NB`` keep the plants of one sample on the same memory pages:
row-major per plant put them 32 KB apart and TLB misses made the step 5x slower.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from ..systems.simulate import (
    N2_MAX_EXPONENT,
    N2_MAX_MONOMIALS,
    rk4_hold_soa,
    rk4_hold_soa_n2,
    rk4_hold_soa_rows,
)

# Rows of the info array INFO (N_INFO, B) (see envs/core.py INFO_KEYS).
I_YTRUE, I_YMEAS, I_YREF, I_V, I_U, I_CLIP = 0, 1, 2, 3, 4, 5
N_INFO = 6
# Bits of a step kernel's return code (-1: non-finite input, nothing changed).
CODE_REFILL, CODE_DONE = 1, 2


@njit(cache=True)
def _preview(Ad, Bd, Cr, XR, YR, v, tmp=None):
    """Advance the reference state ``XR`` (n,) over one outer period with ``v`` held.

    Writes ``YR[j] = y_ref(j+1 | k)`` for j = 0 … Np-1.  ``tmp`` (n,) is scratch space;
    the step kernels pass one in (an allocation per call cost ≈ 5 % of a 1000-env step,
    since all rows refresh on the same sample).
    """
    n = XR.shape[0]
    if tmp is None:
        tmp = np.empty(n)
    for j in range(YR.shape[0]):
        for a in range(n):
            acc = Bd[a] * v
            for c in range(n):
                acc += Ad[a, c] * XR[c]
            tmp[a] = acc
        y = 0.0
        for a in range(n):
            XR[a] = tmp[a]
            y += Cr[a] * tmp[a]
        YR[j] = y


@njit(cache=True, inline="always")
def _tick(IT, b, i, k, np_max):
    """Advance the sub-sample counter of row ``b``; returns the new ``i`` (0: new period).

    Counters instead of ``t // np_max``: numba's signed floor division (sign fix-up and
    zero check) cost ≈ 25 ns per row and step, a quarter of the 1000-env step.
    """
    i += 1
    if i == np_max:
        i = 0
        IT[b, 5] = k + 1
    IT[b, 4] = i
    return i


@njit(cache=True, inline="always")
def _obs_row(b, XS, ST, IT, V, YR, np_max, ideal, OBS):
    K = IT[b, 1]
    i = IT[b, 4]
    k = IT[b, 5]
    OBS[b, 0] = ST[b, 1]
    OBS[b, 1] = ST[b, 0]
    OBS[b, 2] = V[k, b] if k < K else 0.0
    OBS[b, 3] = i
    last = YR[b, np_max - 1]
    for j in range(np_max):
        src = i + j
        OBS[b, 4 + j] = YR[b, src] if src < np_max else last
    if ideal:
        for a in range(XS.shape[0]):
            OBS[b, 4 + np_max + a] = XS[a, b]


@njit(cache=True)
def write_obs(XS, ST, IT, V, YR, np_max, ideal, OBS):
    """Fill every observation row from the state arrays (layout: envs/core.py)."""
    for b in range(OBS.shape[0]):
        _obs_row(b, XS, ST, IT, V, YR, np_max, ideal, OBS)


@njit(cache=True)
def reset_rows(rows, XS, XR, ST, IT, V, YR, NB, Cp, Ad, Bd, Cr, noise_std):
    """Initialise ``rows`` after their XS columns, V, NB and IT[:, 1] were set."""
    for r in range(rows.shape[0]):
        b = rows[r]
        IT[b, 0] = 0
        IT[b, 3] = 0
        IT[b, 4] = 0
        IT[b, 5] = 0
        ST[b, 0] = 0.0
        y = 0.0
        for a in range(XS.shape[0]):
            y += Cp[a] * XS[a, b]
        ym = y + noise_std * NB[0, b]
        IT[b, 2] = 1
        ST[b, 1] = ym
        ST[b, 2] = ym
        for a in range(XR.shape[1]):
            XR[b, a] = 0.0
        v0 = V[0, b] if IT[b, 1] > 0 else 0.0
        _preview(Ad, Bd, Cr, XR[b], YR[b], v0)


@functools.cache
def step_lure_kernel(exps2=None, user_rk4=None):
    """The step kernel for continuous Lur'e plants, optionally fused for order 2.

    Parameters
    ----------
    exps2 : tuple of int, optional
        ``None``: the generic kernel (any order, exponents at run time).  A tuple: the
        kernel for second-order plants with exactly these monomial exponents, which
        integrates with :func:`~fblin_gym.systems.simulate.rk4_hold_soa_n2` with the
        exponents as compile-time constants (2.4x faster RK4 at 1000 plants, measured;
        bitwise the same results).
    user_rk4 : numba dispatcher, optional
        The structure-of-arrays RK4 of a plant with user basis terms
        (:func:`fblin_gym.systems.simulate.user_kernels`); such a kernel closes over a
        compiled function and is compiled once per process (not cached on disk).

    Notes
    -----
    The kernel is a closure so that ``exps2`` is a constant for LLVM.  It closes over
    plain ints and tuples only, which numba's on-disk cache keys by value; a closure
    over another compiled function would not be cached across processes (the
    dispatcher pickles with a per-process id), which is why the bookkeeping is not
    split into a second closure.
    """
    FUSED = exps2 is not None
    USER = user_rk4 is not None
    # (a placeholder in the generic kernel, whose fused branch is never taken)
    EXPS = tuple(int(p) for p in exps2) if FUSED else (2,)
    rk4_user = user_rk4

    @njit(cache=not USER)
    def step_lure(A, Bp, Cp, Dp, E, exps, zsc, dt, n_sub, Ad, Bd, Cr, np_max,
                  u_max, y_max,
                  y_scale, noise_std, ideal, XS, XR, ST, IT, V, YR, NB, U, active,
                  OBS, REW, TERM, TRUNC, INFO, UE, XSAVE, FIN):
        """One agent sample of a batch of continuous Lur'e plants (RK4, ZOH input).

        Rows with ``active[b] == False`` are left untouched.

        Returns
        -------
        int
            -1 if an input was not finite (then nothing was changed); otherwise the sum
            of :data:`CODE_REFILL` (some row's noise buffer is used up: refill before
            the next step) and :data:`CODE_DONE` (some row terminated or truncated).
        """
        B = XS.shape[1]
        for b in range(B):
            if not np.isfinite(U[b]):
                return -1
        n = XS.shape[0]
        tmp = np.empty(n)
        inv_scale = 1.0 / y_scale
        for b in range(B):
            u = U[b]
            clipped = 0.0
            if u > u_max:
                u = u_max
                clipped = 1.0
            elif u < -u_max:
                u = -u_max
                clipped = 1.0
            UE[b] = u
            INFO[I_CLIP, b] = clipped
        # inactive rows keep their state; a row whose new state is not finite keeps its
        # last finite state and terminates (FIN[b] is False)
        if FUSED:
            rk4_hold_soa_n2(A, Bp, Cp, Dp, E, EXPS, XS, UE, dt, n_sub, 0, B, active, FIN)
        elif USER:
            rk4_user(A, Bp, Cp, Dp, E, exps, zsc, XS, UE, dt, n_sub, 0, B, active, FIN)
        else:
            rk4_hold_soa(A, Bp, Cp, Dp, E, exps, zsc, XS, UE, dt, n_sub, 0, B, active, FIN)
        # The per-row bookkeeping below is repeated in envs/beam.py::step_beam on purpose:
        # moving it into a shared njit function (inline="always" or a plain call) made this
        # kernel 3x slower at 1000 envs (75 -> 235 us per step, measured).  Keep the copies
        # in step.
        for b in range(B):
            if not active[b]:
                continue
            u = UE[b]
            if INFO[I_CLIP, b] > 0.0:
                IT[b, 3] += 1
            finite = FIN[b]
            y = Dp * u
            for a in range(n):
                y += Cp[a] * XS[a, b]
            t = IT[b, 0]
            i = IT[b, 4]
            k = IT[b, 5]
            v = V[k, b] if k < IT[b, 1] else 0.0
            y_ref = YR[b, i]
            e = (y - y_ref) * inv_scale
            t += 1
            IT[b, 0] = t
            i = _tick(IT, b, i, k, np_max)
            if i == 0:
                k_new = k + 1
                v_new = V[k_new, b] if k_new < IT[b, 1] else 0.0
                _preview(Ad, Bd, Cr, XR[b], YR[b], v_new, tmp)
            ym = y + noise_std * NB[IT[b, 2], b]
            IT[b, 2] += 1
            ST[b, 0] = u
            ST[b, 1] = ym
            ST[b, 2] = ym
            unsafe = (not finite) or abs(y) > y_max
            TERM[b] = unsafe
            TRUNC[b] = t >= IT[b, 1] * np_max
            # An unsafe sample is charged as an error of 2·y_max: finite and worse than
            # any in-range sample.
            REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
            INFO[I_YTRUE, b] = y
            INFO[I_YMEAS, b] = ym
            INFO[I_YREF, b] = y_ref
            INFO[I_V, b] = v
            INFO[I_U, b] = u
            _obs_row(b, XS, ST, IT, V, YR, np_max, ideal, OBS)
        return status_code(IT, NB, 1, TERM, TRUNC)

    return step_lure


@njit(cache=True)
def status_code(IT, NB, noise_per_step, TERM, TRUNC):
    """Return code of a step kernel: refill flag + done flag (see :func:`step_lure`).

    Computed in the kernel so that the Python shell needs no ``.any()`` reductions
    (two of them cost ≈ 3 µs of a 10-env step, measured).
    """
    code = 0
    for b in range(IT.shape[0]):
        if IT[b, 2] > NB.shape[0] - noise_per_step:
            code = CODE_REFILL
            break
    for b in range(TERM.shape[0]):
        if TERM[b] or TRUNC[b]:
            return code + CODE_DONE
    return code


# The generic kernel (any plant order).
step_lure = step_lure_kernel(None)


def lure_kernel(spec):
    """Kernel and plant arguments for a continuous :class:`~fblin_gym.systems.LureSystem`.

    Returns ``(kernel, plant_args, noise_per_step, generic)``; the kernel is called as
    ``kernel(*plant_args, Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal,
    XS, XR, ST, IT, V, YR, NB, U, active, OBS, REW, TERM, TRUNC, INFO, UE, XSAVE, FIN)`` and
    returns 0 (ok), -1 (non-finite input, nothing changed) or 1 (some row has fewer
    than ``noise_per_step`` pre-drawn noise samples left: refill before the next step).
    """
    from ..systems import plant_arrays

    plant = spec.plant
    # the fused kernel indexes the exponent tuple, so it needs at least one monomial
    fused = (plant.order == 2 and plant.basis.is_monomial
             and 1 <= len(plant.basis) <= N2_MAX_MONOMIALS
             and all(p <= N2_MAX_EXPONENT for p in plant.basis.exponents))
    exps = plant.basis.exponents if fused else None
    if plant.basis.has_user:
        from ..systems.simulate import user_kernels

        kernel = generic = step_lure_kernel(None, user_kernels(plant.basis)[0])
    else:
        kernel = step_lure_kernel(tuple(exps) if fused else None)
        generic = step_lure
    return kernel, (*plant_arrays(plant), float(spec.dt), int(spec.substeps())), 1, generic


# Plant type → function(spec) returning (kernel, plant_args, noise_per_step).  A new plant kind adds
# its entry with :func:`register_plant_kernel` (see envs/beam.py).
PLANT_KERNELS: dict = {}


def register_plant_kernel(plant_type, factory) -> None:
    """Declare how environments step plants of ``plant_type``."""
    PLANT_KERNELS[plant_type] = factory


def kernel_for(spec):
    """``(kernel, plant_args, noise_per_step, generic)`` for ``spec.plant``.

    ``generic`` is a module-level kernel with the same arguments and bitwise the same
    results as ``kernel`` (which may be a specialised closure), for compiled loops that
    call it statically (:mod:`fblin_gym.envs.fused`).

    Raises a clear ``TypeError`` for a plant type without a registered kernel.
    """
    for typ, factory in PLANT_KERNELS.items():
        if isinstance(spec.plant, typ):
            return factory(spec)
    raise TypeError(f"no environment kernel for plant type {type(spec.plant).__name__}; "
                    f"known: {[t.__name__ for t in PLANT_KERNELS]}")


def _register_lure():
    from ..systems import LureSystem

    register_plant_kernel(LureSystem, lure_kernel)


_register_lure()


# -- per-row plants (perturbed tasks) ---------------------------------------------------
# A perturbed task draws one plant per sub-environment at every reset, so the plant and
# target arrays carry a leading row axis and the kernels loop over plants with each row's
# matrices.  These kernels serve domain-randomised training and robustness protocols,
# where a few hundred plants at most are stepped; the fast fixed-plant kernels above are
# unchanged.  Their bookkeeping is one shared function (the fast kernels keep their inline
# copies, see the note in step_lure_kernel: a call cost 3x there, it does not matter here).


@njit(cache=True)
def _preview_row(RA, RB, RC, r, XR, YR, v):
    """:func:`_preview` with the target ``(RA[r], RB[r], RC[r])`` of row ``r``."""
    n = XR.shape[0]
    tmp = np.empty(n)
    for j in range(YR.shape[0]):
        for a in range(n):
            acc = RB[r, a] * v
            for c in range(n):
                acc += RA[r, a, c] * XR[c]
            tmp[a] = acc
        y = 0.0
        for a in range(n):
            XR[a] = tmp[a]
            y += RC[r, a] * tmp[a]
        YR[j] = y


@njit(cache=True)
def reset_rows_per_row(rows, XS, XR, ST, IT, V, YR, NB, PC, PD, RA, RB, RC, noise_std):
    """:func:`reset_rows` for per-row plants (output vector ``PC[b]``, target of row ``b``)."""
    for r in range(rows.shape[0]):
        b = rows[r]
        IT[b, 0] = 0
        IT[b, 3] = 0
        IT[b, 4] = 0
        IT[b, 5] = 0
        ST[b, 0] = 0.0
        y = 0.0
        for a in range(XS.shape[0]):
            y += PC[b, a] * XS[a, b]
        ym = y + noise_std * NB[0, b]
        IT[b, 2] = 1
        ST[b, 1] = ym
        ST[b, 2] = ym
        for a in range(XR.shape[1]):
            XR[b, a] = 0.0
        v0 = V[0, b] if IT[b, 1] > 0 else 0.0
        _preview_row(RA, RB, RC, b, XR[b], YR[b], v0)


@njit(cache=True, inline="always")
def bookkeep_rows(Y, YM, YFB, noise_inc, RA, RB, RC, np_max, y_max, y_scale, ideal, XS, XR,
                  ST, IT, V, YR, NB, active, OBS, REW, TERM, TRUNC, INFO, UE, FIN,
                  noise_per_step):
    """Clock, reference preview, reward, flags, info and observation of every active row.

    ``Y``, ``YM``, ``YFB`` (B,) are the true output, the measurement and the fed-back sensor
    sample after the plant step; ``FIN[b]`` whether row ``b``'s new state is finite;
    ``noise_inc`` the noise draws a row consumed.  Same semantics as the bookkeeping of
    :func:`step_lure_kernel` (an unsafe sample is charged as an error of 2·y_max).
    """
    B = XS.shape[1]
    inv_scale = 1.0 / y_scale
    for b in range(B):
        if not active[b]:
            continue
        u = UE[b]
        if INFO[I_CLIP, b] > 0.0:
            IT[b, 3] += 1
        y = Y[b]
        t = IT[b, 0]
        i = IT[b, 4]
        k = IT[b, 5]
        v = V[k, b] if k < IT[b, 1] else 0.0
        y_ref = YR[b, i]
        e = (y - y_ref) * inv_scale
        t += 1
        IT[b, 0] = t
        i = _tick(IT, b, i, k, np_max)
        if i == 0:
            k_new = k + 1
            v_new = V[k_new, b] if k_new < IT[b, 1] else 0.0
            _preview_row(RA, RB, RC, b, XR[b], YR[b], v_new)
        IT[b, 2] += noise_inc
        ST[b, 0] = u
        ST[b, 1] = YM[b]
        ST[b, 2] = YFB[b]
        unsafe = (not FIN[b]) or abs(y) > y_max
        TERM[b] = unsafe
        TRUNC[b] = t >= IT[b, 1] * np_max
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = YM[b]
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        _obs_row(b, XS, ST, IT, V, YR, np_max, ideal, OBS)
    return status_code(IT, NB, noise_per_step, TERM, TRUNC)


@njit(cache=True)
def _clip_inputs(U, u_max, UE, INFO):
    for b in range(U.shape[0]):
        if not np.isfinite(U[b]):
            return False
    for b in range(U.shape[0]):
        u = U[b]
        clipped = 0.0
        if u > u_max:
            u = u_max
            clipped = 1.0
        elif u < -u_max:
            u = -u_max
            clipped = 1.0
        UE[b] = u
        INFO[I_CLIP, b] = clipped
    return True


@njit(cache=True)
def step_lure_rows(PA, PB, PC, PD, PE, exps, zsc, dt, n_sub, RA, RB, RC, np_max,
                   u_max, y_max, y_scale, noise_std, ideal, XS, XR, ST, IT, V, YR, NB, U,
                   active, OBS, REW, TERM, TRUNC, INFO, UE, XSAVE, FIN):
    """One agent sample of continuous Lur'e plants with a plant per row (RK4, ZOH input).

    ``PA`` (B, n, n), ``PB``/``PC`` (B, n), ``PD`` (B,), ``PE`` (B, n, s): each row's plant;
    ``RA``, ``RB``, ``RC``: each row's target (its plant's linear part, ZOH at ``dt``).
    Otherwise the calling convention and return code of :func:`step_lure_kernel`.
    """
    if not _clip_inputs(U, u_max, UE, INFO):
        return -1
    B = XS.shape[1]
    n = XS.shape[0]
    Y = np.empty(B)
    YM = np.empty(B)
    # a row whose new state is not finite keeps its last finite state (FIN[b] False)
    rk4_hold_soa_rows(PA, PB, PC, PD, PE, exps, zsc, XS, UE, dt, n_sub, active, FIN)
    for b in range(B):
        if not active[b]:
            continue
        y = PD[b] * UE[b]
        for a in range(n):
            y += PC[b, a] * XS[a, b]
        Y[b] = y
        YM[b] = y + noise_std * NB[IT[b, 2], b]
    return bookkeep_rows(Y, YM, YM, 1, RA, RB, RC, np_max, y_max, y_scale, ideal, XS, XR, ST,
                         IT, V, YR, NB, active, OBS, REW, TERM, TRUNC, INFO, UE, FIN, 1)


class LureRows:
    """Per-row plant and target arrays of a perturbed continuous Lur'e task."""

    def __init__(self, spec, n: int):
        p = spec.plant
        if p.basis.has_user:
            raise NotImplementedError("perturbed tasks with user basis terms are not "
                                      "supported (use built-in terms for the family)")
        nx, s = p.order, len(p.basis)
        self.spec = spec
        self.PA = np.zeros((n, nx, nx))
        self.PB = np.zeros((n, nx))
        self.PC = np.zeros((n, nx))
        self.PD = np.zeros(n)
        self.PE = np.zeros((n, nx, s))
        self.RA = np.zeros((n, nx, nx))
        self.RB = np.zeros((n, nx))
        self.RC = np.zeros((n, nx))
        self.n_sub = int(spec.substeps())
        for r in range(n):
            self.set_row(r, p)

    def set_row(self, r: int, plant) -> None:
        """Put ``plant`` (same order and basis as the nominal one) in row ``r``."""
        from ..systems import zoh

        if plant.order != self.spec.plant.order or plant.basis != self.spec.plant.basis:
            raise ValueError("a perturbed plant must keep the nominal order and basis")
        self.PA[r], self.PB[r], self.PC[r] = plant.A, plant.B, plant.C
        self.PD[r] = plant.D
        self.PE[r] = plant.E
        Ad, Bd = zoh(plant.A, plant.B, self.spec.dt)
        self.RA[r], self.RB[r], self.RC[r] = Ad, Bd, plant.C

    @property
    def plant_args(self) -> tuple:
        """Leading kernel arguments."""
        from ..systems.simulate import basis_arrays

        return (self.PA, self.PB, self.PC, self.PD, self.PE,
                *basis_arrays(self.spec.plant.basis), float(self.spec.dt), self.n_sub)

    @property
    def ref_args(self) -> tuple:
        """Per-row target arguments."""
        return (self.RA, self.RB, self.RC)

    @property
    def out_args(self) -> tuple:
        """``(PC, PD)`` for :func:`reset_rows_per_row`."""
        return (self.PC, self.PD)


# Plant type → (row-array class, kernel, noise_per_step(spec)) for perturbed tasks.
PLANT_ROW_KERNELS: dict = {}


def register_row_kernel(plant_type, rows_class, kernel, noise_per_step) -> None:
    """Declare how perturbed environments step plants of ``plant_type``."""
    PLANT_ROW_KERNELS[plant_type] = (rows_class, kernel, noise_per_step)


def row_kernel_for(spec, n: int):
    """``(rows, kernel, noise_per_step)`` of a perturbed task with ``n`` rows."""
    for typ, (cls, kernel, nps) in PLANT_ROW_KERNELS.items():
        if isinstance(spec.plant, typ):
            return cls(spec, n), kernel, nps(spec)
    raise TypeError(f"no per-row environment kernel for plant type "
                    f"{type(spec.plant).__name__}; known: "
                    f"{[t.__name__ for t in PLANT_ROW_KERNELS]}")


def _register_lure_rows():
    from ..systems import LureSystem

    register_row_kernel(LureSystem, LureRows, step_lure_rows, lambda spec: 1)


_register_lure_rows()
