"""Frontier plants outside the PNLSS model class: kernels against independent integration,
physical invariants, and deterministic environments."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import fblin_gym  # noqa: F401  (registers the tasks)
from fblin_gym.envs import env_spec
from fblin_gym.systems import BacklashPlant, duffing, play_operator, zoh
from fblin_gym.systems.backlash import simulate_backlash
from fblin_gym.systems.bouc_wen import BoucWenPlant, bouc_wen, simulate_bouc_wen
from fblin_gym.systems.deadzone import simulate_dead_zone

HYST = "fblin_gym/DuffingHysteretic-v0"


def _bw_rhs(p: BoucWenPlant, u: float):
    def f(_t, x):
        y, v, z = x
        force = (u - p.c * v - p.alpha * p.k * y - (1 - p.alpha) * p.k * z - p.kq * y ** 2
                 - p.kc * y ** 3)
        dz = (p.A_bw * v - p.beta * abs(v) * abs(z) ** (p.n - 1) * z
              - p.gamma * v * abs(z) ** p.n)
        return [v, force / p.m, dz]
    return f


def _ivp_zoh(rhs_of_u, u, dt, x0):
    """Reference: solve_ivp (DOP853, rtol 1e-10) restarted at every held input sample."""
    x = np.array(x0, dtype=float)
    ys = np.empty(len(u))
    for k, uk in enumerate(u):
        ys[k] = x[0]
        sol = solve_ivp(rhs_of_u(uk), (0.0, dt), x, method="DOP853", rtol=1e-10, atol=1e-14)
        x = sol.y[:, -1]
    return ys, x


def _task_input(n=3000, seed=0):
    spec = env_spec(HYST)
    env = gym.make(HYST, n_points=n // spec.np_max).unwrapped
    env.reset(seed=seed)
    return np.repeat(env.task_signal, spec.np_max)[:n]


def test_bouc_wen_kernel_matches_solve_ivp():
    spec = env_spec(HYST)
    p = spec.plant
    u = _task_input()
    y, x_end = simulate_bouc_wen(p, u, spec.dt, n_sub=spec.substeps(), return_state=True)
    y_ref, x_ref = _ivp_zoh(lambda uk: _bw_rhs(p, uk), u, spec.dt, [0.0, 0.0, 0.0])
    scale = np.sqrt(np.mean(y_ref ** 2))
    assert scale > 1e-4  # the task's amplitude, where the loops open (z_max = 0.5 mm)
    # RK4 at the task's substeps; |ẏ| and |z| make the right-hand side non-smooth, which
    # costs RK4 an order locally: measured 1.6e-6 of the RMS, bound 2e-5
    assert np.max(np.abs(y - y_ref)) <= 2e-5 * scale
    zscale = np.max(np.abs(x_ref[2])) + p.z_max
    assert abs(x_end[2] - x_ref[2]) <= 1e-4 * zscale


def test_bouc_wen_z_stays_bounded_and_hysteresis_matters():
    p = bouc_wen()
    assert p.z_max == pytest.approx(5e-4)
    u = 0.6 * np.sin(2 * np.pi * 3.0 * np.arange(4000) * 1e-3)
    _, X = _states(p, u, 1e-3)
    assert np.max(np.abs(X[:, 2])) <= p.z_max * (1 + 1e-9)
    assert np.max(np.abs(X[:, 0])) > 2 * p.z_max  # the spring yields at this amplitude


def _states(p, u, dt):
    X = np.zeros((len(u) + 1, 3))
    x = np.zeros(3)
    for k, uk in enumerate(u):
        _, x = simulate_bouc_wen(p, [uk], dt, x0=x, n_sub=p.substeps(dt), return_state=True)
        X[k + 1] = x
    return u, X


def test_hysteresis_loop_dissipates_energy_per_cycle():
    """Loop area ∮ F_hys dy > 0 over a steady cycle, and the input's work balances the losses."""
    p = bouc_wen()
    dt, f, n_cycles = 2.5e-4, 2.0, 12
    n_cyc = round(1 / (f * dt))
    u = 0.5 * np.sin(2 * np.pi * f * np.arange(n_cycles * n_cyc) * dt)
    _, X = _states(p, u, dt)
    last = slice((n_cycles - 1) * n_cyc, n_cycles * n_cyc + 1)  # the last cycle
    y, v, z = X[last, 0], X[last, 1], X[last, 2]
    amp = np.max(np.abs(y))
    # near-steady (the offset of z left by the start-up decays slowly): measured 1e-3, 4e-3
    assert abs(y[-1] - y[0]) < 1e-2 * amp and abs(z[-1] - z[0]) < 1e-2 * p.z_max
    dy = np.diff(y)
    mid = lambda a: 0.5 * (a[1:] + a[:-1])  # noqa: E731
    w_hys = np.sum(mid((1 - p.alpha) * p.k * z) * dy)
    w_visc = np.sum(mid(p.c * v) * dy)
    w_in = np.sum(u[last.start:] * dy)  # the input is held over each sample
    assert amp > 2 * p.z_max  # the spring yields
    assert w_hys > 0.0
    # the loop is significant: more than the viscous loss at this amplitude
    assert w_hys > w_visc > 0.0
    # energy balance over the cycle (kinetic and elastic energy change included):
    # trapezoidal sums, 1 % bound
    def stored(i):
        yi = y[i]
        return (0.5 * p.m * v[i] ** 2 + 0.5 * p.alpha * p.k * yi ** 2 + p.kq * yi ** 3 / 3
                + p.kc * yi ** 4 / 4)
    assert w_in == pytest.approx(stored(-1) - stored(0) + w_hys + w_visc, rel=0.01)


