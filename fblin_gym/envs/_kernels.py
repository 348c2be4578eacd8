"""Compiled per-sample kernels that wire plant, reference, noise, reward and observation.

The physics lives in :mod:`fblin_gym.systems`; these kernels only sequence one agent
sample for a batch of independent environments so that the single and the vector
environment run the very same code (and therefore agree bitwise).

Kernel arguments
----------------
A step kernel takes four named tuples, ``kernel(plant, consts, state, io)``:

- ``plant``: the plant's arrays, one bundle type per plant kind
  (:class:`~fblin_gym.systems.simulate.RK4Plant`,
  :class:`~fblin_gym.systems.beam.BeamFastPlant`);
- ``consts`` (:class:`EnvConsts`): target dynamics, rates, bounds, noise level;
- ``state`` (:class:`EnvState`): the episode state arrays;
- ``io`` (:class:`StepIO`): the input buffer, the per-step outputs and scratch arrays.

A perturbed task's kernels take the same bundles with a leading row axis on the plant and
target arrays (each row's plant).  The column layouts of ``IT``, ``ST`` and of the
observation are named in :mod:`fblin_gym.envs.layout`.  Python callers that step often call
the overload bound once with :func:`fblin_gym._jit.bound_call` (named tuples are typed
slowly by numba's dispatcher).

Time-major ``V`` and ``NB`` keep the plants of one sample on the same memory pages:
row-major per plant put them 32 KB apart and TLB misses made the step 5x slower.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..systems.simulate import (
    N2_MAX_EXPONENT,
    N2_MAX_MONOMIALS,
    RK4Plant,
    rk4_hold_soa,
    rk4_hold_soa_n2,
    rk4_hold_soa_rows,
    rk4_plant,
)
from .layout import (
    IT_I,
    IT_K,
    IT_K_OUTER,
    IT_NCLIP,
    IT_NOISE,
    IT_T,
    OBS_I,
    OBS_PREVIEW,
    OBS_U_PREV,
    OBS_V,
    OBS_Y_MEAS,
    ST_U_PREV,
    ST_Y_FB,
    ST_Y_MEAS,
)

# Rows of the info array INFO (N_INFO, B) (see envs/core.py INFO_KEYS).
I_YTRUE, I_YMEAS, I_YREF, I_V, I_U, I_CLIP = 0, 1, 2, 3, 4, 5
N_INFO = 6
# Row blocks of a parallel step kernel (numba deals them out to its threads).
PARALLEL_BLOCKS = 32
# Bits of a step kernel's return code (-1: non-finite input, nothing changed).
CODE_REFILL, CODE_DONE = 1, 2


class EnvConsts(NamedTuple):
    """Constants of a task: its target dynamics, rates, bounds and noise level.

    ``Ad`` (n, n), ``Bd``/``Cr`` (n,): the target (ZOH at the agent rate); a perturbed task
    holds each row's target, ``Ad`` (B, n, n), ``Bd``/``Cr`` (B, n).
    """

    Ad: np.ndarray
    Bd: np.ndarray
    Cr: np.ndarray
    np_max: int
    u_max: float
    y_max: float
    y_scale: float
    noise_std: float
    ideal: bool


class EnvState(NamedTuple):
    """Episode state arrays of a batch of ``B`` environments (updated in place)."""

    XS: np.ndarray
    """float64 (n, B): plant states, structure-of-arrays (plant index innermost)."""
    XR: np.ndarray
    """float64 (B, n): reference states."""
    ST: np.ndarray
    """float64 (B, N_ST): sensor values, columns ``ST_*`` (:mod:`~fblin_gym.envs.layout`)."""
    IT: np.ndarray
    """int64 (N_IT, B): counters, rows ``IT_*`` (:mod:`~fblin_gym.envs.layout`)."""
    V: np.ndarray
    """float64 (K_max, B): outer-rate task samples (time-major)."""
    YR: np.ndarray
    """float64 (B, np_max): ``y_ref(1 … np_max | k)`` of the current outer period."""
    NB: np.ndarray
    """float64 (chunk, B): pre-drawn standard normal noise (time-major)."""


class StepIO(NamedTuple):
    """Input, outputs and scratch arrays of one step kernel call (length ``B`` unless noted)."""

    U: np.ndarray
    """Plant inputs (read)."""
    active: np.ndarray
    """bool: rows to step (others are left untouched)."""
    OBS: np.ndarray
    """(B, obs_dim): observations (written)."""
    REW: np.ndarray
    TERM: np.ndarray
    TRUNC: np.ndarray
    INFO: np.ndarray
    """(N_INFO, B): the info block, rows ``I_*``."""
    UE: np.ndarray
    """Scratch: the clipped inputs."""
    XSAVE: np.ndarray
    """Scratch (n, B): saved states."""
    FIN: np.ndarray
    """Scratch, bool: whether a row's new state is finite."""


