"""Tests of the UKF (thesis section 2.1.2, (2.15)).

Independent truths: filterpy's ``UnscentedKalmanFilter`` on the same model and data
(at spreads where its naive weighted sums are accurate), a 50-digit mpmath run of the
textbook algorithm at the thesis' α = 1e-3, invariants (symmetry, positive
definiteness) over 1e5 steps, and the measurement noise level.
"""

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit

from fblin_gym.control import UKF, merwe_weights, ukf_filter, ukf_noise
from fblin_gym.ident.model import PNLSSModel
from fblin_gym.signals.multisine import full_lines, multisine
from fblin_gym.systems.basis import Basis

TABLE_B1 = PNLSSModel(
    A=[[0.9992, 0.02428], [-0.02070, 0.9994]], B=[-2.468e-3, 2.916e-4],
    C=[2.467e-3, 1.854e-2], D=5.190e-7, E=[[132.6, 2.598e5], [7.221, -4.306e4]],
    exponents=(2, 3), dt=1e-3)
SIGMA_DUFFING = 3.8e-6


@njit(cache=True)
def _simulate_pnlss(A, B, C, D, E, exps, u):
    """PNLSS (1.3) record, env sampling: y[k] = C x[k] + D u[k-1], u[-1] = 0."""
    N = u.shape[0]
    n = A.shape[0]
    x = np.zeros(n)
    y = np.empty(N)
    up = 0.0
    for k in range(N):
        y[k] = C @ x + D * up
        ym = C @ x + D * u[k]
        xn = A @ x + B * u[k]
        for m in range(exps.shape[0]):
            xn += E[:, m] * ym ** exps[m]
        x = xn
        up = u[k]
    return y


def simulate(model, u):
    return _simulate_pnlss(model.A, model.B, model.C, model.D, model.E,
                           np.asarray(model.exponents, dtype=np.int64), u)


def duffing_input(rng, n_samples):
    """0.12 N RMS full random-phase multisine up to 50 Hz at 1 kHz (the thesis'
    identification input, section 3.2.1)."""
    period = multisine(full_lines(10_000, 1000.0, f_max=50.0), 0.12, rng)
    return np.tile(period, -(-n_samples // period.size))[:n_samples]


def filterpy_run(model, Q, R, u, y, x0, P0, alpha, beta=2.0, kappa=0.0):
    """filterpy with the same conventions: prior at sample 0, u(k-1) in f and h."""
    pts = MerweScaledSigmaPoints(model.order, alpha=alpha, beta=beta, kappa=kappa)

    def fx(x, dt, u):
        ym = model.C @ x + model.D * u
        z = (np.array([ym ** p for p in model.exponents]) if model.basis.is_monomial
             else model.zeta(ym))  # numpy's own functions for the other terms
        return model.A @ x + model.B * u + model.E @ z

    def hx(x, u):
        return np.array([model.C @ x + model.D * u])

    f = UnscentedKalmanFilter(model.order, 1, model.dt, hx, fx, pts)
    f.x, f.P, f.Q, f.R = x0.copy(), P0.copy(), Q.copy(), np.array([[R]])
    f.sigmas_f = pts.sigma_points(f.x, f.P)     # the prior's sigma points for update 0
    xs, Ps = [], []
    for k in range(len(y)):
        uk = 0.0 if k == 0 else u[k - 1]
        if k > 0:
            f.predict(u=uk)
        f.update(np.array([y[k]]), u=uk)
        xs.append(f.x.copy())
        Ps.append(f.P.copy())
    return np.array(xs), np.array(Ps)


def rel_err(a, b):
    """Max error relative to the largest entry of b, per time step."""
    scale = np.abs(b).reshape(b.shape[0], -1).max(axis=1)
    return np.max(np.abs(a - b).reshape(b.shape[0], -1).max(axis=1) / scale)


def test_weights_are_filterpy_merwe_weights():
    for n, a, b, k in [(2, 1e-3, 2.0, 0.0), (4, 0.3, 2.0, 1.0), (3, 1.0, 0.0, 0.0)]:
        Wm, Wc = merwe_weights(n, a, b, k)
        pts = MerweScaledSigmaPoints(n, alpha=a, beta=b, kappa=k)
        np.testing.assert_array_equal(Wm, pts.Wm)
        np.testing.assert_array_equal(Wc, pts.Wc)
        assert np.isclose(Wm.sum(), 1.0, rtol=1e-9)


@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.1])
def test_matches_filterpy_table_b1(alpha):
    """Thesis Table B.1 model at the Duffing noise level, 1500 steps."""
    rng = np.random.default_rng(0)
    u = duffing_input(rng, 1500)
    y = simulate(TABLE_B1, u) + SIGMA_DUFFING * rng.standard_normal(u.size)
    Q, R = ukf_noise(2, SIGMA_DUFFING, 0.05)
    x0, P0 = np.zeros(2), 100 * Q
    xf, yf, Pf = ukf_filter(TABLE_B1, Q, R, u[None], y[None], x0, P0, alpha=alpha)
    xs, Ps = filterpy_run(TABLE_B1, Q, R, u, y, x0, P0, alpha)
    assert rel_err(xf[0], xs) < 1e-9
    assert rel_err(Pf[0], Ps) < 1e-9
    np.testing.assert_allclose(yf[0], xs @ TABLE_B1.C + TABLE_B1.D * np.r_[0.0, u[:-1]],
                               rtol=1e-9, atol=1e-9 * np.abs(yf).max())


