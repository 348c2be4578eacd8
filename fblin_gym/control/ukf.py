"""Unscented Kalman filter for PNLSS models (thesis section 2.1.2, (2.15)).

Additive-noise model on the agent-rate samples::

    x(i) = f(x(i−1), u(i−1)) + w,   f(x, u) = A x + B u + E ζ(C x + D u),  w ~ N(0, Q)
    y(i) = h(x(i), u(i−1)) + z,     h(x, u) = C x + D u,                   z ~ N(0, R)

Time indexing.  ``u(i−1)`` is the input applied over ``[t(i−1), t(i))``.  It enters
the state update through the PNLSS state equation (1.3), with ζ evaluated on the
model output ``C x(i−1) + D u(i−1)``, and it is also the input inside the measurement
at sample ``i``: the environment samples its output just before the new input is
applied, ``y(i) = C x(i) + D u(i−1)`` (:func:`fblin_gym.systems.simulate`).  One
filter step therefore takes ``(u(i−1), y_meas(i))`` and returns ``x̂(i)`` and the
filtered output ``ŷ(i) = C x̂(i) + D u(i−1)``.

Numerics
--------
* Merwe scaled sigma points (α, β, κ), the weights of filterpy's
  ``MerweScaledSigmaPoints``.  With the thesis' α = 1e-3 the central weight is
  ≈ −1/α² = −1e6 and the others ≈ 1/(2 n α²); the naive weighted sums (filterpy's
  ``unscented_transform``) then lose about 6 digits (measured on Table B.1 at the
  Duffing noise level against 50-digit arithmetic: filterpy 1e-9 relative, this
  code 1e-15).  Here every sigma-point deviation from the centre is formed directly
  (``±A L_k`` plus ``E Δζ`` with ``Δζ = (y₀ + c)^p − y₀^p`` expanded binomially in
  ``c = ±C L_k``), and the mean and covariance are expanded about the central point:
  ``x̄ = f(x) + W Σ_i d_i``, ``P = W Σ_i d_i d_iᵀ + (β − α²) δ δᵀ + Q`` with
  ``δ = x̄ − f(x)``, algebraically identical to the standard formulas (they follow
  from ``Σ Wm = 1``) and a sum of positive semi-definite terms for β ≥ α².
* The measurement function is linear in ``x``, so its unscented transform is exact
  and equals the closed form ``ŷ⁻ = C x⁻ + D u``, ``S = C P⁻ Cᵀ + R``,
  ``P_xy = P⁻ Cᵀ`` (identical to filterpy's update, which redraws sigma points
  from the prior); the covariance update uses the Joseph form.
* P is symmetrised after every step.  The sigma-point square root is a Cholesky
  factor; if it fails, a jitter relative to ``trace(P)/n`` (1e-15, growing ×10 up
  to 1e-8) is added; beyond that the step raises.

Kernel arguments
----------------
The compiled kernels take the filter's model and constants as one named tuple,
:class:`UKFModel`, and a batch's filter state as another, :class:`UKFState`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints
from numba import njit

from ..ident.model import PNLSSModel
from ..systems.basis import zeta1

__all__ = ["UKF", "UKFModel", "UKFState", "merwe_weights", "predict_into", "ukf_filter",
           "ukf_noise", "ukf_predict", "ukf_step_batch", "ukf_update", "ukf_workspace",
           "update_into"]


class UKFModel(NamedTuple):
    """Model arrays, sigma-point constants and noise of a UKF, as the kernels take them.

    ``A`` (n, n), ``B``/``C`` (n,), ``D`` float, ``E`` (n, s); ``exps``, ``zsc`` the basis
    codes (s,) (:meth:`fblin_gym.systems.basis.Basis.codes`).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    E: np.ndarray
    exps: np.ndarray
    zsc: np.ndarray
    lam_n: float
    """``n + λ = α² (n + κ)``."""
    W: float
    """Weight of every non-central sigma point, ``1 / (2 (n + λ))``."""
    c0: float
    """``Wc[0] − Wm[0] − 1 = β − α²``."""
    Q: np.ndarray
    """Process-noise covariance (n, n)."""
    R: float
    """Measurement-noise variance."""


