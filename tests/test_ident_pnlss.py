import numpy as np
import pytest

from fblin_gym.ident import (
    PNLSSModel,
    fit_pnlss,
    identify,
    n_params,
    pack,
    simulate,
    simulate_periodic,
    steady_state_jacobian,
    unpack,
)
from fblin_gym.signals import full_lines, multisine
from fblin_gym.systems.basis import as_basis


def true_model(D=0.05):
    return PNLSSModel(A=[[0.9, 0.25], [-0.25, 0.85]], B=[1.0, 0.4], C=[0.6, -0.3], D=D,
                      E=[[0.04, -0.02], [0.03, -0.03]], exponents=(2, 3), dt=1.0)


def ref_sim(model, u, x0=None):
    """Independent reference: the model equations in plain numpy, one sample at a time."""
    x = np.zeros(model.order) if x0 is None else np.array(x0, float)
    y = np.empty(u.shape[-1])
    for k, uk in enumerate(u):
        y[k] = model.C @ x + model.D * uk
        z = (np.array([y[k] ** p for p in model.exponents]) if model.basis.is_monomial
             else model.zeta(y[k]))  # numpy's own functions for the other terms
        x = model.A @ x + model.B * uk + model.E @ z
    return y


def ms(rng, R, N, rms=0.5, fmax=0.4):
    lines = full_lines(N, 1.0, f_max=fmax)
    return lines, multisine(lines, rms, rng, n_realisations=R)


@pytest.mark.parametrize("basis", [(2, 3), "y|y|, tanh(y/0.2), y^3"])
def test_simulate_matches_reference_and_is_batched(basis):
    rng = np.random.default_rng(0)
    m = true_model()
    if basis != (2, 3):
        m = m.replace(basis=as_basis(basis), E=np.c_[m.E, [-0.01, -0.01]])
    u = 0.5 * rng.standard_normal((3, 400))
    x0 = rng.standard_normal(2) * 0.1
    y, xe = simulate(m, u, x0=x0, return_state=True)
    for r in range(3):
        np.testing.assert_allclose(y[r], ref_sim(m, u[r], x0), rtol=1e-13, atol=1e-14)
    assert y.shape == (3, 400) and xe.shape == (3, 2)
    np.testing.assert_array_equal(simulate(m, u[1], x0=x0), y[1])


