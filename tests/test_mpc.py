"""Tests of the linearising MPC (thesis section 2.1, Appendix A).

Independent truths: forward simulation of the original model (2.1) and of the
velocity form written as a plain recursion, a dense least-squares solution of the
cost (2.8), exact tracking of a reachable reference, and the spec's measured ideal
Duffing sine figure of the thesis (section 3.1), as re-measured by an independent
implementation of the same experiment.
"""

import numpy as np
import pytest

from fblin_gym.control import (
    BEAM_TUNING,
    DUFFING_TUNING,
    UKF,
    LinearisingMPC,
    augment,
    mpc_control,
    mpc_gains,
    prediction_matrices,
    ukf_noise,
)
from fblin_gym.ident.model import PNLSSModel
from fblin_gym.signals.multisine import multisine, odd_lines
from fblin_gym.systems import duffing, rk4_hold_batch, zoh, zoh_input_matrix
from fblin_gym.systems.basis import as_basis
from fblin_gym.systems.simulate import rk4_plant

TABLE_B1 = PNLSSModel(
    A=[[0.9992, 0.02428], [-0.02070, 0.9994]], B=[-2.468e-3, 2.916e-4],
    C=[2.467e-3, 1.854e-2], D=5.190e-7, E=[[132.6, 2.598e5], [7.221, -4.306e4]],
    exponents=(2, 3), dt=1e-3)


def zeta(y, basis):
    """ζ(y) in plain numpy (monomials y**p, or any built-in basis term)."""
    bas = as_basis(basis)
    if bas.is_monomial:
        return np.array([y ** p for p in bas.exponents])
    return bas.eval(y)


def random_model(rng, n, exps, D=0.0, scale_e=0.3, min_phase=False):
    """Stable (optionally minimum-phase) unit-scale random PNLSS model."""
    while True:
        A = rng.normal(size=(n, n)) * 0.5 / np.sqrt(n)
        B = rng.normal(size=n)
        C = rng.normal(size=n)
        if np.max(np.abs(np.linalg.eigvals(A))) > 0.95 or abs(C @ B) < 0.2:
            continue
        if min_phase:
            # zeros of C (zI - A)^-1 B (CB != 0): the nonzero eigenvalues of
            # (I - B C / CB) A (the remaining one is 0)
            zeros = np.linalg.eigvals((np.eye(n) - np.outer(B, C) / (C @ B)) @ A)
            if np.max(np.abs(zeros)) > 0.9:
                continue
        break
    E = rng.normal(size=(n, len(as_basis(exps)))) * scale_e
    return PNLSSModel(A=A, B=B, C=C, D=D, E=E, basis=exps, dt=1.0)


def duffing_pnlss(D=0.0, dt=1e-3):
    """Exact-ZOH discretisation of the Duffing Lur'e form (3.2) in the model class (1.3)."""
    d = duffing()
    Ad, Bd = zoh(d.A, d.B, dt)
    return PNLSSModel(A=Ad, B=Bd, C=d.C, D=D, E=zoh_input_matrix(d.A, d.E, dt),
                      exponents=d.exponents, dt=dt)


def disturbance_estimate(exps, Np, y_hat, y_prev, ref):
    """(2.7) written out: list of Np arrays of shape (s,)."""
    dz = [zeta(y_hat, exps) - zeta(y_prev, exps)]
    prev = y_hat
    for m in range(1, Np):
        dz.append(zeta(ref[m - 1], exps) - zeta(prev, exps))
        prev = ref[m - 1]
    return dz


def velocity_prediction(model, Np, dx0, ybar0, u_prev, dU, dz, feedthrough):
    """Outputs y(i+1..i+Np) of the velocity form as a plain recursion (no matrices)."""
    A, B, C, D, E = model.A, model.B, model.C, model.D, model.E
    us = u_prev + np.cumsum(dU)           # u(i), ..., u(i+Np-1)
    dx, yb, Y = dx0.copy(), ybar0, []
    for j in range(Np):
        dx = A @ dx + B * dU[j] + E @ dz[j]
        yb = yb + C @ dx
        if feedthrough == "thesis":
            uj = us[j + 1] if j + 1 < Np else us[Np - 1]   # (A.6): u(i+Np) = u(i+Np-1)
        else:
            uj = us[j]
        Y.append(yb + D * uj)
    return np.array(Y)


