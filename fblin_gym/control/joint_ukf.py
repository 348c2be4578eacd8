"""Joint UKF on PNLSS models (state, nonlinearity scales, linear corrections) and robust MPC.

Augmented model on the agent-rate samples (conventions of :mod:`.ukf`)::

    x(i) = A x + B u + Σ_q E_q θ̃_q ζ_q(C x + D u) + Gl Σ_m φ_m H_m x + G d + w_x
                                                         (right side at i−1, u = u(i−1))
    θ(i) = θ(i−1) + w_θ,   φ(i) = φ(i−1) + w_φ,   d(i) = d(i−1) + w_d     (random walks)
    y(i) = C x(i) + D u(i−1) + z

with the augmented state ``z = [x (n); θ (n_θ); φ (n_l); d (n_d)]``.  Column ``q`` of ``E``
is scaled by ``θ̃_q = θ_{col[q]}`` when it is estimated (``col[q] >= 0``) and by the fixed
``θ̃_q = theta_fixed[q]`` otherwise.  ``θ`` scales a column of the identified ``E``, so a
plant whose cubic gain is 1.2 × the model's has ``θ_y³ ≈ 1.2``, and a pure-cubic plant seen
through a model with a y² term has ``θ_y² ≈ 0``.  ``φ`` are relative corrections of the
linear part fed back through ``Gl = B`` (:func:`linear_terms`: a stiffness-like and a
damping-like term); without them a linear model error (a stiffness 6 % off) is absorbed by
``θ_y³`` — ``y³`` is correlated with ``y`` — and θ̂ is biased (``θ_y³ ≈ 2.2`` for a true
1.04).  ``G`` (n, n_d) is the input direction of an optional input disturbance (``G = B``,
offset-free MPC).

Numerics (as :mod:`.ukf`, extended to the bilinear term)
--------------------------------------------------------
* Merwe scaled sigma points ``z ± L_k``, ``L Lᵀ = (n_a + λ) P``.  With the thesis'
  α = 1e-3 the naive weighted sums lose ≈ 6 digits; here every deviation of a propagated
  sigma point from the propagated centre is formed directly.  With ``c = C L_k`` (x part of
  ``L_k``) and ``t_q`` the θ part of ``L_k`` for column ``q`` (0 for a fixed column)::

      f(z ± L_k) − f(z) = ± a_k + b_k
      a_k = A L_k + G L_k^d + Σ_q E_q (θ̃_q o_q + t_q (ζ_q(y₀) + e_q))     (odd in ±)
      b_k = Σ_q E_q (θ̃_q e_q + t_q o_q)                                  (even in ±)

  where ``o_q``, ``e_q`` are the parts of ``ζ_q(y₀ ± c) − ζ_q(y₀) = ± o_q + e_q`` odd and
  even in ``c`` — for monomials the odd and even terms of the binomial expansion, so no
  difference of nearly equal numbers is ever formed (for ``y|y|^k`` and ``tanh``: from the
  direct differences).  The matched linear term adds ``Gl Σ_m (φ_m H_m L_k + L_k^φm H_m x)``
  to ``a_k`` and ``Gl Σ_m L_k^φm H_m L_k`` to ``b_k``.  The θ, φ and d parts of ``a_k``
  are those of ``L_k``; ``b_k`` is zero there.  Then ``x̄ = f(z) + δ``, ``δ = 2W Σ_k b_k``,
  ``P = 2W Σ_k (a_k a_kᵀ + b_k b_kᵀ) + (β − α²) δ δᵀ + Q``: algebraically the standard
  unscented transform (``Σ Wm = 1``) and a sum of positive semi-definite terms for β ≥ α².
* The measurement is linear in ``z``: the update is the closed form of :mod:`.ukf`
  (``S = C P Cᵀ + R``) with ``C`` padded by zeros, in the Joseph form, symmetrised.
* SPD guard: if the Cholesky factor of ``(n_a + λ) P`` fails, a jitter proportional to
  *each* diagonal entry (1e-15, growing ×10 up to 1e-8) is added — the augmented state
  mixes states of ≈ 1e-4 and scales of ≈ 1, so a jitter relative to ``trace(P)/n`` (as in
  :mod:`.ukf`) would swamp the small ones; beyond that the step fails.
* Without any estimated scale, correction or disturbance (``n_a = n``) the step is the UKF of
  :mod:`.ukf` (the same compiled functions on ``E diag(theta_fixed)``), bitwise.

Robust MPC law
--------------
Scaling column ``q`` of ``E`` by ``θ̂_q`` scales the matching columns of the MPC's ``Sg``;
the gains ``K`` do not depend on ``E``.  :func:`observe_and_control_joint` therefore runs
the linearising MPC of :mod:`.mpc` with every disturbance increment ``Δζ_q`` multiplied by
the current ``θ̂_q``, and optionally adds the disturbance increment
``Δd(i) = d̂(i) − d̂(i−1)`` to the first block of the velocity-form prediction
(``Δx(i+1) = A Δx(i) + B Δu(i) + G Δd(i) + E diag(θ̂) Δζ(i)``; later increments are zero
for a random walk).  The linear corrections ``φ`` serve the observer only: the MPC keeps
the identified linear part, whose small error its integral action and near-deadbeat
feedback absorb once the state estimate is right.  Filter step and law are one numba call
per agent sample.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..ident.model import PNLSSModel
from ..systems.basis import zeta1
from .mpc import LinearisingMPC, prediction_matrices, zeta_diff
from .ukf import (
    UKFModel,
    check_sigma_params,
    merwe_weights,
    predict_into,
    ukf_workspace,
    update_into,
)

__all__ = ["JointUKF", "disturbance_gain", "joint_ukf_filter", "linear_terms",
           "observe_and_control_joint", "zeta_parts"]

_JITTER_START = 1e-15
_JITTER_STOP = 1e-8


@njit(cache=True)
def zeta_parts(b, c, p):
    """Odd and even parts in ``c`` of ``(b + c)**p − b**p`` (binomial, no cancellation).

    Parameters
    ----------
    b, c : float
        Centre and increment.
    p : int
        Exponent, >= 1.

    Returns
    -------
    odd, even : float
        ``(b ± c)**p − b**p = ± odd + even``.
    """
    odd = 0.0
    even = 0.0
    coef = 1.0
    cpow = 1.0
    for j in range(1, p + 1):
        coef = coef * (p - j + 1) / j
        cpow *= c
        bpow = 1.0
        for _ in range(p - j):
            bpow *= b
        t = coef * bpow * cpow
        if j % 2 == 1:
            odd += t
        else:
            even += t
    return odd, even


@njit(cache=True)
def _chol(P, L):
    """Lower Cholesky factor of a small SPD matrix into ``L`` (upper part zeroed)."""
    n = P.shape[0]
    for j in range(n):
        acc = P[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        dj = math.sqrt(acc)
        L[j, j] = dj
        for i in range(j + 1, n):
            a = P[i, j]
            for k in range(j):
                a -= L[i, k] * L[j, k]
            L[i, j] = a / dj
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _sqrt_scaled_diag(P, scale, L, Ps):
    """``L Lᵀ = scale (P + jitter diag(P))``; jitter 0, then 1e-15 … 1e-8 (×10)."""
    n = P.shape[0]
    for r in range(n):
        for c in range(n):
            Ps[r, c] = scale * P[r, c]
    if _chol(Ps, L):
        return True
    for j in range(n):
        if not P[j, j] > 0.0:
            return False
    jit = _JITTER_START
    while jit <= _JITTER_STOP:
        for j in range(n):
            Ps[j, j] = scale * P[j, j] * (1.0 + jit)
        if _chol(Ps, L):
            return True
        jit *= 10.0
    return False


@njit(cache=True)
def _jworkspace(na, s):
    """Scratch arrays of :func:`_jpredict_into`."""
    return (np.zeros((na, na)), np.zeros((na, na)), np.zeros(na), np.zeros(na), np.zeros(na),
            np.zeros(s), np.zeros(s), np.zeros(s), np.zeros(s), np.zeros(na), np.zeros(na))


# A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
@njit(cache=True)
def _jpredict_into(z, P, u, A, B, C, D, E, exps, zsc, col, th_fix, G, H, Gl, lam_n, W, c0, Q,  # noqa: C901
                   ws, z_out, P_out):
    """Unscented prediction of the augmented state (module docstring) into ``z_out``/``P_out``."""
    L, Ps, av, bv, delta, z0, od, ev, th, hx, hl = ws
    na = z.shape[0]
    n = A.shape[0]
    s = exps.shape[0]
    ng = G.shape[1]
    nl = H.shape[0]
    nt = na - n - nl - ng
    if not _sqrt_scaled_diag(P, lam_n, L, Ps):
        return False
    y0 = D * u
    for j in range(n):
        y0 += C[j] * z[j]
    for q in range(s):
        th[q] = z[n + col[q]] if col[q] >= 0 else th_fix[q]
        z0[q] = zeta1(exps[q], zsc[q], y0)
    lin0 = 0.0
    for m in range(nl):
        acc = 0.0
        for j in range(n):
            acc += H[m, j] * z[j]
        hx[m] = acc
        lin0 += z[n + nt + m] * acc
    # central point
    for r in range(n):
        acc = B[r] * u
        for j in range(n):
            acc += A[r, j] * z[j]
        for g in range(ng):
            acc += G[r, g] * z[n + nt + nl + g]
        for q in range(s):
            acc += E[r, q] * (th[q] * z0[q])
        if nl:
            acc += Gl[r] * lin0
        z_out[r] = acc
    for r in range(n, na):
        z_out[r] = z[r]
    for r in range(na):
        delta[r] = 0.0
        for c in range(na):
            P_out[r, c] = 0.0
    w2 = 2.0 * W
    for k in range(na):
        ck = 0.0
        for j in range(n):
            ck += C[j] * L[j, k]
        for q in range(s):
            ex = exps[q]
            if ex > 0:
                o, e = zeta_parts(y0, ck, ex)
            else:
                zp = zeta1(ex, zsc[q], y0 + ck) - z0[q]
                zm = zeta1(ex, zsc[q], y0 - ck) - z0[q]
                o = 0.5 * (zp - zm)
                e = 0.5 * (zp + zm)
            od[q] = o
            ev[q] = e
        # matched linear terms Gl Σ_m φ_m (H_m x): odd and even parts in ±L_k
        lo = 0.0
        le = 0.0
        for m in range(nl):
            acc = 0.0
            for j in range(n):
                acc += H[m, j] * L[j, k]
            hl[m] = acc
            lo += z[n + nt + m] * acc + L[n + nt + m, k] * hx[m]
            le += L[n + nt + m, k] * acc
        for r in range(n):
            a = Gl[r] * lo if nl else 0.0
            for j in range(n):
                a += A[r, j] * L[j, k]
            for g in range(ng):
                a += G[r, g] * L[n + nt + nl + g, k]
            b = 0.0
            for q in range(s):
                t = L[n + col[q], k] if col[q] >= 0 else 0.0
                a += E[r, q] * (th[q] * od[q] + t * (z0[q] + ev[q]))
                b += E[r, q] * (th[q] * ev[q] + t * od[q])
            if nl:
                b += Gl[r] * le
            av[r] = a
            bv[r] = b
        for r in range(n, na):
            av[r] = L[r, k]
            bv[r] = 0.0
        for r in range(na):
            for c in range(r + 1):
                P_out[r, c] += w2 * (av[r] * av[c] + bv[r] * bv[c])
            delta[r] += w2 * bv[r]
    for r in range(na):
        z_out[r] += delta[r]
    for r in range(na):
        for c in range(r + 1):
            v = P_out[r, c] + c0 * delta[r] * delta[c] + 0.5 * (Q[r, c] + Q[c, r])
            P_out[r, c] = v
            P_out[c, r] = v
    return True


class JointModel(NamedTuple):
    """The augmented model and sigma-point constants of a :class:`JointUKF` (kernel bundle).

    Passed to the kernels as a plain tuple of this layout (numba's dispatcher types plain
    tuples in C, named tuples in Python).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Ca: np.ndarray
    """Output vector of the augmented state, ``[C, 0]``."""
    D: float
    E: np.ndarray
    Ef: np.ndarray
    """``E diag(theta_fixed)``."""
    exps: np.ndarray
    zsc: np.ndarray
    col: np.ndarray
    """Column of term ``q``'s scale in ``θ`` (−1: fixed)."""
    th_fix: np.ndarray
    G: np.ndarray
    H: np.ndarray
    Gl: np.ndarray
    lam_n: float
    W: float
    c0: float
    Q: np.ndarray
    R: float