class EnvArgs(NamedTuple):
    """The four argument bundles of a step kernel, in call order."""

    plant: tuple
    """The plant bundle (:class:`RK4Plant`, ...)."""
    consts: EnvConsts
    state: EnvState
    io: StepIO


@njit(cache=True)
def preview(Ad, Bd, Cr, XR, YR, v, tmp=None):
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
def tick(IT, b, i, k, np_max):
    """Advance the sub-sample counter of row ``b``; returns the new ``i`` (0: new period).

    Counters instead of ``t // np_max``: numba's signed floor division (sign fix-up and
    zero check) cost ≈ 25 ns per row and step, a quarter of the 1000-env step.
    """
    i += 1
    if i == np_max:
        i = 0
        IT[IT_K_OUTER, b] = k + 1
    IT[IT_I, b] = i
    return i


@njit(cache=True, inline="always")
def obs_row(b, state, np_max, ideal, OBS):
    """Write the observation of row ``b`` (layout: :mod:`fblin_gym.envs.layout`)."""
    XS, ST, IT, V, YR = state.XS, state.ST, state.IT, state.V, state.YR
    K = IT[IT_K, b]
    i = IT[IT_I, b]
    k = IT[IT_K_OUTER, b]
    OBS[b, OBS_Y_MEAS] = ST[b, ST_Y_MEAS]
    OBS[b, OBS_U_PREV] = ST[b, ST_U_PREV]
    OBS[b, OBS_V] = V[k, b] if k < K else 0.0
    OBS[b, OBS_I] = i
    last = YR[b, np_max - 1]
    for j in range(np_max):
        src = i + j
        OBS[b, OBS_PREVIEW + j] = YR[b, src] if src < np_max else last
    if ideal:
        for a in range(XS.shape[0]):
            OBS[b, OBS_PREVIEW + np_max + a] = XS[a, b]


@njit(cache=True)
def write_obs(state, consts, OBS):
    """Fill every observation row from the state arrays (layout: :mod:`.layout`)."""
    for b in range(OBS.shape[0]):
        obs_row(b, state, consts.np_max, consts.ideal, OBS)


@njit(cache=True)
def reset_rows(rows, state, consts, Cp):
    """Initialise ``rows`` after their XS columns, V, NB and ``IT[IT_K]`` were set.

    ``Cp`` (n,) is the plant's output vector.
    """
    XS, XR, ST, IT, V, YR, NB = state
    Ad, Bd, Cr, noise_std = consts.Ad, consts.Bd, consts.Cr, consts.noise_std
    for r in range(rows.shape[0]):
        b = rows[r]
        IT[IT_T, b] = 0
        IT[IT_NCLIP, b] = 0
        IT[IT_I, b] = 0
        IT[IT_K_OUTER, b] = 0
        ST[b, ST_U_PREV] = 0.0
        y = 0.0
        for a in range(XS.shape[0]):
            y += Cp[a] * XS[a, b]
        ym = y + noise_std * NB[0, b]
        IT[IT_NOISE, b] = 1
        ST[b, ST_Y_MEAS] = ym
        ST[b, ST_Y_FB] = ym
        for a in range(XR.shape[1]):
            XR[b, a] = 0.0
        v0 = V[0, b] if IT[IT_K, b] > 0 else 0.0
        preview(Ad, Bd, Cr, XR[b], YR[b], v0)


