"""BeamDelay-v0: the input delay and the third mode against independent truth, and the
environment's determinism and single/vector equality."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy import signal

import fblin_gym  # noqa: F401  (registers the tasks)
from fblin_gym.envs import env_spec
from fblin_gym.systems.input_delay import InputDelayPlant, beam_delay, simulate_beam_delay

ID = "fblin_gym/BeamDelay-v0"


def _modal_tf(modes):
    """``Σ r/(s² + 2ζωs + ω²)`` as one (num, den) polynomial pair (closed form)."""
    num, den = np.zeros(1), np.ones(1)
    for f, z, r in modes:
        w = 2 * np.pi * f
        d_i = np.array([1.0, 2 * z * w, w * w])
        num = np.polyadd(np.polymul(num, d_i), np.polymul([r], den))
        den = np.polymul(den, d_i)
    return num, den


def _modal_frf(modes, f):
    s = 2j * np.pi * np.asarray(f)
    return sum(r / (s * s + 2 * z * (2 * np.pi * fm) * s + (2 * np.pi * fm) ** 2)
               for fm, z, r in modes)


def _run(env, actions):
    """Step ``env`` with ``actions`` (None: open loop, u = v); info and observations."""
    obs, _ = env.reset(seed=3)
    lay = env.unwrapped.observation_layout
    out = {"y_true": [], "y_meas": [], "y_ref": [], "u": [], "obs": [], "rew": []}
    for t in range(len(actions) if actions is not None else 10**9):
        u = obs[lay["v"]] if actions is None else np.array([actions[t]])
        obs, rew, term, trunc, info = env.step(u)
        for k in ("y_true", "y_meas", "y_ref", "u"):
            out[k].append(info[k])
        out["obs"].append(obs)
        out["rew"].append(rew)
        if term or trunc:
            break
    return {k: np.array(v) for k, v in out.items()}


def test_spec_is_beam_v0_with_the_delayed_three_mode_plant():
    s, beam = env_spec(ID), env_spec("fblin_gym/Beam-v0")
    assert s.track == "frontier" and isinstance(s.plant, InputDelayPlant)
    assert s.plant.input_delay == 1 and s.plant.order == 7 and s.plant.beam.order == 6
    assert s.plant.beam.modes[:2] == beam.plant.modes and s.plant.beam.modes[2][0] == 46.4
    assert (s.dt, s.np_max, s.noise_std, s.u_max, s.task) == (
        beam.dt, beam.np_max, beam.noise_std, beam.u_max, beam.task)
    assert dict(s.protocols) == dict(beam.protocols) and s.tuning == beam.tuning
    p = s.ident_protocol()
    assert p.order == 4 and tuple(p.basis.labels) == ("y^3",) and p.rms == beam.ident["thesis"].rms


def test_input_delay_is_checked():
    with pytest.raises(ValueError, match="input_delay"):
        beam_delay(input_delay=-1)
    with pytest.raises(ValueError, match="input_delay"):
        gym.make(ID, input_delay=65)
    with pytest.raises(TypeError, match="input_delay"):
        beam_delay(input_delay=1.5)


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
@pytest.mark.parametrize("d", [1, 3])
def test_a_step_appears_d_samples_later_as_the_delayed_discrete_system(d):
    """Linear beam (kc = 0), no noise: y_true against scipy's ZOH of the closed-form modal
    transfer function, driven by the step delayed by d samples (dlsim)."""
    env = gym.make(ID, kc=0.0, noise_std=0.0, input_delay=d, n_points=40)
    spec = env.unwrapped.task_spec
    n = 150
    u = np.full(n, 0.1)
    y = _run(env, u)["y_true"]  # y(t+1), the response to u(0 … t)
    assert np.all(y[:d] == 0.0) and abs(y[d]) > 0.0  # nothing reaches the beam before t = d
    sysd = signal.cont2discrete(_modal_tf(spec.plant.beam.modes), spec.dt, method="zoh")
    ud = np.concatenate([np.zeros(d), u])  # u(t − d)
    _, yd = signal.dlsim((sysd[0].ravel(), sysd[1], sysd[2]), ud, t=np.arange(n + d) * spec.dt)
    # (the polynomial route of scipy is conditioned to ≈ 1e-9; one sample of delay more or
    # less changes y by 1e-2 of its maximum)
    np.testing.assert_allclose(y, yd[1: n + 1, 0], rtol=0, atol=1e-8 * np.max(np.abs(y)))


def test_target_is_the_delayed_linear_part():
    """kc = 0, no noise, open loop: the plant is its own linear part (with its delay), so
    y_true equals the target y_ref."""
    env = gym.make(ID, kc=0.0, noise_std=0.0, n_points=200)
    r = _run(env, None)
    assert r["y_true"].size == 1000
    np.testing.assert_allclose(r["y_true"], r["y_ref"], rtol=0,
                               atol=1e-12 * np.max(np.abs(r["y_ref"])))
    assert np.max(np.abs(r["y_ref"])) > 1e-5


@pytest.mark.filterwarnings("ignore::scipy.signal.BadCoefficients")
def test_third_mode_frf_against_the_closed_form_modal_frf():
    spec = env_spec(ID)
    modes = spec.plant.beam.modes
    f = np.linspace(0.5, 51.0, 400)
    # the continuous linear part is the three-mode modal sum
    p = spec.plant.beam
    g = np.array([p.C @ np.linalg.solve(2j * np.pi * fk * np.eye(6) - p.A, p.B) for fk in f])
    np.testing.assert_allclose(g, _modal_frf(modes, f), rtol=1e-10)
    # the third mode matters in the excited band: against the two-mode beam it changes the
    # FRF at 46.4 Hz by a quarter (complex; 14° of phase, 0.3 dB of magnitude)
    f3 = modes[2][0]
    g3, g2 = _modal_frf(modes, [f3])[0], _modal_frf(modes[:2], [f3])[0]
    assert abs(g3 - g2) / abs(g2) > 0.2 and abs(np.angle(g3 / g2, deg=True)) > 10.0
    # empirical FRF of the environment (kc = 0, open loop on the multisine, a steady
    # period) against the ZOH of the closed form, with the delay and the record's advance
    env = gym.make(ID, kc=0.0, noise_std=0.0, n_points=820, n_periods=3)
    r = _run(env, None)
    N = 820 * spec.np_max
    U = np.fft.rfft(r["u"][-N:])
    Y = np.fft.rfft(r["y_true"][-N:])
    k = np.flatnonzero(np.abs(U) > 1e-2 * np.abs(U).max())
    fk = k / (N * spec.dt)
    num, den, _ = signal.cont2discrete(_modal_tf(modes), spec.dt, method="zoh")
    z = np.exp(2j * np.pi * fk * spec.dt)
    g_d = np.polyval(num.ravel(), z) / np.polyval(den, z) * z ** (1 - spec.plant.input_delay)
    np.testing.assert_allclose(Y[k] / U[k], g_d, rtol=1e-6)
    assert np.any(np.abs(fk - f3) < 1.0)  # lines around the third mode are excited


def test_environment_is_the_beam_on_delayed_commands_bitwise():
    """BeamDelay-v0 on actions u equals Beam-v0 with the same three-mode beam on u(t − 1),
    noise included (same seed), across a noise refill."""
    spec = env_spec(ID)
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.05, 0.05, 700)
    a = _run(gym.make(ID, n_points=150), u)
    b = _run(gym.make("fblin_gym/Beam-v0", plant=spec.plant.beam, n_points=150),
             np.concatenate([[0.0], u[:-1]]))
    assert a["y_true"].size == 700
    np.testing.assert_array_equal(a["y_true"], b["y_true"])
    np.testing.assert_array_equal(a["y_meas"], b["y_meas"])
    # simulate_beam_delay (noiseless) is the environment's y_true, bitwise
    c = _run(gym.make(ID, n_points=150, noise_std=0.0), u)
    y, _ = simulate_beam_delay(spec.plant, u, 1.0 / spec.dt, sigma=0.0)
    np.testing.assert_array_equal(y[1:], c["y_true"][:-1])


def test_single_and_vector_envs_agree_bitwise_and_are_deterministic():
    n_env, steps = 3, 560  # 4 episodes of 140 steps with autoreset; a noise refill at 512
    venv = gym.make_vec(ID, num_envs=n_env, vectorization_mode="vector_entry_point",
                        n_points=28)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-0.3, 0.3, (steps, n_env))
    obs_v, _ = venv.reset(seed=10)
    lay = venv.unwrapped.observation_layout
    vo, vr = [obs_v], []
    for t in range(steps):
        obs_v, rew, term, trunc, _ = venv.step((acts[t] + obs_v[:, lay["v"].start])[:, None])
        vo.append(obs_v)
        vr.append(rew)
    vo, vr = np.array(vo), np.array(vr)
    for j in range(n_env):
        for _ in range(2):  # twice: deterministic
            env = gym.make(ID, n_points=28)
            obs, _ = env.reset(seed=10 + j)
            np.testing.assert_array_equal(obs, vo[0, j])
            done = False
            for t in range(steps):
                if done:  # the vector env's NEXT_STEP autoreset
                    obs, _ = env.reset()
                    done = False
                else:
                    obs, rew, term, trunc, _ = env.step(
                        np.array([acts[t, j] + obs[lay["v"].start]]))
                    assert rew == vr[t, j]
                    done = term or trunc
                np.testing.assert_array_equal(obs, vo[t + 1, j])
