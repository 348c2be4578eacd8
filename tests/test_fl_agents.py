"""Classical feedback-linearisation laws and agents against closed forms and measurements."""

from pathlib import Path

import numpy as np
import pytest
import scipy.signal

import fblin_gym  # noqa: F401
from baselines.fl_agents import (
    IOLinearisationAgent,
    PhysicsAgent,
    assumed_plant,
    make_fl_inverse,
    make_fl_io,
    make_fl_physics,
    make_fl_physics_ukf,
    physics_gains,
    zoh_model,
)
from baselines.mpc_ukf import exact_zoh_model
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.entries import load_entries
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.benchmark.rollout import rollout
from fblin_gym.control import (
    chain_gains,
    inverse_gain,
    io_law,
    io_linearisation,
    lie_derivatives,
    matched_gains,
    one_step_inverse,
    physics_cancellation,
    target_outer_law,
)
from fblin_gym.envs import env_spec
from fblin_gym.ident import PNLSSModel, load_model, table_b1_model, table_b2_model
from fblin_gym.systems import duffing

IDEAL = "fblin_gym/DuffingIdeal-v0"
NOISY = "fblin_gym/Duffing-v0"
SI, SN = env_spec(IDEAL), env_spec(NOISY)  # agents are built from the env's TaskSpec
RNG_SEED = 1
ROOT = Path(__file__).resolve().parents[1]
# the leaderboard's robustness entries for fl-physics on the Ideal Duffing (±20 % on both)
ROBUSTNESS_CONFIGS = ({"kq_scale": 1.2, "kc_scale": 1.2}, {"kq_scale": 0.8, "kc_scale": 0.8})


def _states(n_pl, scale=(5e-4, 0.02), seed=RNG_SEED):
    """Random Duffing states at the task's scale (y ~ 0.5 mm, ẏ ~ 2 cm/s)."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n_pl, 2)) * np.asarray(scale)


# -- pure laws ---------------------------------------------------------------------------

def test_physics_cancellation_leaves_exactly_the_linear_dynamics():
    """Continuous time, exact y and parameters: ẋ(x, u(v, y)) = A x + B v."""
    p = duffing()
    x = _states(50)
    v = np.random.default_rng(2).standard_normal(50) * 0.12
    u = physics_cancellation(v, x[:, 0], kq=5e4, kc=1e8)
    lin = x @ p.A.T + np.outer(v, p.B)
    np.testing.assert_allclose(p.rhs(x, u), lin, rtol=0, atol=1e-12 * np.abs(lin).max())
    assert float(physics_cancellation(0.1, 1e-3, kq=5e4, kc=1e8)) == pytest.approx(0.25)


def test_matched_gains_are_table_3_1_and_reject_unmatched():
    p = duffing()
    np.testing.assert_allclose(matched_gains(p.B, p.E), [5e4, 1e8], rtol=1e-14)
    basis, g = physics_gains(SI)
    assert basis.exponents == (2, 3)
    np.testing.assert_allclose(g, [5e4, 1e8], rtol=1e-14)
    # read from the (overridden) plant of the spec, not from a table of ids
    basis, g = physics_gains(SI.with_overrides(kq=0.0, kc=3e8, m=2.0))
    np.testing.assert_allclose(g, [0.0, 3e8], rtol=1e-14)
    with pytest.raises(ValueError, match="not matched"):
        matched_gains(p.B, np.array([[1.0, 0.0], [0.0, -1e8]]))


def test_io_law_gives_the_commanded_and_the_target_second_derivative():
    """ÿ = w for any w; with the outer law ÿ equals a (different) target's ÿ exactly."""
    p = duffing()
    x = _states(40)
    rng = np.random.default_rng(3)
    w = rng.standard_normal(40) * 10.0
    u = io_linearisation(x, w, p.A, p.B, p.C, p.E, p.exponents)
    ydd = p.rhs(x, u)[:, 1]  # x = [y, ẏ]
    np.testing.assert_allclose(ydd, w, rtol=1e-12, atol=1e-12 * np.abs(w).max())
    # a target with other poles (8 Hz, 30 % damping) and gain: the IO map is the target's
    wn, zt, g = 2 * np.pi * 8.0, 0.3, 3.0
    A_t = np.array([[0.0, 1.0], [-wn**2, -2 * zt * wn]])
    B_t = np.array([0.0, g])
    v = rng.standard_normal(40) * 0.12
    u = io_linearisation(x, target_outer_law(x, v, A_t, B_t, p.C), p.A, p.B, p.C, p.E,
                         p.exponents)
    target_ydd = (x @ A_t.T + np.outer(v, B_t))[:, 1]
    np.testing.assert_allclose(p.rhs(x, u)[:, 1], target_ydd, rtol=1e-10,
                               atol=1e-12 * np.abs(target_ydd).max())
    # the textbook chain form w = −a0 y − a1 ẏ + b0 v has the same numbers (n = 2)
    a0, a1, b0 = chain_gains(A_t, B_t, p.C)
    assert (a0, a1, b0) == pytest.approx((wn**2, 2 * zt * wn, g), rel=1e-12)
    np.testing.assert_allclose(target_outer_law(x, v, A_t, B_t, p.C),
                               -a0 * x[:, 0] - a1 * x[:, 1] + b0 * v, rtol=1e-12, atol=1e-9)
    # the precomputed law is the same composition
    law = io_law(p.A, p.B, p.C, p.E, p.exponents, A_t, B_t)
    np.testing.assert_allclose(law(x, v), u, rtol=1e-12, atol=1e-15)


