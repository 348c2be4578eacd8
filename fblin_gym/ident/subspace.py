"""Parametric BLA: frequency-domain subspace identification and LM refinement, thesis 2.2.3.2.

The subspace step is the algorithm of McKelvey, Akçay & Ljung (1996, "Subspace-based
multivariable system identification from frequency response data", IEEE TAC 41(7)) for
discrete-time models from FRF samples at arbitrary frequencies, with the noise-covariance
weighting of Pintelon (2002, Automatica 38) built from the sample variance of the BLA
(thesis refs. [63], [64]).  For SISO data ``G_k`` at ``z_k = e^{j2πf_k/fs}``, ``k = 1 … F``:

1. ``W_r(z) = [1, z, …, z^{r−1}]ᵀ``; ``𝒢 = [W_r(z_k) G_k]_k`` and ``𝒲 = [W_r(z_k)]_k``
   (``r × F``), split into real form ``[Re, Im]`` (``r × 2F``).
2. LQ factorisation ``[𝒲; 𝒢] = L Qᵀ``; ``L₂₂`` spans the part of ``𝒢`` orthogonal to ``𝒲``,
   which is ``O_r X`` (``O_r`` the extended observability matrix) plus noise.
3. Weighting: ``C_N = Re Σ_k σ²_k W_r(z_k) W_r(z_k)ᴴ = K Kᵀ``; SVD of ``K⁻¹ L₂₂``; the ``n``
   dominant left singular vectors, mapped back with ``K``, estimate ``O_r``.
4. ``C`` is the first row of ``O_r``; ``A`` solves the shift equation ``O_r[1:] = O_r[:-1] A``
   in least squares; ``B, D`` solve the (linear) weighted least-squares fit of
   ``G_k ≈ C (z_k I − A)⁻¹ B + D``.

The subspace estimate then initialises a Levenberg–Marquardt minimisation of the weighted
cost (2.23) ``V_L = mean_k |G_L(z_k, θ_L) − Ĝ_BLA(k)|² / σ²_BLA(k)`` over all of
``θ_L = [vec(A); B; C; D]`` (column-major ``vec``, as in (2.22)) with
:func:`scipy.optimize.least_squares` (``method="lm"``) and the analytic Jacobian
``∂G/∂A_ij = (C X)_i (X B)_j``, ``∂G/∂B = C X``, ``∂G/∂C = X B``, ``∂G/∂D = 1`` with
``X = (zI − A)⁻¹``.  The state-space parameterisation is redundant (any similarity transform
gives the same FRF): the Jacobian has ``n²`` null directions, which the LM damping handles.

Frequencies are given in Hz with the sample rate ``fs``; the FRF is scaled to unit RMS
internally (results are returned in the original units).
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np
from scipy.linalg import qr, svd
from scipy.optimize import least_squares

from ..systems.frf import transfer_function

__all__ = ["frf", "parametric_bla", "refine_lm", "singular_values", "subspace", "weighted_cost"]


def _z(freqs, fs):
    freqs = np.asarray(freqs, dtype=np.float64)
    if freqs.ndim != 1 or freqs.size == 0:
        raise ValueError(f"freqs must be a non-empty 1-D array, got shape {freqs.shape}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be finite and > 0, got {fs}")
    if not (np.all(np.isfinite(freqs)) and np.all(freqs >= 0) and np.all(freqs <= fs / 2)):
        raise ValueError(f"freqs must lie in [0, fs/2] = [0, {fs / 2}] Hz")
    return np.exp(2j * np.pi * freqs / fs)


def _check_G_var(G, var, F):
    G = np.asarray(G, dtype=np.complex128)
    if G.shape != (F,):
        raise ValueError(f"G must have shape (F,) = ({F},), got {G.shape}")
    if not np.all(np.isfinite(G)):
        raise ValueError("G must be finite")
    if var is None:
        return G, np.ones(F)
    var = np.asarray(var, dtype=np.float64)
    if var.shape != (F,):
        raise ValueError(f"var must have shape (F,) = ({F},), got {var.shape}")
    if not (np.all(np.isfinite(var)) and np.all(var > 0)):
        raise ValueError("var must be finite and > 0 at every line")
    return G, var


def _check_abcd(A, B, C, D):
    A = np.asarray(A, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    n = A.shape[0]
    B = np.asarray(B, dtype=np.float64).reshape(-1)
    C = np.asarray(C, dtype=np.float64).reshape(-1)
    if B.shape != (n,) or C.shape != (n,):
        raise ValueError(f"B and C must have shape ({n},), got {B.shape}, {C.shape}")
    return A, B, C, float(D)


def _resolvent(A, B, C, z):
    """``X B`` and ``(C X)ᵀ`` with ``X = (zI − A)⁻¹``; shapes (F, n) each."""
    n = A.shape[0]
    M = z[:, None, None] * np.eye(n) - A
    F = z.size
    v = np.linalg.solve(M, np.broadcast_to(B.astype(np.complex128), (F, n))[..., None])[..., 0]
    w = np.linalg.solve(np.swapaxes(M, 1, 2),
                        np.broadcast_to(C.astype(np.complex128), (F, n))[..., None])[..., 0]
    return v, w


def frf(A, B, C, D, freqs, fs: float) -> np.ndarray:
    """FRF ``C (zI − A)⁻¹ B + D`` of a discrete-time SISO model.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B, C : ndarray, shape (n,)
    D : float
    freqs : ndarray, shape (F,)
        Frequencies [Hz] in ``[0, fs/2]``.
    fs : float
        Sample rate [Hz].

    Returns
    -------
    ndarray of complex, shape (F,)
    """
    A, B, C, D = _check_abcd(A, B, C, D)
    return transfer_function(A, B, C, D, _z(freqs, fs))


def weighted_cost(A, B, C, D, G, freqs, fs: float, var=None) -> float:
    """Weighted cost (2.23) ``mean_k |G_L(z_k) − G_k|² / var_k``.

    Parameters
    ----------
    A, B, C, D
        Model matrices, shapes (n, n), (n,), (n,), scalar.
    G : ndarray of complex, shape (F,)
        Nonparametric FRF.
    freqs : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    var : ndarray, shape (F,), optional
        Variance weighting ``σ²_BLA`` (unit weights if omitted).

    Returns
    -------
    float
    """
    z = _z(freqs, fs)
    G, var = _check_G_var(G, var, z.size)
    e = frf(A, B, C, D, freqs, fs) - G
    return float(np.mean(np.abs(e) ** 2 / var))


def subspace(G, freqs, fs: float, n: int, r: int, var=None):
    """Frequency-domain subspace estimate of a discrete-time SISO state-space model.

    Parameters
    ----------
    G : ndarray of complex, shape (F,)
        FRF samples (e.g. the nonparametric BLA).
    freqs : ndarray, shape (F,)
        Their frequencies [Hz] in ``[0, fs/2]``.
    fs : float
        Sample rate [Hz] of the model.
    n : int
        Model order, ``>= 1``.
    r : int
        Dimension parameter, ``n < r`` and ``r <= F``.
    var : ndarray, shape (F,), optional
        Variance of ``G`` per line (noise-covariance weighting); unweighted if omitted.

    Returns
    -------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n,)
    C : ndarray, shape (n,)
    D : float

    Notes
    -----
    The estimate is exact (to rounding) for noise-free data of an order-``n`` system when
    the frequencies are rich enough; it is not guaranteed to be stable (check with the
    spectral radius of ``A``).
    """
    z = _z(freqs, fs)
    F = z.size
    G, var_w = _check_G_var(G, var, F)
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n}")
    if int(r) != r or r <= n:
        raise ValueError(f"r must be an integer > n = {n}, got {r}")
    n, r = int(n), int(r)
    if r > F:
        raise ValueError(f"r must be <= the number of lines F = {F}, got {r}")
    g, Gs, Msvd, back = _weighted_range(G, z, r, var, var_w)
    Us = svd(Msvd, full_matrices=False)[0]
    if back is None:
        Or = Us[:, :n]
    else:
        V, sq = back
        Or = V @ (sq[:, None] * Us[:, :n])  # K U_s with K = V Λ^{1/2}
    C = Or[0, :].copy()
    A = np.linalg.lstsq(Or[:-1], Or[1:], rcond=None)[0]
    # B, D: weighted linear least squares on G_k = C (z_k I − A)^{-1} B + D.
    _, w = _resolvent(A, np.zeros(n), C, z)  # w[k] = (C X_k)ᵀ
    Phi = np.hstack([w, np.ones((F, 1))]) / np.sqrt(var_w / g**2)[:, None]
    rhs = Gs / np.sqrt(var_w / g**2)
    sol = np.linalg.lstsq(np.vstack([Phi.real, Phi.imag]), np.concatenate([rhs.real, rhs.imag]),
                          rcond=None)[0]
    B = sol[:n] * g
    D = float(sol[n] * g)
    return A, B, C, D


def _weighted_range(G, z, r, var, var_w):
    """Steps 1–3 of :func:`subspace`: the matrix whose left singular vectors span ``O_r``.

    Returns ``g`` (the RMS of ``G``), ``G/g``, that matrix and, when weighted, ``(V, √λ)``
    of ``C_N = V Λ Vᵀ`` to map the singular vectors back.
    """
    g = float(np.sqrt(np.mean(np.abs(G) ** 2)))
    if g == 0:
        raise ValueError("G is identically zero")
    Gs = G / g
    Wr = z[None, :] ** np.arange(r)[:, None]  # (r, F)
    Yc = Wr * Gs[None, :]
    M = np.vstack([np.hstack([Wr.real, Wr.imag]), np.hstack([Yc.real, Yc.imag])])  # (2r, 2F)
    Rf = qr(M.T, mode="r", check_finite=False)[0]  # (2F, 2r) upper part is (2r, 2r)
    L22 = Rf[r:2 * r, r:2 * r].T  # lower-right block of L = Rᵀ
    if var is None:
        return g, Gs, L22, None
    CN = np.real((Wr * (var_w / g**2)[None, :]) @ Wr.conj().T)
    CN = 0.5 * (CN + CN.T)
    lam, V = np.linalg.eigh(CN)
    lam = np.maximum(lam, lam.max() * 1e-14)
    sq = np.sqrt(lam)
    return g, Gs, (V.T @ L22) / sq[:, None], (V, sq)


def singular_values(G, freqs, fs: float, r: int, var=None) -> np.ndarray:
    """Singular values of the (weighted) subspace step, largest first, shape (r,).

    The model order shows as a drop after the ``n``-th value: for noise-free data of an
    order-``n`` system the values beyond ``n`` are rounding; with noise and nonlinear
    distortions they level off at the weighted noise level (about 1 per degree of freedom
    when weighted by ``σ²_BLA``).

    Parameters
    ----------
    G : ndarray of complex, shape (F,)
    freqs : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    r : int
        Dimension parameter, ``2 <= r <= F``.
    var : ndarray, shape (F,), optional
        Variance weighting, as in :func:`subspace`.
    """
    z = _z(freqs, fs)
    G, var_w = _check_G_var(G, var, z.size)
    if int(r) != r or not 2 <= r <= z.size:
        raise ValueError(f"r must be an integer in [2, F = {z.size}], got {r}")
    _, _, Msvd, _ = _weighted_range(G, z, int(r), var, var_w)
    return svd(Msvd, compute_uv=False)


def _pack(A, B, C, D):
    return np.concatenate([A.reshape(-1, order="F"), B, C, [D]])


def _unpack(theta, n):
    A = theta[:n * n].reshape((n, n), order="F")
    B = theta[n * n:n * n + n]
    C = theta[n * n + n:n * n + 2 * n]
    D = float(theta[n * n + 2 * n])
    return A, B, C, D


def refine_lm(A, B, C, D, G, freqs, fs: float, var=None, max_nfev: int | None = None,
              ftol: float = 1e-10, xtol: float = 1e-10, gtol: float = 1e-10):
    """Levenberg–Marquardt minimisation of the weighted cost (2.23) over all of ``θ_L``.

    Parameters
    ----------
    A, B, C, D
        Initial model, shapes (n, n), (n,), (n,), scalar (e.g. from :func:`subspace`).
    G : ndarray of complex, shape (F,)
        Nonparametric FRF.
    freqs : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    var : ndarray, shape (F,), optional
        ``σ²_BLA``; residuals are weighted by ``1/σ_BLA`` (unit weights if omitted).
    max_nfev : int, optional
        Residual evaluations allowed (scipy's default ``100·(n_params)`` if omitted).
    ftol, xtol, gtol : float
        Termination tolerances passed to :func:`scipy.optimize.least_squares`.

    Returns
    -------
    A, B, C, D
        Refined model (same shapes).
    cost : float
        Weighted cost (2.23) at the refined model; never above the initial cost.
    """
    A, B, C, D = _check_abcd(A, B, C, D)
    z = _z(freqs, fs)
    F = z.size
    G, var_w = _check_G_var(G, var, F)
    n = A.shape[0]
    g = float(np.sqrt(np.mean(np.abs(G) ** 2)))
    if g == 0:
        raise ValueError("G is identically zero")
    # Work with G/g: B and D scale with g.
    wt = 1.0 / np.sqrt(var_w / g**2)
    Gs = G / g
    eye = np.eye(n)

    def fun(theta):
        a, b, c, d = _unpack(theta, n)
        v = np.linalg.solve(z[:, None, None] * eye - a,
                            np.broadcast_to(b.astype(np.complex128), (F, n))[..., None])[..., 0]
        e = (v @ c + d - Gs) * wt
        return np.concatenate([e.real, e.imag])

    def jac(theta):
        a, b, c, _ = _unpack(theta, n)
        v, w = _resolvent(a, b, c, z)
        JA = np.einsum("fi,fj->fji", w, v).reshape(F, n * n)
        Jc = np.hstack([JA, w, v, np.ones((F, 1))]) * wt[:, None]
        return np.vstack([Jc.real, Jc.imag])

    theta0 = _pack(A, B / g, C, D / g)
    r0 = fun(theta0)
    cost0 = float(np.mean(r0**2) * 2)
    res = least_squares(fun, theta0, jac=jac, method="lm", max_nfev=max_nfev, ftol=ftol,
                        xtol=xtol, gtol=gtol)
    cost = float(np.mean(res.fun**2) * 2)
    if not np.isfinite(cost) or cost > cost0:
        return A, B, C, D, cost0
    a, b, c, d = _unpack(res.x, n)
    return a.copy(), b * g, c.copy(), d * g, cost


def parametric_bla(G, freqs, fs: float, var, orders, r_range: Iterable[int] | None = None,
                   refine: bool = True, max_nfev: int | None = None):
    """Scan orders ``n`` and dimension parameters ``r``; keep the stable model of lowest cost.

    For every ``(n, r)``: :func:`subspace`, then (if ``refine``) :func:`refine_lm`.  Models
    whose ``A`` has spectral radius ``>= 1`` are discarded.

    Parameters
    ----------
    G : ndarray of complex, shape (F,)
        Nonparametric BLA.
    freqs : ndarray, shape (F,)
        Frequencies [Hz].
    fs : float
        Sample rate [Hz].
    var : ndarray, shape (F,)
        ``σ²_BLA`` (2.26).
    orders : int or iterable of int
        Model order(s) ``n``.
    r_range : iterable of int, optional
        Dimension parameters; values ``<= n`` are skipped.  Default ``n+1 … n+10``.
    refine : bool
        Run the LM refinement.
    max_nfev : int, optional
        Residual evaluations allowed to each refinement (:func:`refine_lm`'s default if
        omitted).

    Returns
    -------
    (A, B, C, D) : tuple
        Best stable model.
    info : dict
        ``order``, ``r``, ``cost`` (2.23) of the best model, ``scan``: a list of dicts
        ``{"order", "r", "cost_subspace", "cost", "stable"}`` for every candidate, and
        ``time_subspace``, ``time_lm``: seconds spent in each step.

    Raises
    ------
    RuntimeError
        If no candidate is stable.
    """
    orders = [int(orders)] if np.ndim(orders) == 0 else [int(o) for o in orders]
    if not orders or min(orders) < 1:
        raise ValueError(f"orders must be integers >= 1, got {orders}")
    scan = []
    best = None
    t_sub = t_lm = 0.0
    for n in orders:
        rs = range(n + 1, n + 11) if r_range is None else [int(r) for r in r_range if r > n]
        for r in rs:
            rec = {"order": n, "r": r, "cost_subspace": float("nan"), "cost": float("nan"),
                   "stable": False}
            t0 = time.perf_counter()
            try:
                A, B, C, D = subspace(G, freqs, fs, n, r, var)
            except (np.linalg.LinAlgError, ValueError):
                scan.append(rec)
                continue
            finally:
                t_sub += time.perf_counter() - t0
            if not np.all(np.isfinite(A)) or not (np.all(np.isfinite(B)) and np.isfinite(D)):
                scan.append(rec)
                continue
            rec["cost_subspace"] = weighted_cost(A, B, C, D, G, freqs, fs, var)
            cost = rec["cost_subspace"]
            if refine:
                t0 = time.perf_counter()
                A, B, C, D, cost = refine_lm(A, B, C, D, G, freqs, fs, var, max_nfev=max_nfev)
                t_lm += time.perf_counter() - t0
            rec["cost"] = cost
            rec["stable"] = bool(np.max(np.abs(np.linalg.eigvals(A))) < 1.0)
            scan.append(rec)
            if rec["stable"] and np.isfinite(cost) and (best is None or cost < best[1]):
                best = ((A, B, C, D), cost, n, r)
    if best is None:
        raise RuntimeError("no stable parametric BLA found for orders "
                           f"{orders} and r in {r_range}; scan: {scan}")
    return best[0], {"order": best[2], "r": best[3], "cost": best[1], "scan": scan,
                     "time_subspace": t_sub, "time_lm": t_lm}