def test_bouc_wen_small_amplitude_is_the_target():
    """Far below z_max the plant is its linear part (the target)."""
    spec = env_spec(HYST)
    p = spec.plant
    u = _task_input() * 1e-5  # ~1 nm: |z| ≪ z_max, cubic terms negligible
    y = simulate_bouc_wen(p, u, spec.dt, n_sub=spec.substeps())
    Ad, Bd, C = spec.target()
    x = np.zeros(3)
    y_lin = np.empty(len(u))
    for k, uk in enumerate(u):
        y_lin[k] = C @ x
        x = Ad @ x + Bd * uk
    # the loops shrink in proportion to |z|/z_max (n = 1): measured 2.3e-5 here
    assert np.max(np.abs(y - y_lin)) < 1e-4 * np.max(np.abs(y_lin))
    # and its linear part is the Duffing target from rest
    Ad2, Bd2 = zoh(*(lambda s: (s.A, s.B))(p.continuous_lure()), spec.dt)
    x2 = np.zeros(2)
    for uk in u[:500]:
        x2 = Ad2 @ x2 + Bd2 * uk
    x3 = np.zeros(3)
    for uk in u[:500]:
        x3 = Ad @ x3 + Bd * uk
    assert x3[0] == pytest.approx(x2[0], rel=1e-9, abs=1e-18)


def test_hysteretic_env_is_deterministic_and_steps_as_the_kernel():
    spec = env_spec(HYST)
    assert spec.track == "frontier"
    runs = []
    for _ in range(2):
        env = gym.make(HYST, n_points=60).unwrapped
        obs, _ = env.reset(seed=7)
        u = np.repeat(env.task_signal, spec.np_max) * 1.5
        out = [obs]
        for x in u:
            o, r, _, _, info = env.step(np.array([x]))
            out.append(np.concatenate([o, [r, info["y_true"], info["y_meas"]]]))
        runs.append(np.concatenate(out))
    assert np.array_equal(runs[0], runs[1])  # same seed → same bits
    env = gym.make(HYST, n_points=60).unwrapped
    env.reset(seed=7)
    ys = [env.step(np.array([x]))[4]["y_true"] for x in u]
    y_sim = simulate_bouc_wen(spec.plant, u, spec.dt, n_sub=spec.substeps())
    assert np.array_equal(ys[:-1], y_sim[1:])
    ym7 = _meas(env, 7, u[:50])
    assert np.array_equal(ym7, _meas(env, 7, u[:50]))
    assert not np.array_equal(ym7, _meas(env, 8, u[:50]))  # the seed reaches the noise


def _meas(env, seed, u):
    env.reset(seed=seed)
    return [env.step(np.array([x]))[4]["y_meas"] for x in u]


def test_hysteretic_family_keywords_and_bad_parameters():
    env = gym.make(HYST, alpha=0.8).unwrapped
    assert env.task_spec.plant.alpha == 0.8
    with pytest.raises(ValueError, match="alpha"):
        bouc_wen(alpha=1.5)
    with pytest.raises(ValueError, match="beta >= gamma"):
        bouc_wen(beta=100.0, gamma=500.0)
    with pytest.raises(ValueError, match="track"):
        env_spec(HYST).replace(track="bogus")


DZ = "fblin_gym/DuffingDeadzone-v0"