def test_io_law_with_the_plant_as_target_is_the_physics_law():
    """Duffing, outer law from m, c, k: the two stages collapse to u = v + kq y² + kc y³."""
    p = duffing()
    x = _states(30)
    v = np.linspace(-0.3, 0.3, 30)
    a0, a1, b0 = chain_gains(p.A, p.B, p.C)
    assert (a0, a1, b0) == pytest.approx((500.0, 1.0, 1.0), rel=1e-14)
    law = io_law(p.A, p.B, p.C, p.E, p.exponents, p.A, p.B)
    np.testing.assert_allclose(law(x, v), physics_cancellation(v, x[:, 0], 5e4, 1e8),
                               rtol=1e-12, atol=1e-14)


def test_io_law_on_the_four_state_beam_model():
    """ρ = 2 with two-dimensional zero dynamics: ÿ = C A ẋ equals w."""
    beam = pytest.importorskip("fblin_gym.systems.beam")
    p = beam.beam().continuous_lure()
    rng = np.random.default_rng(4)
    x = rng.standard_normal((20, 4)) * np.array([1e-4, 2e-3, 1e-5, 2e-3])
    w = rng.standard_normal(20)
    u = io_linearisation(x, w, p.A, p.B, p.C, p.E, p.exponents)
    ydd = p.rhs(x, u) @ (p.C @ p.A)
    np.testing.assert_allclose(ydd, w, rtol=1e-9, atol=1e-10 * np.abs(w).max())
    lf2h, lglfh = lie_derivatives(x, p.A, p.B, p.C, p.E, p.exponents)
    drift = p.rhs(x, np.zeros(20)) @ (p.C @ p.A)  # ÿ at u = 0
    np.testing.assert_allclose(lf2h, drift, rtol=1e-12, atol=1e-12 * np.abs(drift).max())
    assert float(lglfh) == pytest.approx(float(p.C @ p.A @ p.B), rel=1e-14)