def test_simulate_periodic_is_last_period_of_long_run():
    rng = np.random.default_rng(1)
    m = true_model()
    _, u = ms(rng, 2, 128)
    long = simulate(m, np.tile(u, 3))
    np.testing.assert_allclose(simulate_periodic(m, u), long[:, 128:256], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(simulate_periodic(m, u, n_lead=256), long[:, 256:], rtol=1e-13,
                               atol=1e-15)
    # a lead that is not a whole number of periods starts inside the period (wrap-around)
    np.testing.assert_allclose(simulate_periodic(m, u, n_lead=200),
                               simulate(m, np.concatenate([u[:, 56:], u, u], axis=1))[:, 200:],
                               rtol=1e-13, atol=1e-15)


def test_simulation_blow_up_is_reported():
    m = true_model().linear_part().replace(A=np.array([[1.1, 0.0], [0.0, 0.5]]))
    u = np.ones((1, 5000))
    with pytest.raises(FloatingPointError, match="blew up"):
        simulate(m, u)
    with pytest.raises(FloatingPointError, match="blew up"):
        simulate_periodic(m, u[:, :100], ylim=1e3)


def test_pack_unpack_roundtrip_and_vec_order():
    m = true_model()
    th = pack(m)
    assert th.size == n_params(2, 2) == 13
    # column-major vec(A) as in (2.22)
    np.testing.assert_array_equal(th[:4], [m.A[0, 0], m.A[1, 0], m.A[0, 1], m.A[1, 1]])
    np.testing.assert_array_equal(th[9:], [m.E[0, 0], m.E[1, 0], m.E[0, 1], m.E[1, 1]])
    m2 = unpack(th, m)
    for f in ("A", "B", "C", "E"):
        np.testing.assert_array_equal(getattr(m2, f), getattr(m, f))
    assert m2.D == m.D
    with pytest.raises(ValueError, match="theta must have shape"):
        unpack(th[:-1], m)


@pytest.mark.parametrize("exponents", [(2, 3), (3,), "y|y|, tanh(y/0.3)", "y^2, y|y|^2"])
def test_jacobian_matches_finite_differences(exponents):
    rng = np.random.default_rng(2)
    m = PNLSSModel(A=[[0.8, 0.3, 0.0], [-0.3, 0.8, 0.1], [0.0, -0.1, 0.6]],
                   B=[1.0, 0.5, -0.2], C=[0.7, -0.3, 0.2], D=0.1,
                   E=0.05 * rng.standard_normal((3, len(as_basis(exponents)))),
                   basis=exponents, dt=1.0)
    _, u = ms(rng, 2, 256)
    Y, J = steady_state_jacobian(m, u, n_lead=300)
    np.testing.assert_allclose(Y, simulate_periodic(m, u, n_lead=300), rtol=1e-14, atol=1e-15)
    th = pack(m)
    assert J.shape == (2, th.size, 256)
    Jfd = np.empty_like(J)
    for j in range(th.size):
        h = 1e-6 * max(1.0, abs(th[j]))
        tp, tm = th.copy(), th.copy()
        tp[j] += h
        tm[j] -= h
        Jfd[:, j] = (simulate_periodic(unpack(tp, m), u, 300)
                     - simulate_periodic(unpack(tm, m), u, 300)) / (2 * h)
    err = np.max(np.abs(J - Jfd), axis=(0, 2)) / np.max(np.abs(J), axis=(0, 2))
    assert np.max(err) <= 1e-5


def canonical(m):
    """Similarity-invariant quantities: observability-weighted E and B, and D."""
    obs = np.vstack([m.C @ np.linalg.matrix_power(m.A, k) for k in range(m.order)])
    return obs @ m.E, obs @ m.B, obs @ m.A @ np.linalg.inv(obs), m.D


def test_fit_recovers_known_pnlss_from_noise_free_data():
    rng = np.random.default_rng(3)
    truth = true_model()
    lines, u = ms(rng, 2, 1024)
    y = np.stack([ref_sim(truth, np.tile(ur, 3))[-1024:] for ur in u])
    start = truth.linear_part()
    m, info = fit_pnlss(start, u, y, lines.excited)
    assert info["accepted"] and info["cost"] < 1e-16 * info["cost0"]
    # input-output behaviour on a fresh input
    _, u_new = ms(rng, 1, 1024)
    y_t = simulate_periodic(truth, u_new)
    y_m = simulate_periodic(m, u_new)
    assert np.std(y_m - y_t) <= 1e-8 * np.std(y_t)
    for a, b in zip(canonical(m), canonical(truth), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9)


def test_fit_in_physical_units_is_scale_invariant():
    # the same problem with u' = 100 u and y' = 1e-4 y (E then ~1e7 … 1e11): the internal
    # normalisation makes the fit as exact as in unit scale
    rng = np.random.default_rng(4)
    truth = true_model()
    lines, u = ms(rng, 2, 512)
    y = simulate_periodic(truth, u)
    su, sy = 100.0, 1e-4
    scaled = truth.replace(B=truth.B / su, C=truth.C * sy, D=truth.D * sy / su,
                           E=truth.E / np.array([sy**2, sy**3]))
    np.testing.assert_allclose(simulate_periodic(scaled, u * su), y * sy, rtol=1e-10,
                               atol=1e-12 * sy)
    m, info = fit_pnlss(scaled.linear_part(), u * su, y * sy, lines.excited)
    assert info["accepted"] and info["su"] == pytest.approx(np.std(u * su))
    y_m = simulate_periodic(m, u * su)
    assert np.std(y_m - y * sy) <= 1e-8 * np.std(y * sy)
    np.testing.assert_allclose(canonical(m)[0], canonical(scaled)[0], rtol=1e-6)


def test_fit_never_worse_than_start_and_bad_arguments():
    rng = np.random.default_rng(5)
    truth = true_model()
    lines, u = ms(rng, 2, 256)
    y = simulate_periodic(truth, u) + 0.01 * rng.standard_normal((2, 256))
    m, info = fit_pnlss(truth.linear_part(), u, y, lines.excited, max_nfev=3)
    assert info["cost"] <= info["cost0"]
    assert np.all(np.isfinite(simulate_periodic(m, u)))
    with pytest.raises(ValueError, match="shape of u_period"):
        fit_pnlss(truth, u, y[:, :100], lines.excited)
    with pytest.raises(ValueError, match="sigma_G"):
        fit_pnlss(truth, u, y, lines.excited, sigma_G=np.ones(3))
    with pytest.raises(TypeError, match="PNLSSModel"):
        fit_pnlss("model", u, y, lines.excited)
    with pytest.raises(TypeError, match="progress"):
        fit_pnlss(truth, u, y, lines.excited, progress=3)


def _damped_duffing_data(P, seed=6, R=5, N=1024, fs=200.0):
    """A heavily damped Duffing oscillator (settles within a period), R × P periods at
    200 Hz, output noise 0.1 % of the output; the continuous plant is outside the model
    class."""
    from fblin_gym.systems import duffing
    from fblin_gym.systems import simulate as plant_simulate

    rng = np.random.default_rng(seed)
    lines = full_lines(N, fs, f_max=40.0)
    u = np.tile(multisine(lines, 0.8, rng, n_realisations=R)[:, None], (1, P, 1))
    y_clean = plant_simulate(duffing(c=10.0), u.reshape(R, -1), dt=1 / fs).reshape(R, P, N)
    y = y_clean + 1e-3 * np.std(y_clean) * rng.standard_normal(u.shape)
    return lines, u, y, fs


def test_identify_chain_small(tmp_path):
    lines, u, y, fs = _damped_duffing_data(P=3)
    N = u.shape[-1]
    calls = []
    model, rep = identify(u[:-1], y[:-1], fs, (2, 3), 2, u_val=u[-1], y_val=y[-1],
                          excited=lines.excited, n_transient=1, r_range=range(3, 6),
                          progress=lambda stage, info: calls.append(stage),
                          meta={"seed": 6})
    assert rep["err_bla_pct"] > 10.0  # the test is meaningful: strong distortions
    assert rep["err_nl_pct"] < 0.25 * rep["err_bla_pct"]
    assert model.dt == pytest.approx(1 / fs) and model.exponents == (2, 3)
    assert model.meta["fit"]["err_nl_pct"] == rep["err_nl_pct"]
    assert model.meta["data"]["seed"] == 6 and model.meta["data"]["n_realisations_est"] == 4
    ch = rep["choices"]
    assert ch["excited_from"] == "given" and ch["n_transient_from"] == "given"
    assert ch["n_transient"] == 1 and ch["n_excited"] == lines.excited.size
    assert model.meta["data"]["choices"]["n_lead"] == ch["n_lead"]
    assert {"bla", "subspace", "lm_linear", "pnlss", "validation", "total"} <= set(rep["timing"])
    F = lines.excited.size
    for k in ("freqs", "G_bla", "sigma_total", "sigma_noise", "G_param"):
        assert rep[k].shape == (F,)
    for k in ("t", "y", "y_lin", "y_nl"):
        assert rep["validation"][k].shape == (N,)
    np.testing.assert_allclose(rep["validation"]["y"], y[-1, -1])
    err = 100 * np.std(rep["validation"]["y"] - rep["validation"]["y_nl"]) / np.std(y[-1, -1])
    assert err == pytest.approx(rep["err_nl_pct"])
    assert calls[:2] == ["bla", "parametric_bla"] and calls[-2:] == ["pnlss", "validation"]
    assert "pnlss" in calls[2:-2]  # per-iteration calls of the LM
    # the model, with its fit statistics and provenance, survives a model file round trip
    from fblin_gym.ident import load_model, save_model

    m2 = load_model(save_model(model, tmp_path / "duffing.json"))
    assert m2.meta == model.meta
    uv = u[-1].reshape(-1)
    np.testing.assert_array_equal(simulate(m2, uv), simulate(model, uv))
    with pytest.raises(ValueError, match="u_val"):
        identify(u[:-1], y[:-1], fs, (2, 3), 2, u_val=u[-1, 0], y_val=y[-1, 0],
                 excited=lines.excited, n_transient=1)
    with pytest.raises(ValueError, match="give both u_val and y_val"):
        identify(u[:-1], y[:-1], fs, (2, 3), 2, u_val=u[-1], excited=lines.excited,
                 n_transient=1)
    with pytest.raises(ValueError, match="R >= 3"):
        identify(u[:2], y[:2], fs, (2, 3), 2, excited=lines.excited, n_transient=1)
    # P = 3 leaves no period to verify a steady state after the transient of period 0
    with pytest.raises(ValueError, match="never reaches steady state"):
        identify(u, y, fs, (2, 3), 2, excited=lines.excited)


def test_identify_chooses_lines_transient_validation_and_lead_from_data():
    """With only (u, y, fs, basis, order): the excited lines are found in u, the transient
    from the period-to-period change of y, the last realisation is held out and the lead
    follows the slowest pole of the parametric BLA."""
    from fblin_gym.ident import choose_lead

    lines, u, y, fs = _damped_duffing_data(P=4)
    N = u.shape[-1]
    model, rep = identify(u, y, fs, (2, 3), 2, r_range=range(3, 6))
    ch = rep["choices"]
    assert ch["excited_from"] == "data" and ch["n_excited"] == lines.excited.size
    assert ch["n_transient_from"] == "data" and ch["n_transient"] == 1  # rest → period 1
    assert ch["steady_state"]["ratios_db"][0] > 20.0   # period 0 holds the start-up
    assert ch["validation"] == "last realisation held out"
    np.testing.assert_allclose(rep["validation"]["y"], y[-1, -1])
    assert model.meta["data"]["n_realisations_est"] == 4
    # the lead: ln(tol)/ln(ρ) samples of the parametric BLA's slowest pole, whole periods
    A = np.array(model.meta["linear"]["A"])
    rho = np.max(np.abs(np.linalg.eigvals(A)))
    assert ch["lead"]["from"] == "model"
    assert ch["lead"]["spectral_radius"] == pytest.approx(rho, rel=1e-12)
    periods = max(1, int(np.ceil(np.log(1e-5) / np.log(rho) / N)))
    assert ch["n_lead"] == periods * N == choose_lead(A, N)[0]
    assert rep["err_bla_pct"] > 10.0 and rep["err_nl_pct"] < 0.25 * rep["err_bla_pct"]
    # the same choices made explicitly give the same fit (to the LM's tolerance)
    _, rep2 = identify(u[:-1], y[:-1], fs, (2, 3), 2, u_val=u[-1], y_val=y[-1],
                       excited=lines.excited, n_transient=1, n_lead=ch["n_lead"],
                       r_range=range(3, 6))
    assert rep2["choices"]["lead"]["from"] == "given"
    np.testing.assert_array_equal(rep2["G_bla"], rep["G_bla"])
    # The BLA's parametric fit is itself a Levenberg–Marquardt run: the same data in another
    # memory layout (a slice against a copy) can change SIMD summation order and so the
    # iterates in the last digits. CI measured 3.7e-8 relative on another CPU.
    assert rep2["err_bla_pct"] == pytest.approx(rep["err_bla_pct"], rel=1e-6)
    assert rep2["err_nl_pct"] == pytest.approx(rep["err_nl_pct"], rel=1e-3)


def test_choose_lead_closed_form():
    from fblin_gym.ident import choose_lead

    # ρ = 0.9: ln(1e-5)/ln(0.9) = 109.27 samples → 11 periods of 10
    n, info = choose_lead(np.diag([0.9, 0.5]), 10)
    assert n == 110 and info["lead_periods"] == 11
    assert info["decay_samples"] == pytest.approx(np.log(1e-5) / np.log(0.9), rel=1e-12)
    assert choose_lead(np.diag([0.1, 0.0]), 1000)[0] == 1000  # at least one period
    assert choose_lead(np.zeros((2, 2)), 64)[0] == 64
    with pytest.raises(ValueError, match="not stable"):
        choose_lead(np.diag([1.0, 0.5]), 10)
    with pytest.raises(ValueError, match="more than"):
        choose_lead(np.diag([0.9999, 0.5]), 10)


def test_identify_with_a_non_monomial_basis():
    """A y|y| plant identified with the basis ["y|y|"] fits better than its BLA."""
    from fblin_gym.systems import LureSystem, duffing
    from fblin_gym.systems import simulate as plant_simulate

    rng = np.random.default_rng(8)
    R, P, N, fs = 4, 3, 1024, 200.0
    base = duffing(c=10.0)
    plant = LureSystem(base.A, base.B, base.C, 0.0, [[0.0], [-1.5e5]], "y|y|")
    lines = full_lines(N, fs, f_max=40.0)
    u = np.tile(multisine(lines, 0.8, rng, n_realisations=R)[:, None], (1, P, 1))
    y = plant_simulate(plant, u.reshape(R, -1), dt=1 / fs).reshape(R, P, N)
    y = y + 1e-3 * np.std(y) * rng.standard_normal(y.shape)
    model, rep = identify(u, y, fs, "y|y|", 2, excited=lines.excited, n_transient=1,
                          r_range=range(3, 6))
    assert model.basis.labels == ("y|y|",) and model.E.shape == (2, 1)
    assert rep["err_bla_pct"] > 10.0
    assert rep["err_nl_pct"] < 0.25 * rep["err_bla_pct"]


@pytest.mark.slow
def test_identify_duffing_protocol():
    """Thesis 3.2.1 protocol (about 15 s plus 6 s data generation)."""
    from fblin_gym.ident import table_b1_model
    from fblin_gym.systems import duffing
    from fblin_gym.systems import simulate as plant_simulate

    rng = np.random.default_rng(0)
    R, P, N, fs = 20, 5, 40000, 1000.0
    lines = full_lines(N, fs, f_max=50.0)
    u = np.tile(multisine(lines, 0.12, rng, n_realisations=R)[:, None], (1, P, 1))
    y = plant_simulate(duffing(), u.reshape(R, -1), dt=1 / fs).reshape(R, P, N)
    y = y + 3.8e-6 * rng.standard_normal(y.shape)
    model, rep = identify(u[:-1], y[:-1], fs, (2, 3), 2, u_val=u[-1], y_val=y[-1],
                          excited=lines.excited, n_transient=1)
    y_b1 = simulate(table_b1_model(), u[-1].reshape(-1))[-N:]
    err_b1 = 100 * np.std(y[-1, -1] - y_b1) / np.std(y[-1, -1])
    assert rep["err_nl_pct"] <= 6.64 and rep["err_nl_pct"] < err_b1
    assert 25 < rep["err_bla_pct"] < 60
    res = rep["resonance"]
    assert abs(res["f_param_peak"] / res["f_bla_peak_smooth"] - 1) < 0.01
    u22 = np.tile(multisine(lines, 0.22, rng), 3)
    assert np.all(np.isfinite(simulate(model, u22, ylim=1e-2)))
    assert rep["timing"]["total"] < 120
