"""Flexible beam of thesis chapter 4: modal model, digital hardening spring, environments.

Independent truths: closed-form modal quantities, a state space built by scipy from the
transfer functions (another state basis), scipy's ZOH/dlsim, a plain-numpy loop at the
4096 Hz sensor rate, and a first-order (linear periodically time-varying) model of how the
sensor noise travels through the cubic feedback.
"""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils import seeding
from scipy import linalg, signal

import fblin_gym  # noqa: F401  (registers)
from fblin_gym.analysis import distortion_analysis, summarise
from fblin_gym.benchmark.open_loop import OpenLoopAgent
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.envs import env_spec
from fblin_gym.envs.core import _NOISE_CHUNK
from fblin_gym.signals import multisine as make_multisine
from fblin_gym.signals import odd_lines
from fblin_gym.systems import (
    BeamPlant,
    LureSystem,
    beam,
    linear_natural_frequency,
    simulate_beam,
)

FS, FS_AGENT, N_FAST, NP_MAX = 4096.0, 512.0, 8, 5
# two-mode fit of Table B.2's linear part (fblin_gym/systems/beam.py)
MODES = [(3.565, 0.1606, 10.32), (38.68, 0.01554, 8.455)]
SIGMA = 1e-6


# ------------------------------------------------------------------- references
def reference_ss():
    """The modal model from its transfer functions (scipy tf2ss, controllable form)."""
    As, Bs, Cs = [], [], []
    for f, z, r in MODES:
        w = 2 * np.pi * f
        A, B, C, _ = signal.tf2ss([r], [1.0, 2 * z * w, w * w])
        As.append(A)
        Bs.append(B[:, 0])
        Cs.append(C[0])
    return linalg.block_diag(*As), np.concatenate(Bs), np.concatenate(Cs)


def reference_G(s):
    """Closed-form G(s) = Σ r/(s² + 2ζωs + ω²)."""
    return sum(r / (s * s + 2 * z * (2 * np.pi * f) * s + (2 * np.pi * f) ** 2)
               for f, z, r in MODES)