# Positions of JointModel fields read from the plain-tuple form the kernels are called with
# (module constants: numba indexes the tuple statically).
_JM_A, _JM_EXPS, _JM_ZSC, _JM_COL, _JM_TH_FIX = (
    JointModel._fields.index(f) for f in ("A", "exps", "zsc", "col", "th_fix"))


@njit(cache=True)
def _joint_step_batch(state, model, U, Y):
    """One filter step for every plant, in place on ``state = (Z, P, fresh, y_out)``.

    ``Z`` (n_pl, n_a); ``model`` a :class:`JointModel` layout (plain tuple).
    """
    Z, P, fresh, y_out = state
    A, B, C, Ca, D, E, Ef, exps, zsc, col, th_fix, G, H, Gl, lam_n, W, c0, Q, R = model
    n_pl, na = Z.shape
    n = A.shape[0]
    s = exps.shape[0]
    plain = na == n
    ws = ukf_workspace(na, s)
    jws = _jworkspace(na, s)
    plain_model = UKFModel(A, B, C, D, Ef, exps, zsc, lam_n, W, c0, Q, R)
    meas = (Ca, D, R)
    zp = np.empty(na)
    Pp = np.empty((na, na))
    ok_all = True
    for p in range(n_pl):
        if fresh[p]:
            zp[:] = Z[p]
            Pp[:, :] = P[p]
        elif plain:
            if not predict_into(Z[p], P[p], U[p], plain_model, ws, zp, Pp):
                ok_all = False
                y_out[p] = np.nan
                continue
        elif not _jpredict_into(Z[p], P[p], U[p], A, B, C, D, E, exps, zsc, col, th_fix, G,
                                H, Gl, lam_n, W, c0, Q, jws, zp, Pp):
            ok_all = False
            y_out[p] = np.nan
            continue
        y_out[p] = update_into(zp, Pp, U[p], Y[p], meas, ws, Z[p], P[p])
        if not np.isfinite(y_out[p]):
            ok_all = False
        fresh[p] = False
    return ok_all