@functools.cache
def step_lure_kernel(exps2=None, user_rk4=None, parallel=False):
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
    parallel : bool
        Whether the rows are split into :data:`PARALLEL_BLOCKS` blocks over numba's
        threads (``prange`` over the blocks).  Every row's operations are the same as in
        the serial kernel, so the results are bitwise equal; the split pays above
        :data:`PARALLEL_MIN_ROWS` rows.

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
    PARALLEL = bool(parallel)
    # a fixed number of row blocks, which numba's scheduler deals out to its threads: the
    # kernel does not depend on the thread count (a call of get_num_threads() in it would
    # keep numba from caching it on disk)
    NBLK = PARALLEL_BLOCKS if PARALLEL else 1

    @njit(cache=not USER, parallel=PARALLEL)
    def step_lure(plant, consts, state, io):
        """One agent sample of a batch of continuous Lur'e plants (RK4, ZOH input).

        ``plant`` is a :class:`RK4Plant`, ``consts`` an :class:`EnvConsts`, ``state``
        an :class:`EnvState` and ``io`` a :class:`StepIO`.  Rows with
        ``io.active[b] == False`` are left untouched.

        Returns
        -------
        int
            -1 if an input was not finite (then nothing was changed); otherwise the sum
            of :data:`CODE_REFILL` (some row's noise buffer is used up: refill before
            the next step) and :data:`CODE_DONE` (some row terminated or truncated).
        """
        Cp, Dp = plant.C, plant.D
        Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
        XS, XR, ST, IT, V, YR, NB = state
        U, active, OBS, REW, TERM, TRUNC, INFO, UE, _, FIN = io
        B = XS.shape[1]
        for b in range(B):
            if not np.isfinite(U[b]):
                return -1
        n = XS.shape[0]
        inv_scale = 1.0 / y_scale
        # Row blocks, split over the threads in the parallel kernel (rows are independent,
        # so the split changes no result); a single block in the serial one.
        nblk = min(NBLK, B)
        codes = np.zeros(max(nblk, 1), dtype=np.int64)  # each block's status_code bits
        for blk in prange(nblk):
            lo = blk * B // nblk
            hi = (blk + 1) * B // nblk
            tmp = np.empty(n)
            for b in range(lo, hi):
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
                rk4_hold_soa_n2(plant, EXPS, XS, UE, lo, hi, active, FIN)
            elif USER:
                rk4_user(plant, XS, UE, lo, hi, active, FIN)
            else:
                rk4_hold_soa(plant, XS, UE, lo, hi, active, FIN)
            # The per-row bookkeeping below is repeated in envs/beam.py::step_beam on purpose:
            # moving it into a shared njit function (inline="always" or a plain call) made this
            # kernel 3x slower at 1000 envs (75 -> 235 us per step, measured).  Keep the copies
            # in step.
            for b in range(lo, hi):
                if not active[b]:
                    continue
                u = UE[b]
                if INFO[I_CLIP, b] > 0.0:
                    IT[IT_NCLIP, b] += 1
                finite = FIN[b]
                y = Dp * u
                for a in range(n):
                    y += Cp[a] * XS[a, b]
                t = IT[IT_T, b]
                i = IT[IT_I, b]
                k = IT[IT_K_OUTER, b]
                v = V[k, b] if k < IT[IT_K, b] else 0.0
                y_ref = YR[b, i]
                e = (y - y_ref) * inv_scale
                t += 1
                IT[IT_T, b] = t
                i = tick(IT, b, i, k, np_max)
                if i == 0:
                    k_new = k + 1
                    v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
                    preview(Ad, Bd, Cr, XR[b], YR[b], v_new, tmp)
                ym = y + noise_std * NB[IT[IT_NOISE, b], b]
                IT[IT_NOISE, b] += 1
                ST[b, ST_U_PREV] = u
                ST[b, ST_Y_MEAS] = ym
                ST[b, ST_Y_FB] = ym
                unsafe = (not finite) or abs(y) > y_max
                TERM[b] = unsafe
                TRUNC[b] = t >= IT[IT_K, b] * np_max
                # An unsafe sample is charged as an error of 2·y_max: finite and worse than
                # any in-range sample.
                REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
                INFO[I_YTRUE, b] = y
                INFO[I_YMEAS, b] = ym
                INFO[I_YREF, b] = y_ref
                INFO[I_V, b] = v
                INFO[I_U, b] = u
                obs_row(b, state, np_max, ideal, OBS)
            # the block's share of status_code, while its rows are in this core's cache (a
            # serial pass over all rows after the split cost ≈ 5 % of a threaded step)
            codes[blk] = block_status(IT, NB, 1, TERM, TRUNC, lo, hi)
        return or_codes(codes)

    return step_lure