_EXPS = UKFModel._fields.index("exps")
"""Position of ``exps`` in a :class:`UKFModel` passed as a plain tuple (the kernels' fast
dispatch form; a module constant, so numba indexes the tuple statically)."""


class UKFState(NamedTuple):
    """Filter state of a batch of ``n_pl`` plants (updated in place by the kernels)."""

    X: np.ndarray
    """(n_pl, n): state estimates."""
    P: np.ndarray
    """(n_pl, n, n): covariances."""
    fresh: np.ndarray
    """bool (n_pl,): plants whose next step only updates (the prior was just set)."""
    y: np.ndarray
    """(n_pl,): filtered outputs of the last step."""

_JITTER_START = 1e-15
_JITTER_STOP = 1e-8


def ukf_noise(n: int, sigma: float, q_ratio: float) -> tuple[np.ndarray, float]:
    """UKF covariances of the thesis: ``R = σ²``, ``Q = q_ratio · R · I``.

    Parameters
    ----------
    n : int
        Model order.
    sigma : float
        Measurement-noise standard deviation of the environment [m]
        (Duffing 3.8e-6, beam 1e-6).
    q_ratio : float
        0.05 (Duffing, Table 3.2) or 10 (beam, Table 4.1).

    Returns
    -------
    Q : ndarray, shape (n, n)
    R : float
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma!r}")
    if not (np.isfinite(q_ratio) and q_ratio > 0):
        raise ValueError(f"q_ratio must be finite and > 0, got {q_ratio!r}")
    R = float(sigma) ** 2
    return q_ratio * R * np.eye(int(n)), R


def merwe_weights(n: int, alpha: float = 1e-3, beta: float = 2.0,
                  kappa: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance weights of Merwe's scaled sigma points (from filterpy).

    Parameters
    ----------
    n : int
        State dimension.
    alpha, beta, kappa : float
        Spread (> 0), prior-knowledge and secondary scaling parameters; ``n + κ > 0``.

    Returns
    -------
    Wm, Wc : ndarray, shape (2n+1,)
    """
    check_sigma_params(n, alpha, beta, kappa)
    pts = MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)
    return pts.Wm.copy(), pts.Wc.copy()


def check_sigma_params(n, alpha, beta, kappa):
    """Validate Merwe sigma-point parameters for order ``n`` (clear errors naming them)."""
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be finite and > 0, got {alpha!r}")
    if not np.isfinite(beta):
        raise ValueError(f"beta must be finite, got {beta!r}")
    if not (np.isfinite(kappa) and n + kappa > 0):
        raise ValueError(f"kappa must be finite with n + kappa > 0 (n = {n}), got {kappa!r}")


@njit(cache=True)
def zeta_inc(b, c, p):
    """``(b + c)**p − b**p`` by the binomial expansion (exact in the increment ``c``)."""
    acc = 0.0
    coef = 1.0
    cpow = 1.0
    for j in range(1, p + 1):
        coef = coef * (p - j + 1) / j
        cpow *= c
        bpow = 1.0
        for _ in range(p - j):
            bpow *= b
        acc += coef * bpow * cpow
    return acc


@njit(cache=True)
def _cholesky(P, L):
    """Lower Cholesky factor of a small SPD matrix into ``L``; False if not SPD.

    Own loop (not ``np.linalg.cholesky``) so that failure is a return value inside
    compiled code, where the jitter retry lives, and no LAPACK call overhead is paid
    for n = 2–6.
    """
    n = P.shape[0]
    for j in range(n):
        acc = P[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        d = math.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            a = P[i, j]
            for k in range(j):
                a -= L[i, k] * L[j, k]
            L[i, j] = a / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _sqrt_scaled(P, scale, L, Ps):
    """``L`` with ``L Lᵀ = scale (P + jitter I)``; jitter relative to trace(P)/n.

    ``Ps`` (n, n) is workspace.
    """
    n = P.shape[0]
    for r in range(n):
        for c in range(n):
            Ps[r, c] = scale * P[r, c]
    if _cholesky(Ps, L):
        return True
    tr = 0.0
    for j in range(n):
        tr += P[j, j]
    tr = abs(tr) / n
    if not tr > 0.0:
        return False
    jit = _JITTER_START
    while jit <= _JITTER_STOP:
        for j in range(n):
            Ps[j, j] = scale * (P[j, j] + jit * tr)
        if _cholesky(Ps, L):
            return True
        jit *= 10.0
    return False


@njit(cache=True)
def ukf_workspace(n, s):
    """Scratch arrays of :func:`predict_into` / :func:`update_into` (order n, s terms)."""
    return (np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n)), np.zeros(n),
            np.zeros(n), np.zeros(n), np.zeros(s), np.zeros(s))