@njit(cache=True)
def _joint_filter_kernel(U, u_prev, Y, Z0, P0, model, z_out, y_out, P_out):
    n_pl, N = Y.shape
    na = Z0.shape[1]
    Zc = np.empty((1, na))
    Pc = np.empty((1, na, na))
    fr = np.empty(1, dtype=np.bool_)
    uu = np.empty(1)
    yy = np.empty(1)
    yo = np.empty(1)
    for p in range(n_pl):
        Zc[0] = Z0[p]
        Pc[0] = P0[p]
        fr[0] = True
        for k in range(N):
            uu[0] = u_prev[p] if k == 0 else U[p, k - 1]
            yy[0] = Y[p, k]
            if not _joint_step_batch((Zc, Pc, fr, yo), model, uu, yy):
                return False
            z_out[p, k] = Zc[0]
            P_out[p, k] = Pc[0]
            y_out[p, k] = yo[0]
    return True


class _JointFilter:
    """Augmented model arrays and sigma-point constants (validated)."""

    def __init__(self, model, Q, R, estimate, theta_fixed, Q_theta, disturbance, Q_d, G,
                 linear, Q_lin, alpha, beta, kappa):
        if not isinstance(model, PNLSSModel):
            raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
        n, s = model.order, model.n_monomials
        self.n, self.s = n, s
        idx = _column_indices(model, estimate)
        self.estimate = idx
        self.n_theta = len(idx)
        col = np.full(s, -1, dtype=np.int64)
        for j, q in enumerate(idx):
            col[q] = j
        self.col = col
        th_fix = np.ones(s) if theta_fixed is None else np.array(theta_fixed, dtype=np.float64)
        if th_fix.shape != (s,) or not np.all(np.isfinite(th_fix)):
            raise ValueError(f"theta_fixed must be {s} finite numbers, got {theta_fixed!r}")
        self.theta_fixed = th_fix
        self.n_d = 1 if disturbance else 0
        if G is None:
            G = np.asarray(model.B, dtype=np.float64)
        G = np.array(G, dtype=np.float64).reshape(n, -1) if disturbance else np.zeros((n, 0))
        if G.shape != (n, self.n_d) or not np.all(np.isfinite(G)):
            raise ValueError(f"G must have shape ({n},) or ({n}, 1), got {G.shape}")
        self.G = np.ascontiguousarray(G)
        H, Gl = linear_terms(model, linear)
        self.H, self.Gl = H, Gl
        self.n_lin = nl = H.shape[0]
        self.na = na = n + self.n_theta + nl + self.n_d
        check_sigma_params(na, alpha, beta, kappa)
        Qx = _psd("Q", Q, (n, n))
        Qt = _psd("Q_theta", np.zeros((0, 0)) if self.n_theta == 0 else
                  _as_cov(Q_theta, self.n_theta), (self.n_theta, self.n_theta))
        Qd = _psd("Q_d", np.zeros((0, 0)) if self.n_d == 0 else _as_cov(Q_d, 1), (self.n_d,
                                                                                   self.n_d))
        Ql = _psd("Q_lin", np.zeros((0, 0)) if nl == 0 else _as_cov(Q_lin, nl), (nl, nl))
        Qa = np.zeros((na, na))
        Qa[:n, :n] = Qx
        o = n + self.n_theta
        Qa[n:o, n:o] = Qt
        Qa[o:o + nl, o:o + nl] = Ql
        Qa[o + nl:, o + nl:] = Qd
        self.Q = Qa
        R = float(R)
        if not (np.isfinite(R) and R > 0):
            raise ValueError(f"R must be finite and > 0, got {R!r}")
        self.R = R
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        self.lam_n = self.alpha ** 2 * (na + self.kappa)
        Wm, Wc = merwe_weights(na, alpha, beta, kappa)
        self.W = 0.5 / self.lam_n
        self.c0 = self.beta - self.alpha ** 2
        assert np.allclose(Wm[1:], self.W, rtol=1e-9) and np.isclose(
            Wc[0] - Wm[0] - 1.0, self.c0, rtol=1e-6, atol=1e-9)
        Ca = np.zeros(na)
        Ca[:n] = model.C
        E = np.ascontiguousarray(model.E)
        self.model = model
        self.arrays = (np.ascontiguousarray(model.A), np.ascontiguousarray(model.B),
                       np.ascontiguousarray(model.C), Ca, float(model.D), E,
                       np.ascontiguousarray(E * th_fix[None, :]), *model.basis.codes(),
                       col, th_fix, self.G, self.H, self.Gl)

    def consts(self) -> JointModel:
        return JointModel(*self.arrays, self.lam_n, self.W, self.c0, self.Q, self.R)


