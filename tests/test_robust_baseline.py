"""The robust reference baseline (``mpc-ukf-robust``) and its joint UKF.

Independent truths: filterpy's ``UnscentedKalmanFilter`` on the augmented model (at a
spread where its naive weighted sums are accurate), a simulated plant whose true scales
and linear corrections the filter must find, the fixed ``mpc-ukf`` (which the robust agent
with frozen scales must reproduce bitwise), and the distortion protocol.
"""

from fractions import Fraction

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from numba import njit

from baselines.mpc_ukf import load_model_arg
from baselines.mpc_ukf_robust import robust_noise
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.control import UKF, JointUKF, joint_ukf_filter, linear_terms, ukf_noise
from fblin_gym.control.joint_ukf import zeta_parts
from fblin_gym.envs import env_spec
from fblin_gym.signals.multisine import full_lines, multisine

DUFFING = "fblin_gym/Duffing-v0"
SIGMA = 3.8e-6


@pytest.fixture(scope="module")
def model():
    return load_model_arg(None, env_spec(DUFFING))


@njit(cache=True)
def _simulate(A, B, C, D, Es, H, phi, u, noise):
    """PNLSS plant with scaled E (``Es``) and a matched linear error ``B φᵀ H x``."""
    N = u.shape[0]
    n = A.shape[0]
    x = np.zeros(n)
    y = np.empty(N)
    up = 0.0
    for k in range(N):
        y[k] = C @ x + D * up + noise[k]
        ym = C @ x + D * u[k]
        lin = 0.0
        for m in range(H.shape[0]):
            lin += phi[m] * (H[m] @ x)
        x = A @ x + B * (u[k] + lin) + Es[:, 0] * ym ** 2 + Es[:, 1] * ym ** 3
        up = u[k]
    return y