# A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
@njit(cache=True)
def predict_into(x, P, u, model, ws, x_out, P_out):  # noqa: C901
    """:func:`ukf_predict` writing into ``x_out`` (n,) and ``P_out`` (n, n); returns ok.

    ``model`` is a :class:`UKFModel` (its ``R`` is not read), ``ws`` :func:`ukf_workspace`.
    """
    A, B, C, D, E, exps, zsc, lam_n, W, c0, Q, _ = model
    L, Ps, _, delta, ALk, d, dzp, dzm = ws
    n = x.shape[0]
    s = exps.shape[0]
    for r in range(n):
        for c in range(n):
            L[r, c] = 0.0
    if not _sqrt_scaled(P, lam_n, L, Ps):
        return False
    y0 = D * u
    for j in range(n):
        y0 += C[j] * x[j]
    # central point f(x)
    for r in range(n):
        acc = B[r] * u
        for j in range(n):
            acc += A[r, j] * x[j]
        for m in range(s):
            ex = exps[m]
            acc += E[r, m] * (y0 ** ex if ex > 0 else zeta1(ex, zsc[m], y0))
        x_out[r] = acc
        delta[r] = 0.0
        for c in range(n):
            P_out[r, c] = 0.0
    for k in range(n):
        ck = 0.0
        for j in range(n):
            ck += C[j] * L[j, k]
        for r in range(n):
            acc = 0.0
            for j in range(n):
                acc += A[r, j] * L[j, k]
            ALk[r] = acc
        for m in range(s):
            ex = exps[m]
            if ex > 0:
                dzp[m] = zeta_inc(y0, ck, ex)
                dzm[m] = zeta_inc(y0, -ck, ex)
            else:  # y|y|^k, tanh: no binomial form; a direct difference
                z0 = zeta1(ex, zsc[m], y0)
                dzp[m] = zeta1(ex, zsc[m], y0 + ck) - z0
                dzm[m] = zeta1(ex, zsc[m], y0 - ck) - z0
        # deviations of the two sigma points x ± L_k from the centre, after f
        for side in range(2):
            for r in range(n):
                acc = ALk[r] if side == 0 else -ALk[r]
                for m in range(s):
                    acc += E[r, m] * (dzp[m] if side == 0 else dzm[m])
                d[r] = acc
            for r in range(n):
                for c in range(r + 1):
                    P_out[r, c] += W * d[r] * d[c]
        # pair sum W (d+ + d-) = W E (Δζ+ + Δζ-): the ±A L_k parts cancel exactly
        for r in range(n):
            acc = 0.0
            for m in range(s):
                acc += E[r, m] * (dzp[m] + dzm[m])
            delta[r] += W * acc
    for r in range(n):
        x_out[r] += delta[r]
    for r in range(n):
        for c in range(r + 1):
            v = P_out[r, c] + c0 * delta[r] * delta[c] + 0.5 * (Q[r, c] + Q[c, r])
            P_out[r, c] = v
            P_out[c, r] = v
    return True


