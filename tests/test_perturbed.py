"""Perturbed tasks (a plant drawn per reset and per sub-environment) and the robustness protocol."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fblin_gym
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.robustness import evaluate_robustness
from fblin_gym.systems import beam, duffing

PERTURBED = ("fblin_gym/DuffingPerturbed-v0", "fblin_gym/BeamPerturbed-v0")
NOMINAL = {"fblin_gym/DuffingPerturbed-v0": "fblin_gym/Duffing-v0",
           "fblin_gym/BeamPerturbed-v0": "fblin_gym/Beam-v0"}


@pytest.mark.parametrize("env_id", PERTURBED)
def test_gymnasium_and_sb3_env_checkers_pass(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check

    check_env(gym.make(env_id, n_points=50).unwrapped, skip_render_check=True)
    sb3_check(gym.make(env_id, n_points=50), warn=True)


@pytest.mark.parametrize("env_id", PERTURBED)
def test_same_seed_same_plant_and_rollout(env_id):
    runs = []
    for _ in range(2):
        env = gym.make(env_id, n_points=60)
        obs, info = env.reset(seed=11)
        traj = [obs]
        for t in range(300):
            obs, *_ = env.step(obs[2:3] * (1.0 + 0.1 * np.sin(t)))
            traj.append(obs)
        runs.append((info["plant_params"], np.array(traj)))
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    other = gym.make(env_id, n_points=60).reset(seed=12)[1]["plant_params"]
    assert other != runs[0][0]


@pytest.mark.parametrize("env_id", PERTURBED)
def test_draws_stay_in_the_stated_ranges(env_id):
    spec = fblin_gym.env_spec(env_id)
    venv = gym.make_vec(env_id, num_envs=64, vectorization_mode="vector_entry_point",
                        n_points=20)
    _, info = venv.reset(seed=0)
    for k, (lo, hi) in spec.perturbation.ranges.items():
        f = info["plant_params"][k] / spec.plant_params[k]
        assert np.all((f >= lo) & (f <= hi)), k
        assert np.ptp(f) > 0.5 * (hi - lo), k  # 64 uniform draws spread over the range
    for k in set(spec.plant_params) - set(spec.perturbation.ranges):
        assert np.all(info["plant_params"][k] == spec.plant_params[k])


@pytest.mark.parametrize("env_id", PERTURBED)
def test_vector_env_rows_are_the_single_envs_and_kernels_are_reused(env_id):
    venv = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point",
                        n_points=40)
    obs, info = venv.reset(seed=4)
    kernel = venv.unwrapped.sim._kernel
    singles = [gym.make(env_id, n_points=40) for _ in range(3)]
    sobs = [e.reset(seed=4 + j) for j, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack([o for o, _ in sobs]))
    for j, (_, inf) in enumerate(sobs):
        assert {k: v[j] for k, v in info["plant_params"].items()} == pytest.approx(
            inf["plant_params"])
    for _ in range(200):
        a = obs[:, 2:3]
        obs, r, *_ = venv.step(a)
        sr = [e.step(a[j])[1] for j, e in enumerate(singles)]
        np.testing.assert_array_equal(r, sr)
    venv.reset(seed=99)  # new plants: same compiled kernel, no recompilation
    assert venv.unwrapped.sim._kernel is kernel


def test_fixed_plant_option_and_nominal_rows_equal_the_nominal_env():
    """plant_params = nominal: the per-row kernel reproduces the fixed-plant env bitwise."""
    pid = "fblin_gym/DuffingPerturbed-v0"
    spec = fblin_gym.env_spec(pid)
    vp = gym.make_vec(pid, num_envs=2, vectorization_mode="vector_entry_point")
    vn = gym.make_vec(NOMINAL[pid], num_envs=2, vectorization_mode="vector_entry_point")
    op, _ = vp.reset(seed=5, options={"plant_params": dict(spec.plant_params), "n_points": 80})
    on, _ = vn.reset(seed=5, options={"n_points": 80})
    for t in range(800):
        a = on[:, 2:3] * 1.2 + 0.01 * np.cos(t)
        op, rp, *_ = vp.step(a)
        on, rn, *_ = vn.step(a)
        np.testing.assert_array_equal(op, on)
        np.testing.assert_array_equal(rp, rn)


def test_target_is_the_drawn_plants_linear_part():
    from fblin_gym.systems import zoh

    env = gym.make("fblin_gym/DuffingPerturbed-v0", n_points=30)
    _, info = env.reset(seed=3)
    p = duffing(**info["plant_params"])
    Ad, Bd = zoh(p.A, p.B, 1e-3)
    rows = env.unwrapped._sim.rows
    np.testing.assert_allclose(rows.RA[0], Ad, rtol=1e-14)
    np.testing.assert_allclose(rows.RB[0], Bd, rtol=1e-14)
    b_env = gym.make("fblin_gym/BeamPerturbed-v0", n_points=30)
    _, binfo = b_env.reset(seed=3)
    pb = beam(**{k: v for k, v in binfo["plant_params"].items()})
    Af, _ = pb.fast_matrices()
    np.testing.assert_allclose(b_env.unwrapped._sim.rows.PAf[0], Af, rtol=1e-14)


def test_plant_params_option_is_checked():
    env = gym.make("fblin_gym/DuffingPerturbed-v0")
    with pytest.raises(ValueError, match="unknown parameter"):
        env.reset(options={"plant_params": {"kx": 1.0}})
    with pytest.raises(TypeError, match="kc must be a real number"):
        env.reset(options={"plant_params": {"kc": "abc"}})
    with pytest.raises(ValueError, match="applies only to perturbed tasks"):
        gym.make("fblin_gym/Duffing-v0").reset(options={"plant_params": {"kc": 1e8}})


def test_agents_see_only_the_nominal_plant():
    env = gym.make("fblin_gym/DuffingPerturbed-v0")
    spec = env.unwrapped.task_spec
    agent = make_agent("fl-physics", spec, 1)
    assert agent.config["kc"] == pytest.approx(1e8)  # nominal, whatever the draw


def test_robustness_protocol_record():
    rec = evaluate_robustness(lambda s, n: make_agent("fl-physics", s, n),
                              "fblin_gym/DuffingPerturbed-v0", base="quick", n_random=1)
    assert rec["kind"] == "robustness" and len(rec["plants"]) == 3
    names = [p["name"] for p in rec["plants"]]
    assert names == ["draw-0", "corner-kc0.8", "corner-kc1.2"]
    d = [p["scoring"]["d_tot"] for p in rec["plants"]]
    assert rec["summary"]["scoring"]["d_tot"] == max(d)
    s = [p["scoring"]["suppression_odd"] for p in rec["plants"]]
    assert rec["summary"]["scoring"]["suppression_odd"] == min(s)
    assert rec["summary"]["mean"]["d_tot"] == pytest.approx(np.mean(d))
    assert rec["plants"][1]["params"] == {"kc": pytest.approx(0.8e8)}
    # every plant is scored against open loop on that plant; the record's score is the
    # worst plant's, with its own uncertainty, and a stored score matches its recomputation
    from fblin_gym.benchmark.score import check_stored

    by_hand = [100 * p["scoring"]["suppression_tot"] / p["open_loop"]["dnr_tot"]
               for p in rec["plants"]]
    assert [p["scoring"]["score"] for p in rec["plants"]] == pytest.approx(by_hand, rel=1e-12)
    worst = int(np.argmin(by_hand))
    assert rec["summary"]["scoring"]["score"] == pytest.approx(by_hand[worst], rel=1e-12)
    assert rec["summary"]["scoring"]["score_std"] == rec["plants"][worst]["scoring"]["score_std"]
    assert rec["summary"]["scoring"]["score_std"] > 0
    check_stored(rec)
    # the same plant set every time: the protocol is seeded
    again = fblin_gym.env_spec("fblin_gym/DuffingPerturbed-v0").robustness.plants(
        fblin_gym.env_spec("fblin_gym/DuffingPerturbed-v0").plant_params,
        fblin_gym.env_spec("fblin_gym/DuffingPerturbed-v0").perturbation)
    assert again[0][1] == pytest.approx(rec["plants"][0]["params"])


@pytest.mark.parametrize("env_id", PERTURBED)
def test_a_fixed_draw_is_scored_as_the_nominal_task_on_that_plant(env_id):
    """A drawn plant scored on the perturbed task (reset option) and the same plant as
    overrides of the nominal task: the same figures, the linear-dynamics deviation included
    (its target is the drawn plant's own linear part, not the nominal one)."""
    from fblin_gym.benchmark.protocol import evaluate

    spec = fblin_gym.env_spec(env_id)
    (_, params), = spec.robustness.replace(n_random=1, corners=()).plants(
        spec.plant_params, spec.perturbation)
    proto = spec.protocol("quick", n_realisations=2)

    def ol(s, n):
        return make_agent("open-loop", s, n)

    a = evaluate(ol, env_id, proto, sine=False, reset_options={"plant_params": params}).record
    b = evaluate(ol, NOMINAL[env_id], proto, sine=False, env_kwargs=params).record
    sa, sb = a["summary"]["scoring"], b["summary"]["scoring"]
    for k in ("d_tot", "d_odd", "d_even", "linear_dynamics_deviation_db"):
        assert sa[k] == pytest.approx(sb[k], rel=1e-9, abs=1e-9), k
    # the drawn plant is far enough from the nominal one for the target to matter
    nominal = evaluate(ol, NOMINAL[env_id], proto, sine=False).record["summary"]["scoring"]
    assert abs(nominal["linear_dynamics_deviation_db"]
               - sa["linear_dynamics_deviation_db"]) > 0.1