def _record(model, theta, phi, n_samples, seed):
    rng = np.random.default_rng(seed)
    period = multisine(full_lines(4000, 1000.0, f_max=50.0), 0.12, rng)
    u = np.tile(period, -(-n_samples // period.size))[:n_samples]
    H, _ = linear_terms(model, "matched")
    Es = np.ascontiguousarray(model.E * np.asarray(theta)[None, :])
    y = _simulate(model.A, model.B, model.C, model.D, Es, H, np.asarray(phi, float), u,
                  rng.normal(0.0, SIGMA, n_samples))
    return u, y


def test_zeta_parts_exact():
    for b, c, p in [(Fraction(3, 7), Fraction(-2, 11), 3), (Fraction(-5, 3), Fraction(1, 9), 2),
                    (Fraction(1, 2), Fraction(1, 3), 5)]:
        o, e = zeta_parts(float(b), float(c), p)
        plus, minus = (b + c) ** p - b ** p, (b - c) ** p - b ** p
        assert o == pytest.approx(float((plus - minus) / 2), rel=1e-15)
        assert e == pytest.approx(float((plus + minus) / 2), rel=1e-15)


def _filterpy(model, jukf, u, y, alpha):
    """filterpy UKF on the augmented model, conventions of tests/test_ukf.py."""
    n, nt, nl, nd = jukf.n, jukf.n_theta, jukf.n_lin, jukf.n_d
    na = jukf.n_aug
    H, Gl = linear_terms(model, "matched") if nl else (np.zeros((0, n)), np.zeros(n))
    G = np.asarray(model.B)

    def fx(z, dt, u):
        x, th, ph = z[:n], z[n:n + nt], z[n + nt:n + nt + nl]
        ym = model.C @ x + model.D * u
        out = z.copy()
        out[:n] = (model.A @ x + model.B * u + model.E @ (th * np.array([ym ** 2, ym ** 3]))
                   + Gl * (ph @ (H @ x)) + (G * z[-1] if nd else 0.0))
        return out

    def hx(z, u):
        return np.array([model.C @ z[:n] + model.D * u])

    pts = MerweScaledSigmaPoints(na, alpha=alpha, beta=2.0, kappa=0.0)
    f = UnscentedKalmanFilter(na, 1, model.dt, hx, fx, pts)
    f.x = np.concatenate([np.zeros(n), np.ones(nt), np.zeros(nl + nd)])
    f.P, f.Q, f.R = jukf.P0, jukf.Q.copy(), np.array([[jukf.R]])
    f.sigmas_f = pts.sigma_points(f.x, f.P)
    xs, Ps = [], []
    for k in range(len(y)):
        uk = 0.0 if k == 0 else u[k - 1]
        if k > 0:
            f.predict(u=uk)
        f.update(np.array([y[k]]), u=uk)
        xs.append(f.x.copy())
        Ps.append(f.P.copy())
    return np.array(xs), np.array(Ps)


@pytest.mark.parametrize("disturbance", [False, True])
@pytest.mark.parametrize("alpha, tol_z, tol_P", [(0.5, 1e-9, 1e-10), (1e-3, 1e-4, 1e-6)])
def test_joint_filter_matches_filterpy(model, disturbance, alpha, tol_z, tol_P):
    """Errors in units of the reference's σ (measured: 2e-11 and 8e-13 at α = 0.5; at the
    thesis' α = 1e-3 filterpy's own sums lose digits: 9e-6 and 2e-8)."""
    u, y = _record(model, (0.7, 1.3), (-0.05, 0.01), 400, seed=1)
    Qx, R = ukf_noise(2, SIGMA, 0.05)
    jukf = JointUKF(model, Qx, R, Q_theta=1e-8, P0_theta=0.05 ** 2, linear="matched",
                    Q_lin=1e-9, P0_lin=0.02 ** 2, disturbance=disturbance, Q_d=1e-10,
                    P0_d=1e-4, alpha=alpha)
    assert jukf.n_aug == (7 if disturbance else 6)
    z, yf, P = joint_ukf_filter(jukf, u[None], y[None])
    zr, Pr = _filterpy(model, jukf, u, y, alpha=alpha)
    sd = np.sqrt(np.diagonal(Pr, axis1=1, axis2=2))
    assert np.max(np.abs(z[0] - zr) / sd) < tol_z
    assert np.max(np.abs(P[0] - Pr) / (sd[:, :, None] * sd[:, None, :])) < tol_P
    np.testing.assert_allclose(yf[0], z[0, :, :2] @ model.C + model.D * np.r_[0.0, u[:-1]],
                               rtol=1e-12, atol=1e-18)
    assert np.all(np.linalg.eigvalsh(P[0]) > 0)


def test_joint_filter_finds_true_scales(model):
    """Simulated plant: no y² term, cubic 1.25 ×, stiffness 5 % up and more damping."""
    theta, phi = (0.0, 1.25), (-0.05, -0.02)
    u, y = _record(model, theta, phi, 40_000, seed=2)
    Qx, R = ukf_noise(2, SIGMA, 0.05)
    nz = robust_noise(model, env_spec(DUFFING))
    jukf = JointUKF(model, Qx, R, Q_theta=nz["theta_walk"] ** 2,
                    P0_theta=nz["theta_std"] ** 2, linear="matched",
                    Q_lin=nz["lin_walk"] ** 2, P0_lin=nz["lin_std"] ** 2)
    z, _, P = joint_ukf_filter(jukf, u[None], y[None])
    est = z[0, -5000:, 2:].mean(axis=0)
    np.testing.assert_allclose(est[:2], theta, atol=0.01)
    np.testing.assert_allclose(est[2:], phi, atol=0.002)
    sd = np.sqrt(np.diagonal(P[0, -1]))[2:]
    assert np.all(np.abs(z[0, -1, 2:] - np.r_[theta, phi]) < 5 * sd + [0.01, 0.01, 2e-3, 2e-3])
    assert np.all(np.linalg.eigvalsh(P[0, -1]) > 0)


def test_plain_path_is_the_ukf_bitwise(model):
    u, y = _record(model, (1.0, 1.0), (0.0, 0.0), 300, seed=3)
    Qx, R = ukf_noise(2, SIGMA, 0.05)
    a, b = UKF(model, Qx, R), JointUKF(model, Qx, R, estimate="none")
    assert b.n_aug == 2
    a.reset(np.zeros((2, 2)))
    b.reset(np.zeros((2, 2)))
    for k in range(300):
        uk = np.full(2, 0.0 if k == 0 else u[k - 1])
        xa, ya = a.step(uk, np.array([y[k], -y[k]]))
        zb, yb = b.step(uk, np.array([y[k], -y[k]]))
        np.testing.assert_array_equal(xa, zb)
        np.testing.assert_array_equal(ya, yb)
    np.testing.assert_array_equal(a.P, b.P)


def _run(name, n, opts, env_kwargs=None, **cfg):
    venv = make_vec(env_spec(DUFFING), n, **(env_kwargs or {}))
    try:
        agent = make_agent(name, venv.unwrapped.task_spec, n, **cfg)
        return agent, rollout(agent, venv, seed=0, options=opts)
    finally:
        venv.close()


OPTS = {"task": "multisine", "n_periods": 1, "n_points": 200}


def test_frozen_scales_reproduce_mpc_ukf():
    _, ref = _run("mpc-ukf", 3, OPTS, {"kc": 1.2e8})
    agent, ro = _run("mpc-ukf-robust", 3, OPTS, {"kc": 1.2e8}, theta_std=0.0,
                     theta_walk=0.0, linear=None)
    assert agent.ukf.n_aug == 2
    np.testing.assert_array_equal(ro.u, ref.u)
    np.testing.assert_array_equal(ro.extra["y_filt"], ref.extra["y_filt"])


def test_deterministic_and_records_scales():
    a1, r1 = _run("mpc-ukf-robust", 2, OPTS, {"kc": 1.2e8})
    _, r2 = _run("mpc-ukf-robust", 2, OPTS, {"kc": 1.2e8})
    np.testing.assert_array_equal(r1.u, r2.u)
    assert set(r1.extra) == {"y_filt", "theta_y^2", "theta_y^3", "phi_0", "phi_1"}
    for k in r1.extra:
        np.testing.assert_array_equal(r1.extra[k], r2.extra[k])
    assert np.all(r1.extra["theta_y^3"][:, 0] == 1.0)   # prior at the first sample
    assert a1.config["noise_from"] == "identification record"


def test_episode_start_resets_only_those_rows():
    spec = env_spec(DUFFING)
    agent = make_agent("mpc-ukf-robust", spec, 3)
    venv = make_vec(spec, 3, kc=1.2e8)
    try:
        obs, _ = venv.reset(seed=0, options=OPTS)
        start = np.ones(3, dtype=bool)
        for _ in range(1500):
            act, _ = agent.predict(obs, episode_start=start)
            start = np.zeros(3, dtype=bool)
            obs, *_ = venv.step(act)
    finally:
        venv.close()
    z_before = agent.ukf.z
    assert np.all(z_before[:, 3] - 1.0 > 5e-3)       # θ_y³ has moved (towards 1.2)
    agent.predict(obs, episode_start=np.array([False, True, False]))
    z_after = agent.ukf.z
    # row 1 restarted: prior at this first measurement, updated once, MPC Δx = 0
    fresh = JointUKF(agent.model, agent.ukf.Q[:2, :2], agent.ukf.R,
                     Q_theta=agent.theta_walk ** 2, P0_theta=agent.theta_std ** 2,
                     linear="matched", Q_lin=agent.lin_walk ** 2, P0_lin=agent.lin_std ** 2)
    fresh.reset(np.zeros((1, 2)))
    lay = spec.observation_layout
    zf, _ = fresh.step(obs[1:2, lay["u_prev"].start], obs[1:2, lay["y_meas"].start])
    np.testing.assert_array_equal(z_after[1], zf[0])
    # the other rows went on filtering (not reset)
    assert np.all(np.abs(z_after[[0, 2], 3] - z_before[[0, 2], 3]) < 1e-3)
    assert np.all(z_after[[0, 2], 3] - 1.0 > 5e-3)
    # a block-diagonal prior: the first update moves the state, not θ and φ
    np.testing.assert_array_equal(z_after[1, 2:], [1.0, 1.0, 0.0, 0.0])
    assert not agent.mpc._fresh.any()
    agent.predict(obs, episode_start=np.ones(3, dtype=bool))   # full reset
    np.testing.assert_array_equal(agent.ukf.z[:, 2:], [[1.0, 1.0, 0.0, 0.0]] * 3)
    np.testing.assert_array_equal(agent.ukf.P[:, 2:, 2:], np.broadcast_to(
        agent.ukf.P0[2:, 2:], (3, 4, 4)))


def test_config_validation(model):
    spec = env_spec(DUFFING)
    with pytest.raises(ValueError, match="both be 0"):
        make_agent("mpc-ukf-robust", spec, 1, theta_std=0.0)
    with pytest.raises(ValueError, match="needs disturbance"):
        make_agent("mpc-ukf-robust", spec, 1, disturbance_feedforward=True)
    with pytest.raises(ValueError, match="linear"):
        make_agent("mpc-ukf-robust", spec, 1, linear="full")
    with pytest.raises(ValueError, match="unknown basis term"):
        make_agent("mpc-ukf-robust", spec, 1, estimate=["y^4"])
    with pytest.raises(ValueError, match="identification record"):
        robust_noise(model.replace(meta={}), spec)
    nz = robust_noise(model, spec)
    fit = model.meta["fit"]
    assert nz["theta_std"] == pytest.approx(fit["err_nl_pct"] / fit["err_bla_pct"])
    assert nz["lin_std"] == pytest.approx(fit["err_nl_pct"] / 100)


def test_kc_plus_20pct_quick_protocol():
    """Fixed baseline 20.4 dB odd suppression here; measured robust: 42.2 dB."""
    ev = evaluate(lambda s, n: make_agent("mpc-ukf-robust", s, n), DUFFING, "quick",
                  env_kwargs={"kc": 1.2e8}, sine=False)
    sc = ev.record["summary"]["scoring"]
    assert sc["suppression_odd"] >= 38.0
    assert sc["suppression_even"] >= 25.0
    assert ev.record["metrics"]["linear_tracking_error_pct"] < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("kw, odd, even", [
    ({}, 53.4, None), ({"kc": 1.2e8}, 45.0, None), ({"kc": 0.8e8}, 45.0, None),
    ({"kc": 3e8}, 30.0, None), ({"kq": 0.0}, 45.0, 0.0)])
def test_duffing_targets_thesis_protocol(kw, odd, even):
    """Targets of the robust baseline (nominal: not below the fixed baseline's 53.4 dB)."""
    ev = evaluate(lambda s, n: make_agent("mpc-ukf-robust", s, n), DUFFING, "thesis",
                  env_kwargs=kw, sine=False)
    sc = ev.record["summary"]["scoring"]
    assert sc["suppression_odd"] >= odd
    if even is not None:
        assert sc["suppression_even"] >= even


@pytest.mark.slow
@pytest.mark.parametrize("kc", [1.6e9, 2.4e9])
def test_beam_resonance_target_thesis_protocol(kc):
    ev = evaluate(lambda s, n: make_agent("mpc-ukf-robust", s, n), "fblin_gym/Beam-v0",
                  "thesis", env_kwargs={"kc": kc}, sine=False)
    assert ev.record["summary"]["resonance"]["suppression_odd"] >= 40.0