@njit(cache=True)
def update_into(x_prior, P_prior, u, y_meas, meas, ws, x_out, P_out):
    """:func:`ukf_update` writing into ``x_out`` and ``P_out``; returns ŷ.

    ``meas`` is ``(C, D, R)``: the output map ``h(x, u) = C x + D u`` and the noise
    variance; ``ws`` :func:`ukf_workspace`.
    """
    C, D, R = meas
    IKC, T, _, PCt, K, _, _, _ = ws
    n = x_prior.shape[0]
    S = R
    y_pred = D * u
    for r in range(n):
        acc = 0.0
        for j in range(n):
            acc += P_prior[r, j] * C[j]
        PCt[r] = acc
        S += C[r] * acc
        y_pred += C[r] * x_prior[r]
    innov = y_meas - y_pred
    for r in range(n):
        K[r] = PCt[r] / S
        x_out[r] = x_prior[r] + K[r] * innov
    # Joseph form (I - K C) P (I - K C)^T + R K K^T, symmetrised
    for r in range(n):
        for c in range(n):
            IKC[r, c] = (1.0 if r == c else 0.0) - K[r] * C[c]
    for r in range(n):
        for c in range(n):
            acc = 0.0
            for j in range(n):
                acc += IKC[r, j] * P_prior[j, c]
            T[r, c] = acc
    for r in range(n):
        for c in range(r + 1):
            a1 = 0.0
            a2 = 0.0
            for j in range(n):
                a1 += T[r, j] * IKC[c, j]
                a2 += T[c, j] * IKC[r, j]
            v = 0.5 * (a1 + a2) + R * K[r] * K[c]
            P_out[r, c] = v
            P_out[c, r] = v
    y_filt = D * u
    for j in range(n):
        y_filt += C[j] * x_out[j]
    return y_filt


@njit(cache=True)
def ukf_predict(x, P, u, model):
    """Unscented prediction through ``f(x, u) = A x + B u + E ζ(C x + D u)``.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Posterior mean ``x̂(i−1)``.
    P : ndarray, shape (n, n)
        Posterior covariance.
    u : float
        ``u(i−1)``.
    model : UKFModel
        Model arrays, sigma-point constants and process noise (``R`` is not read).

    Returns
    -------
    x_prior : ndarray, shape (n,)
    P_prior : ndarray, shape (n, n)
    ok : bool
        False if ``P`` had no (jittered) Cholesky factor (outputs are then NaN).
    """
    n = x.shape[0]
    x_out = np.empty(n)
    P_out = np.empty((n, n))
    ok = predict_into(x, P, u, model, ukf_workspace(n, model[_EXPS].shape[0]), x_out, P_out)
    if not ok:
        x_out[:] = np.nan
        P_out[:, :] = np.nan
    return x_out, P_out, ok


@njit(cache=True)
def ukf_update(x_prior, P_prior, u, y_meas, C, D, R):
    """Measurement update with ``h(x, u) = C x + D u`` (exact unscented transform).

    Parameters
    ----------
    x_prior : ndarray, shape (n,)
    P_prior : ndarray, shape (n, n)
    u : float
        Input inside the measurement, ``u(i−1)``.
    y_meas : float
        Measured output ``y(i)``.
    C : ndarray, shape (n,)
    D : float
    R : float
        Measurement-noise variance.

    Returns
    -------
    x : ndarray, shape (n,)
    P : ndarray, shape (n, n)
        Joseph-form posterior covariance, symmetrised.
    y_filt : float
        ``C x + D u``.
    """
    n = x_prior.shape[0]
    x_out = np.empty(n)
    P_out = np.empty((n, n))
    y_filt = update_into(x_prior, P_prior, u, y_meas, (C, D, R), ukf_workspace(n, 1), x_out,
                         P_out)
    return x_out, P_out, y_filt


@njit(cache=True)
def _copy_state(x, P, x_out, P_out):
    n = x.shape[0]
    for r in range(n):
        x_out[r] = x[r]
        for c in range(n):
            P_out[r, c] = P[r, c]