@pytest.mark.parametrize("n,exps,kappa", [(1, (3,), 0.0), (3, (2, 3), 1.0), (4, (3,), 0.0)])
def test_matches_filterpy_random_models(n, exps, kappa):
    """Unit-scale random models with strong nonlinearity and direct feedthrough."""
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    m = PNLSSModel(A=A, B=rng.normal(size=n), C=rng.normal(size=n), D=0.3,
                   E=0.02 * rng.normal(size=(n, len(exps))), exponents=exps, dt=1.0)
    u = 0.3 * rng.standard_normal(400)
    y = simulate(m, u)
    assert np.all(np.isfinite(y)) and np.abs(y).max() < 10
    y = y + 0.05 * rng.standard_normal(u.size)
    Q = 1e-3 * np.eye(n) + 1e-4 * np.ones((n, n))
    R = 0.05 ** 2
    x0, P0 = 0.1 * rng.standard_normal(n), 0.1 * np.eye(n)
    for alpha in (1.0, 0.3):
        xf, _, Pf = ukf_filter(m, Q, R, u[None], y[None], x0, P0, alpha=alpha, kappa=kappa)
        xs, Ps = filterpy_run(m, Q, R, u, y, x0, P0, alpha, kappa=kappa)
        assert rel_err(xf[0], xs) < 1e-9
        assert rel_err(Pf[0], Ps) < 1e-9


def simulate_numpy(model, u):
    """PNLSS (1.3) record in plain numpy, env sampling, any built-in basis."""
    x = np.zeros(model.order)
    y = np.empty(u.size)
    up = 0.0
    for k in range(u.size):
        y[k] = model.C @ x + model.D * up
        ym = model.C @ x + model.D * u[k]
        x = model.A @ x + model.B * u[k] + model.E @ model.zeta(ym)
        up = u[k]
    return y


