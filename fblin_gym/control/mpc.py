"""Linearising MPC with integral action (thesis section 2.1, Appendix A).

The controller works on a :class:`~fblin_gym.ident.model.PNLSSModel`
``x(k+1) = A x + B u + E ζ(y)``, ``y = C x + D u`` of any order ``n`` with ``s``
output monomials.  Everything that does not change online is a pure function
(:func:`augment`, :func:`prediction_matrices`, :func:`mpc_gains`); the online law is
one compiled kernel over a batch of plants (:func:`mpc_control`);
:class:`LinearisingMPC` only remembers the previous state estimate and output.

Conventions
-----------
Time indices are inner-loop (agent-rate) samples.  At sub-sample ``i`` of outer
period ``k`` (``i = 0 .. Np_max - 1``) the horizon is ``Np = Np_max - i`` and the
references ``y_ref(i+1 .. i+Np | k)`` are known (thesis Figure 1.3, (1.6)).

Measured output.  The environment samples its output just before the new input is
applied: ``y(i) = C x(i) + D u(i-1)``.  The ``y_hat`` passed to the controller is an
estimate of that quantity (the UKF's filtered output, or the true output in the
ideal case).  The last component of the velocity-form state (2.3) must be the
D-free output ``C x(i)`` — the augmented recursion propagates ``ȳ(i+1) = ȳ(i) +
C Δx(i+1)`` and adds ``D u`` only in the output equation — so the controller uses
``ȳ(i) = y_hat(i) − D u(i−1)``; with ``D = 0`` this is the thesis' ``y(i)``.

Disturbance estimate (2.7).  ``Δζ(y(i)) = ζ(y_hat(i)) − ζ(y_hat(i−1))`` with the
current and the previous call's ``y_hat``; later blocks use the references.

Feedthrough in the predictions (``feedthrough`` argument):

``"thesis"`` (default)
    (A.3)–(A.7) as written: the predicted output is the model output
    ``y(i+j) = C x(i+j) + D u(i+j)``, and for the last prediction
    ``u(i+Np) = u(i+Np−1)`` (A.6).
``"sampled"``
    The predicted output is the environment's sampled output
    ``y(i+j) = C x(i+j) + D u(i+j−1)``; every input it needs lies inside the
    horizon, so no assumption (A.6) is needed and 𝓔 is lower triangular.

The two coincide for ``D = 0``.

Episode start.  The velocity form needs ``x̂(i−1)`` and ``ŷ(i−1)``.  After
:meth:`LinearisingMPC.reset` without ``x_prev``/``y_prev`` the first step uses
``Δx(i) = 0`` and ``Δζ(y(i)) = 0`` — exact for a plant at rest.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from .. import _thesis
from ..ident.model import PNLSSModel
from ..systems.basis import zeta1

__all__ = [
    "BEAM_TUNING",
    "DUFFING_TUNING",
    "FEEDTHROUGH_CONVENTIONS",
    "AugmentedModel",
    "LinearisingMPC",
    "MPCGains",
    "MPCLaw",
    "MPCMemory",
    "MPCTuning",
    "PredictionMatrices",
    "augment",
    "mpc_control",
    "mpc_gains",
    "mpc_kernel",
    "prediction_matrices",
]

FEEDTHROUGH_CONVENTIONS = ("thesis", "sampled")


@dataclass(frozen=True)
class MPCTuning:
    """MPC weights of the thesis.

    Parameters
    ----------
    Q : float
        Weight on the tracking error (Ω = Q I).
    R_delta : float
        Weight on the input increments (Ψ = R_Δ I).
    """

    Q: float
    R_delta: float


DUFFING_TUNING = MPCTuning(Q=_thesis.DUFFING_TUNING["Q"], R_delta=_thesis.DUFFING_TUNING["R_delta"])
"""Duffing oscillator, thesis Table 3.2."""

BEAM_TUNING = MPCTuning(Q=_thesis.BEAM_TUNING["Q"], R_delta=_thesis.BEAM_TUNING["R_delta"])
"""Flexible beam, thesis Table 4.1."""


def _check_model(model) -> PNLSSModel:
    if not isinstance(model, PNLSSModel):
        raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
    return model


def _check_np(Np, name="Np") -> int:
    if isinstance(Np, bool) or not isinstance(Np, int | np.integer):
        raise TypeError(f"{name} must be an int >= 1, got {Np!r}")
    if Np < 1:
        raise ValueError(f"{name} must be >= 1, got {Np}")
    return int(Np)


def _check_feedthrough(feedthrough) -> str:
    if feedthrough not in FEEDTHROUGH_CONVENTIONS:
        raise ValueError(
            f"feedthrough must be one of {FEEDTHROUGH_CONVENTIONS}, got {feedthrough!r}")
    return feedthrough


def _check_weight(name, value) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class AugmentedModel:
    """Velocity-form augmented model (2.3), state ``x̄ = [Δx; ȳ]``.

    Parameters
    ----------
    A : ndarray, shape (n+1, n+1)
        ``[[A, 0], [C A, 1]]``.
    B : ndarray, shape (n+1,)
        ``[B; C B]``.
    E : ndarray, shape (n+1, s)
        ``[E; C E]``.
    C : ndarray, shape (n+1,)
        ``[0 … 0, 1]``.
    D : float
        Direct feedthrough of the original model.
    """

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray
    D: float


def augment(model: PNLSSModel) -> AugmentedModel:
    """Velocity-form augmentation (2.3) of a PNLSS model.

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``, ``s`` monomials.

    Returns
    -------
    AugmentedModel
        Matrices of shapes (n+1, n+1), (n+1,), (n+1, s), (n+1,).
    """
    m = _check_model(model)
    n, s = m.order, m.n_monomials
    Ab = np.zeros((n + 1, n + 1))
    Ab[:n, :n] = m.A
    Ab[n, :n] = m.C @ m.A
    Ab[n, n] = 1.0
    Bb = np.concatenate([m.B, [m.C @ m.B]])
    Eb = np.vstack([m.E, (m.C @ m.E).reshape(1, s)])
    Cb = np.zeros(n + 1)
    Cb[n] = 1.0
    return AugmentedModel(A=Ab, B=Bb, E=Eb, C=Cb, D=m.D)


@dataclass(frozen=True, eq=False)
class PredictionMatrices:
    """Prediction matrices (A.3)–(A.7) for one horizon ``Np``.

    ``Y = Sx x̄(i) + (Su + D Ecal) ΔU + Sg ΔG + D M u(i−1)`` with
    ``Y = [y(i+1) … y(i+Np)]``, ``ΔU = [Δu(i) … Δu(i+Np−1)]`` and
    ``ΔG = [Δζ(y(i)); … ; Δζ(y(i+Np−1))]`` (block ``m`` = columns ``m s … m s + s − 1``).

    Parameters
    ----------
    Sx : ndarray, shape (Np, n+1)
    Su : ndarray, shape (Np, Np)
    Sg : ndarray, shape (Np, s Np)
    Ecal : ndarray, shape (Np, Np)
        Maps ``ΔU`` to the inputs entering the feedthrough of each prediction.
    M : ndarray, shape (Np,)
        Ones.
    D : float
    feedthrough : str
    """

    Sx: np.ndarray
    Su: np.ndarray
    Sg: np.ndarray
    Ecal: np.ndarray
    M: np.ndarray
    D: float
    feedthrough: str

    @property
    def Phi(self) -> np.ndarray:
        """``Su + D Ecal``, shape (Np, Np): the map from ``ΔU`` to ``Y``."""
        return self.Su + self.D * self.Ecal


def _ecal(Np: int, feedthrough: str) -> np.ndarray:
    """𝓔 of (A.6) (``"thesis"``) or its sampled-output counterpart, shape (Np, Np)."""
    if feedthrough == "sampled":
        # prediction j (0-based) needs u(i+j) = u(i-1) + Δu(i) + … + Δu(i+j)
        return np.tril(np.ones((Np, Np)))
    # prediction j needs u(i+j+1); the last one u(i+Np) := u(i+Np-1)   (A.6)
    Ec = np.tril(np.ones((Np, Np)), k=1)
    Ec[Np - 1, :] = 1.0
    return Ec


def prediction_matrices(model: PNLSSModel, Np: int,
                        feedthrough: str = "thesis") -> PredictionMatrices:
    """Prediction matrices (A.3)–(A.7) of the augmented model over horizon ``Np``.

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``, ``s`` monomials.
    Np : int
        Prediction horizon, >= 1.
    feedthrough : {"thesis", "sampled"}
        Which output the predictions describe (module docstring).

    Returns
    -------
    PredictionMatrices
        ``Sx`` (Np, n+1), ``Su`` (Np, Np), ``Sg`` (Np, s Np), ``Ecal`` (Np, Np),
        ``M`` (Np,).

    Notes
    -----
    ``Sx``, ``Su``, ``Sg`` and ``M`` for a shorter horizon are the leading blocks of
    these; with ``feedthrough="thesis"`` the last row of ``Ecal`` is not (A.6).
    """
    aug = augment(model)
    Np = _check_np(Np)
    feedthrough = _check_feedthrough(feedthrough)
    na = aug.A.shape[0]
    s = aug.E.shape[1]
    Sx = np.empty((Np, na))
    cb_pow_b = np.empty(Np)        # C̄ Ā^j B̄
    cb_pow_e = np.empty((Np, s))   # C̄ Ā^j Ē
    row = aug.C.copy()             # C̄ Ā^j
    for j in range(Np):
        cb_pow_b[j] = row @ aug.B
        cb_pow_e[j] = row @ aug.E
        row = row @ aug.A
        Sx[j] = row
    Su = np.zeros((Np, Np))
    Sg = np.zeros((Np, s * Np))
    for j in range(Np):
        for m in range(j + 1):
            Su[j, m] = cb_pow_b[j - m]
            Sg[j, m * s:(m + 1) * s] = cb_pow_e[j - m]
    return PredictionMatrices(Sx=Sx, Su=Su, Sg=Sg, Ecal=_ecal(Np, feedthrough),
                              M=np.ones(Np), D=aug.D, feedthrough=feedthrough)


@dataclass(frozen=True, eq=False)
class MPCGains:
    """Precomputed analytic MPC law (2.11)–(2.14) for every horizon ``1 … Np_max``.

    Parameters
    ----------
    K : ndarray, shape (Np_max, Np_max)
        Row ``Np − 1`` holds, in its first ``Np`` entries, the first row of
        ``W⁻¹ F`` for horizon ``Np`` (rest zero).
    Sx : ndarray, shape (Np_max, n+1)
    Sg : ndarray, shape (Np_max, s Np_max)
        Prediction matrices for ``Np_max``; horizon ``Np`` uses the leading blocks.
    D : float
    exponents : ndarray of int64, shape (s,)
        Basis codes ``exps`` (:meth:`fblin_gym.systems.basis.Basis.codes`).
    zeta_scales : ndarray of float64, shape (s,)
        Basis codes ``zsc``.
    Q, R_delta : float
    Np_max : int
    feedthrough : str
    """

    K: np.ndarray
    Sx: np.ndarray
    Sg: np.ndarray
    D: float
    exponents: np.ndarray
    zeta_scales: np.ndarray
    Q: float
    R_delta: float
    Np_max: int
    feedthrough: str

    @functools.cached_property
    def law(self) -> MPCLaw:
        """The arrays of the law as the kernels take them."""
        return MPCLaw(self.K, self.Sx, self.Sg, self.D, self.exponents, self.zeta_scales)


def mpc_gains(model: PNLSSModel, Q: float, R_delta: float, Np_max: int,
              feedthrough: str = "thesis") -> MPCGains:
    """Gains of the analytic MPC law for horizons ``1 … Np_max``.

    For each ``Np`` the first row of ``W⁻¹F`` (2.12)–(2.13), with
    ``Φ = Su + D 𝓔``, is the first row of the least-squares solution of
    ``[√Q Φ; √R_Δ I] X = [√Q I; 0]``: the normal equations of that problem are
    ``(Q ΦᵀΦ + R_Δ I) X = Q Φᵀ``, i.e. ``X = W⁻¹F``.  Solving it by QR squares the
    condition number less than forming and inverting ``W``.

    Parameters
    ----------
    model : PNLSSModel
    Q : float
        Tracking weight, > 0.
    R_delta : float
        Input-increment weight, > 0.
    Np_max : int
        Largest horizon (inner samples per outer sample), >= 1.
    feedthrough : {"thesis", "sampled"}

    Returns
    -------
    MPCGains
    """
    model = _check_model(model)
    Q = _check_weight("Q", Q)
    R_delta = _check_weight("R_delta", R_delta)
    Np_max = _check_np(Np_max, "Np_max")
    pm = prediction_matrices(model, Np_max, feedthrough)
    K = np.zeros((Np_max, Np_max))
    sq, sr = np.sqrt(Q), np.sqrt(R_delta)
    for Np in range(1, Np_max + 1):
        Phi = pm.Su[:Np, :Np] + model.D * _ecal(Np, feedthrough)
        lhs = np.vstack([sq * Phi, sr * np.eye(Np)])
        rhs = np.vstack([sq * np.eye(Np), np.zeros((Np, Np))])
        X = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        K[Np - 1, :Np] = X[0]
    if not np.all(np.isfinite(K)):
        raise ValueError("MPC gains are not finite; check the model and the weights")
    return MPCGains(K=K, Sx=pm.Sx, Sg=pm.Sg, D=model.D,
                    exponents=model.basis.codes()[0], zeta_scales=model.basis.codes()[1],
                    Q=Q, R_delta=R_delta, Np_max=Np_max, feedthrough=feedthrough)


@njit(cache=True)
def zeta_diff(a, b, p):
    """``a**p − b**p`` computed as ``(a − b) Σ_j a^j b^(p−1−j)`` (no cancellation)."""
    acc = 0.0
    apow = 1.0
    for j in range(p):
        bpow = 1.0
        for _ in range(p - 1 - j):
            bpow *= b
        acc += apow * bpow
        apow *= a
    return (a - b) * acc


class MPCLaw(NamedTuple):
    """The analytic MPC law as the kernels take it (from :class:`MPCGains`)."""

    K: np.ndarray
    Sx: np.ndarray
    Sg: np.ndarray
    D: float
    exps: np.ndarray
    zsc: np.ndarray


class MPCMemory(NamedTuple):
    """Per-plant memory of the velocity form (updated in place by the closed-loop kernels)."""

    x_prev: np.ndarray
    """(n_pl, n): ``x̂(i−1)``."""
    y_prev: np.ndarray
    """(n_pl,): ``ŷ(i−1)``."""
    fresh: np.ndarray
    """bool (n_pl,): plants whose ``x̂(i−1)``, ``ŷ(i−1)`` are unknown (episode start)."""


@njit(cache=True)
def mpc_kernel(law, memory, x_hat, y_hat, u_prev, y_ref, i_sub, u_out):
    """The law of :func:`mpc_control` for every plant, writing ``u_out`` (n_pl,).

    ``law`` is an :class:`MPCLaw`, ``memory`` an :class:`MPCMemory` (read, not updated;
    both read by position, so plain tuples of the same layout work too); the other
    arguments as for :func:`mpc_control` (``i_sub`` an int64 array).  Returns False if
    some input is not finite.
    """
    K, Sx, Sg, D, exps, zsc = law
    x_prev, y_prev, fresh = memory
    n_pl, n = x_hat.shape
    Np_max = K.shape[0]
    s = exps.shape[0]
    xbar = np.empty(n + 1)
    dG = np.empty(s * Np_max)
    all_finite = True
    for p in range(n_pl):
        Np = Np_max - i_sub[p]
        yh = y_hat[p]
        if fresh[p]:
            for j in range(n):
                xbar[j] = 0.0
            yp = yh
        else:
            for j in range(n):
                xbar[j] = x_hat[p, j] - x_prev[p, j]
            yp = y_prev[p]
        up = u_prev[p]
        xbar[n] = yh - D * up
        # disturbance estimate (2.7)
        for m in range(Np):
            if m == 0:
                a, b = yh, yp
            elif m == 1:
                a, b = y_ref[p, 0], yh
            else:
                a, b = y_ref[p, m - 1], y_ref[p, m - 2]
            for q in range(s):
                ex = exps[q]
                if ex > 0:
                    dG[m * s + q] = zeta_diff(a, b, ex)
                else:
                    dG[m * s + q] = zeta1(ex, zsc[q], a) - zeta1(ex, zsc[q], b)
        # free response minus reference, then the first row of W^-1 F   (2.11), (2.14)
        du = 0.0
        for j in range(Np):
            r = D * up - y_ref[p, j]
            for c in range(n + 1):
                r += Sx[j, c] * xbar[c]
            for c in range((j + 1) * s):
                r += Sg[j, c] * dG[c]
            du -= K[Np - 1, j] * r
        u_out[p] = up + du
        if not np.isfinite(u_out[p]):
            all_finite = False
    return all_finite


def _as_batch(name, value, shape):
    a = np.asarray(value, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return np.ascontiguousarray(a)


def _sub_index(i, n_pl, Np_max):
    if isinstance(i, int | np.integer) and not isinstance(i, bool):
        if not 0 <= i <= Np_max - 1:
            raise ValueError(f"i must lie in [0, Np_max - 1] = [0, {Np_max - 1}], got {i!r}")
        return np.full(n_pl, i, dtype=np.int64)
    ii = np.asarray(i)
    if ii.dtype.kind not in "iu":
        raise TypeError(f"i must be an int or an integer array, got dtype {ii.dtype}")
    ii = np.ascontiguousarray(np.broadcast_to(ii.astype(np.int64), (n_pl,)))
    if ii.size and (ii.min() < 0 or ii.max() > Np_max - 1):
        raise ValueError(f"i must lie in [0, Np_max - 1] = [0, {Np_max - 1}], got {i!r}")
    return ii


def mpc_control(gains: MPCGains, x_hat, x_prev, y_hat, y_prev, u_prev, y_ref_preview, i,
                fresh=None) -> np.ndarray:
    """Control input ``u(i)`` of the analytic MPC law for a batch of plants.

    Parameters
    ----------
    gains : MPCGains
    x_hat, x_prev : ndarray, shape (n_plants, n)
        State estimates ``x̂(i)`` and ``x̂(i−1)``.
    y_hat, y_prev : ndarray, shape (n_plants,)
        Output estimates ``ŷ(i)`` and ``ŷ(i−1)`` of the sampled output
        ``C x + D u(·−1)`` (module docstring).
    u_prev : ndarray, shape (n_plants,)
        Input ``u(i−1)`` applied over the previous sample.
    y_ref_preview : ndarray, shape (n_plants, Np_max)
        Columns ``0 … Np−1`` hold ``y_ref(i+1 … i+Np | k)`` with ``Np = Np_max − i``;
        the remaining columns are ignored.
    i : int or ndarray of int, shape (n_plants,)
        Sub-sample index within the outer period, ``0 … Np_max − 1``.
    fresh : ndarray of bool, shape (n_plants,), optional
        Plants whose ``x_prev``/``y_prev`` are unknown (episode start): they use
        ``Δx = 0`` and ``Δζ(y(i)) = 0``.

    Returns
    -------
    u : ndarray, shape (n_plants,)
    """
    x_hat = np.asarray(x_hat, dtype=np.float64)
    if x_hat.ndim != 2 or x_hat.shape[1] != gains.Sx.shape[1] - 1:
        raise ValueError(f"x_hat must have shape (n_plants, {gains.Sx.shape[1] - 1}), "
                         f"got {x_hat.shape}")
    n_pl, n = x_hat.shape
    x_hat = np.ascontiguousarray(x_hat)
    x_prev = _as_batch("x_prev", x_prev, (n_pl, n))
    y_hat = _as_batch("y_hat", y_hat, (n_pl,))
    y_prev = _as_batch("y_prev", y_prev, (n_pl,))
    u_prev = _as_batch("u_prev", u_prev, (n_pl,))
    y_ref = _as_batch("y_ref_preview", y_ref_preview, (n_pl, gains.Np_max))
    ii = _sub_index(i, n_pl, gains.Np_max)
    if fresh is None:
        fr = np.zeros(n_pl, dtype=np.bool_)
    else:
        fr = np.asarray(fresh, dtype=np.bool_)
        if fr.shape != (n_pl,):
            raise ValueError(f"fresh must have shape ({n_pl},), got {fr.shape}")
        fr = np.ascontiguousarray(fr)
    u = np.empty(n_pl)
    # plain tuples: numba's dispatcher types them in C, named tuples in Python (slower)
    if not mpc_kernel(tuple(gains.law), (x_prev, y_prev, fr), x_hat, y_hat, u_prev, y_ref,
                      ii, u):
        bad = np.flatnonzero(~np.isfinite(u))
        raise ValueError(f"MPC input is not finite for plants {bad.tolist()}; check that "
                         "x_hat, y_hat, u_prev and the used reference entries are finite")
    return u


class LinearisingMPC:
    """Batched linearising MPC (thesis section 2.1) on a PNLSS model.

    Holds the gains and, per plant, the previous state estimate and output that the
    velocity form needs; the law itself is :func:`mpc_control`.

    Parameters
    ----------
    model : PNLSSModel
        Prediction model (order ``n``, ``s`` monomials).
    Q : float
        Tracking weight, > 0 (Duffing 1e12, beam 3e8: :data:`DUFFING_TUNING`,
        :data:`BEAM_TUNING`).
    R_delta : float
        Input-increment weight, > 0 (thesis: 1).
    Np_max : int
        Inner samples per outer sample, >= 1.
    feedthrough : {"thesis", "sampled"}
        Output convention of the predictions (module docstring).

    Examples
    --------
    Per agent sample ``i`` (``sub`` = position in the outer period)::

        mpc.reset(n_plants)
        ...
        x_f, y_f = ukf.step(u_prev, y_meas)          # x̂(i), ŷ(i)
        u = mpc.step(x_f, y_f, y_ref_preview, sub, u_prev)
        u_prev = u
    """

    def __init__(self, model: PNLSSModel, Q: float, R_delta: float, Np_max: int,
                 feedthrough: str = "thesis"):
        self.model = _check_model(model)
        self.gains = mpc_gains(model, Q, R_delta, Np_max, feedthrough)
        self._x_prev = None
        self._y_prev = None
        self._fresh = None
        self._memory = None

    @property
    def Np_max(self) -> int:
        """Largest prediction horizon."""
        return self.gains.Np_max

    @property
    def n_plants(self) -> int:
        """Batch size set by :meth:`reset` (0 before)."""
        return 0 if self._fresh is None else self._fresh.shape[0]

    @property
    def memory(self) -> MPCMemory:
        """The per-plant memory as the kernels take it (the arrays themselves)."""
        if self._fresh is None:
            raise RuntimeError("call reset(n_plants) first")
        return self._memory

    def reset(self, n_plants: int, x_prev=None, y_prev=None) -> None:
        """Start episodes for ``n_plants`` plants.

        Parameters
        ----------
        n_plants : int
            Batch size, >= 1.
        x_prev : ndarray, shape (n_plants, n), optional
            ``x̂(−1)``; without it the first step uses ``Δx = 0``.
        y_prev : ndarray, shape (n_plants,), optional
            ``ŷ(−1)``; without it the first step uses ``Δζ(y(0)) = 0``.  Give both
            or neither.
        """
        n_plants = _check_np(n_plants, "n_plants")
        n = self.model.order
        if (x_prev is None) != (y_prev is None):
            raise ValueError("give both x_prev and y_prev, or neither")
        if x_prev is None:
            self._x_prev = np.zeros((n_plants, n))
            self._y_prev = np.zeros(n_plants)
            self._fresh = np.ones(n_plants, dtype=np.bool_)
        else:
            self._x_prev = _as_batch("x_prev", x_prev, (n_plants, n)).copy()
            self._y_prev = _as_batch("y_prev", y_prev, (n_plants,)).copy()
            self._fresh = np.zeros(n_plants, dtype=np.bool_)
        self._memory = MPCMemory(self._x_prev, self._y_prev, self._fresh)

    def reset_plants(self, plants) -> None:
        """Restart the episodes of some plants (e.g. a vector env's autoreset).

        Parameters
        ----------
        plants : ndarray of int or bool, shape (m,) or (n_plants,)
            Indices or mask of the plants whose next step uses ``Δx = 0``.
        """
        if self._fresh is None:
            raise RuntimeError("call reset(n_plants) first")
        self._fresh[np.asarray(plants)] = True

    def step(self, x_hat, y_hat, y_ref_preview, i, u_prev) -> np.ndarray:
        """Input ``u(i)`` for every plant, and remember ``x̂(i)``, ``ŷ(i)``.

        Parameters
        ----------
        x_hat : ndarray, shape (n_plants, n)
            State estimate ``x̂(i)``.
        y_hat : ndarray, shape (n_plants,)
            Estimate of the sampled output ``y(i) = C x(i) + D u(i−1)``.
        y_ref_preview : ndarray, shape (n_plants, Np_max)
            ``y_ref(i+1 … i+Np | k)`` in the first ``Np = Np_max − i`` columns.
        i : int or ndarray of int, shape (n_plants,)
            Sub-sample index ``0 … Np_max − 1``.
        u_prev : ndarray, shape (n_plants,)
            ``u(i−1)``.

        Returns
        -------
        u : ndarray, shape (n_plants,)
        """
        if self._fresh is None:
            raise RuntimeError("call reset(n_plants) before step()")
        x_hat = np.asarray(x_hat, dtype=np.float64)
        if x_hat.shape != self._x_prev.shape:
            raise ValueError(f"x_hat must have shape {self._x_prev.shape}, got {x_hat.shape}")
        u = mpc_control(self.gains, x_hat, self._x_prev, y_hat, self._y_prev, u_prev,
                        y_ref_preview, i, self._fresh)
        self._x_prev[...] = x_hat
        self._y_prev[...] = y_hat
        self._fresh[...] = False
        return u
