"""Simulation, forward sensitivity and weighted least-squares fit of the PNLSS model (1.3).

Model (thesis (1.3), :class:`~fblin_gym.ident.model.PNLSSModel`)::

    x(k+1) = A x(k) + B u(k) + E ζ(y(k)),    y(k) = C x(k) + D u(k),    ζ(y) = [y**p]

Parameter vector (2.27): ``θ = [vec(A); B; C; D; vec(E)]`` with column-major ``vec`` —
``n² + 2n + 1 + n·s`` entries (:func:`pack`, :func:`unpack`).

Simulation kernels are compiled with numba and batched over realisations (``u`` of shape
``(R, N)`` → ``y`` of shape ``(R, N)``), parallel over realisations.  For periodic data
(:func:`simulate_periodic`) the kernel first runs ``n_lead`` samples of the periodically
extended input (by default one full period) and returns only the last period, which is then
in steady state whenever the model forgets its initial state within ``n_lead`` samples.

The forward sensitivity propagates ``S(k) = ∂x(k)/∂θ`` (``n × n_θ``) alongside the state,
exactly (no finite differences)::

    ∂y(k)/∂θ   = C S(k) + [∂C/∂θ] x(k) + [∂D/∂θ] u(k)
    S(k+1)     = A S(k) + g(k) ∂y(k)/∂θ + [∂A/∂θ] x(k) + [∂B/∂θ] u(k) + [∂E/∂θ] ζ(y(k))
    g(k)       = E ζ'(y(k)),   ζ'(y) = [p y**(p−1)]

Fit (2.27)–(2.29), :func:`fit_pnlss`: Levenberg–Marquardt (:func:`scipy.optimize.least_squares`,
``method="lm"``, Jacobian from the forward sensitivity) of the weighted output-spectrum error
at the excited lines, ``ε_r(q) = (Y_m,r(q, θ) − Ŷ_r(q)) / σ_r(q)``, where ``Y_m,r`` is the DFT
of the steady-state period simulated for the input period of realisation ``r`` and ``Ŷ_r`` the
DFT of the period-averaged measured output.  Choices (documented deviations / specifics):

* **All estimation realisations** are fitted jointly (the thesis uses one); this averages the
  distortions and noise over ``R`` times more data and costs ``R`` simulations per iteration.
* **Weights**: ``σ_r(q) = |Û_r(q)| · σ_G(q)`` with ``σ_G`` a per-line FRF standard deviation
  (the BLA's ``√(R σ²_BLA)``).  That is the output-domain equivalent of the thesis' ``1/σ_BLA``
  weighting; for a flat-amplitude multisine ``|Û_r(q)|`` is constant and the minimiser is the
  same.  Only excited lines enter the cost (``σ_BLA`` exists only there).
* **Normalisation**: ``u`` and ``y`` are divided by their standard deviations ``s_u`` and
  ``s_y`` before fitting (``y ~ 1e-3`` m and ``E ~ 1e5 … 1e8`` otherwise make the problem
  badly scaled); the model is mapped back exactly afterwards
  (``B·s_u``, ``C/s_y``, ``D·s_u/s_y``, ``E[:, m]·s_y^{p_m}`` in the normalised model).
* **Guards**: a simulation whose output leaves ``|y| <= blowup·max|y_data|`` or becomes
  non-finite returns a large residual, so the LM step is rejected; the result is re-checked
  and the start model is returned if the fit did not lower the cost.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
from numba import njit, prange
from scipy.optimize import least_squares

from ..systems.basis import as_basis, dzeta1, zeta1
from .bla import bla, check_excited
from .model import PNLSSModel
from .subspace import frf, parametric_bla

__all__ = [
    "LEAD_TOLERANCE",
    "MAX_LEAD_PERIODS",
    "choose_lead",
    "fit_pnlss",
    "identify",
    "n_params",
    "pack",
    "prepare_data",
    "simulate",
    "simulate_periodic",
    "steady_state_jacobian",
    "unpack",
    "validate_model",
]


# ---------------------------------------------------------------------------------------------
# parameter vector
# ---------------------------------------------------------------------------------------------
def n_params(n: int, s: int) -> int:
    """Length of ``θ`` for order ``n`` and ``s`` monomials: ``n² + 2n + 1 + n s``."""
    return n * n + 2 * n + 1 + n * s


def pack(model: PNLSSModel) -> np.ndarray:
    """``θ = [vec(A); B; C; D; vec(E)]`` (column-major vec), shape (n_params,)."""
    return np.concatenate([model.A.reshape(-1, order="F"), model.B, model.C, [model.D],
                           model.E.reshape(-1, order="F")])


def unpack(theta, like: PNLSSModel) -> PNLSSModel:
    """Inverse of :func:`pack`: a copy of ``like`` with the parameters ``theta``."""
    n, s = like.order, like.n_monomials
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (n_params(n, s),):
        raise ValueError(f"theta must have shape ({n_params(n, s)},), got {theta.shape}")
    A, B, C, D, E = _split(theta, n, s)
    return like.replace(A=A, B=B, C=C, D=D, E=E)


def _split(theta, n, s):
    i = 0
    A = theta[i:i + n * n].reshape((n, n), order="F")
    i += n * n
    B = theta[i:i + n]
    i += n
    C = theta[i:i + n]
    i += n
    D = float(theta[i])
    i += 1
    E = theta[i:i + n * s].reshape((n, s), order="F")
    return A, B, C, D, E


def _arrays(model: PNLSSModel):
    exps, zsc = model.basis.codes()
    return (np.ascontiguousarray(model.A), np.ascontiguousarray(model.B),
            np.ascontiguousarray(model.C), float(model.D),
            np.ascontiguousarray(model.E.reshape(model.order, model.n_monomials)), exps, zsc)


# ---------------------------------------------------------------------------------------------
# compiled kernels
# ---------------------------------------------------------------------------------------------
@njit(cache=True)
def _step(A, B, C, D, E, exps, zsc, x, u, xn):
    """One step; writes x(k+1) into ``xn`` and returns y(k)."""
    n = x.shape[0]
    y = D * u
    for i in range(n):
        y += C[i] * x[i]
    for i in range(n):
        acc = B[i] * u
        for j in range(n):
            acc += A[i, j] * x[j]
        xn[i] = acc
    for m in range(exps.shape[0]):
        p = exps[m]
        z = y ** p if p > 0 else zeta1(p, zsc[m], y)
        for i in range(n):
            xn[i] += E[i, m] * z
    return y


@njit(cache=True, parallel=True)
def _sim_batch(A, B, C, D, E, exps, zsc, X0, U, n_lead, ylim, Y, Xend):
    """Simulate each row of ``U`` (shape (R, N)) from ``X0`` (R, n).

    The first ``n_lead`` samples are the periodic extension ``U[r, (k − n_lead) mod N]``
    and are not stored; ``Y`` (R, N) receives the next N outputs.  Returns a flag per
    realisation: 0 = ok, 1 = |y| exceeded ``ylim`` or became non-finite.
    """
    R, N = U.shape
    n = A.shape[0]
    flags = np.zeros(R, dtype=np.int64)
    for r in prange(R):
        x = X0[r].copy()
        xn = np.empty(n)
        for k in range(n_lead + N):
            idx = (k - n_lead) % N
            y = _step(A, B, C, D, E, exps, zsc, x, U[r, idx], xn)
            if not (abs(y) <= ylim and math.isfinite(y)):
                flags[r] = 1
                break
            if k >= n_lead:
                Y[r, k - n_lead] = y
            for i in range(n):
                x[i] = xn[i]
        if flags[r] == 0:
            for i in range(n):
                Xend[r, i] = x[i]
    return flags


# A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
@njit(cache=True, parallel=True)
def _sens_batch(A, B, C, D, E, exps, zsc, U, n_lead, ylim, Y, J):  # noqa: C901
    """Simulate with forward sensitivity over periodic input, from zero state.

    ``J`` has shape (R, n_θ, N) and receives ∂y(k)/∂θ of the last N samples.
    """
    R, N = U.shape
    n = A.shape[0]
    s = exps.shape[0]
    npar = J.shape[1]
    iA = 0
    iB = n * n
    iC = iB + n
    iD = iC + n
    iE = iD + 1
    flags = np.zeros(R, dtype=np.int64)
    for r in prange(R):
        x = np.zeros(n)
        xn = np.empty(n)
        S = np.zeros((n, npar))
        Sn = np.empty((n, npar))
        dy = np.empty(npar)
        g = np.empty(n)
        zeta = np.empty(s)
        for k in range(n_lead + N):
            u = U[r, (k - n_lead) % N]
            y = _step(A, B, C, D, E, exps, zsc, x, u, xn)
            if not (abs(y) <= ylim and math.isfinite(y)):
                flags[r] = 1
                break
            # dy/dθ = C S + [dC/dθ] x + [dD/dθ] u
            for j in range(npar):
                acc = 0.0
                for i in range(n):
                    acc += C[i] * S[i, j]
                dy[j] = acc
            for i in range(n):
                dy[iC + i] += x[i]
            dy[iD] += u
            # g = E ζ'(y), ζ(y)
            for i in range(n):
                g[i] = 0.0
            for m in range(s):
                p = exps[m]
                if p > 0:
                    zeta[m] = y ** p
                    dz = p * y ** (p - 1)
                else:
                    zeta[m] = zeta1(p, zsc[m], y)
                    dz = dzeta1(p, zsc[m], y)
                for i in range(n):
                    g[i] += E[i, m] * dz
            # S(k+1) = A S + g dyᵀ + direct terms
            for i in range(n):
                for j in range(npar):
                    acc = g[i] * dy[j]
                    for c in range(n):
                        acc += A[i, c] * S[c, j]
                    Sn[i, j] = acc
            for i in range(n):
                for c in range(n):
                    Sn[i, iA + i + c * n] += x[c]
                Sn[i, iB + i] += u
                for m in range(s):
                    Sn[i, iE + i + m * n] += zeta[m]
            if k >= n_lead:
                kk = k - n_lead
                Y[r, kk] = y
                for j in range(npar):
                    J[r, j, kk] = dy[j]
            for i in range(n):
                x[i] = xn[i]
                for j in range(npar):
                    S[i, j] = Sn[i, j]
    return flags


# ---------------------------------------------------------------------------------------------
# public simulation API
# ---------------------------------------------------------------------------------------------
def _as_batch(u, name="u"):
    u = np.asarray(u, dtype=np.float64)
    if u.ndim not in (1, 2) or u.shape[-1] == 0:
        raise ValueError(f"{name} must have shape (R, N) or (N,), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"{name} must be finite")
    return np.ascontiguousarray(np.atleast_2d(u)), u.ndim == 1


def simulate(model: PNLSSModel, u, x0=None, return_state: bool = False, ylim: float = np.inf):
    """Simulate the PNLSS model (1.3) for a batch of input records.

    Parameters
    ----------
    model : PNLSSModel
    u : ndarray, shape (R, N) or (N,)
        Input records.
    x0 : ndarray, shape (R, n) or (n,), optional
        Initial states (zero by default).
    return_state : bool
        Also return the state after the last sample.
    ylim : float
        Raise ``FloatingPointError`` if ``|y|`` exceeds this (default: only on non-finite y).

    Returns
    -------
    y : ndarray, same shape as ``u``
    x_end : ndarray, shape (R, n) or (n,)
        Only if ``return_state``.

    Raises
    ------
    FloatingPointError
        If the simulation blows up (non-finite output or ``|y| > ylim``).
    """
    U, squeeze = _as_batch(u)
    R, N = U.shape
    n = model.order
    X0 = np.zeros((R, n)) if x0 is None else np.array(
        np.broadcast_to(np.asarray(x0, dtype=np.float64), (R, n)))
    Y = np.empty((R, N))
    Xend = np.empty((R, n))
    flags = _sim_batch(*_arrays(model), X0, U, 0, float(ylim), Y, Xend)
    if np.any(flags):
        raise FloatingPointError(f"simulation blew up for realisation(s) "
                                 f"{np.flatnonzero(flags).tolist()}")
    y = Y[0] if squeeze else Y
    if return_state:
        return y, (Xend[0] if squeeze else Xend)
    return y


def simulate_periodic(model: PNLSSModel, u_period, n_lead: int | None = None,
                      ylim: float = np.inf):
    """Steady-state response to a periodic input, one period per realisation.

    The model starts from zero, runs ``n_lead`` samples of the periodically extended input
    (the last ``n_lead`` samples before the period, wrapping over as many periods as needed)
    and records the following period.

    Parameters
    ----------
    model : PNLSSModel
    u_period : ndarray, shape (R, N) or (N,)
        One period of input per realisation.
    n_lead : int, optional
        Leading (discarded) samples; one period ``N`` by default.
    ylim : float
        Blow-up threshold on ``|y|`` (see :func:`simulate`).

    Returns
    -------
    ndarray, same shape as ``u_period``
    """
    U, squeeze = _as_batch(u_period, "u_period")
    R, N = U.shape
    n_lead = N if n_lead is None else int(n_lead)
    if n_lead < 0:
        raise ValueError(f"n_lead must be >= 0, got {n_lead}")
    Y = np.empty((R, N))
    Xend = np.empty((R, model.order))
    flags = _sim_batch(*_arrays(model), np.zeros((R, model.order)), U, n_lead, float(ylim),
                       Y, Xend)
    if np.any(flags):
        raise FloatingPointError(f"simulation blew up for realisation(s) "
                                 f"{np.flatnonzero(flags).tolist()}")
    return Y[0] if squeeze else Y


def steady_state_jacobian(model: PNLSSModel, u_period, n_lead: int | None = None,
                          ylim: float = np.inf):
    """Steady-state output and its exact Jacobian ``∂y/∂θ`` for periodic input.

    Parameters
    ----------
    model : PNLSSModel
    u_period : ndarray, shape (R, N)
        One input period per realisation.
    n_lead : int, optional
        Leading samples (sensitivities are propagated through them too); ``N`` by default.
    ylim : float
        Blow-up threshold on ``|y|``.

    Returns
    -------
    y : ndarray, shape (R, N)
    J : ndarray, shape (R, n_params, N)
        ``J[r, j, k] = ∂y_r(k)/∂θ_j`` with ``θ`` as in :func:`pack`.
    """
    U, _ = _as_batch(u_period, "u_period")
    R, N = U.shape
    n_lead = N if n_lead is None else int(n_lead)
    if n_lead < 0:
        raise ValueError(f"n_lead must be >= 0, got {n_lead}")
    p = n_params(model.order, model.n_monomials)
    Y = np.empty((R, N))
    J = np.empty((R, p, N))
    flags = _sens_batch(*_arrays(model), U, n_lead, float(ylim), Y, J)
    if np.any(flags):
        raise FloatingPointError(f"simulation blew up for realisation(s) "
                                 f"{np.flatnonzero(flags).tolist()}")
    return Y, J


# ---------------------------------------------------------------------------------------------
# normalisation
# ---------------------------------------------------------------------------------------------
def _scale_model(model: PNLSSModel, su: float, sy: float) -> PNLSSModel:
    """Express the model in normalised signals ``ũ = u/su``, ``ỹ = y/sy`` (same state).

    ``ζ_j(sy·ỹ) = c_j ζ̃_j(ỹ)`` (:meth:`~fblin_gym.systems.basis.Basis.scaled`), so column
    ``j`` of ``E`` is multiplied by ``c_j`` (``sy^p`` for monomials).
    """
    basis, c = model.basis.scaled(sy)
    return model.replace(B=model.B * su, C=model.C / sy, D=model.D * su / sy,
                         E=model.E * c[None, :], basis=basis)


def _unscale_model(model: PNLSSModel, su: float, sy: float, basis) -> PNLSSModel:
    """Inverse of :func:`_scale_model` (``basis``: the original basis)."""
    _, c = basis.scaled(sy)
    return model.replace(B=model.B / su, C=model.C * sy, D=model.D * sy / su,
                         E=model.E / c[None, :], basis=basis)


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------
def _progress_hook(progress, desc):
    if progress is None:
        return lambda info: None
    if hasattr(progress, "update"):
        if hasattr(progress, "set_description") and not getattr(progress, "desc", ""):
            progress.set_description(desc)

        def hook(info):
            if hasattr(progress, "set_postfix"):
                progress.set_postfix(cost=f"{info['cost']:.4g}")
            progress.update(1)
        return hook
    if callable(progress):
        return lambda info: progress(desc, info)
    raise TypeError("progress must be None, a callable or a tqdm-like object with .update()")


def _fit_inputs(model0, u_period, y_period, excited, sigma_G, blowup):
    """Checked inputs of :func:`fit_pnlss`: ``U, Y`` (R, N), excited bins, ``σ_G`` (F,)."""
    if not isinstance(model0, PNLSSModel):
        raise TypeError(f"model0 must be a PNLSSModel, got {type(model0).__name__}")
    U, _ = _as_batch(u_period, "u_period")
    Yd, _ = _as_batch(y_period, "y_period")
    if Yd.shape != U.shape:
        raise ValueError(f"y_period must have the shape of u_period {U.shape}, got {Yd.shape}")
    q = check_excited(excited, U.shape[1])
    F = q.size
    if sigma_G is None:
        sG = np.ones(F)
    else:
        sG = np.asarray(sigma_G, dtype=np.float64)
        if sG.shape != (F,) or not (np.all(np.isfinite(sG)) and np.all(sG > 0)):
            raise ValueError(f"sigma_G must be finite, > 0 and of shape ({F},)")
    if not (np.isfinite(blowup) and blowup > 1):
        raise ValueError(f"blowup must be > 1, got {blowup}")
    return U, Yd, q, sG


def fit_pnlss(model0: PNLSSModel, u_period, y_period, excited, sigma_G=None,
              n_lead: int | None = None, normalise: bool = True, max_nfev: int = 200,
              ftol: float = 1e-10, xtol: float = 1e-10, gtol: float = 1e-10,
              blowup: float = 1e3, progress=None):
    """Weighted least-squares fit (2.27)–(2.29) of all PNLSS parameters.

    Parameters
    ----------
    model0 : PNLSSModel
        Start model, typically the parametric BLA with ``E = 0`` (then the result is never
        worse than the linear model on the fit cost).
    u_period : ndarray, shape (R, N)
        One period of the (noiseless, periodic) input per estimation realisation.
    y_period : ndarray, shape (R, N)
        Measured output per realisation, averaged over its steady-state periods.
    excited : array_like of int, shape (F,)
        Excited DFT bins; the cost uses these lines only.
    sigma_G : ndarray, shape (F,), optional
        Per-line FRF standard deviation for the weights ``1/(|Û_r(q)| σ_G(q))``
        (e.g. ``√(R·σ²_BLA)``); unit FRF weights if omitted.
    n_lead : int, optional
        Leading samples of each steady-state simulation (one period by default).
    normalise : bool
        Fit in signals normalised by their standard deviations (recommended).
    max_nfev : int
        Residual evaluations allowed to the LM.
    ftol, xtol, gtol : float
        Termination tolerances of :func:`scipy.optimize.least_squares`.
    blowup : float
        Simulations with ``|y| > blowup·max|y_period|`` count as diverged.
    progress : callable or tqdm-like, optional
        Called once per Jacobian evaluation (LM iteration): ``progress("pnlss", info)`` for a
        callable, ``progress.update(1)`` for a tqdm-like object; ``info`` has ``cost``,
        ``iteration``, ``elapsed``.

    Returns
    -------
    model : PNLSSModel
        Fitted model (original units), ``meta`` of ``model0`` kept.
    info : dict
        ``cost0`` and ``cost`` (mean of ``|ε|²`` over lines and realisations),
        ``nfev``, ``njev``, ``status``, ``message``, ``time`` [s], ``accepted`` (False if the
        start model was returned), ``su``, ``sy``.
    """
    U, Yd, q, sG = _fit_inputs(model0, u_period, y_period, excited, sigma_G, blowup)
    R, N = U.shape
    F = q.size
    su = float(np.std(U)) if normalise else 1.0
    sy = float(np.std(Yd)) if normalise else 1.0
    if su == 0 or sy == 0:
        raise ValueError("u_period and y_period must not be constant")
    Un = U / su
    Yn = Yd / sy
    m0 = _scale_model(model0, su, sy)
    Ud = np.fft.rfft(Un, axis=-1)[:, q] / N
    Ydat = np.fft.rfft(Yn, axis=-1)[:, q] / N
    W = 1.0 / (np.abs(Ud) * (sG[None, :] * su / sy))  # (R, F), in normalised units
    if sigma_G is None:
        W = W / np.sqrt(np.mean(W**2))  # unit-RMS weights; the scale leaves the minimiser
    ylim = blowup * float(np.max(np.abs(Yn)))
    n_lead = N if n_lead is None else int(n_lead)
    nres = 2 * R * F

    def residual_from(Ysim):
        e = (np.fft.rfft(Ysim, axis=-1)[:, q] / N - Ydat) * W
        return np.concatenate([e.real.ravel(), e.imag.ravel()])

    theta0 = pack(m0)
    r0 = residual_from(simulate_periodic(m0, Un, n_lead, ylim))
    if not np.all(np.isfinite(r0)):
        raise ValueError("the start model does not simulate on the data")
    big = np.full(nres, 1e3 * np.sqrt(np.mean(r0**2)) + 1.0)
    cache = {}

    def fun(theta):
        if not np.all(np.isfinite(theta)):
            return big
        mdl = unpack(theta, m0)
        Y = np.empty((R, N))
        Xe = np.empty((R, mdl.order))
        flags = _sim_batch(*_arrays(mdl), np.zeros((R, mdl.order)), Un, n_lead, ylim, Y, Xe)
        if np.any(flags):
            return big
        r = residual_from(Y)
        return r if np.all(np.isfinite(r)) else big

    t0 = time.perf_counter()
    hook = _progress_hook(progress, "pnlss")
    it = [0]

    def jac(theta):
        # MINPACK's lmder overwrites the Jacobian it is handed (with its QR factor): always
        # hand out a copy, keep the cached one pristine.  Returning the cached array itself
        # made a repeated evaluation depend on what ran before (measured: 16 or 17
        # evaluations and A[0,0] 0.897 or 0.939 for the same data).
        key = theta.tobytes()
        if key in cache:
            return cache[key].copy()
        mdl = unpack(theta, m0)
        try:
            Y, J = steady_state_jacobian(mdl, Un, n_lead, ylim)
        except FloatingPointError:  # cannot happen at an accepted iterate; be safe
            return np.zeros((nres, theta.size))
        Jf = np.fft.rfft(J, axis=-1)[:, :, q] / N  # (R, p, F)
        Jf = Jf * W[:, None, :]
        Jr = np.concatenate([Jf.real.transpose(0, 2, 1).reshape(R * F, -1),
                             Jf.imag.transpose(0, 2, 1).reshape(R * F, -1)])
        cache.clear()
        cache[key] = Jr
        it[0] += 1
        e = residual_from(Y)
        hook({"cost": float(np.mean(e**2) * 2), "iteration": it[0],
              "elapsed": time.perf_counter() - t0})
        return Jr.copy()

    res = least_squares(fun, theta0, jac=jac, method="lm", max_nfev=max_nfev, ftol=ftol,
                        xtol=xtol, gtol=gtol)
    cost0 = float(np.mean(r0**2) * 2)
    r_end = fun(res.x)
    cost = float(np.mean(r_end**2) * 2)
    accepted = bool(np.isfinite(cost) and cost <= cost0 and r_end is not big)
    m_fit = unpack(res.x, m0) if accepted else m0
    info = {"cost0": cost0, "cost": cost if accepted else cost0, "nfev": int(res.nfev),
            "njev": None if res.njev is None else int(res.njev), "status": int(res.status),
            "message": str(res.message), "time": time.perf_counter() - t0,
            "accepted": accepted, "su": su, "sy": sy, "n_realisations": R,
            "n_lines": F}
    return _unscale_model(m_fit, su, sy, model0.basis), info


# ---------------------------------------------------------------------------------------------
# the whole chain
# ---------------------------------------------------------------------------------------------
def _validation_arrays(u_val, y_val):
    u = np.asarray(u_val, dtype=np.float64)
    y = np.asarray(y_val, dtype=np.float64)
    if u.ndim == 3:
        if u.shape[0] != 1:
            raise ValueError(f"u_val must hold one realisation, shape (P, N) or (1, P, N), "
                             f"got {u.shape}")
        u = u[0]
        y = y[0] if y.ndim == 3 else y
    if u.ndim != 2:
        raise ValueError(f"u_val must have shape (P, N) or (1, P, N), got {np.shape(u_val)}")
    if y.shape != u.shape:
        raise ValueError(f"y_val must have the shape of u_val {u.shape}, got {np.shape(y_val)}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u_val and y_val must be finite")
    return u, y


def _val_error(y, yhat):
    return float(100.0 * np.std(y - yhat) / np.std(y))


def _mode_frequencies(A, dt):
    lam = np.linalg.eigvals(A)
    lam = lam[np.imag(lam) >= 0]
    s = np.log(lam.astype(np.complex128)) / dt
    return np.sort(np.abs(s) / (2 * np.pi))


LEAD_TOLERANCE = 1e-5
"""The simulation lead must let the slowest mode decay to this fraction of its start."""
MAX_LEAD_PERIODS = 64


def choose_lead(A, n_points: int, tol: float = LEAD_TOLERANCE) -> tuple[int, dict]:
    """Lead samples before the recorded period of every steady-state simulation.

    The lead is the number of samples after which the slowest mode of the linear model
    ``A`` (spectral radius ρ) has decayed to ``tol``, ``ln(tol)/ln(ρ)``, rounded up to whole
    periods and at least one period.  One fixed period (the old rule) leaves a slowly
    settling plant's transient in the simulated period: measured on a plant with 16 384
    samples per period, 1, 2 and 4 lead periods gave 8.4, 1.2 and 0.65 % validation error.

    Returns
    -------
    n_lead : int
        Samples (a multiple of ``n_points``).
    info : dict
        ``spectral_radius``, ``decay_samples``, ``lead_periods``.
    """
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A, dtype=np.float64)))))
    if not rho < 1.0:
        raise ValueError(f"the linear model is not stable (spectral radius {rho:.6g})")
    decay = math.inf if rho == 0 else math.log(tol) / math.log(rho) if rho > 0 else 0.0
    periods = max(1, math.ceil(decay / n_points)) if math.isfinite(decay) else 1
    if periods > MAX_LEAD_PERIODS:
        raise ValueError(f"the slowest mode (spectral radius {rho:.8f}) needs {periods} "
                         f"periods of {n_points} samples to settle (more than "
                         f"{MAX_LEAD_PERIODS}); measure longer periods")
    return periods * n_points, {"spectral_radius": rho,
                                "decay_samples": float(decay) if math.isfinite(decay) else 0.0,
                                "lead_periods": periods}


def prepare_data(u, y, fs, excited=None, n_transient=None):
    """Checks and the data-driven choices of :func:`identify`, before any fitting.

    Returns
    -------
    u, y : ndarray, shape (R, P, N)
    excited : ndarray of int
        The given bins, or those found in ``u`` (:func:`~fblin_gym.ident.data.excited_bins`).
    n_transient : int
    info : dict
        ``excited_from`` ("given" or "data"), ``steady_state`` (the
        :func:`~fblin_gym.ident.data.steady_state` result, when chosen from the data).
    """
    from .data import check_experiment, check_periodic, excited_bins, steady_state

    u, y, fs = check_experiment(u, y, fs, name="estimation data")
    check_periodic(u)
    info: dict = {}
    if excited is None:
        excited = excited_bins(u)
        info["excited_from"] = "data"
    else:
        excited = check_excited(excited, u.shape[-1])
        info["excited_from"] = "given"
    if n_transient is None:
        st = steady_state(y)
        n_transient = int(st["n_transient"])
        info["steady_state"] = {k: v for k, v in st.items() if k != "ratios_db"} | {
            "ratios_db": [float(r) for r in st["ratios_db"]]}
        info["n_transient_from"] = "data"
    else:
        n_transient = int(n_transient)
        info["n_transient_from"] = "given"
    return u, y, fs, np.asarray(excited, dtype=np.int64), n_transient, info


def _resonance(b, A, B, C, D, fs, dt):
    f_fine = np.linspace(b.freqs[0], b.freqs[-1], 20 * b.freqs.size)
    w = min(9, b.freqs.size)
    smooth = np.convolve(np.abs(b.G), np.ones(w) / w, mode="same")
    return {"f_bla_peak": float(b.freqs[np.argmax(np.abs(b.G))]),
            "f_bla_peak_smooth": float(b.freqs[np.argmax(smooth)]),
            "f_param_peak": float(f_fine[np.argmax(np.abs(frf(A, B, C, D, f_fine, fs)))]),
            "f_modes": _mode_frequencies(A, dt).tolist()}


def validate_model(model: PNLSSModel, u_val, y_val) -> tuple[float, np.ndarray]:
    """Validation error ``100·std(y − ŷ)/std(y)`` over the last period, and ``ŷ``.

    The model is simulated from rest over every period of the validation record; a model
    that blows up scores ``inf`` (``ŷ`` NaN).
    """
    uv, yv = _validation_arrays(u_val, y_val)
    Nv = uv.shape[1]
    try:
        y_hat = simulate(model, uv.reshape(-1), ylim=1e3 * float(np.max(np.abs(yv))))[-Nv:]
    except FloatingPointError:
        return float("inf"), np.full(Nv, np.nan)
    return _val_error(yv[-1], y_hat), y_hat


def identify(u, y, fs: float, basis, order, *, u_val=None, y_val=None, excited=None,
             n_transient: int | None = None, n_lead: int | None = None, r_range=None,
             progress=None, max_nfev: int = 200, meta: dict | None = None,
             weighting: str = "auto", check_basis: bool = True):
    """Identify a PNLSS model (1.3) from periodic multisine data: the chain of thesis 2.2.3.

    BLA (:func:`~fblin_gym.ident.bla.bla`) → subspace scan + LM refinement
    (:func:`~fblin_gym.ident.subspace.parametric_bla`) → nonlinear fit (:func:`fit_pnlss`,
    started from the parametric BLA with ``E = 0``, fitted on all estimation realisations) →
    validation.  Pure: no files, no global state.

    Parameters
    ----------
    u, y : ndarray, shape (R, P, N)
        Estimation data: noiseless periodic input and measured output, ``R >= 2``.
    fs : float
        Sample rate [Hz]; the model's ``dt`` is ``1/fs``.
    basis : Basis, tuple of int or str
        Model basis ``ζ`` (monomials ``(2, 3)``, ``"y|y|"``, ``"y^3, y^5"`` …).
    order : int or iterable of int
        Model order(s) scanned for the parametric BLA.
    u_val, y_val : ndarray, shape (P_v, N_v) or (1, P_v, N_v), optional
        One validation realisation of ``P_v`` periods (the model is simulated from rest
        over all of them; the errors use the last period).  Default: the last realisation
        of ``u, y`` is held out (then ``R >= 3``).
    excited : array_like of int, optional
        Excited DFT bins; default: found from ``u``.
    n_transient : int, optional
        Leading periods dropped from the estimation data; default: chosen from the data
        (period-to-period change of ``y`` against its noise,
        :func:`~fblin_gym.ident.data.steady_state`).
    n_lead : int, optional
        Lead samples of every steady-state simulation; default :func:`choose_lead` on the
        parametric BLA.
    r_range : iterable of int, optional
        Subspace dimension parameters (default ``n+1 … n+10``).
    progress : None, True, callable or tqdm-like
        ``True`` shows a tqdm bar over the LM iterations of the nonlinear fit; a callable is
        called as ``progress(stage, info)`` after each stage and each LM iteration; a
        tqdm-like object is updated once per LM iteration.
    max_nfev : int
        Residual evaluations allowed to the nonlinear LM.
    meta : dict, optional
        Extra provenance stored in ``model.meta["data"]`` (e.g. seeds, environment id).
    weighting : {"auto", "bla", "unit"}
        Weights of the nonlinear fit: ``"bla"`` the BLA's per-line standard deviation,
        ``"unit"`` unit FRF weights, ``"auto"`` the BLA's with at least
        :data:`~fblin_gym.ident.checks.MIN_WEIGHT_REALISATIONS` estimation realisations,
        unit weights with fewer (the variance estimate is then too rough to weight by).
    check_basis : bool
        Test every basis column for identifiability from the data
        (:func:`~fblin_gym.ident.checks.basis_identifiability`); columns the excitation
        cannot identify are dropped with a warning (recorded in ``meta["fit"]
        ["warnings"]``), and the identification is refused if none is left.

    Returns
    -------
    model : PNLSSModel
        The nonlinear model in the balanced realisation of its linear part;
        ``meta["fit"]`` holds the fit statistics, ``meta["data"]`` the data provenance and
        the choices made from the data, ``meta["linear"]`` the parametric BLA.
    report : dict
        ``timing`` (seconds per stage), the FRFs at the excited lines (``freqs``,
        ``G_bla``, ``sigma_total``, ``sigma_noise``, ``sigma_nl``, ``G_param``,
        ``G_nl_linear``), ``err_bla_pct``, ``err_nl_pct``, ``validation`` (``t``, ``y``,
        ``y_lin``, ``y_nl`` over the last period), ``linear`` and ``pnlss`` (fit
        statistics), ``resonance`` (peak and mode frequencies [Hz]), ``choices``
        (excited lines, transient and lead periods and how they were chosen),
        ``linear_model``.

    Raises
    ------
    ValueError
        Bad data (:func:`prepare_data`), a model that cannot settle within
        :data:`MAX_LEAD_PERIODS` periods, a bad ``weighting``, or no basis column
        identifiable from the data.
    RuntimeError
        If no stable parametric BLA exists in the scan.
    """
    t_start = time.perf_counter()
    bas = as_basis(basis)
    if weighting not in ("auto", "bla", "unit"):
        raise ValueError(f"weighting must be 'auto', 'bla' or 'unit', got {weighting!r}")
    u, y, fs, excited, n_transient, choices = prepare_data(u, y, fs, excited, n_transient)
    if u_val is None or y_val is None:
        if u_val is not None or y_val is not None:
            raise ValueError("give both u_val and y_val, or neither")
        if u.shape[0] < 3:
            raise ValueError("holding out a validation realisation needs R >= 3 (2 remain "
                             "for the BLA); pass u_val, y_val")
        u, y, u_val, y_val = u[:-1], y[:-1], u[-1], y[-1]
        choices["validation"] = "last realisation held out"
    uv, yv = _validation_arrays(u_val, y_val)
    warn: list[str] = []
    if check_basis and len(bas):
        bas = _checked_basis(bas, y, excited, n_transient, choices, warn)
    own_bar, progress = _own_bar(progress)
    stage_hook = progress if (callable(progress) and not hasattr(progress, "update")) else None

    def stage(name, **info):
        if stage_hook is not None:
            stage_hook(name, info)

    timing = {}
    t0 = time.perf_counter()
    b = bla(u, y, excited, n_transient=n_transient, fs=fs)
    timing["bla"] = time.perf_counter() - t0
    stage("bla", time=timing["bla"])
    (A, B, C, D), lin = parametric_bla(b.G, b.freqs, fs, b.var_total, order, r_range)
    timing["subspace"], timing["lm_linear"] = lin["time_subspace"], lin["time_lm"]
    stage("parametric_bla", time=timing["subspace"] + timing["lm_linear"], cost=lin["cost"],
          order=lin["order"], r=lin["r"])
    n, dt = A.shape[0], 1.0 / fs
    m_lin = PNLSSModel(A=A, B=B, C=C, D=D, E=np.zeros((n, len(bas))), basis=bas, dt=dt)
    if n_lead is None:
        n_lead, lead_info = choose_lead(A, b.n_points)
        choices["lead"] = {"from": "model", **lead_info}
    else:
        choices["lead"] = {"from": "given", "lead_periods": n_lead / b.n_points}
    choices.update(n_transient=n_transient, n_lead=int(n_lead), n_excited=int(excited.size))
    sigma_G = _fit_weights(b, weighting, choices)
    t0 = time.perf_counter()
    try:
        m_nl, fit = fit_pnlss(m_lin, b.u_period, b.y_mean, b.bins, sigma_G, n_lead=n_lead,
                              max_nfev=max_nfev, progress=progress)
        if any(t.kind == "tanh" for t in bas):
            m_nl, fit = _tanh_restart(m_nl, fit, m_lin, b, sigma_G, n_lead, max_nfev)
    finally:
        if own_bar is not None:
            own_bar.close()
    timing["pnlss"] = time.perf_counter() - t0
    stage("pnlss", time=timing["pnlss"], cost=fit["cost"], cost0=fit["cost0"])
    t0 = time.perf_counter()
    err_lin, y_lin = validate_model(m_lin, uv, yv)
    err_nl, y_nl = validate_model(m_nl, uv, yv)
    timing["validation"] = time.perf_counter() - t0
    stage("validation", time=timing["validation"], err_bla_pct=err_lin, err_nl_pct=err_nl)
    timing["total"] = time.perf_counter() - t_start
    from .checks import bla_margin

    verdict = bla_margin(err_lin, err_nl)
    if not verdict["met"]:
        warn.append(verdict["reason"])
    for w in warn:
        warnings.warn(w, UserWarning, stacklevel=2)
    model = _finish_model(m_nl, A, B, C, D, b, lin, fit, err_lin, err_nl, choices, timing,
                          n_transient, u.shape[1], meta)
    model.meta["fit"]["bla_margin"] = verdict
    if warn:
        model.meta["fit"]["warnings"] = warn
    Pv, Nv = uv.shape
    report = {"timing": timing, "freqs": b.freqs, "G_bla": b.G, "sigma_total": b.sigma_total,
              "sigma_noise": b.sigma_noise, "sigma_nl": np.sqrt(b.var_nl),
              "G_param": frf(A, B, C, D, b.freqs, fs), "G_nl_linear": m_nl.frf(b.freqs),
              "err_bla_pct": err_lin, "err_nl_pct": err_nl,
              "validation": {"t": (Pv - 1) * Nv * dt + np.arange(Nv) * dt, "y": yv[-1],
                             "y_lin": y_lin, "y_nl": y_nl},
              "linear": lin, "pnlss": fit, "resonance": _resonance(b, A, B, C, D, fs, dt),
              "choices": choices, "linear_model": m_lin, "bla_margin": verdict,
              "warnings": warn}
    return model, report


def _fit_weights(b, weighting, choices):
    """``σ_G`` of the nonlinear fit (None: unit weights); a non-default choice is recorded."""
    from .checks import MIN_WEIGHT_REALISATIONS

    if weighting == "auto":
        weighting = "bla" if b.n_realisations >= MIN_WEIGHT_REALISATIONS else "unit"
    if weighting != "bla":
        choices["weighting"] = weighting
    return np.sqrt(b.n_realisations * b.var_total) if weighting == "bla" else None


def _checked_basis(bas, y, excited, n_transient, choices, warn):
    """``bas`` without the columns the data cannot identify (warned and recorded)."""
    from ..systems.basis import Basis
    from .checks import basis_identifiability

    check = basis_identifiability(bas, y, excited, n_transient)
    bad = [c for c in check if not c["identifiable"]]
    if not bad:
        return bas
    keep = [t for t, c in zip(bas, check, strict=True) if c["identifiable"]]
    why = "; ".join(f"{c['term']}: {c['excited_fraction']:.2g} of its power at the excited "
                    f"lines, {c['snr']:.3g} × its noise (threshold {c['threshold']:.3g})"
                    for c in bad)
    if not keep:
        raise ValueError(f"no column of the basis {list(bas.labels)} can be identified from "
                         f"these data ({why}): the excitation does not reach them (e.g. even "
                         "terms under an odd multisine); choose another basis")
    msg = (f"basis term(s) {[c['term'] for c in bad]} cannot be identified from these data "
           f"and were dropped ({why})")
    warn.append(msg)
    choices["dropped_terms"] = [c["term"] for c in bad]
    return Basis(keep)


def _tanh_restart(m_nl, fit, m_lin, b, sigma_G, n_lead, max_nfev):
    """A second start for bases with tanh terms; keeps the fit of lower cost.

    The start is continued from the cubic: a PNLSS fit with the basis ``y³`` (which
    converges from ``E = 0``) gives ``E₃``; each ``tanh(y/a)`` column starts at
    ``−3a³E₃/T`` (``T`` tanh columns), matching ``tanh(y/a) ≈ y/a − y³/(3a³)``, and the
    linear part is compensated for the ``y/a`` part.  Measured on a tanh spring: the fit
    from ``E = 0`` stopped at 6.5–7.1 % validation error, from this start at 1 %.
    """
    from ..systems.basis import Basis

    n = m_lin.order
    try:
        m3, _ = fit_pnlss(m_lin.replace(E=np.zeros((n, 1)), basis=Basis.powers(3)),
                          b.u_period, b.y_mean, b.bins, sigma_G, n_lead=n_lead,
                          max_nfev=max_nfev)
    except ValueError:
        return m_nl, fit
    tanh_cols = [j for j, t in enumerate(m_lin.basis) if t.kind == "tanh"]
    E = np.zeros_like(m_lin.E)
    A, B = m_lin.A.copy(), m_lin.B.copy()
    for j in tanh_cols:
        a = m_lin.basis[j].scale
        E[:, j] = -3.0 * a**3 * m3.E[:, 0] / len(tanh_cols)
        A -= np.outer(E[:, j] / a, m_lin.C)
        B -= E[:, j] / a * m_lin.D
    start = m3.replace(A=A, B=B, E=E, basis=m_lin.basis)
    try:
        m2, fit2 = fit_pnlss(start, b.u_period, b.y_mean, b.bins, sigma_G, n_lead=n_lead,
                             max_nfev=max_nfev)
    except (ValueError, FloatingPointError):
        return m_nl, fit
    if np.isfinite(fit2["cost"]) and fit2["cost"] < fit["cost"] and fit2["accepted"] and \
            np.max(np.abs(np.linalg.eigvals(m2.A))) < 1.0:
        fit2 = {**fit2, "start": "continued from the cubic fit", "accepted": True,
                "cost0": fit["cost0"]}
        return m2, fit2
    return m_nl, fit


def _own_bar(progress):
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(desc="pnlss LM", unit="it", leave=False)
        return bar, bar
    return None, progress


def _finish_model(m_nl, A, B, C, D, b, lin, fit, err_lin, err_nl, choices, timing,
                  n_transient, n_periods, meta):
    """The fitted model in its balanced basis, with the fit statistics and provenance."""
    fit_stats = {"err_bla_pct": err_lin, "err_nl_pct": err_nl, "cost_linear": lin["cost"],
                 "cost_nl0": fit["cost0"], "cost_nl": fit["cost"], "order": A.shape[0],
                 "r": lin["r"], "nfev": fit["nfev"], "njev": fit["njev"],
                 "lm_message": fit["message"], "accepted": fit["accepted"],
                 "linear_stable": m_nl.is_stable(), "time_total_s": timing["total"]}
    data = {"fs": float(b.fs), "n_realisations_est": b.n_realisations,
            "n_periods_total": int(n_periods), "n_transient": int(n_transient),
            "n_points": b.n_points, "n_excited": int(b.bins.size),
            "excited_range": [int(b.bins[0]), int(b.bins[-1])],
            "u_rms": float(np.sqrt(np.mean(b.u_period**2))), "y_std": float(np.std(b.y_mean)),
            "fitted_on": "all estimation realisations, period-averaged output, excited lines",
            "choices": {k: v for k, v in choices.items() if k != "steady_state"}}
    if meta:
        data.update(meta)
    # Store the model in the balanced realisation of its linear part: a canonical basis
    # for quantities given in state units (UKF process noise), see PNLSSModel.balanced.
    if m_nl.is_stable():
        m_nl = m_nl.balanced()
    return m_nl.replace(meta={"fit": fit_stats, "data": data, "basis": "balanced",
                              "linear": {"A": A.tolist(), "B": B.tolist(), "C": C.tolist(),
                                         "D": float(D)},
                              "source": "fblin_gym.ident.identify"})