def test_dead_zone_plant_matches_solve_ivp_on_the_dead_zoned_input():
    spec = env_spec(DZ)
    p = spec.plant
    w = p.width
    u = _task_input()
    env = gym.make(DZ, n_points=len(u) // spec.np_max).unwrapped
    env.reset(seed=0)
    y_env = np.array([env.step(np.array([x]))[4]["y_true"] for x in u])

    def rhs(uk):
        ua = np.sign(uk) * max(abs(uk) - w, 0.0)  # the dead zone on the held input

        def f(_t, x):  # m ÿ + c ẏ + k y + kq y² + kc y³ = u_act (Table 3.1)
            y, v = x
            return [v, ua - 1.0 * v - 500.0 * y - 5e4 * y ** 2 - 1e8 * y ** 3]
        return f

    # the kernel maps the command, then runs the Lur'e RK4: bitwise simulate() of the map
    assert np.array_equal(y_env[:-1], simulate_dead_zone(p, u, spec.dt,
                                                         n_sub=spec.substeps())[1:])
    y_ref, _ = _ivp_zoh(rhs, u, spec.dt, [0.0, 0.0])
    scale = np.sqrt(np.mean(y_ref ** 2))
    # the environment's y_true at t is the output after sample t: compare y_ref[1:]
    assert np.max(np.abs(y_env[:-1] - y_ref[1:])) <= 1e-7 * scale
    # the dead zone matters: the plant without it is far off
    y_free, _ = _ivp_zoh(lambda uk: rhs(uk + np.sign(uk) * w), u, spec.dt, [0.0, 0.0])
    assert np.max(np.abs(y_free - y_ref)) > 0.1 * scale


def test_dead_zone_width_against_the_task_input():
    spec = env_spec(DZ)
    u = _task_input(4000)
    w = spec.plant.width
    assert w == 0.05
    # the width is ≈ 0.4 of the task's input RMS (0.12 N): about a third of the commands
    # of the open loop fall inside it
    assert np.std(u) == pytest.approx(0.12, rel=0.05)
    assert 0.25 < np.mean(np.abs(u) < w) < 0.4


def test_dead_zone_env_is_deterministic_and_observes_the_command():
    spec = env_spec(DZ)
    assert spec.track == "frontier" and spec.plant.exact_lure is False
    env = gym.make(DZ, n_points=40).unwrapped
    env.reset(seed=3)  # the task signal exists after a reset
    u = np.repeat(env.task_signal, spec.np_max) * 0.3  # mostly inside the dead zone
    assert len(u) > 0 and np.any(np.abs(u) > spec.plant.width)  # some force gets through
    a = _meas(env, 3, u)
    assert np.array_equal(a, _meas(env, 3, u))
    assert not np.array_equal(a, _meas(env, 4, u))  # another seed, other noise
    env.reset(seed=3)
    info = env.step(np.array([0.04]))[4]
    assert info["u"] == 0.04 and info["y_true"] == 0.0  # commanded, not actuated
    assert gym.make(DZ, width=0.1).unwrapped.task_spec.plant.width == 0.1
    with pytest.raises(ValueError, match="width"):
        gym.make(DZ, width=-1.0)


BL = "fblin_gym/DuffingBacklash-v0"


def _play_numpy(u, b, v=0.0):
    """The play operator written out: the force moves only when the command pushes it."""
    out = np.empty(len(u))
    for k, uk in enumerate(u):
        if uk - b > v:
            v = uk - b
        elif uk + b < v:
            v = uk + b
        out[k] = v
    return out


def test_play_operator_closed_form_properties():
    b = 0.05
    rng = np.random.default_rng(0)
    u = np.cumsum(rng.normal(0.0, 0.02, 3000))
    ua = play_operator(u, b)
    assert np.array_equal(ua, _play_numpy(u, b))
    assert np.all(ua >= u - b) and np.all(ua <= u + b)
    # it moves only at the edge of the gap: where it changes, it is u − b or u + b
    moved = np.flatnonzero(np.diff(ua) != 0) + 1
    assert np.all((ua[moved] == u[moved] - b) | (ua[moved] == u[moved] + b))
    # a rising ramp from rest: 0 until the command has crossed b, then u − b
    ramp = np.linspace(0.0, 0.3, 301)
    r = play_operator(ramp, b)
    inside, past = ramp < b - 1e-9, ramp > b + 1e-9  # (the sample at the edge left out)
    assert np.all(r[inside] == 0.0)
    np.testing.assert_allclose(r[past], ramp[past] - b, rtol=0, atol=1e-15)
    # a reversal by less than 2b transmits nothing; past 2b it follows u + b
    down = 0.3 - np.linspace(0.0, 0.2, 201)
    d = play_operator(down, b, u0=r[-1])
    back = 0.3 - down
    inside, past = back < 2 * b - 1e-9, back > 2 * b + 1e-9
    assert np.all(d[inside] == r[-1])
    np.testing.assert_allclose(d[past], down[past] + b, rtol=0, atol=1e-15)
    # zero width transmits the command; rows are independent plants
    assert np.array_equal(play_operator(u, 0.0), u)
    two = play_operator(np.stack([u, -u]), b)
    assert np.array_equal(two[1], _play_numpy(-u, b))
    with pytest.raises(ValueError, match="width"):
        play_operator(u, -0.1)


def test_backlash_plant_matches_solve_ivp_on_the_played_input():
    spec = env_spec(BL)
    p = spec.plant
    b = p.width
    u = _task_input()
    env = gym.make(BL, n_points=len(u) // spec.np_max).unwrapped
    env.reset(seed=0)
    steps = [env.step(np.array([x]))[4] for x in u]
    y_env = np.array([i["y_true"] for i in steps])
    assert [i["u"] for i in steps] == list(u)  # the agent sees its command
    ua = _play_numpy(u, b)
    # the force is the plant's last state; the kernel plays, then runs the Lur'e RK4:
    # bitwise simulate() on the played input
    assert env.state[-1] == ua[-1] and p.order == 3
    assert np.array_equal(y_env[:-1], simulate_backlash(p, u, spec.dt,
                                                        n_sub=spec.substeps())[1:])

    def rhs(uk):
        def f(_t, x):  # m ÿ + c ẏ + k y + kq y² + kc y³ = u_act (Table 3.1)
            y, v = x
            return [v, uk - 1.0 * v - 500.0 * y - 5e4 * y ** 2 - 1e8 * y ** 3]
        return f

    y_ref, _ = _ivp_zoh(rhs, ua, spec.dt, [0.0, 0.0])
    scale = np.sqrt(np.mean(y_ref ** 2))
    assert np.max(np.abs(y_env[:-1] - y_ref[1:])) <= 1e-7 * scale
    # the backlash matters: the plant on the command itself is far off
    y_free, _ = _ivp_zoh(rhs, u, spec.dt, [0.0, 0.0])
    assert np.max(np.abs(y_free - y_ref)) > 0.1 * scale


def test_backlash_width_against_the_task_input():
    spec = env_spec(BL)
    u = _task_input(4000)
    b = spec.plant.width
    assert b == 0.05 and spec.u_max == 1.0
    assert np.std(u) == pytest.approx(0.12, rel=0.05)
    # the force error u_act − u is ±b except while the gap is crossed (measured: 79 % of
    # the samples at the edge), as large as the dead zone's of the same width (RMS 0.046 N
    # against 0.045 N) ...
    err = _play_numpy(u, b) - u
    assert np.mean(np.abs(np.abs(err) - b) < 1e-12) > 0.7
    dz = np.where(u > b, u - b, np.where(u < -b, u + b, 0.0)) - u
    assert np.std(err) == pytest.approx(np.std(dz), rel=0.1)
    # ... but not a function of the command: near u = 0 it is +b or −b by the direction
    # the command came from (measured 33 % each)
    near = np.abs(u) < 0.02
    assert near.sum() > 200
    assert np.mean(err[near] > 0.9 * b) > 0.25 and np.mean(err[near] < -0.9 * b) > 0.25


def test_backlash_env_resets_its_force_and_rejects_bad_widths():
    spec = env_spec(BL)
    assert spec.track == "frontier" and spec.plant.exact_lure is False
    assert spec.tags == {"frontier", "realistic", "duffing", "backlash"}
    env = gym.make(BL, n_points=40).unwrapped
    env.reset(seed=3)
    u = np.repeat(env.task_signal, spec.np_max)
    assert len(u) == 400
    a = _meas(env, 3, u)
    assert env.state[2] != 0.0
    env.reset(seed=3)
    assert np.array_equal(env.state, np.zeros(3))  # the force resets with the plant
    assert np.array_equal(a, [env.step(np.array([x]))[4]["y_meas"] for x in u])
    env.reset(seed=3)
    info = env.step(np.array([0.04]))[4]
    assert info["u"] == 0.04 and env.state[2] == 0.0  # inside the gap: no force
    # a force given at the reset is the play's starting point
    env.reset(seed=3, options={"x0": [0.0, 0.0, 0.02]})
    env.step(np.array([0.04]))
    assert env.state[2] == 0.02
    # the target is the inner plant's linear part
    Ad, Bd, C = spec.target()
    Ad2, Bd2 = zoh(spec.plant.lure.A, spec.plant.lure.B, spec.dt)
    np.testing.assert_allclose(Ad[:2, :2], Ad2, rtol=1e-12)
    np.testing.assert_allclose(Bd[:2], Bd2, rtol=1e-12)
    assert Bd[2] == 0.0 and C[2] == 0.0
    assert gym.make(BL, width=0.1).unwrapped.task_spec.plant.width == 0.1
    with pytest.raises(ValueError, match="width"):
        gym.make(BL, width=-1.0)
    with pytest.raises(ValueError, match="width"):
        BacklashPlant(duffing(), -0.01)
    with pytest.raises(TypeError, match="lure"):
        BacklashPlant("duffing", 0.05)