def reference_loop(u, noise, kc, delay, sigma):
    """Plain-numpy digital loop at 4096 Hz.

    ``u`` (T,) commands at the agent rate, ``noise`` (8T + 1,) standard normal draws for the
    sensor samples j = 0 … 8T.  Returns the true and measured output at j = 0, 8, …, 8T.
    """
    A, B, C = reference_ss()
    Ad, Bd, *_ = signal.cont2discrete((A, B[:, None], C[None], np.zeros((1, 1))), 1 / FS,
                                      method="zoh")
    Bd = Bd[:, 0]
    x = np.zeros(A.shape[0])
    ym_prev = None
    y_true, y_meas = [], []
    for j in range(N_FAST * len(u) + 1):
        y = C @ x
        ym = y + sigma * noise[j]
        if j == 0:
            ym_prev = ym  # the delay line starts at the first reading
        if j % N_FAST == 0:
            y_true.append(y)
            y_meas.append(ym)
        if j == N_FAST * len(u):
            break
        fb = ym if delay == 0 else ym_prev
        x = Ad @ x + Bd * (u[j // N_FAST] - kc * fb**3)
        ym_prev = ym
    return np.array(y_true), np.array(y_meas)


def env_noise_stream(seed, n_steps):
    """The standard normal draws an environment reset with ``seed`` feeds its sensor.

    One draw at reset (sample 0), then 8 per agent sample from a buffer of
    ``_NOISE_CHUNK`` draws refilled from the same generator when fewer than 8 remain.
    Valid for tasks that draw nothing from the generator (array tasks).
    """
    rng = seeding.np_random(seed)[0]
    buf = rng.standard_normal(_NOISE_CHUNK)
    out, idx, refill = [buf[:1]], 1, False
    for _ in range(n_steps):
        if refill:
            buf, idx = rng.standard_normal(_NOISE_CHUNK), 0
        out.append(buf[idx:idx + N_FAST])
        idx += N_FAST
        refill = idx > _NOISE_CHUNK - N_FAST
    return np.concatenate(out)


def outer_multisine(n_points, n_real, seed, n_periods, rms=0.015):
    """Odd multisine task arrays (n_real, n_points·n_periods) and their lines at 512 Hz."""
    lines = odd_lines(n_points, 102.4, np.random.default_rng(0))
    v = make_multisine(lines, rms, np.random.default_rng(seed), n_realisations=n_real)
    return np.tile(v, (1, n_periods)), lines.at_rate(FS_AGENT)


# ---------------------------------------------------------------------- plant
def test_modal_model_frequencies_damping_dc_gain():
    p = beam()
    fn, zeta = linear_natural_frequency(p)
    np.testing.assert_allclose(fn, [3.565, 38.68], rtol=1e-12)
    np.testing.assert_allclose(zeta, [0.1606, 0.01554], rtol=1e-12)
    dc = sum(r / (2 * np.pi * f) ** 2 for f, _, r in MODES)
    assert p.dc_gain == pytest.approx(dc, rel=1e-12)
    assert round(p.dc_gain, 4) == 0.0207                       # SPEC: ≈ 0.0207 m/V
    # frequency response of the state space equals the closed-form sum of modes
    s = 2j * np.pi * np.array([0.5, 3.565, 10.0, 38.68, 100.0])
    G = np.array([p.C @ np.linalg.solve(si * np.eye(4) - p.A, p.B) for si in s])
    np.testing.assert_allclose(G, reference_G(s), rtol=1e-12)
    assert isinstance(p, BeamPlant) and p.order == 4 and p.D == 0.0
    assert (p.kc, p.delay, p.fs_sensor, p.sensor_noise) == (2e9, 1, 4096.0, 1e-6)


def test_minimum_phase_relative_degree_two():
    p = beam()
    # Markov parameters: CB = 0, CAB ≠ 0 → relative degree 2
    assert p.C @ p.B == 0.0
    assert abs(p.C @ p.A @ p.B) > 1.0
    # invariant zeros: finite generalised eigenvalues of the Rosenbrock pencil
    n = p.order
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n], M[n, :n] = p.A, p.B, p.C
    Nn = np.zeros_like(M)
    Nn[:n, :n] = np.eye(n)
    ev = linalg.eigvals(M, Nn)
    zeros = ev[np.isfinite(ev)]
    assert zeros.size == n - 2
    assert np.all(zeros.real < 0)                                 # minimum phase
    # closed form: numerator r1(s² + 2ζ2ω2 s + ω2²) + r2(s² + 2ζ1ω1 s + ω1²)
    (f1, z1, r1), (f2, z2, r2) = MODES
    w1, w2 = 2 * np.pi * f1, 2 * np.pi * f2
    num = r1 * np.array([1, 2 * z2 * w2, w2**2]) + r2 * np.array([1, 2 * z1 * w1, w1**2])
    np.testing.assert_allclose(np.sort_complex(zeros), np.sort_complex(np.roots(num)),
                               rtol=1e-9)


def test_linear_part_lure_approximation_and_fast_matrices():
    p = beam()
    lin = p.linear_part()
    assert isinstance(lin, LureSystem) and lin.exponents == () and lin.D == 0.0
    np.testing.assert_array_equal(lin.A, p.A)
    lure = p.continuous_lure()
    assert lure.exponents == (3,)
    np.testing.assert_array_equal(lure.E[:, 0], -2e9 * p.B)
    Af, Bf = p.fast_matrices()
    Ad, Bd, *_ = signal.cont2discrete((p.A, p.B[:, None], p.C[None], np.zeros((1, 1))),
                                      1 / FS, method="zoh")
    np.testing.assert_allclose(Af, Ad, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(Bf, Bd[:, 0], rtol=1e-12, atol=1e-18)
    assert p.n_fast(512.0) == 8
    with pytest.raises(ValueError, match="agent rate"):
        p.n_fast(600.0)


@pytest.mark.parametrize("delay", [0, 1])
def test_per_row_fast_step_equals_one_call_per_beam_bitwise(delay):
    """Perturbed beams: a different beam in every column, the same operations per beam as
    beam_fast_soa on that column alone."""
    from fblin_gym.systems.beam import BeamFastPlant, beam_fast_soa, beam_fast_soa_rows

    rng = np.random.default_rng(5 + delay)
    nb = 13
    plants = [beam(f1=MODES[0][0] * rng.uniform(0.9, 1.1), zeta2=0.01554 * rng.uniform(0.8, 1.2),
                   kc=2e9 * rng.uniform(0.8, 1.2), delay=delay) for _ in range(nb)]
    mats = [p.fast_matrices() for p in plants]
    PAf = np.array([m[0] for m in mats])
    PBf = np.array([m[1] for m in mats])
    PC = np.array([p.C for p in plants])
    PKC = np.array([p.kc for p in plants])
    n = PAf.shape[1]
    X_rows = 1e-4 * rng.standard_normal((n, nb))
    X_cols = X_rows.copy()
    YFB_r, YM_r = 1e-4 * rng.standard_normal(nb), 1e-4 * rng.standard_normal(nb)
    YFB_c, YM_c = YFB_r.copy(), YM_r.copy()
    rows = BeamFastPlant(PAf, PBf, PC, PKC, delay, N_FAST)
    cols = [BeamFastPlant(PAf[b], PBf[b], PC[b], float(PKC[b]), delay, N_FAST) for b in range(nb)]
    for _ in range(40):
        U = 0.2 * rng.standard_normal(nb)
        W = rng.standard_normal((N_FAST, nb))
        beam_fast_soa_rows(rows, 1e-6, X_rows, (YFB_r, YM_r), U, W)
        for b in range(nb):
            beam_fast_soa(cols[b], 1e-6, X_cols, (YFB_c, YM_c), U, W, b, b + 1)
        np.testing.assert_array_equal(X_rows, X_cols)
        np.testing.assert_array_equal(YM_r, YM_c)
        np.testing.assert_array_equal(YFB_r, YFB_c)
    assert np.std(YM_r) > 1e-6  # a real response, above the sensor noise


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"delay": 2}, "delay"), ({"delay": 0.5}, "delay"), ({"kc": np.nan}, "kc"),
    ({"f1": -1.0}, "frequency"), ({"zeta2": 0.0}, "damping"), ({"r1": 0.0}, "residue"),
    ({"sensor_noise": -1e-6}, "sensor_noise"), ({"fs_sensor": 0.0}, "fs_sensor"),
])
def test_bad_plant_parameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        beam(**kwargs)