def test_relative_degree_checks():
    p = duffing()
    with pytest.raises(ValueError, match="relative degree is 1"):
        lie_derivatives(_states(2), p.A, np.array([1.0, 1.0]), p.C, p.E, p.exponents)
    with pytest.raises(ValueError, match="C E"):
        lie_derivatives(_states(2), p.A, p.B, p.C, np.array([[1.0, 0.0], [0.0, -1.0]]),
                        p.exponents)
    A3 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -3.0]])
    C3 = np.array([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="2-state"):
        chain_gains(A3, np.array([0.0, 1.0, 0.0]), C3)
    with pytest.raises(ValueError, match="relative degree > 2"):
        chain_gains(A3, np.array([0.0, 0.0, 1.0]), C3)
    with pytest.raises(ValueError, match=r"basis must have 2 terms \(columns of E\)"):
        lie_derivatives(_states(2), p.A, p.B, p.C, p.E, (3,))


def _step_model(m: PNLSSModel, x, u):
    """One step of (1.3): x⁺ = A x + B u + E ζ(C x + D u) (independent of the package)."""
    y = x @ m.C + m.D * u
    z = np.stack([y**p for p in m.exponents], axis=-1)
    return x @ m.A.T + np.outer(u, m.B) + z @ m.E.T


def test_one_step_inverse_is_deadbeat_on_its_own_model():
    """Relative degree 1: the next output lands on the reference at every step.

    The reference is the target's response (the model's linear part) to a smooth v, as in
    the environments; the input then stays near v (sampling zero −0.9997, inside).
    """
    m = exact_zoh_model(SI)  # D = 0: the conventions coincide
    k = np.arange(3000)
    v = np.stack([0.3 * np.sin(2 * np.pi * 2.0 * k * m.dt),
                  0.2 * np.sin(2 * np.pi * 5.0 * k * m.dt) ** 2])
    xr = np.zeros((2, 2))
    y_ref = np.zeros_like(v)
    for t in range(k.size - 1):
        xr = xr @ m.A.T + np.outer(v[:, t], m.B)
        y_ref[:, t + 1] = xr @ m.C
    x = np.zeros((2, 2))
    y_out = np.zeros_like(y_ref)
    u_max = 0.0
    for t in range(k.size - 1):
        u = one_step_inverse(m, x, x @ m.C, y_ref[:, t + 1])
        x = _step_model(m, x, u)
        y_out[:, t + 1] = x @ m.C
        u_max = max(u_max, float(np.abs(u).max()))
    assert np.abs(y_out - y_ref).max() < 1e-12 * np.abs(y_ref).max()
    assert u_max < 1.0


def test_one_step_inverse_sampled_convention_with_feedthrough():
    """``"sampled"`` puts C x(k+1) + D u(k) on the reference (linear model, D ≠ 0)."""
    m = table_b1_model().linear_part()
    rng = np.random.default_rng(5)
    x = rng.standard_normal((4, 2)) * 1e-3
    r = rng.standard_normal(4) * 1e-4
    u = one_step_inverse(m, x, x @ m.C, r, feedthrough="sampled")
    x1 = _step_model(m, x, u)
    np.testing.assert_allclose(x1 @ m.C + m.D * u, r, rtol=1e-10, atol=1e-16)
    u = one_step_inverse(m, x, x @ m.C, r, feedthrough="exclude")
    np.testing.assert_allclose(_step_model(m, x, u) @ m.C, r, rtol=1e-10, atol=1e-16)
    assert inverse_gain(m, "sampled") == pytest.approx(m.C @ m.B + m.D)


def test_one_step_inverse_input_grows_with_the_largest_zero():
    """Thesis 1.2, measured: the inverse's internal dynamics are the model's zeros.

    Table B.1's linear part has its zeros outside the unit circle: tracking y_ref = 0 from
    a non-zero state, u(k+1)/u(k) tends to the largest zero (scipy's ss2tf, independent).
    """
    m = table_b1_model().linear_part()
    num, _ = scipy.signal.ss2tf(m.A, m.B[:, None], m.C[None, :], [[0.0]])
    zeros = np.roots(np.trim_zeros(num[0], "f"))
    zmax = np.abs(zeros).max()
    assert zmax > 1.0
    x = np.array([[1e-4, -2e-4]])
    us = []
    for _ in range(80):
        u = one_step_inverse(m, x, x @ m.C, np.zeros(1))
        x = _step_model(m, x, u)
        us.append(float(u[0]))
    us = np.abs(us)
    assert us[-1] / us[-2] == pytest.approx(zmax, rel=1e-6)
    assert us[-1] > 1e10 * us[0]


def test_one_step_inverse_errors():
    m = exact_zoh_model(SI)
    dead = m.replace(B=np.array([1.0, 0.0]), C=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="relative degree > 1"):
        one_step_inverse(dead, np.zeros((1, 2)), np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="feedthrough"):
        inverse_gain(m, "thesis")
    with pytest.raises(ValueError, match="x must have shape"):
        one_step_inverse(m, np.zeros((1, 3)), np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="y_ref_next must be finite"):
        one_step_inverse(m, np.zeros((1, 2)), np.zeros(1), np.array([np.nan]))
    with pytest.raises(TypeError, match="PNLSSModel"):
        inverse_gain("model")
    with pytest.raises(ValueError, match="kc must be finite"):
        physics_cancellation(0.0, 0.0, kc=np.inf)


# -- agents on the environments -----------------------------------------------------------

SHORT = {"task": "multisine", "n_periods": 1, "n_points": 300}


@pytest.fixture(scope="module")
def ideal_results():
    """Quick protocol (2 realisations, 3 periods of 10 s) on the Ideal Duffing, no sine."""
    proto = get_protocol(IDEAL, "quick", n_realisations=2)
    cases = {"physics": {}, "physics+20": ROBUSTNESS_CONFIGS[0],
             "physics-20": ROBUSTNESS_CONFIGS[1]}
    return {key: evaluate(lambda spec, n, cfg=cfg: make_fl_physics(spec, n, **cfg), IDEAL,
                          proto, sine=False, open_loop=(key == "physics"))
            for key, cfg in cases.items()}


def test_robustness_configs_are_the_leaderboard_entries():
    entries = load_entries(ROOT / "leaderboards" / "entries.json")
    for agent in ("fl-physics",):
        cfgs = [dict(e.config) for e in entries if e.env_id == IDEAL and e.agent == agent]
        for cfg in ROBUSTNESS_CONFIGS:
            assert cfg in cfgs, (agent, cfg)


def test_physics_law_suppresses_distortions(ideal_results):
    """Measured (quick): 34 dB odd / 33 dB even; ZOH makes the cancellation approximate."""
    s = ideal_results["physics"].record["summary"]["scoring"]
    assert s["suppression_odd"] > 28 and s["suppression_even"] > 25
    assert s["linear_dynamics_deviation_db"] < 0.1
    assert ideal_results["physics"].record["metrics"]["linear_tracking_error_pct"] < 1.0
    # the ZOH hold is the limit: far from an exact cancellation (oracle MPC: ≈ −60 dB here)
    assert s["d_odd"] > -80


def test_io_law_with_true_state_equals_physics_law_on_ideal_env():
    """Exact state and physics: the textbook law is law 1 to rounding (same rollout)."""
    ro_p = rollout(make_fl_physics(SI, 2), IDEAL, 2, seed=0, options=SHORT)
    ro_i = rollout(make_fl_io(SI, 2), IDEAL, 2, seed=0, options=SHORT)
    np.testing.assert_allclose(ro_i.u, ro_p.u, rtol=0, atol=1e-13)
    err = np.std(ro_i.y_true - ro_i.y_ref) / np.std(ro_i.y_ref)
    assert err < 0.02  # open loop: ≈ 0.6


def test_parameter_error_suppresses_less(ideal_results):
    """±20 % on kq and kc: measured ≈ 10 dB instead of ≈ 34 dB."""
    exact = ideal_results["physics"].record["summary"]["scoring"]
    ol = exact["open_loop"]
    for key in ("physics+20", "physics-20"):
        s = ideal_results[key].record["summary"]["scoring"]
        sup = ol["d_odd"] - s["d_odd"]
        assert 5 < sup < exact["suppression_odd"] - 15
        assert ideal_results[key].record["metrics"]["linear_tracking_error_pct"] > 3.0


def test_physics_ukf_on_noisy_env_records_filtered_output():
    ag = make_fl_physics_ukf(SN, 2)
    ro = rollout(ag, NOISY, 2, seed=0, options={"task": "multisine", "n_periods": 1,
                                                "n_points": 500})
    yf = ro.extra["y_filt"]
    assert yf.shape == ro.y_true.shape and np.all(np.isfinite(yf))
    # the filtered output at t+1 follows the true output better than the raw measurement
    e_f = np.std(yf[:, 1001:] - ro.y_true[:, 1000:-1])
    e_m = np.std(ro.y_meas[:, 1000:] - ro.y_true[:, 1000:])
    assert e_f < 0.5 * e_m
    assert make_fl_physics(SN, 1).record() == {}


def test_inverse_with_the_exact_model_on_ideal_env_tracks():
    """Perfect model and state (thesis 1.2's question): measured 1.5e-5 % (quick)."""
    ro = rollout(make_fl_inverse(SI, 2), IDEAL, 2, seed=0,
                 options=SHORT)
    err = np.std(ro.y_true - ro.y_ref) / np.std(ro.y_ref)
    assert err < 1e-5 and not ro.terminated.any()


def test_inverse_of_identified_model_saturates_without_nan():
    """An identified model's sampling zero outside the unit circle: u grows to the bound.

    Whatever the model, the agent's output stays finite and the env clips/terminates.
    """
    path = SN.default_model_path()
    if path is None or not path.exists():
        pytest.skip("no committed Duffing model")
    ag = make_fl_inverse(SN, 2)
    assert ag.model.meta == load_model(path).meta  # the task's default model
    m = ag.model
    num, _ = scipy.signal.ss2tf(m.A, m.B[:, None], m.C[None, :], [[0.0]])
    zmax = np.abs(np.roots(np.trim_zeros(num[0], "f"))).max()
    ro = rollout(ag, NOISY, 2, seed=0, options={"task": "multisine", "n_periods": 1,
                                                "n_points": 500})
    assert np.all(np.isfinite(ro.u)) and np.all(np.isfinite(ro.y_true))
    if zmax > 1.0:
        assert ro.n_clipped.sum() > 0 and np.abs(ro.u).max() == pytest.approx(20.0)


def test_episode_start_resets_the_observer():
    ag = make_fl_physics_ukf(SN, 2)
    fresh = make_fl_physics_ukf(SN, 2)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((2, ag.spec.obs_dim)) * 1e-4
    for _ in range(5):
        ag.predict(obs, episode_start=np.zeros(2, dtype=bool))
    a, _ = ag.predict(obs, episode_start=np.array([True, False]))
    b, _ = fresh.predict(obs, episode_start=np.ones(2, dtype=bool))
    assert a[0, 0] == b[0, 0] and a[1, 0] != b[1, 0]
    assert a.shape == (2, 1)


def test_assumed_plant_scales_only_the_nonlinearity():
    p = assumed_plant(SI, kq_scale=1.2, kc_scale=0.8)
    ref = duffing(kq=6e4, kc=8e7)
    np.testing.assert_allclose(p.E, ref.E, rtol=1e-14)
    np.testing.assert_array_equal(p.A, ref.A)
    m = zoh_model(duffing(), 1e-3)
    np.testing.assert_allclose(m.E, exact_zoh_model(SI).E, rtol=1e-14)
    ag = PhysicsAgent(SI, 1, kq_scale=1.2, kc_scale=0.8)
    assert (ag.config["kq"], ag.config["kc"]) == pytest.approx((6e4, 8e7))
    np.testing.assert_allclose(ag.gains, [6e4, 8e7], rtol=1e-14)
    # the belief is relative to the plant of the env the agent acts on (overrides applied)
    stiff = SI.with_overrides(kc=2e8)
    ag = PhysicsAgent(stiff, 1, kc_scale=0.5)
    assert ag.config["kc"] == pytest.approx(1e8, rel=1e-14)
    np.testing.assert_allclose(assumed_plant(stiff, kc_scale=0.5).E, duffing().E, rtol=1e-14)


def test_registry_names_build():
    for name in ("fl-physics", "fl-physics-ukf", "fl-io", "fl-inverse"):
        ag = make_agent(name, NOISY, 2)
        a, _ = ag.predict(np.zeros((2, ag.spec.obs_dim)))
        assert a.shape == (2, 1) and np.all(a == 0.0)  # plant at rest, zero reference


def test_beam_physics_law_uses_the_digital_spring():
    pytest.importorskip("fblin_gym.envs.beam")
    spec = env_spec("fblin_gym/Beam-v0")
    basis, g = physics_gains(spec)
    assert basis.exponents == (3,)
    np.testing.assert_allclose(g, [2e9], rtol=1e-12)
    ag = make_fl_physics(spec, 1)
    obs = np.zeros((1, ag.spec.obs_dim))
    obs[0, ag.lay["y_meas"].start] = 1e-3
    obs[0, ag.lay["v"].start] = 0.01
    a, _ = ag.predict(obs)
    assert a[0, 0] == pytest.approx(0.01 + 2e9 * 1e-9)
    assert isinstance(make_fl_io(env_spec("fblin_gym/BeamIdeal-v0"), 1), IOLinearisationAgent)
    # a kc override of the beam reaches the law
    ag = make_fl_physics(spec.with_overrides(kc=1e9), 1)
    a, _ = ag.predict(obs)
    assert a[0, 0] == pytest.approx(0.01 + 1e9 * 1e-9)


@pytest.mark.parametrize(("factory", "env", "kwargs", "match"), [
    (make_fl_physics, NOISY, {"observer": "true-state"}, "Ideal environment"),
    (make_fl_physics, IDEAL, {"observer": "ukf"}, "noiseless"),
    (make_fl_physics, NOISY, {"observer": "kalman"}, "observer must be one of"),
    (make_fl_physics, NOISY, {"kc_scale": -0.2}, "kc_scale must be >= 0"),
    (make_fl_physics, NOISY, {"kc_scale": "big"}, "kc_scale must be a real number"),
    (make_fl_physics, NOISY, {"model": "exact-zoh"}, "only with observer='ukf'"),
    (make_fl_physics, NOISY, {"q_ratio": 0.1}, "q_ratio applies only"),
    (make_fl_physics_ukf, NOISY, {"model": table_b2_model()}, "sample time"),
    (make_fl_physics_ukf, NOISY, {"model": 3}, "model must be"),
    (make_fl_io, NOISY, {"observer": "measured"}, "observer must be one of"),
    (make_fl_io, NOISY, {"model": "exact-zoh"}, "do not pass --model"),
    (make_fl_io, "fblin_gym/DuffingFeedthrough-v0", {}, "direct feedthrough"),
    (make_fl_inverse, NOISY, {"feedthrough": "thesis"}, "feedthrough must be one of"),
    (make_fl_inverse, IDEAL, {"model": table_b1_model()}, "state coordinates"),
])
def test_bad_configurations_raise(factory, env, kwargs, match):
    kwargs = dict(kwargs)
    model = kwargs.pop("model", None)
    with pytest.raises((ValueError, TypeError), match=match):
        factory(env_spec(env), 1, model=model, **kwargs)


@pytest.mark.parametrize(("name", "config"), [("fl-physics", {"gain": 1}),
                                              ("fl-inverse", {"kc_scale": 1.2}),
                                              ("fl-io", {"feedthrough": "sampled"})])
def test_unknown_configuration_keys_are_listed(name, config):
    with pytest.raises(ValueError, match=r"does not accept configuration key\(s\) \['"
                       + next(iter(config)) + r"'\]; accepted: \["):
        make_agent(name, NOISY, 1, **config)


def test_predict_rejects_bad_observations():
    ag = make_fl_physics(SI, 2)
    with pytest.raises(ValueError, match="observation must have shape"):
        ag.predict(np.zeros((3, ag.spec.obs_dim)))
    obs = np.zeros((2, ag.spec.obs_dim))
    obs[0, 0] = np.nan
    with pytest.raises(ValueError, match="y must be finite"):
        ag.predict(obs)