def linear_terms(model: PNLSSModel, linear) -> tuple[np.ndarray, np.ndarray]:
    """Functionals ``H`` (n_l, n) and direction ``Gl`` (n,) of the matched linear correction.

    ``linear=None``: none.  ``linear="matched"``: an input-matched feedback of the model
    output and of its rate, ``Gl = B`` and

    * ``H_0 x = C x / G₀`` — the output over the model's static gain ``G₀ = C (I − A)⁻¹ B
      + D``: a stiffness force, so ``φ_0 = −Δk/k`` for a spring-mass plant;
    * ``H_1 x = C (A − I) x / (Δt ω_r G₀)`` — the output rate at the dominant mode
      ``ω_r`` (the eigenvalue of ``A`` of largest ``|C v||w B|``), scaled so that it equals
      ``H_0 x`` in amplitude for a sine at ``ω_r``: a damping-like force.

    Both parameters are dimensionless relative corrections of the model's linear part.

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``; its linear part must have a finite, nonzero static gain.
    linear : None, "none" or "matched"

    Returns
    -------
    H : ndarray, shape (n_l, n)
        ``n_l = 0`` (none) or 2 (matched).
    Gl : ndarray, shape (n,)
        ``B`` (zeros without corrections).
    """
    n = model.order
    if linear is None or linear == "none":
        return np.zeros((0, n)), np.zeros(n)
    if linear != "matched":
        raise ValueError(f"linear must be None or 'matched', got {linear!r}")
    A, B, C = np.asarray(model.A), np.asarray(model.B), np.asarray(model.C)
    G0 = float(C @ np.linalg.solve(np.eye(n) - A, B) + model.D)
    lam, V = np.linalg.eig(A)
    Wl = np.linalg.inv(V)
    res = np.abs(C @ V) * np.abs(Wl @ B)
    lr = lam[int(np.argmax(res))]
    w_r = abs(np.log(lr)) / model.dt if abs(lr.imag) > 0 else 1.0 / model.dt
    if not (np.isfinite(G0) and G0 != 0 and np.isfinite(w_r) and w_r > 0):
        raise ValueError("the model's linear part has no finite static gain: no matched "
                         "correction")
    H = np.vstack([C / G0, C @ (A - np.eye(n)) / (model.dt * w_r * G0)])
    return np.ascontiguousarray(H), np.ascontiguousarray(B, dtype=np.float64)