def test_simulate_beam_bad_input_raises():
    p = beam()
    u = np.zeros((2, 10))
    with pytest.raises(ValueError, match="rng or noise"):
        simulate_beam(p, u, 512.0)
    with pytest.raises(ValueError, match="noise must have shape"):
        simulate_beam(p, u, 512.0, noise=np.zeros((2, 80)))
    with pytest.raises(ValueError, match="either rng or noise"):
        simulate_beam(p, u, 512.0, rng=np.random.default_rng(0), noise=np.zeros((2, 81)))
    with pytest.raises(ValueError, match="finite"):
        simulate_beam(p, np.full(10, np.nan), 512.0, sigma=0.0)
    with pytest.raises(ValueError, match="agent rate"):
        simulate_beam(p, u, 1000.0, sigma=0.0)
    with pytest.raises(TypeError, match="BeamPlant"):
        simulate_beam(p.linear_part(), u, 512.0, sigma=0.0)
    with pytest.raises(ValueError, match="x0"):
        simulate_beam(p, u, 512.0, sigma=0.0, x0=np.zeros(3))


def test_simulate_beam_kc0_is_exact_zoh_at_agent_rate():
    """Eight exact 4096 Hz steps of the linear beam = one exact ZOH step at 512 Hz."""
    rng = np.random.default_rng(3)
    u = rng.normal(0, 0.02, (2, 3000))
    y, ym = simulate_beam(beam(kc=0.0), u, FS_AGENT, sigma=0.0)
    A, B, C = reference_ss()
    sysd = signal.cont2discrete((A, B[:, None], C[None], np.zeros((1, 1))), 1 / FS_AGENT,
                                method="zoh")
    for b in range(2):
        _, yd, _ = signal.dlsim((*sysd[:4], 1 / FS_AGENT), u[b])
        np.testing.assert_allclose(y[b], yd[:, 0], rtol=0, atol=1e-12 * np.std(yd))
    np.testing.assert_array_equal(y, ym)