@njit(cache=True, inline="always")
def block_status(IT, NB, noise_per_step, TERM, TRUNC, lo, hi):
    """:func:`status_code` of rows ``lo … hi-1`` (the bits; the OR over blocks is the code)."""
    code = 0
    last = NB.shape[0] - noise_per_step
    for b in range(lo, hi):
        if IT[IT_NOISE, b] > last:
            code |= CODE_REFILL
        if TERM[b] or TRUNC[b]:
            code |= CODE_DONE
    return code


@njit(cache=True, inline="always")
def or_codes(codes):
    """The status code of a step from its blocks' :func:`block_status` bits."""
    code = 0
    for c in codes:
        code |= c
    return code


@njit(cache=True)
def status_code(IT, NB, noise_per_step, TERM, TRUNC):
    """Return code of a step kernel: refill flag + done flag (see :func:`step_lure`).

    Computed in the kernel so that the Python shell needs no ``.any()`` reductions
    (two of them cost ≈ 3 µs of a 10-env step, measured).
    """
    return block_status(IT, NB, noise_per_step, TERM, TRUNC, 0, TERM.shape[0])


# The generic kernel (any plant order).
step_lure = step_lure_kernel(None)


def _lure_variant(plant):
    """``(exps2, user_rk4)`` of :func:`step_lure_kernel` for a :class:`LureSystem`."""
    # the fused kernel indexes the exponent tuple, so it needs at least one monomial
    fused = (plant.order == 2 and plant.basis.is_monomial
             and 1 <= len(plant.basis) <= N2_MAX_MONOMIALS
             and all(p <= N2_MAX_EXPONENT for p in plant.basis.exponents))
    exps = tuple(plant.basis.exponents) if fused else None
    if plant.basis.has_user:
        from ..systems.simulate import user_kernels

        return None, user_kernels(plant.basis)[0]
    return exps, None


def lure_kernel(spec):
    """Kernel and plant arguments for a continuous :class:`~fblin_gym.systems.LureSystem`.

    Returns ``(kernel, plant, noise_per_step, generic)`` with ``plant`` a
    :class:`RK4Plant`; the kernel is called as ``kernel(plant, consts, state, io)``
    (:class:`EnvConsts`, :class:`EnvState`, :class:`StepIO`) and returns 0 (ok), -1
    (non-finite input, nothing changed) or a sum of :data:`CODE_REFILL` and
    :data:`CODE_DONE`.
    """
    plant = spec.plant
    exps, user = _lure_variant(plant)
    if user is None:
        kernel, generic = step_lure_kernel(exps), step_lure
    else:
        kernel = generic = step_lure_kernel(None, user)
    return kernel, rk4_plant(plant, spec.dt, spec.substeps()), 1, generic