@njit(cache=True)
def ukf_step_batch(state, model, U, Y):
    """One filter step for every plant, in place on ``state`` (a :class:`UKFState`).

    ``U`` (n_pl,) holds ``u(i−1)``, ``Y`` (n_pl,) ``y_meas(i)``; ``model`` is a
    :class:`UKFModel`.  Returns False if some plant's estimate is not finite.  The bundles
    are read by position, so plain tuples of the same layout work too.
    """
    X, P, fresh, y_out = state
    _, _, C, D, _, exps, _, _, _, _, _, R = model
    meas = (C, D, R)
    n_pl, n = X.shape
    ws = ukf_workspace(n, exps.shape[0])
    xp = np.empty(n)
    Pp = np.empty((n, n))
    ok_all = True
    for p in range(n_pl):
        if fresh[p]:
            # element loops, not slice assignments: those compile shape checks with
            # message formatting, which tripled this kernel's compile time (measured)
            _copy_state(X[p], P[p], xp, Pp)
        elif not predict_into(X[p], P[p], U[p], model, ws, xp, Pp):
            ok_all = False
            y_out[p] = np.nan
            continue
        y_out[p] = update_into(xp, Pp, U[p], Y[p], meas, ws, X[p], P[p])
        if not np.isfinite(y_out[p]):
            ok_all = False
        fresh[p] = False
    return ok_all


@njit(cache=True)
def _ukf_filter_kernel(U, u_prev, Y, X0, P0, model, x_out, y_out, P_out):
    _, _, C, D, _, exps, _, _, _, _, _, R = model
    meas = (C, D, R)
    n_pl, N = Y.shape
    n = X0.shape[1]
    ws = ukf_workspace(n, exps.shape[0])
    xp = np.empty(n)
    Pp = np.empty((n, n))
    for p in range(n_pl):
        for k in range(N):
            uk = u_prev[p] if k == 0 else U[p, k - 1]
            if k == 0:
                _copy_state(X0[p], P0[p], xp, Pp)
            elif not predict_into(x_out[p, k - 1], P_out[p, k - 1], uk, model, ws, xp, Pp):
                return False
            y_out[p, k] = update_into(xp, Pp, uk, Y[p, k], meas, ws, x_out[p, k], P_out[p, k])
    return True


class _Filter:
    """Model arrays and sigma-point constants shared by :class:`UKF` and ukf_filter."""

    def __init__(self, model, Q, R, alpha, beta, kappa):
        if not isinstance(model, PNLSSModel):
            raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
        n = model.order
        check_sigma_params(n, alpha, beta, kappa)
        Q = np.array(Q, dtype=np.float64)
        if Q.shape != (n, n):
            raise ValueError(f"Q must have shape ({n}, {n}), got {Q.shape}")
        if not np.all(np.isfinite(Q)) or not np.allclose(Q, Q.T, rtol=1e-12, atol=0.0):
            raise ValueError("Q must be finite and symmetric")
        if np.linalg.eigvalsh(Q).min() < 0:
            raise ValueError("Q must be positive semi-definite")
        R = float(R)
        if not (np.isfinite(R) and R > 0):
            raise ValueError(f"R must be finite and > 0, got {R!r}")
        self.model = model
        self.n = n
        self.Q = Q
        self.R = R
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.lam_n = self.alpha ** 2 * (n + self.kappa)
        Wm, Wc = merwe_weights(n, alpha, beta, kappa)
        self.W = 0.5 / self.lam_n
        self.c0 = self.beta - self.alpha ** 2
        # the closed forms above are filterpy's weights, written without cancellation
        assert np.allclose(Wm[1:], self.W, rtol=1e-9) and np.isclose(
            Wc[0] - Wm[0] - 1.0, self.c0, rtol=1e-6, atol=1e-9)
        self.arrays = (np.ascontiguousarray(model.A), np.ascontiguousarray(model.B),
                       np.ascontiguousarray(model.C), float(model.D),
                       np.ascontiguousarray(model.E), *model.basis.codes())

    def consts(self) -> UKFModel:
        return UKFModel(*self.arrays, self.lam_n, self.W, self.c0, self.Q, self.R)


def _prior(x0, P0, n_pl, n):
    X = np.array(np.broadcast_to(np.asarray(x0, dtype=np.float64), (n_pl, n)))
    P = np.array(np.broadcast_to(np.asarray(P0, dtype=np.float64), (n_pl, n, n)))
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(P))):
        raise ValueError("x0 and P0 must be finite")
    if not np.allclose(P, np.swapaxes(P, 1, 2), rtol=1e-10, atol=0.0):
        raise ValueError("P0 must be symmetric")
    if np.linalg.eigvalsh(P).min() <= 0:
        raise ValueError("P0 must be positive definite")
    return X, P