def _column_indices(model, estimate) -> tuple[int, ...]:
    """Columns of E whose scale is estimated: "all", "none", indices or basis labels."""
    s = model.n_monomials
    labels = model.basis.labels
    if estimate is None or (isinstance(estimate, str) and estimate == "none"):
        return ()
    if isinstance(estimate, str) and estimate == "all":
        return tuple(range(s))
    items = [estimate] if isinstance(estimate, str | int | np.integer) else list(estimate)
    out = []
    for it in items:
        if isinstance(it, str):
            lab = it.replace(" ", "")
            if lab not in labels:
                raise ValueError(f"unknown basis term {it!r}; the model's terms: {list(labels)}")
            out.append(labels.index(lab))
        elif isinstance(it, int | np.integer) and not isinstance(it, bool) and 0 <= it < s:
            out.append(int(it))
        else:
            raise ValueError(f"estimate must be 'all', 'none', column indices < {s} or basis "
                             f"labels {list(labels)}, got {estimate!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"estimate lists a column twice: {estimate!r}")
    return tuple(sorted(out))


def _as_cov(v, m):
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        return float(a) * np.eye(m)
    if a.ndim == 1:
        return np.diag(a)
    return a


def _psd(name, M, shape):
    M = np.array(M, dtype=np.float64)
    if M.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {M.shape}")
    if not np.all(np.isfinite(M)) or not np.allclose(M, M.T, rtol=1e-12, atol=0.0):
        raise ValueError(f"{name} must be finite and symmetric")
    if M.size and np.linalg.eigvalsh(M).min() < 0:
        raise ValueError(f"{name} must be positive semi-definite")
    return M


class JointUKF:
    """Batched joint UKF on a PNLSS model: state, scales of columns of E, input disturbance.

    Parameters
    ----------
    model : PNLSSModel
        Order ``n``, ``s`` basis terms.
    Q : ndarray, shape (n, n)
        Process noise of the model state (as :class:`~fblin_gym.control.UKF`).
    R : float
        Measurement-noise variance.
    estimate : "all", "none", or sequence of int or str
        Columns of ``E`` whose scale ``θ`` is estimated (indices or basis labels such as
        ``"y^3"``); ``n_θ`` of them.
    Q_theta : float, ndarray of shape (n_θ,) or (n_θ, n_θ)
        Random-walk covariance of ``θ`` per sample.
    P0_theta : float, ndarray of shape (n_θ,) or (n_θ, n_θ)
        Prior covariance of ``θ`` at every (re)start.
    theta0 : float or ndarray, shape (n_θ,)
        Prior mean of ``θ`` (ones: the identified model).
    theta_fixed : ndarray, shape (s,), optional
        Scales of the columns that are not estimated (ones).
    disturbance : bool
        Add an input-disturbance state ``d`` (random walk entering through ``G``).
    Q_d, P0_d : float
        Random-walk variance per sample and prior variance of ``d``.
    G : ndarray, shape (n,), optional
        Input direction of ``d`` (default ``B``).
    linear : None or "matched"
        Matched linear corrections ``φ`` (:func:`linear_terms`), ``n_l = 2``.
    Q_lin, P0_lin : float or ndarray of shape (n_l,) or (n_l, n_l)
        Random-walk covariance per sample and prior covariance of ``φ`` (prior mean 0).
    alpha, beta, kappa : float
        Merwe sigma-point parameters (thesis: 1e-3, 2, 0).

    Notes
    -----
    The augmented state is ``z = [x; θ; φ; d]`` (``n_a = n + n_θ + n_l + n_d``).
    :meth:`reset` sets the prior at the first measurement (``x0``, ``θ0``, ``φ = 0``,
    ``d = 0``; ``P0 = blockdiag(Q, P0_theta, P0_lin, P0_d)`` by default, i.e. the UKF's
    default ``P0 = Q`` for the state); the first :meth:`step` after it only updates.  With
    ``n_θ = n_l = n_d = 0`` the filter is :class:`~fblin_gym.control.UKF` on
    ``E diag(theta_fixed)``, bitwise.
    """

    def __init__(self, model: PNLSSModel, Q, R: float, estimate="all", Q_theta=0.0,
                 P0_theta=0.0, theta0=1.0, theta_fixed=None, disturbance: bool = False,
                 Q_d: float = 0.0, P0_d: float = 0.0, G=None, linear=None, Q_lin=0.0,
                 P0_lin=0.0, alpha: float = 1e-3, beta: float = 2.0, kappa: float = 0.0):
        self._flt = f = _JointFilter(model, Q, R, estimate, theta_fixed, Q_theta,
                                     bool(disturbance), Q_d, G, linear, Q_lin, alpha, beta,
                                     kappa)
        self.model = model
        nt, nd, nl = f.n_theta, f.n_d, f.n_lin
        th0 = np.broadcast_to(np.asarray(theta0, dtype=np.float64), (nt,)).copy()
        if not np.all(np.isfinite(th0)):
            raise ValueError("theta0 must be finite")
        self.theta0 = th0
        self.P0_theta = _psd("P0_theta", _as_cov(P0_theta, nt) if nt else np.zeros((0, 0)),
                             (nt, nt))
        self.P0_d = _psd("P0_d", _as_cov(P0_d, nd) if nd else np.zeros((0, 0)), (nd, nd))
        self.P0_lin = _psd("P0_lin", _as_cov(P0_lin, nl) if nl else np.zeros((0, 0)),
                           (nl, nl))
        P0 = np.zeros((f.na, f.na))
        P0[:f.n, :f.n] = f.Q[:f.n, :f.n]
        o = f.n + nt
        P0[f.n:o, f.n:o] = self.P0_theta
        P0[o:o + nl, o:o + nl] = self.P0_lin
        P0[o + nl:, o + nl:] = self.P0_d
        self._P0_default = P0
        self._consts = tuple(f.consts())  # a JointModel as a plain tuple (see JointModel)
        self._Z = None
        self._P = None
        self._fresh = None
        self._y = None

    # -- sizes and constants ------------------------------------------------------------
    @property
    def n(self) -> int:
        """Model order."""
        return self._flt.n

    @property
    def n_theta(self) -> int:
        """Number of estimated scales."""
        return self._flt.n_theta

    @property
    def n_d(self) -> int:
        """Number of disturbance states (0 or 1)."""
        return self._flt.n_d

    @property
    def n_lin(self) -> int:
        """Number of matched linear corrections (0 or 2)."""
        return self._flt.n_lin

    @property
    def n_aug(self) -> int:
        """Augmented dimension ``n + n_θ + n_d``."""
        return self._flt.na

    @property
    def estimate(self) -> tuple[int, ...]:
        """Columns of ``E`` whose scale is estimated."""
        return self._flt.estimate

    @property
    def Q(self) -> np.ndarray:
        """Augmented process-noise covariance, shape (n_a, n_a)."""
        return self._flt.Q

    @property
    def R(self) -> float:
        """Measurement-noise variance."""
        return self._flt.R

    @property
    def P0(self) -> np.ndarray:
        """Default prior covariance, shape (n_a, n_a)."""
        return self._P0_default.copy()

    # -- current estimates --------------------------------------------------------------
    def _require(self):
        if self._Z is None:
            raise RuntimeError("call reset(x0) first")

    @property
    def z(self) -> np.ndarray:
        """Augmented estimates, shape (n_plants, n_a) (a copy)."""
        self._require()
        return self._Z.copy()

    @property
    def x(self) -> np.ndarray:
        """State estimates, shape (n_plants, n) (a copy)."""
        self._require()
        return self._Z[:, :self.n].copy()

    @property
    def theta(self) -> np.ndarray:
        """Estimated scales, shape (n_plants, n_θ) (a copy)."""
        self._require()
        return self._Z[:, self.n:self.n + self.n_theta].copy()

    @property
    def scales(self) -> np.ndarray:
        """Scale of every column of ``E``, shape (n_plants, s) (estimated or fixed)."""
        self._require()
        f = self._flt
        out = np.tile(f.theta_fixed, (self._Z.shape[0], 1))
        for q in f.estimate:
            out[:, q] = self._Z[:, f.n + f.col[q]]
        return out

    @property
    def phi(self) -> np.ndarray:
        """Matched linear corrections, shape (n_plants, n_l) (a copy)."""
        self._require()
        o = self.n + self.n_theta
        return self._Z[:, o:o + self.n_lin].copy()

    @property
    def d(self) -> np.ndarray:
        """Disturbance estimates, shape (n_plants, n_d) (a copy)."""
        self._require()
        return self._Z[:, self.n_aug - self.n_d:].copy()

    @property
    def P(self) -> np.ndarray:
        """Augmented covariances, shape (n_plants, n_a, n_a) (a copy)."""
        self._require()
        return self._P.copy()

    # -- episodes -----------------------------------------------------------------------
    def _prior(self, x0, theta0, d0, P0, m):
        f = self._flt
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (m, f.n):
            raise ValueError(f"x0 must have shape ({m}, {f.n}), got {x0.shape}")
        Z = np.empty((m, f.na))
        Z[:, :f.n] = x0
        Z[:, f.n:f.n + f.n_theta] = np.broadcast_to(
            self.theta0 if theta0 is None else np.asarray(theta0, dtype=np.float64),
            (m, f.n_theta))
        Z[:, f.n + f.n_theta:f.n + f.n_theta + f.n_lin] = 0.0
        Z[:, f.na - f.n_d:] = np.broadcast_to(
            0.0 if d0 is None else np.asarray(d0, dtype=np.float64), (m, f.n_d))
        P = np.array(np.broadcast_to(self._P0_default if P0 is None else
                                     np.asarray(P0, dtype=np.float64), (m, f.na, f.na)))
        if not (np.all(np.isfinite(Z)) and np.all(np.isfinite(P))):
            raise ValueError("the prior must be finite")
        if not np.allclose(P, np.swapaxes(P, 1, 2), rtol=1e-10, atol=0.0):
            raise ValueError("P0 must be symmetric")
        if m and np.linalg.eigvalsh(P).min() < 0:
            raise ValueError("P0 must be positive semi-definite")
        return Z, P

    def reset(self, x0, theta0=None, d0=None, P0=None) -> None:
        """Set the prior at the first measurement sample for every plant.

        Parameters
        ----------
        x0 : ndarray, shape (n_plants, n)
            Prior means of the state.
        theta0 : float or ndarray, shape (n_θ,) or (n_plants, n_θ), optional
            Prior means of the scales (default: the constructor's ``theta0``).
        d0 : float or ndarray, optional
            Prior mean of the disturbance (0).
        P0 : ndarray, shape (n_a, n_a) or (n_plants, n_a, n_a), optional
            Prior covariance (default :attr:`P0`).
        """
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.ndim != 2:
            raise ValueError(f"x0 must have shape (n_plants, {self.n}), got {x0.shape}")
        self._Z, self._P = self._prior(x0, theta0, d0, P0, x0.shape[0])
        self._fresh = np.ones(x0.shape[0], dtype=np.bool_)
        self._y = np.empty(x0.shape[0])
        self._state = (self._Z, self._P, self._fresh, self._y)  # the kernels' state bundle

    def reset_plants(self, plants, x0, theta0=None, d0=None, P0=None) -> None:
        """Restart the filters of some plants (every augmented state back to its prior).

        Parameters
        ----------
        plants : ndarray of int or bool, shape (m,) or (n_plants,)
        x0 : ndarray, shape (m, n)
        theta0, d0, P0
            As :meth:`reset`, for those plants.
        """
        self._require()
        idx = np.atleast_1d(np.asarray(plants))
        if idx.dtype == np.bool_:
            idx = np.flatnonzero(idx)
        Z, P = self._prior(x0, theta0, d0, P0, idx.size)
        self._Z[idx] = Z
        self._P[idx] = P
        self._fresh[idx] = True

    def step(self, u_applied, y_meas) -> tuple[np.ndarray, np.ndarray]:
        """Predict with ``u(i−1)`` and update with ``y_meas(i)``, for every plant.

        Parameters
        ----------
        u_applied, y_meas : ndarray, shape (n_plants,)

        Returns
        -------
        z_filt : ndarray, shape (n_plants, n_a)
            ``[x̂(i); θ̂(i); φ̂(i); d̂(i)]``.
        y_filt : ndarray, shape (n_plants,)
            ``C x̂(i) + D u(i−1)``.
        """
        self._require()
        n_pl = self._Z.shape[0]
        U = np.ascontiguousarray(np.asarray(u_applied, dtype=np.float64))
        Y = np.ascontiguousarray(np.asarray(y_meas, dtype=np.float64))
        if U.shape != (n_pl,) or Y.shape != (n_pl,):
            raise ValueError(f"u_applied and y_meas must have shape ({n_pl},), got "
                             f"{U.shape} and {Y.shape}")
        if not _joint_step_batch(self._state, self._consts, U, Y):
            raise ValueError("joint UKF step failed: non-finite input/measurement or "
                             "covariance no longer positive definite")
        return self._Z.copy(), self._y.copy()


def joint_ukf_filter(jukf: JointUKF, u, y_meas, x0=None, theta0=None, P0=None, u_prev=None):
    """Filter whole records with a joint UKF's model and noise (batched, compiled).

    Parameters
    ----------
    jukf : JointUKF
        The filter whose model, noise and priors to use (its own state is not touched).
    u : ndarray, shape (n_plants, N)
        ``u[:, k]`` applied over ``[t_k, t_(k+1))``.
    y_meas : ndarray, shape (n_plants, N)
        ``y_meas[:, k] = C x(k) + D u[:, k−1] + noise``.
    x0 : ndarray, shape (n_plants, n), optional
        Prior state means (zeros).
    theta0 : ndarray, optional
        Prior scale means (the filter's ``theta0``).
    P0 : ndarray, shape (n_a, n_a) or (n_plants, n_a, n_a), optional
        Prior covariance (:attr:`JointUKF.P0`).
    u_prev : ndarray, shape (n_plants,), optional
        Input before sample 0 (zeros).

    Returns
    -------
    z_filt : ndarray, shape (n_plants, N, n_a)
    y_filt : ndarray, shape (n_plants, N)
    P : ndarray, shape (n_plants, N, n_a, n_a)
    """
    U = np.ascontiguousarray(np.asarray(u, dtype=np.float64))
    Y = np.ascontiguousarray(np.asarray(y_meas, dtype=np.float64))
    if U.ndim != 2 or Y.shape != U.shape:
        raise ValueError(f"u and y_meas must both have shape (n_plants, N), got {U.shape} "
                         f"and {Y.shape}")
    if not (np.all(np.isfinite(U)) and np.all(np.isfinite(Y))):
        raise ValueError("u and y_meas must be finite")
    n_pl, N = U.shape
    na = jukf.n_aug
    Z0, P0_ = jukf._prior(np.zeros((n_pl, jukf.n)) if x0 is None else x0, theta0, None, P0,
                          n_pl)
    up = np.zeros(n_pl) if u_prev is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(u_prev, dtype=np.float64), (n_pl,)))
    z_out = np.empty((n_pl, N, na))
    y_out = np.empty((n_pl, N))
    P_out = np.empty((n_pl, N, na, na))
    if not _joint_filter_kernel(U, up, Y, Z0, P0_, jukf._consts, z_out, y_out, P_out):
        raise ValueError("joint UKF covariance lost positive definiteness beyond the jitter "
                         "limit")
    return z_out, y_out, P_out