@pytest.mark.parametrize("basis", ["y|y|, tanh(y/0.5)", "y^2, y|y|^2, tanh(y/2)"])
def test_matches_filterpy_non_monomial_basis(basis):
    """Signed powers and tanh in the compiled UKF against filterpy on numpy's functions."""
    n = 3
    rng = np.random.default_rng(7)
    A = rng.normal(size=(n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    s = len(Basis.parse(basis))
    m = PNLSSModel(A=A, B=rng.normal(size=n), C=rng.normal(size=n), D=0.3,
                   E=0.05 * rng.normal(size=(n, s)), basis=basis, dt=1.0)
    u = 0.3 * rng.standard_normal(400)
    y = simulate_numpy(m, u)
    assert np.all(np.isfinite(y)) and np.abs(y).max() < 10
    # the nonlinearity is not negligible: the linear part alone gives another record
    assert np.std(y - simulate_numpy(m.linear_part(), u)) > 0.01 * np.std(y)
    y = y + 0.05 * rng.standard_normal(u.size)
    Q = 1e-3 * np.eye(n) + 1e-4 * np.ones((n, n))
    R = 0.05 ** 2
    x0, P0 = 0.1 * rng.standard_normal(n), 0.1 * np.eye(n)
    for alpha in (1.0, 0.3):
        xf, _, Pf = ukf_filter(m, Q, R, u[None], y[None], x0, P0, alpha=alpha)
        xs, Ps = filterpy_run(m, Q, R, u, y, x0, P0, alpha)
        assert rel_err(xf[0], xs) < 1e-9
        assert rel_err(Pf[0], Ps) < 1e-9


def test_small_alpha_matches_50_digit_reference():
    """α = 1e-3 (thesis): compare with the textbook UKF in 50-digit arithmetic."""
    mp = pytest.importorskip("mpmath")
    mp.mp.dps = 50
    rng = np.random.default_rng(1)
    m = TABLE_B1
    n_steps = 25
    u = duffing_input(rng, n_steps)
    y = simulate(m, u) + SIGMA_DUFFING * rng.standard_normal(n_steps)
    Q, R = ukf_noise(2, SIGMA_DUFFING, 0.05)
    x0, P0 = np.array([1e-2, -2e-2]), 20 * Q
    xf, _, Pf = ukf_filter(m, Q, R, u[None], y[None], x0, P0)

    alpha, beta, n = mp.mpf("0.001"), mp.mpf(2), 2
    lam = alpha ** 2 * n - n
    Wm = [lam / (n + lam)] + [1 / (2 * (n + lam))] * (2 * n)
    Wc = [Wm[0] + 1 - alpha ** 2 + beta, *Wm[1:]]
    A, B, C, E = (mp.matrix(a.tolist()) for a in (m.A, m.B, m.C, m.E))
    D = mp.mpf(m.D)
    Qm, Rm = mp.matrix(Q.tolist()), mp.mpf(R)

    def sigmas(x, P):
        L = mp.cholesky((n + lam) * P)
        cols = [L[:, k] for k in range(n)]
        return [x] + [x + c for c in cols] + [x - c for c in cols]

    def f(x, uk):
        ym = (C.T * x)[0] + D * uk
        return A * x + B * uk + E * mp.matrix([ym ** p for p in m.exponents])

    def ut(points):
        mean = sum((w * p for w, p in zip(Wm, points, strict=True)), mp.zeros(n, 1))
        cov = sum((w * (p - mean) * (p - mean).T for w, p in zip(Wc, points, strict=True)),
                  mp.zeros(n, n))
        return mean, cov

    x, P = mp.matrix(x0.tolist()), mp.matrix(P0.tolist())
    for k in range(n_steps):
        uk = mp.mpf(0) if k == 0 else mp.mpf(u[k - 1])
        if k > 0:
            x, P = ut([f(s, uk) for s in sigmas(x, P)])
            P = P + Qm
        pts = sigmas(x, P)
        zs = [(C.T * s)[0] + D * uk for s in pts]
        zp = sum(w * z for w, z in zip(Wm, zs, strict=True))
        S = sum(w * (z - zp) ** 2 for w, z in zip(Wc, zs, strict=True)) + Rm
        Pxz = sum(((w * (z - zp)) * (s - x) for w, z, s in zip(Wc, zs, pts, strict=True)),
                  mp.zeros(n, 1))
        K = Pxz / S
        x = x + K * (mp.mpf(y[k]) - zp)
        P = P - K * S * K.T
        x_ref = np.array([float(v) for v in x])
        P_ref = np.array([[float(P[r, c]) for c in range(n)] for r in range(n)])
        # measured: this code 1e-15, filterpy's naive sums 1e-9
        assert np.max(np.abs(xf[0, k] - x_ref)) < 1e-13 * np.max(np.abs(x_ref)), k
        assert np.max(np.abs(Pf[0, k] - P_ref)) < 1e-13 * np.max(np.abs(P_ref)), k


def test_covariance_stays_spd_for_1e5_steps_and_filters_noise():
    """Thesis tuning on Table B.1 at the Duffing noise level, 1e5 samples (100 s)."""
    rng = np.random.default_rng(2)
    N = 100_000
    u = duffing_input(rng, N)
    y_true = simulate(TABLE_B1, u)
    y = y_true + SIGMA_DUFFING * rng.standard_normal(N)
    Q, R = ukf_noise(2, SIGMA_DUFFING, 0.05)
    _, yf, Pf = ukf_filter(TABLE_B1, Q, R, u[None], y[None])
    P = Pf[0]
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    ev = np.linalg.eigvalsh(P)
    assert np.all(ev[:, 0] > 0)
    assert np.max(ev[:, 1] / ev[:, 0]) < 1e8
    err = yf[0, 1000:] - y_true[1000:]
    assert np.sqrt(np.mean(err ** 2)) < 0.2 * SIGMA_DUFFING      # measured ≈ 0.04 σ
    assert np.std(y_true) > 50 * SIGMA_DUFFING                   # a meaningful signal


def test_step_object_equals_record_filter_and_batches():
    rng = np.random.default_rng(3)
    n_pl, N = 4, 300
    u = np.stack([duffing_input(rng, N) for _ in range(n_pl)])
    y = np.stack([simulate(TABLE_B1, ui) for ui in u]) + SIGMA_DUFFING * rng.standard_normal(
        (n_pl, N))
    Q, R = ukf_noise(2, SIGMA_DUFFING, 0.05)
    x0 = 1e-3 * rng.standard_normal((n_pl, 2))
    xr, yr, Pr = ukf_filter(TABLE_B1, Q, R, u, y, x0, 10 * Q)
    f = UKF(TABLE_B1, Q, R)
    f.reset(x0, 10 * Q)
    u_prev = np.zeros(n_pl)
    for k in range(N):
        xk, yk = f.step(u_prev, y[:, k])
        np.testing.assert_array_equal(xk, xr[:, k])
        np.testing.assert_array_equal(yk, yr[:, k])
        u_prev = u[:, k]
    np.testing.assert_array_equal(f.P, Pr[:, -1])
    # partial restart: plant 2 starts over and reproduces a fresh single-plant run
    f.reset_plants([2], x0[2:3], 10 * Q)
    x_new, _ = f.step(np.zeros(n_pl), y[:, 0])
    np.testing.assert_array_equal(x_new[2], xr[2, 0])


def test_bad_arguments_raise():
    Q, R = ukf_noise(2, SIGMA_DUFFING, 0.05)
    with pytest.raises(TypeError, match="PNLSSModel"):
        UKF(TABLE_B1.A, Q, R)
    with pytest.raises(ValueError, match="Q must have shape"):
        UKF(TABLE_B1, np.eye(3), R)
    with pytest.raises(ValueError, match="semi-definite"):
        UKF(TABLE_B1, -Q, R)
    with pytest.raises(ValueError, match="symmetric"):
        UKF(TABLE_B1, np.array([[1.0, 0.5], [0.0, 1.0]]), R)
    for bad_r in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="R must"):
            UKF(TABLE_B1, Q, bad_r)
    with pytest.raises(ValueError, match="alpha"):
        UKF(TABLE_B1, Q, R, alpha=0.0)
    with pytest.raises(ValueError, match="kappa"):
        UKF(TABLE_B1, Q, R, kappa=-2.0)
    with pytest.raises(ValueError, match="sigma"):
        ukf_noise(2, 0.0, 0.05)
    f = UKF(TABLE_B1, Q, R)
    with pytest.raises(RuntimeError, match="reset"):
        f.step(np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="x0"):
        f.reset(np.zeros(2))
    with pytest.raises(ValueError, match="positive definite"):
        f.reset(np.zeros((1, 2)), np.zeros((2, 2)))
    f.reset(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="shape"):
        f.step(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="non-finite"):
        f.step(np.zeros(2), np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="must both have shape"):
        ukf_filter(TABLE_B1, Q, R, np.zeros((1, 5)), np.zeros((1, 4)))