def ukf_filter(model: PNLSSModel, Q, R: float, u, y_meas, x0=None, P0=None, u_prev=None,
               alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0):
    """Filter whole records with the UKF (batched over plants, compiled).

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``.
    Q : ndarray, shape (n, n)
        Process-noise covariance.
    R : float
        Measurement-noise variance.
    u : ndarray, shape (n_plants, N)
        ``u[:, k]`` applied over ``[t_k, t_(k+1))`` (as :func:`fblin_gym.systems.simulate`).
    y_meas : ndarray, shape (n_plants, N)
        ``y_meas[:, k] = C x(k) + D u[:, k−1] + noise``.
    x0 : ndarray, shape (n,) or (n_plants, n), optional
        Prior mean of ``x(0)`` (zeros).
    P0 : ndarray, shape (n, n) or (n_plants, n, n), optional
        Prior covariance of ``x(0)`` (``Q`` by default).
    u_prev : ndarray, shape (n_plants,), optional
        Input before sample 0 (zeros).
    alpha, beta, kappa : float
        Merwe sigma-point parameters.

    Returns
    -------
    x_filt : ndarray, shape (n_plants, N, n)
    y_filt : ndarray, shape (n_plants, N)
        ``C x̂(k) + D u[:, k−1]``.
    P : ndarray, shape (n_plants, N, n, n)
        Posterior covariances.
    """
    flt = _Filter(model, Q, R, alpha, beta, kappa)
    U = np.ascontiguousarray(np.asarray(u, dtype=np.float64))
    Y = np.ascontiguousarray(np.asarray(y_meas, dtype=np.float64))
    if U.ndim != 2 or Y.shape != U.shape:
        raise ValueError(f"u and y_meas must both have shape (n_plants, N), got {U.shape} "
                         f"and {Y.shape}")
    if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
        raise ValueError("u and y_meas must be finite")
    n_pl, N = U.shape
    n = flt.n
    X0, P0 = _prior(np.zeros(n) if x0 is None else x0, flt.Q if P0 is None else P0, n_pl, n)
    up = np.zeros(n_pl) if u_prev is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(u_prev, dtype=np.float64), (n_pl,)))
    x_out = np.empty((n_pl, N, n))
    y_out = np.empty((n_pl, N))
    P_out = np.empty((n_pl, N, n, n))
    if not _ukf_filter_kernel(U, up, Y, X0, P0, flt.consts(), x_out, y_out, P_out):
        raise ValueError("UKF covariance lost positive definiteness beyond the jitter limit")
    return x_out, y_out, P_out