# A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
@njit(cache=True)
def _mpc_scaled_kernel(K, Sx, Sg, Su0, D, exps, zsc, col, th_fix, Z, x_prev, y_hat, y_prev,  # noqa: C901
                       d_prev, fresh, use_dff, u_prev, y_ref, i_sub, u_out):
    """The law of ``mpc._mpc_kernel`` with ``Δζ_q`` scaled by ``θ̂_q`` and optional ``Δd``."""
    n_pl, na = Z.shape
    n = x_prev.shape[1]
    Np_max = K.shape[0]
    s = exps.shape[0]
    nd = d_prev.shape[1]
    xbar = np.empty(n + 1)
    dG = np.empty(s * Np_max)
    th = np.empty(s)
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
                xbar[j] = Z[p, j] - x_prev[p, j]
            yp = y_prev[p]
        up = u_prev[p]
        xbar[n] = yh - D * up
        for q in range(s):
            th[q] = Z[p, n + col[q]] if col[q] >= 0 else th_fix[q]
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
                    dG[m * s + q] = th[q] * zeta_diff(a, b, ex)
                else:
                    dG[m * s + q] = th[q] * (zeta1(ex, zsc[q], a) - zeta1(ex, zsc[q], b))
        ddist = 0.0
        if use_dff and not fresh[p]:
            for g in range(nd):
                ddist += Z[p, na - nd + g] - d_prev[p, g]
        du = 0.0
        for j in range(Np):
            r = D * up - y_ref[p, j]
            for c in range(n + 1):
                r += Sx[j, c] * xbar[c]
            for c in range((j + 1) * s):
                r += Sg[j, c] * dG[c]
            if use_dff:
                r += Su0[j] * ddist
            du -= K[Np - 1, j] * r
        u_out[p] = up + du
        if not np.isfinite(u_out[p]):
            all_finite = False
    return all_finite