def dense_mpc_input(model, Q, R, Np, x_hat, x_prev, y_hat, y_prev, u_prev, ref, feedthrough):
    """u(i) minimising (2.8) directly: dense least squares on the full cost."""
    n, s = model.order, model.n_monomials
    dz = disturbance_estimate(model.basis, Np, y_hat, y_prev, ref)
    dx0 = x_hat - x_prev
    ybar0 = y_hat - model.D * u_prev
    Y0 = velocity_prediction(model, Np, dx0, ybar0, u_prev, np.zeros(Np), dz, feedthrough)
    zero_dz = [np.zeros(s)] * Np
    G = np.column_stack([
        velocity_prediction(model, Np, np.zeros(n), 0.0, 0.0, e, zero_dz, feedthrough)
        for e in np.eye(Np)])
    lhs = np.vstack([np.sqrt(Q) * G, np.sqrt(R) * np.eye(Np)])
    rhs = np.concatenate([np.sqrt(Q) * (ref[:Np] - Y0), np.zeros(Np)])
    dU = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return u_prev + dU[0], dU[0]


def test_augmented_model_reproduces_original_model():
    rng = np.random.default_rng(0)
    m = random_model(rng, 3, (2, 3), D=0.3, scale_e=0.05)
    aug = augment(m)
    N = 40
    u = 0.1 * rng.normal(size=N)
    x = np.zeros((N + 1, 3))
    x[0] = 0.1 * rng.normal(size=3)
    ym = np.empty(N)
    for k in range(N):
        ym[k] = m.C @ x[k] + m.D * u[k]
        x[k + 1] = m.A @ x[k] + m.B * u[k] + m.E @ zeta(ym[k], m.exponents)
    assert np.all(np.abs(x) < 10)
    for k in range(1, N - 1):
        xbar = np.concatenate([x[k] - x[k - 1], [m.C @ x[k]]])
        nxt = (aug.A @ xbar + aug.B * (u[k] - u[k - 1])
               + aug.E @ (zeta(ym[k], m.exponents) - zeta(ym[k - 1], m.exponents)))
        np.testing.assert_allclose(nxt[:3], x[k + 1] - x[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(nxt[3], m.C @ x[k + 1], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(aug.C @ xbar + aug.D * u[k], ym[k], rtol=1e-12)


@pytest.mark.parametrize("feedthrough", ["thesis", "sampled"])
@pytest.mark.parametrize("n,exps", [(1, (3,)), (2, (2, 3)), (4, (3,)), (3, (2, 3, 5)),
                                    (2, "y|y|, tanh(y/0.5)"), (3, "y^2, y|y|^2")])
def test_prediction_matrices_match_original_model(n, exps, feedthrough):
    """(A.7) with the true ΔG equals a forward simulation of (2.1)."""
    rng = np.random.default_rng(n + len(as_basis(exps)))
    m = random_model(rng, n, exps, D=0.7)
    Np = 6
    pm = prediction_matrices(m, Np, feedthrough)
    # consistent history: x(i-1) -> x(i) under u(i-1)
    x_prev = rng.normal(size=n) * 0.3
    u_prev = rng.normal()
    y_prev_m = m.C @ x_prev + m.D * u_prev
    x = m.A @ x_prev + m.B * u_prev + m.E @ zeta(y_prev_m, exps)
    dU = rng.normal(size=Np) * 0.3
    us = u_prev + np.cumsum(dU)
    us_ext = np.concatenate([us, [us[-1]]])          # u(i+Np) = u(i+Np-1)
    xs, ym = [x], []
    for j in range(Np + 1):
        ym.append(m.C @ xs[j] + m.D * us_ext[j])
        xs.append(m.A @ xs[j] + m.B * us_ext[j] + m.E @ zeta(ym[j], exps))
    dG = np.concatenate([zeta(ym[0], exps) - zeta(y_prev_m, exps)]
                        + [zeta(ym[j], exps) - zeta(ym[j - 1], exps) for j in range(1, Np)])
    if feedthrough == "thesis":
        Y_true = np.array([m.C @ xs[j] + m.D * us_ext[j] for j in range(1, Np + 1)])
    else:
        Y_true = np.array([m.C @ xs[j] + m.D * us[j - 1] for j in range(1, Np + 1)])
    xbar = np.concatenate([x - x_prev, [m.C @ x]])
    Y = pm.Sx @ xbar + pm.Phi @ dU + pm.Sg @ dG + m.D * pm.M * u_prev
    np.testing.assert_allclose(Y, Y_true, rtol=1e-11, atol=1e-12 * np.abs(Y_true).max())
    # shorter horizons: leading blocks of Sx, Su, Sg, M
    for Np_s in range(1, Np):
        ps = prediction_matrices(m, Np_s, feedthrough)
        np.testing.assert_array_equal(ps.Sx, pm.Sx[:Np_s])
        np.testing.assert_array_equal(ps.Su, pm.Su[:Np_s, :Np_s])
        np.testing.assert_array_equal(ps.Sg, pm.Sg[:Np_s, :Np_s * len(m.basis)])


@pytest.mark.parametrize("feedthrough", ["thesis", "sampled"])
def test_gains_match_dense_solution_random_models(feedthrough):
    rng = np.random.default_rng(1)
    Np_max = 7
    for trial in range(8):
        n = 1 + trial % 4
        exps = [(3,), (2, 3), (2, 3, 4), "y|y|, tanh(y/0.5)"][trial % 4]
        m = random_model(rng, n, exps, D=rng.normal() * 0.5)
        Q, R = 10.0 ** rng.uniform(0, 6), 10.0 ** rng.uniform(-2, 1)
        g = mpc_gains(m, Q, R, Np_max, feedthrough)
        for i in range(Np_max):
            Np = Np_max - i
            x_hat = rng.normal(size=n)
            x_prev = x_hat + 0.1 * rng.normal(size=n)
            y_hat, y_prev, u_prev = rng.normal(size=3)
            ref = rng.normal(size=Np_max)
            u = mpc_control(g, x_hat[None], x_prev[None], [y_hat], [y_prev], [u_prev],
                            ref[None], i)[0]
            u_d, du_d = dense_mpc_input(m, Q, R, Np, x_hat, x_prev, y_hat, y_prev, u_prev,
                                        ref, feedthrough)
            assert abs(u - u_d) <= 1e-9 * abs(du_d) + 1e-14 * abs(u_d), (trial, i)


@pytest.mark.parametrize("feedthrough", ["thesis", "sampled"])
def test_gains_match_dense_solution_table_b1(feedthrough):
    """Thesis scales: Table B.1 model, Q = 1e12, R_Δ = 1, Np_max = 10."""
    rng = np.random.default_rng(2)
    g = mpc_gains(TABLE_B1, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, 10, feedthrough)
    for i in range(10):
        x_hat = rng.normal(size=2) * 0.05
        x_prev = x_hat + rng.normal(size=2) * 1e-4
        y_hat, y_prev = TABLE_B1.C @ x_hat, TABLE_B1.C @ x_prev
        u_prev = 0.1 * rng.normal()
        ref = y_hat + 1e-5 * rng.normal(size=10)
        u = mpc_control(g, x_hat[None], x_prev[None], [y_hat], [y_prev], [u_prev],
                        ref[None], i)[0]
        u_d, du_d = dense_mpc_input(TABLE_B1, 1e12, 1.0, 10 - i, x_hat, x_prev, y_hat,
                                    y_prev, u_prev, ref, feedthrough)
        assert abs(u - u_d) <= 1e-9 * abs(du_d), i


def reference_preview(model_lin, x_ref, v, Np_max):
    """y_ref(0..Np_max | k) and x_ref(Np_max | k) from (1.6)."""
    xs = [x_ref]
    for _ in range(Np_max):
        xs.append(model_lin.A @ xs[-1] + model_lin.B * v)
    return np.array([model_lin.C @ z for z in xs]), xs[-1]


def closed_loop_pnlss(plant, mpc, ref_model, v, Np_max, control=True):
    """PNLSS plant, env sampling y(i) = C x(i) + D u(i-1), true state fed to the MPC."""
    n = plant.order
    x, x_ref, u_prev = np.zeros(n), np.zeros(n), 0.0
    y_out, y_ref_out = [], []
    if control:
        mpc.reset(1)
    for vk in v:
        yref, x_ref_next = reference_preview(ref_model, x_ref, vk, Np_max)
        for i in range(Np_max):
            y = plant.C @ x + plant.D * u_prev
            y_out.append(y)
            y_ref_out.append(yref[i])
            prev = np.zeros(Np_max)
            prev[:Np_max - i] = yref[i + 1:]
            u = (mpc.step(x[None], np.array([y]), prev[None], i, np.array([u_prev]))[0]
                 if control else vk)
            x = plant.A @ x + plant.B * u + plant.E @ zeta(plant.C @ x + plant.D * u,
                                                           plant.basis)
            u_prev = u
        x_ref = x_ref_next
    return np.array(y_out), np.array(y_ref_out)


def test_linear_plant_tracks_reachable_reference_to_machine_precision():
    """E = 0, exact model, true state: u = v reaches the reference exactly."""
    rng = np.random.default_rng(3)
    for n in (2, 3):
        m = random_model(rng, n, (3,), scale_e=0.0, min_phase=True)
        mpc = LinearisingMPC(m, 1e12, 1.0, 5)
        v = rng.normal(size=200)
        y, y_ref = closed_loop_pnlss(m, mpc, m, v, 5)
        rel = np.sqrt(np.mean((y - y_ref) ** 2)) / np.sqrt(np.mean(y_ref ** 2))
        assert rel < 1e-9


def test_nonlinear_pnlss_plant_tracks_linear_reference():
    """Duffing-like PNLSS, exact model and true state (thesis section 3.1.1 setting)."""
    rng = np.random.default_rng(4)
    plant = duffing_pnlss()
    mpc = LinearisingMPC(plant, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, 10)
    v = 0.12 * rng.standard_normal(300)          # 0.12 N RMS, held at 100 Hz
    y, y_ref = closed_loop_pnlss(plant, mpc, plant.linear_part(), v, 10)
    y_ol, _ = closed_loop_pnlss(plant, None, plant.linear_part(), v, 10, control=False)
    e_cl = np.sqrt(np.mean((y - y_ref) ** 2))
    e_ol = np.sqrt(np.mean((y_ol - y_ref) ** 2))
    assert e_ol > 0.3 * np.std(y_ref)            # the nonlinearity matters open loop
    assert e_cl < 2e-4 * e_ol                    # measured 4.6e-5


def test_duffing_sine_matches_spec_ideal_figure():
    """Continuous Duffing plant (RK4), ZOH model, true state, 0.5 N 2 Hz sine.

    An independent implementation of this experiment measured std(y − y_ref)/std(y) =
    3.9e-4 % (thesis section 3.1: 2.16e-4 %).
    """
    d = duffing()
    model = duffing_pnlss()
    Np_max, dt = 10, 1e-3
    mpc = LinearisingMPC(model, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, Np_max)
    mpc.reset(1)
    arrs = rk4_plant(d, dt, 4)
    n_out = 600                                   # 6 s, first 3 s dropped
    v = 0.5 * np.sin(2 * np.pi * 2.0 * np.arange(n_out) * Np_max * dt)
    X, x_ref, u_prev = np.zeros((1, 2)), np.zeros(2), 0.0
    y, y_ref = [], []
    for k in range(n_out):
        yr, x_ref_next = reference_preview(model, x_ref, v[k], Np_max)
        for i in range(Np_max):
            y.append(X[0, 0])
            y_ref.append(yr[i])
            prev = np.zeros(Np_max)
            prev[:Np_max - i] = yr[i + 1:]
            u = mpc.step(X, X[:, 0], prev[None], i, np.array([u_prev]))
            rk4_hold_batch(arrs, X, u)
            u_prev = u[0]
        x_ref = x_ref_next
    y, y_ref = np.array(y)[3000:], np.array(y_ref)[3000:]
    ratio = np.std(y - y_ref) / np.std(y)
    assert 1e-6 < ratio < 8e-6                    # 3.9e-6 independently measured


def test_realistic_duffing_with_ukf_matches_spec_figures():
    """Continuous Duffing + noise, Table B.1 model, UKF + MPC (thesis section 3.2).

    An independent implementation measured: output RMS 3.93e-4 m, MPC error
    (filtered − ref) 0.029 %, UKF error (filtered − true) 3.05 % of the output RMS.
    """
    rng = np.random.default_rng(0)
    Np_max, dt, sigma = 10, 1e-3, 3.8e-6
    v = multisine(odd_lines(4000, 100.0, rng, f_max=50.0), 0.12, rng)
    v = np.concatenate([v[-1000:], v])           # 10 s of run-in, then one period
    plant, arrs = duffing(), rk4_plant(duffing(), dt, 4)
    Q, R = ukf_noise(2, sigma, 0.05)
    ukf = UKF(TABLE_B1, Q, R)
    ukf.reset(np.zeros((1, 2)))
    mpc = LinearisingMPC(TABLE_B1, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, Np_max)
    mpc.reset(1)
    lin = TABLE_B1.linear_part()
    X, x_ref, u_prev = np.zeros((1, 2)), np.zeros(2), np.zeros(1)
    noise = sigma * rng.standard_normal(v.size * Np_max)
    rec = np.empty((3, v.size * Np_max))          # true, filtered, reference
    for k, vk in enumerate(v):
        yr, x_ref_next = reference_preview(lin, x_ref, vk, Np_max)
        for i in range(Np_max):
            t = k * Np_max + i
            y = plant.C @ X[0]                       # D = 0 plant
            x_f, y_f = ukf.step(u_prev, np.array([y + noise[t]]))
            prev = np.zeros(Np_max)
            prev[:Np_max - i] = yr[i + 1:]
            u = mpc.step(x_f, y_f, prev[None], i, u_prev)
            rec[:, t] = y, y_f[0], yr[i]
            rk4_hold_batch(arrs, X, u)
            u_prev = u
        x_ref = x_ref_next
    y, y_f, y_r = rec[:, 10_000:]
    rms = np.sqrt(np.mean(y ** 2))
    mpc_err = np.sqrt(np.mean((y_f - y_r) ** 2)) / rms
    ukf_err = np.sqrt(np.mean((y_f - y) ** 2)) / rms
    assert abs(rms / 3.93e-4 - 1) < 0.05                 # measured 3.89e-4
    assert 1.5e-4 < mpc_err < 6e-4                       # measured 2.96e-4
    assert 0.025 < ukf_err < 0.036                       # measured 3.01e-2


def test_sampled_feedthrough_tracks_sampled_output_with_large_d():
    """D = 2e-4 (thesis 3.1.2) on an env-style plant: the sampled convention is exact."""
    rng = np.random.default_rng(5)
    plant = duffing_pnlss(D=2e-4)
    mpc = LinearisingMPC(plant, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, 10,
                         feedthrough="sampled")
    v = 0.12 * rng.standard_normal(200)
    y, y_ref = closed_loop_pnlss(plant, mpc, plant.linear_part(), v, 10)
    assert np.sqrt(np.mean((y - y_ref) ** 2)) < 1e-6 * np.std(y_ref)   # measured 1.1e-7


def test_batch_dynamic_horizon_and_padding():
    """Each plant uses its own horizon; padding columns are never read."""
    rng = np.random.default_rng(6)
    m = random_model(rng, 3, (2, 3), D=0.1)
    g = mpc_gains(m, 1e4, 1.0, 5)
    n_pl = 5
    x_hat, x_prev = rng.normal(size=(2, n_pl, 3))
    y_hat, y_prev, u_prev = rng.normal(size=(3, n_pl))
    i = np.arange(n_pl)
    ref = rng.normal(size=(n_pl, 5))
    ref_nan = ref.copy()
    for p in range(n_pl):
        ref_nan[p, 5 - i[p]:] = np.nan
    u = mpc_control(g, x_hat, x_prev, y_hat, y_prev, u_prev, ref_nan, i)
    for p in range(n_pl):
        u_p = mpc_control(g, x_hat[p:p + 1], x_prev[p:p + 1], y_hat[p:p + 1],
                          y_prev[p:p + 1], u_prev[p:p + 1], ref[p:p + 1], int(i[p]))
        assert u[p] == u_p[0]
    with pytest.raises(ValueError, match="not finite"):
        mpc_control(g, x_hat, x_prev, y_hat, y_prev, u_prev, np.full((n_pl, 5), np.nan), 0)


def test_reset_without_history_equals_zero_increment_history():
    rng = np.random.default_rng(7)
    m = random_model(rng, 2, (2, 3), D=0.2)
    a = LinearisingMPC(m, 1e6, 1.0, 4)
    b = LinearisingMPC(m, 1e6, 1.0, 4)
    x, y, ref, up = rng.normal(size=(3, 2)), rng.normal(size=3), rng.normal(size=(3, 4)), \
        rng.normal(size=3)
    a.reset(3)
    b.reset(3, x_prev=x, y_prev=y)
    np.testing.assert_array_equal(a.step(x, y, ref, 0, up), b.step(x, y, ref, 0, up))
    # second step: both now remember the same history
    x2 = x + 0.1
    np.testing.assert_array_equal(a.step(x2, y, ref, 1, up), b.step(x2, y, ref, 1, up))
    a.reset_plants([1])
    u_a = a.step(x2, y, ref, 2, up)
    b.reset(3, x_prev=x2, y_prev=y)
    assert u_a[1] == b.step(x2, y, ref, 2, up)[1]


def test_tuning_presets():
    assert (DUFFING_TUNING.Q, DUFFING_TUNING.R_delta) == (1e12, 1.0)
    assert (BEAM_TUNING.Q, BEAM_TUNING.R_delta) == (3e8, 1.0)


def test_bad_arguments_raise():
    m = TABLE_B1
    for Q in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="Q"):
            mpc_gains(m, Q, 1.0, 10)
    with pytest.raises(ValueError, match="R_delta"):
        mpc_gains(m, 1e12, 0.0, 10)
    with pytest.raises(ValueError, match="Np_max"):
        mpc_gains(m, 1e12, 1.0, 0)
    with pytest.raises(TypeError, match="Np_max"):
        mpc_gains(m, 1e12, 1.0, 2.5)
    with pytest.raises(ValueError, match="feedthrough"):
        mpc_gains(m, 1e12, 1.0, 10, feedthrough="other")
    with pytest.raises(TypeError, match="PNLSSModel"):
        mpc_gains(m.A, 1e12, 1.0, 10)
    with pytest.raises(ValueError, match="Np"):
        prediction_matrices(m, 0)
    mpc = LinearisingMPC(m, 1e12, 1.0, 10)
    with pytest.raises(RuntimeError, match="reset"):
        mpc.step(np.zeros((1, 2)), np.zeros(1), np.zeros((1, 10)), 0, np.zeros(1))
    mpc.reset(2)
    good = dict(x_hat=np.zeros((2, 2)), y_hat=np.zeros(2), y_ref_preview=np.zeros((2, 10)),
                i=0, u_prev=np.zeros(2))
    for key, bad in [("x_hat", np.zeros((2, 3))), ("y_hat", np.zeros(3)),
                     ("y_ref_preview", np.zeros((2, 9))), ("u_prev", np.zeros((2, 1)))]:
        with pytest.raises(ValueError, match=key):
            mpc.step(**{**good, key: bad})
    for i in (-1, 10, np.array([0, 10])):
        with pytest.raises(ValueError, match="i must lie"):
            mpc.step(**{**good, "i": i})
    with pytest.raises(TypeError, match="i must"):
        mpc.step(**{**good, "i": 1.5})
    with pytest.raises(ValueError, match="both"):
        mpc.reset(2, x_prev=np.zeros((2, 2)))