def lure_parallel_kernel(spec):
    """The row-parallel twin of :func:`lure_kernel`'s kernel (same arguments and results)."""
    return step_lure_kernel(*_lure_variant(spec.plant), parallel=True)


PARALLEL_MIN_ROWS = 2048
"""Batches of at least this many rows step with a plant's parallel kernel (when it has one
and numba runs more than one thread); below it the thread hand-off costs more than it
saves (measured in ``benchmarks/env_throughput.py``)."""

# Plant type → function(spec) returning the row-parallel kernel, with the arguments and
# bitwise the results of the serial one (:func:`register_parallel_kernel`).
PARALLEL_KERNELS: dict = {}


def register_parallel_kernel(plant_type, factory) -> None:
    """Declare the row-parallel step kernel of ``plant_type`` (optional for a plant kind)."""
    PARALLEL_KERNELS[plant_type] = factory


def parallel_kernel_for(spec):
    """The row-parallel step kernel of ``spec.plant``, or None if its kind has none."""
    for typ, factory in PARALLEL_KERNELS.items():
        if isinstance(spec.plant, typ):
            return factory(spec)
    return None


# Plant type → function(spec) returning (kernel, plant_args, noise_per_step, generic).  A new
# plant kind adds its entry with :func:`register_plant_kernel` (see envs/beam.py).
PLANT_KERNELS: dict = {}


def register_plant_kernel(plant_type, factory) -> None:
    """Declare how environments step plants of ``plant_type``."""
    PLANT_KERNELS[plant_type] = factory