@pytest.mark.parametrize("delay", [1, 0])
def test_simulate_beam_matches_numpy_loop(delay):
    rng = np.random.default_rng(4)
    T = 700
    u = 0.02 * np.sin(2 * np.pi * 2.0 * np.arange(T) / FS_AGENT) + rng.normal(0, 0.005, T)
    noise = rng.standard_normal((1, N_FAST * T + 1))
    p = beam(delay=delay)
    y, ym, (x_end, ym_prev, ym_end) = simulate_beam(p, u[None], FS_AGENT, noise=noise,
                                                    return_state=True)
    y_ref, ym_ref = reference_loop(u, noise[0], 2e9, delay, SIGMA)
    scale = np.std(y_ref)
    assert scale > 1e-4  # the cubic feedback is exercised (kc·y³ ≈ 0.1 V at the peaks)
    np.testing.assert_allclose(y[0], y_ref[:-1], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(ym[0], ym_ref[:-1], rtol=0, atol=1e-12 * scale)
    assert ym_end[0] == pytest.approx(ym_ref[-1], rel=0, abs=1e-12 * scale)
    assert x_end.shape == (1, 4) and ym_prev.shape == (1,)
    # the rng path draws the same shape of noise
    y2, _ = simulate_beam(p, u, FS_AGENT, rng=np.random.default_rng(9))
    assert y2.shape == (T,) and np.all(np.isfinite(y2))


def test_digital_spring_close_to_continuous_lure_at_low_amplitude():
    """At 4096 Hz the sampled, delayed spring is close to the continuous y³ spring."""
    from fblin_gym.systems import simulate

    p = beam()
    t = np.arange(2048) / FS_AGENT
    u = 0.02 * np.sin(2 * np.pi * 2.0 * t)
    y, _ = simulate_beam(p, u, FS_AGENT, sigma=0.0)
    y_c = simulate(p.continuous_lure(), u, 1 / FS_AGENT, n_sub=64)
    ylin = simulate(p.linear_part(), u, 1 / FS_AGENT, n_sub=64)
    err = np.std(y[512:] - y_c[512:]) / np.std(y[512:])
    assert err < 0.02                               # sampled ≈ continuous spring
    assert np.std(y[512:] - ylin[512:]) / np.std(y[512:]) > 0.5    # the spring matters


# ------------------------------------------------------------------ environments
def test_env_spec_rates_and_defaults():
    for eid in ("fblin_gym/Beam-v0", "fblin_gym/BeamIdeal-v0"):
        s = env_spec(eid)
        assert isinstance(s.plant, BeamPlant)
        assert s.dt == 1 / 512 and s.np_max == 5
        assert (s.u_max, s.y_max, s.y_scale) == (2.0, 5e-3, 2e-4)
        t = s.task
        assert (t.fs_outer, t.n_points, t.rms, t.f_max, t.n_f) == (102.4, 3280, 0.015, None, 4)
        assert (t.sine_amplitude, t.sine_frequency) == (0.02, 2.0)
    assert env_spec("fblin_gym/Beam-v0").noise_std == 1e-6
    assert env_spec("fblin_gym/BeamIdeal-v0").noise_std == 0.0
    with pytest.raises(ValueError, match="agent rate"):
        gym.make("fblin_gym/Beam-v0", dt=1 / 600)


def test_env_kc0_equals_exact_zoh_target():
    """kc = 0: y_true is the ZOH response at 512 Hz of the linear part; with u = v it is the
    target y_ref itself (reward 0), and sensor noise does not reach the plant."""
    v, _ = outer_multisine(200, 1, 5, 1)
    T = v.shape[1] * NP_MAX
    A, B, C = reference_ss()
    Ad, Bd, Cd, Dd, _ = signal.cont2discrete((A, B[:, None], C[None], np.zeros((1, 1))),
                                             1 / FS_AGENT, method="zoh")
    sysd = (Ad, Bd, Cd, Dd, 1 / FS_AGENT)
    v_held = np.repeat(v[0], NP_MAX)
    _, y_target, _ = signal.dlsim(sysd, v_held)
    scale = np.std(y_target)
    rng = np.random.default_rng(6)
    for u in (v_held, v_held + rng.normal(0, 0.01, T)):
        env = gym.make("fblin_gym/Beam-v0", plant=beam(kc=0.0)).unwrapped
        env.reset(seed=1, options={"task": v[0]})
        rec = []
        for ut in u:
            _, r, _, _, info = env.step(np.array([ut]))
            rec.append((info["y_true"], info["y_ref"], r, info["y_meas"]))
        rec = np.array(rec)
        _, y_u, _ = signal.dlsim(sysd, u)
        np.testing.assert_allclose(rec[:-1, 0], y_u[1:, 0], rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(rec[:-1, 1], y_target[1:, 0], rtol=0, atol=1e-12 * scale)
        assert abs(np.std(rec[:, 3] - rec[:, 0]) / SIGMA - 1) < 0.1
        if u is v_held:
            assert np.max(np.abs(rec[:, 2])) < 1e-20          # u = v tracks exactly
    assert np.max(np.abs(rec[:, 2])) > 0.01                    # u ≠ v is penalised


@pytest.mark.parametrize("delay", [1, 0])
def test_env_equals_numpy_loop_with_same_noise(delay):
    """kc = 2e9: the environment is the 4096 Hz loop u_act(j) = u − kc·y_meas(j−1)³ fed
    the environment's own noise draws (1200 agent samples: two noise-buffer refills)."""
    v, _ = outer_multisine(240, 1, 8, 1)
    T = v.shape[1] * NP_MAX
    u = np.repeat(v[0], NP_MAX) + np.random.default_rng(2).normal(0, 0.005, T)
    env = gym.make("fblin_gym/Beam-v0", plant=beam(delay=delay)).unwrapped
    obs0, _ = env.reset(seed=21, options={"task": v[0]})
    rec = []
    for t in range(T):
        _, _, term, trunc, info = env.step(np.array([u[t]]))
        rec.append((info["y_true"], info["y_meas"]))
        assert not term
    rec = np.array(rec)
    assert trunc
    y_ref, ym_ref = reference_loop(u, env_noise_stream(21, T), 2e9, delay, SIGMA)
    scale = np.std(y_ref)
    assert obs0[0] == pytest.approx(ym_ref[0], abs=1e-15)
    np.testing.assert_allclose(rec[:, 0], y_ref[1:], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(rec[:, 1], ym_ref[1:], rtol=0, atol=1e-12 * scale)


def test_ideal_observes_modal_state_noiselessly():
    env = gym.make("fblin_gym/BeamIdeal-v0", n_points=100).unwrapped
    obs, _ = env.reset(seed=0)
    lay = env.observation_layout
    assert lay["x_true"] == slice(9, 13)
    for _ in range(40):
        obs, _, _, _, info = env.step(obs[lay["v"]] + 0.05)
    x = obs[lay["x_true"]]
    np.testing.assert_array_equal(x, env.state)
    assert obs[lay["y_meas"]][0] == info["y_true"] == info["y_meas"]
    assert info["y_true"] == pytest.approx(x[0] + x[2], rel=1e-15)  # y = q₁ + q₂


def test_vector_equals_single_across_autoreset_and_refill():
    """Open-loop-like actions keep the beams in range for several episodes, crossing the
    NEXT_STEP autoreset and noise refills (the contract test's random actions make the
    beam leave its safe range early)."""
    n_envs, T, opts = 3, 1300, {"n_points": 100}
    rng = np.random.default_rng(5)
    noise = rng.normal(0, 0.003, (T, n_envs, 1))
    venv = make_vec("fblin_gym/Beam-v0", n_envs)
    obs_v, _ = venv.reset(seed=30, options=opts)
    lay = venv.unwrapped.observation_layout
    vrec = [np.c_[obs_v, np.zeros(n_envs)]]
    for t in range(T):
        obs_v, r, term, _, _ = venv.step(obs_v[:, lay["v"]] + noise[t])
        vrec.append(np.c_[obs_v, r])
        assert not term.any()
    vrec = np.array(vrec)
    for j in range(n_envs):
        env = gym.make("fblin_gym/Beam-v0").unwrapped
        obs, _ = env.reset(seed=30 + j, options=opts)
        rec = [np.r_[obs, 0.0]]
        done = False
        for t in range(T):
            if done:
                obs, _ = env.reset(options=opts)  # NEXT_STEP: this step only resets
                r, done = 0.0, False
            else:
                obs, r, term, trunc, _ = env.step(obs[lay["v"]] + noise[t, j])
                done = term or trunc
            rec.append(np.r_[obs, r])
        assert np.array_equal(np.array(rec), vrec[:, j])


def test_pickle_roundtrip_continues_identically():
    env = gym.make("fblin_gym/Beam-v0", n_points=200)
    obs, _ = env.reset(seed=3)
    for _ in range(50):
        obs, *_ = env.step(obs[2:3])
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(600):  # crosses a noise refill
        a = env.step(np.array([0.01]))
        b = clone.step(np.array([0.01]))
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]


# --------------------------------------------------------- open-loop distortion analysis
def _open_loop(env_id, R, P, n_points, seed, **kwargs):
    venv = make_vec(env_id, R, n_points=n_points, n_periods=P, **kwargs)
    ro = rollout(OpenLoopAgent(venv.unwrapped.observation_layout), venv, seed=seed)
    lines = venv.unwrapped.task_lines[0].at_rate(FS_AGENT)
    N = lines.n_points
    a = distortion_analysis(ro.v.reshape(R, P, N), ro.y_meas.reshape(R, P, N), lines)
    return ro, a, N


def _check_figure_4_4(ro, a, N):
    assert not ro.terminated.any() and ro.n_clipped.sum() == 0
    rms = np.std(ro.y_true[:, N:])
    assert 1.0e-4 < rms < 1.4e-4                                    # SPEC: ≈ 1.2e-4 m
    s = summarise(a, (0.0, 15.0))
    rb = summarise(a, (2.0, 6.0))                                   # rigid-body resonance
    assert -10.0 < s.d_odd < -2.0 and -10.0 < rb.d_odd < -2.0       # thesis: < 10 dB below
    assert s.dnr_odd > 40.0
    assert s.d_even < -40.0 and abs(s.dnr_even) < 6.0               # even lines: noise only
    # y_scale: the open loop scores ≈ −1 per step
    assert -1.3 < ro.reward[:, N:].mean() < -0.5
    return rms, s.d_odd, rb.d_odd


def test_open_loop_distortion_figure_4_4_reduced():
    """Figure 4.4 (reduced protocol: 10 s periods, R = 3, P = 3): at 0.015 V RMS the odd
    distortions are within 10 dB of the output; without the spring they are at the floor."""
    ro, a, N = _open_loop("fblin_gym/Beam-v0", 3, 3, 1024, 0)
    _check_figure_4_4(ro, a, N)
    _, a0, _ = _open_loop("fblin_gym/Beam-v0", 3, 3, 1024, 0, plant=beam(kc=0.0))
    s0 = summarise(a0, (0.0, 15.0))
    assert s0.d_odd < -50.0 and abs(s0.dnr_odd) < 3.0


@pytest.mark.slow
def test_open_loop_distortion_figure_4_4_thesis_protocol():
    """Thesis protocol: 5 realisations × 4 periods of 3280 points at 102.4 Hz."""
    ro, a, N = _open_loop("fblin_gym/Beam-v0", 5, 4, 3280, 0)
    rms, d_odd, d_rb = _check_figure_4_4(ro, a, N)
    assert 1.1e-4 < rms < 1.3e-4
    assert -8.0 < d_odd < -4.0 and -8.0 < d_rb < -4.0               # measured −6.0, −5.9 dB


def _band_db(a, expected, band):
    f = a.freqs
    m = (f > band[0]) & (f <= band[1])
    return 10 * np.log10(a.noise_y[m].mean() / expected)


def test_noise_floor_flat_unless_shaped_by_the_feedback_loop():
    """In simulation the noise estimate is unbiased: the input v is noiseless.

    The output noise is not white everywhere, for a physical reason: the sensor reading is
    fed back through the cubic spring, so the noise at the measured output is
    ``σ n + δy``, with ``δy`` the loop's response to the injected ``−3 kc y² σ n`` (a linear
    periodically time-varying filter of the noise about the periodic orbit).  Hence:

    * without the spring (kc = 0) the floor is flat, σ²/(N·P') per bin, at every line —
      including both resonances;
    * with the spring it is flat where the loop gain 3 kc y²·|G| is small (above 12 Hz,
      the flexible mode included), and it rises around the stiffened rigid-body resonance
      (4–8 Hz).  There it equals the first-order prediction, the noise draws of the
      environment propagated through the loop linearised about the noiseless orbit, to
      0.1 dB: the rise is the noise entering the loop, not an estimation bias.
      (Only 1/8 of the 4096 Hz sensor noise lies in the loop band; the rest aliases
      flat into the 512 Hz record, which is why the rise is moderate.)
    """
    R, P, n_points, seed = 3, 3, 1024, 40
    V, lines = outer_multisine(n_points, R, 7, P)
    N, T = lines.n_points, V.shape[1] * NP_MAX
    expected = SIGMA**2 / (N * (P - 1))
    records = {}
    for kc in (0.0, 2e9):
        venv = make_vec("fblin_gym/Beam-v0", R, plant=beam(kc=kc))
        ro = rollout(OpenLoopAgent(venv.unwrapped.observation_layout), venv, seed=seed,
                     options={"task": V})
        records[kc] = distortion_analysis(ro.v.reshape(R, P, N),
                                          ro.y_meas.reshape(R, P, N), lines)
    flat_bands = [(1, 8), (30, 45), (45, 256)]
    for band in flat_bands:
        assert abs(_band_db(records[0.0], expected, band)) < 1.0, band
    a = records[2e9]
    for band in [(12, 30), (30, 45), (45, 256)]:
        assert abs(_band_db(a, expected, band)) < 1.0, band

    # first-order model of the noise through the loop, same draws as the environment
    p = beam()
    u_fast = np.repeat(V, NP_MAX * N_FAST, axis=1)
    y0, _ = simulate_beam(p, np.c_[u_fast, u_fast[:, -N_FAST:]], FS, sigma=0.0)
    Af, Bf = p.fast_matrices()
    w = np.stack([env_noise_stream(seed + j, T) for j in range(R)])      # (R, 8T + 1)
    K = 3 * p.kc * np.c_[y0[:, :1], y0[:, :-1]] ** 2                     # 3 kc y0(j−1)²
    dx = np.zeros((4, R))
    e = np.empty_like(w)
    dym_prev = SIGMA * w[:, 0]
    for j in range(w.shape[1]):
        dym = p.C @ dx + SIGMA * w[:, j]
        e[:, j] = dym
        dx = Af @ dx - np.outer(Bf, K[:, j] * (dym if j == 0 else dym_prev))
        dym_prev = dym
    e_agent = e[:, N_FAST::N_FAST][:, :T]            # noise of y_meas(t+1), as recorded
    pred = distortion_analysis(V.repeat(NP_MAX, axis=1).reshape(R, P, N),
                               e_agent.reshape(R, P, N), lines)
    for band in [(0, 2), (2, 4), (4, 6), (6, 8), (8, 12)]:
        assert abs(_band_db(a, expected, band) - _band_db(pred, expected, band)) < 0.1, band
    assert _band_db(a, expected, (4, 8)) > 3.0       # the loop-shaped rise is real