class UKF:
    """Batched unscented Kalman filter on a PNLSS model (thesis (2.15)).

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``.
    Q : ndarray, shape (n, n)
        Process-noise covariance (thesis: ``q_ratio · R · I``, see :func:`ukf_noise`).
    R : float
        Measurement-noise variance σ² of the environment [m²].
    alpha, beta, kappa : float
        Merwe scaled sigma-point parameters (thesis: 1e-3, 2, 0).

    Notes
    -----
    :meth:`reset` sets the *prior* of the state at the first measurement; the first
    :meth:`step` after it only updates.  Every later step predicts with
    ``u_applied = u(i−1)`` and updates with ``y_meas(i)`` (module docstring).
    """

    def __init__(self, model: PNLSSModel, Q, R: float, alpha: float = 1e-3,
                 beta: float = 2.0, kappa: float = 0.0):
        self._flt = _Filter(model, Q, R, alpha, beta, kappa)
        self.model = model
        self._consts = self._flt.consts()
        self._X = None
        self._P = None
        self._fresh = None
        self._y = None
        self._plain = None  # (state, model) as plain tuples, see step

    @property
    def Q(self) -> np.ndarray:
        """Process-noise covariance, shape (n, n)."""
        return self._flt.Q

    @property
    def R(self) -> float:
        """Measurement-noise variance."""
        return self._flt.R

    @property
    def x(self) -> np.ndarray:
        """Current state estimates, shape (n_plants, n) (a copy)."""
        self._require()
        return self._X.copy()

    @property
    def P(self) -> np.ndarray:
        """Current covariances, shape (n_plants, n, n) (a copy)."""
        self._require()
        return self._P.copy()

    @property
    def kernel_model(self) -> UKFModel:
        """The model bundle the compiled kernels take (shared, do not modify)."""
        return self._consts

    @property
    def kernel_tuples(self) -> tuple[tuple, tuple]:
        """``(state, model)``: :attr:`kernel_state` and :attr:`kernel_model` as plain tuples.

        numba's dispatcher types plain tuples in C and named tuples in Python, so per-call
        entry points pass these (cached: the arrays are replaced only by :meth:`reset`).
        """
        self._require()
        return self._plain

    @property
    def kernel_state(self) -> UKFState:
        """The batch's filter state as the kernels take it (the arrays themselves)."""
        self._require()
        return UKFState(self._X, self._P, self._fresh, self._y)

    def _require(self):
        if self._X is None:
            raise RuntimeError("call reset(x0, P0) first")

    def reset(self, x0, P0=None) -> None:
        """Set the prior of the state at the first measurement sample.

        Parameters
        ----------
        x0 : ndarray, shape (n_plants, n)
            Prior means.
        P0 : ndarray, shape (n, n) or (n_plants, n, n), optional
            Prior covariances, symmetric positive definite (``Q`` by default).
        """
        x0 = np.asarray(x0, dtype=np.float64)
        n = self._flt.n
        if x0.ndim != 2 or x0.shape[1] != n:
            raise ValueError(f"x0 must have shape (n_plants, {n}), got {x0.shape}")
        self._X, self._P = _prior(x0, self._flt.Q if P0 is None else P0, x0.shape[0], n)
        self._fresh = np.ones(x0.shape[0], dtype=np.bool_)
        self._y = np.empty(x0.shape[0])
        self._plain = (tuple(self.kernel_state), tuple(self._consts))

    def reset_plants(self, plants, x0, P0=None) -> None:
        """Restart the filters of some plants.

        Parameters
        ----------
        plants : ndarray of int, shape (m,)
            Plant indices.
        x0 : ndarray, shape (m, n)
        P0 : ndarray, shape (n, n) or (m, n, n), optional
        """
        self._require()
        idx = np.atleast_1d(np.asarray(plants))
        if idx.dtype == np.bool_:
            idx = np.flatnonzero(idx)
        X, P = _prior(x0, self._flt.Q if P0 is None else P0, idx.size, self._flt.n)
        self._X[idx] = X
        self._P[idx] = P
        self._fresh[idx] = True

    def step(self, u_applied, y_meas) -> tuple[np.ndarray, np.ndarray]:
        """Predict with ``u(i−1)`` and update with ``y_meas(i)``, for every plant.

        Parameters
        ----------
        u_applied : ndarray, shape (n_plants,)
            Input ``u(i−1)`` applied over the sample that ended at ``t(i)``.
        y_meas : ndarray, shape (n_plants,)
            Measured output ``y(i)``.

        Returns
        -------
        x_filt : ndarray, shape (n_plants, n)
            ``x̂(i)``.
        y_filt : ndarray, shape (n_plants,)
            ``C x̂(i) + D u(i−1)``.

        Raises
        ------
        ValueError
            On wrong shapes, or if a plant's estimate became non-finite (non-finite
            input or measurement, or a covariance beyond the jitter limit); the
            affected plants must then be restarted with :meth:`reset_plants`.
        """
        self._require()
        n_pl = self._X.shape[0]
        U = np.ascontiguousarray(np.asarray(u_applied, dtype=np.float64))
        Y = np.ascontiguousarray(np.asarray(y_meas, dtype=np.float64))
        if U.shape != (n_pl,) or Y.shape != (n_pl,):
            raise ValueError(f"u_applied and y_meas must have shape ({n_pl},), got "
                             f"{U.shape} and {Y.shape}")
        # plain tuples: the dispatcher types them in C, named tuples in Python (slower)
        if not ukf_step_batch(*self._plain, U, Y):  # plain tuples: see kernel_tuples
            raise ValueError("UKF step failed: non-finite input/measurement or covariance "
                             "no longer positive definite")
        return self._X.copy(), self._y.copy()