def kernel_for(spec):
    """``(kernel, plant, noise_per_step, generic)`` for ``spec.plant`` (``plant``: its bundle).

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
    register_parallel_kernel(LureSystem, lure_parallel_kernel)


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
    """:func:`preview` with the target ``(RA[r], RB[r], RC[r])`` of row ``r``."""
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
def reset_rows_per_row(rows, state, consts, PC):
    """:func:`reset_rows` for per-row plants (output vector ``PC[b]``, target of row ``b``)."""
    XS, XR, ST, IT, V, YR, NB = state
    RA, RB, RC, noise_std = consts.Ad, consts.Bd, consts.Cr, consts.noise_std
    for r in range(rows.shape[0]):
        b = rows[r]
        IT[IT_T, b] = 0
        IT[IT_NCLIP, b] = 0
        IT[IT_I, b] = 0
        IT[IT_K_OUTER, b] = 0
        ST[b, ST_U_PREV] = 0.0
        y = 0.0
        for a in range(XS.shape[0]):
            y += PC[b, a] * XS[a, b]
        ym = y + noise_std * NB[0, b]
        IT[IT_NOISE, b] = 1
        ST[b, ST_Y_MEAS] = ym
        ST[b, ST_Y_FB] = ym
        for a in range(XR.shape[1]):
            XR[b, a] = 0.0
        v0 = V[0, b] if IT[IT_K, b] > 0 else 0.0
        _preview_row(RA, RB, RC, b, XR[b], YR[b], v0)


@njit(cache=True, inline="always")
def bookkeep_rows(Y, YM, YFB, noise_inc, consts, state, io):
    """Clock, reference preview, reward, flags, info and observation of every active row.

    ``Y``, ``YM``, ``YFB`` (B,) are the true output, the measurement and the fed-back sensor
    sample after the plant step; ``io.FIN[b]`` whether row ``b``'s new state is finite;
    ``noise_inc`` the noise draws a row consumed per step (also the draws a row needs left
    for the next step).  ``consts`` holds each row's target.  Same semantics as the
    bookkeeping of :func:`step_lure_kernel` (an unsafe sample is charged as an error of
    2·y_max).
    """
    RA, RB, RC, np_max, _, y_max, y_scale, _, ideal = consts
    XS, XR, ST, IT, V, YR, NB = state
    active, OBS, REW, TERM, TRUNC, INFO, UE, FIN = (io.active, io.OBS, io.REW, io.TERM,
                                                     io.TRUNC, io.INFO, io.UE, io.FIN)
    B = XS.shape[1]
    inv_scale = 1.0 / y_scale
    for b in range(B):
        if not active[b]:
            continue
        u = UE[b]
        if INFO[I_CLIP, b] > 0.0:
            IT[IT_NCLIP, b] += 1
        y = Y[b]
        t = IT[IT_T, b]
        i = IT[IT_I, b]
        k = IT[IT_K_OUTER, b]
        v = V[k, b] if k < IT[IT_K, b] else 0.0
        y_ref = YR[b, i]
        e = (y - y_ref) * inv_scale
        t += 1
        IT[IT_T, b] = t
        i = tick(IT, b, i, k, np_max)
        if i == 0:
            k_new = k + 1
            v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
            _preview_row(RA, RB, RC, b, XR[b], YR[b], v_new)
        IT[IT_NOISE, b] += noise_inc
        ST[b, ST_U_PREV] = u
        ST[b, ST_Y_MEAS] = YM[b]
        ST[b, ST_Y_FB] = YFB[b]
        unsafe = (not FIN[b]) or abs(y) > y_max
        TERM[b] = unsafe
        TRUNC[b] = t >= IT[IT_K, b] * np_max
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = YM[b]
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        obs_row(b, state, np_max, ideal, OBS)
    return status_code(IT, NB, noise_inc, TERM, TRUNC)


@njit(cache=True)
def clip_inputs(U, u_max, UE, INFO):
    """Clip the inputs ``U`` to ``±u_max`` into ``UE`` and flag clipped rows in ``INFO``.

    Returns False (and changes nothing) if some input is not finite.
    """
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
def step_lure_rows(plant, consts, state, io):
    """One agent sample of continuous Lur'e plants with a plant per row (RK4, ZOH input).

    ``plant`` (:class:`RK4Plant`) holds each row's plant, ``consts`` each row's target
    (its plant's linear part, ZOH at ``dt``).  Otherwise the calling convention and return
    code of :func:`step_lure_kernel`.
    """
    PC, PD = plant.C, plant.D
    noise_std = consts.noise_std
    XS, IT, NB = state.XS, state.IT, state.NB
    U, active, UE, INFO, FIN = io.U, io.active, io.UE, io.INFO, io.FIN
    if not clip_inputs(U, consts.u_max, UE, INFO):
        return -1
    B = XS.shape[1]
    n = XS.shape[0]
    Y = np.empty(B)
    YM = np.empty(B)
    # a row whose new state is not finite keeps its last finite state (FIN[b] False)
    rk4_hold_soa_rows(plant, XS, UE, active, FIN)
    for b in range(B):
        if not active[b]:
            continue
        y = PD[b] * UE[b]
        for a in range(n):
            y += PC[b, a] * XS[a, b]
        Y[b] = y
        YM[b] = y + noise_std * NB[IT[IT_NOISE, b], b]
    return bookkeep_rows(Y, YM, YM, 1, consts, state, io)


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
    def plant_args(self) -> RK4Plant:
        """The plant bundle (each row's plant)."""
        from ..systems.simulate import basis_arrays

        return RK4Plant(self.PA, self.PB, self.PC, self.PD, self.PE,
                             *basis_arrays(self.spec.plant.basis), float(self.spec.dt),
                             self.n_sub)

    @property
    def ref_args(self) -> tuple:
        """Per-row target ``(Ad, Bd, Cr)`` of :class:`EnvConsts`."""
        return (self.RA, self.RB, self.RC)

    @property
    def out_vector(self) -> np.ndarray:
        """Each row's output vector ``PC`` (B, n), for :func:`reset_rows_per_row`."""
        return self.PC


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