@njit(cache=True)
def _robust_kernel(inputs, state, model, law, memory, use_dff, u_out):
    """Joint-UKF step then the scaled MPC law, for every plant (bundles as plain tuples).

    ``inputs = (y_meas, u_prev, i_sub, y_ref)``, ``state = (Z, P, fresh, y_hat)``, ``model``
    a :class:`JointModel` layout, ``law = (K, Sx, Sg, Su0, D)``, ``memory = (x_prev, y_prev,
    d_prev, fresh)`` (the MPC's, updated in place).
    """
    y_meas, u_prev, i_sub, y_ref = inputs
    Z, _, _, y_hat = state
    A, exps, zsc = model[_JM_A], model[_JM_EXPS], model[_JM_ZSC]
    col, th_fix = model[_JM_COL], model[_JM_TH_FIX]
    K, Sx, Sg, Su0, Dm = law
    x_prev, y_prev, d_prev, fresh_m = memory
    n_pl, na = Z.shape
    n = A.shape[0]
    nd = d_prev.shape[1]
    if not _joint_step_batch(state, model, u_prev, y_meas):
        return False
    ok = _mpc_scaled_kernel(K, Sx, Sg, Su0, Dm, exps, zsc, col, th_fix, Z, x_prev, y_hat,
                            y_prev, d_prev, fresh_m, use_dff, u_prev, y_ref, i_sub, u_out)
    for p in range(n_pl):
        for j in range(n):
            x_prev[p, j] = Z[p, j]
        for g in range(nd):
            d_prev[p, g] = Z[p, na - nd + g]
        y_prev[p] = y_hat[p]
        fresh_m[p] = False
    return ok


def disturbance_gain(mpc: LinearisingMPC) -> np.ndarray:
    """``C̄ Ā^j B̄`` for ``j = 0 … Np_max − 1``: the response of the predictions to ``Δd(i)``.

    Returns
    -------
    ndarray, shape (Np_max,)
    """
    g = mpc.gains
    return np.ascontiguousarray(prediction_matrices(mpc.model, g.Np_max, g.feedthrough).Su[:, 0])


def observe_and_control_joint(mpc: LinearisingMPC, jukf: JointUKF, y_meas, u_prev, i_sub,
                              y_ref, d_prev, Su0=None, disturbance_feedforward: bool = False):
    """Joint-UKF step and scaled MPC law for a batch, in one compiled call.

    Parameters
    ----------
    mpc : LinearisingMPC
        Reset controller on the same model (its per-plant memory is updated in place).
    jukf : JointUKF
        Reset filter.
    y_meas, u_prev : ndarray, shape (n_plants,)
        ``y(i)`` and ``u(i−1)`` (contiguous float64).
    i_sub : ndarray of int64, shape (n_plants,)
        Sub-sample index ``0 … Np_max − 1``.
    y_ref : ndarray, shape (n_plants, Np_max)
        ``y_ref(i+1 … i+Np | k)`` in the first ``Np_max − i`` columns.
    d_prev : ndarray, shape (n_plants, n_d)
        ``d̂(i−1)`` (updated in place; read only with ``disturbance_feedforward``).
    Su0 : ndarray, shape (Np_max,), optional
        :func:`disturbance_gain` of ``mpc`` (computed if needed and not given).
    disturbance_feedforward : bool
        Add ``Δd̂(i)`` to the first block of the prediction (module docstring).

    Returns
    -------
    u : ndarray, shape (n_plants,)
    y_hat : ndarray, shape (n_plants,)
        The filtered output ``C x̂(i) + D u(i−1)``.

    Raises
    ------
    ValueError
        If the filter or the law produced a non-finite value.
    """
    n_pl = y_meas.shape[0]
    u = np.empty(n_pl)
    g = mpc.gains
    if Su0 is None:
        Su0 = disturbance_gain(mpc) if disturbance_feedforward else np.zeros(g.Np_max)
    if d_prev.shape != (n_pl, jukf.n_d):
        raise ValueError(f"d_prev must have shape ({n_pl}, {jukf.n_d}), got {d_prev.shape}")
    mem = mpc.memory
    jukf._require()
    ok = _robust_kernel((y_meas, u_prev, i_sub, y_ref), jukf._state, jukf._consts,
                        (g.K, g.Sx, g.Sg, Su0, g.D), (mem.x_prev, mem.y_prev, d_prev, mem.fresh),
                        bool(disturbance_feedforward), u)
    if not ok:
        raise ValueError("joint observer or MPC produced a non-finite value; check the inputs "
                         "(restart the affected plants with reset_plants)")
    return u, jukf._y.copy()
