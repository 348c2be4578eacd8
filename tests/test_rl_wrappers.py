"""Residual-on-base-law and observer wrappers, and the SB3 vector adapter (docs/rl.md).

* a = 0 is the base law exactly: ``evaluate`` records of a zero-initialised residual policy
  equal the base agent's, bit for bit (PPO, SAC and TD3; rebuilt from ``config.json``);
* the UKF observer's features equal the filtered state of the UKF agent over a rollout;
* :class:`baselines.rl.vec_env.LureSB3VecEnv` gives the trajectories of SB3's
  ``DummyVecEnv`` of single environments (observations, rewards, dones, terminal
  observations, episode statistics), through every action law and the observer.
"""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import fblin_gym.envs  # noqa: F401
from baselines.rl import train_ppo, train_sac, train_td3
from baselines.rl.callbacks import DistortionEvalCallback, ProgressCallback
from baselines.rl.config import parse_args
from baselines.rl.observers import ObsNormaliser, build_observer, observer_factory
from baselines.rl.policy import save_artifacts
from baselines.rl.train_env import make_train_env
from baselines.rl.training import planned_timesteps, zero_init_policy
from baselines.rl.vec_env import LureSB3VecEnv
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.benchmark.rollout import rollout
from fblin_gym.benchmark.runs import RUN_FORMAT
from fblin_gym.envs import env_spec
from fblin_gym.envs.wrappers import (
    MeasurementHistory,
    ObserverObservation,
    ResidualLaw,
    ResidualOnBase,
    StackedObservers,
    action_law,
    wrap_action,
)

REAL = "fblin_gym/Duffing-v0"
IDEAL = "fblin_gym/DuffingIdeal-v0"
PERTURBED = "fblin_gym/DuffingPerturbed-v0"
BEAM = "fblin_gym/Beam-v0"
SCRIPTS = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3}
# timing and provenance differ between runs; everything else must be equal
_VOLATILE = {"agent_us_per_step", "agent_seconds", "agent_time", "rollout_seconds"}


def _comparable(record: dict) -> dict:
    out = {k: v for k, v in record.items()
           if k not in ("wall_seconds", "provenance", "agent")}
    for key in ("metrics", "open_loop_metrics"):
        if key in out:
            out[key] = {k: v for k, v in out[key].items() if k not in _VOLATILE}
    return out


def _small(env_id):
    return env_spec(env_id).protocol("quick", n_realisations=2, n_periods=3, n_points=120,
                                     sine_seconds=1.5, sine_transient_seconds=0.5)


def _run(tmp_path, algo, env_id, base, observer="", n_envs=2):
    """A zero-initialised residual policy saved as a run; returns its model path."""
    argv = ["--env-id", env_id, "--n-points", "20", "--net-arch", "8,8", "--n-envs",
            str(n_envs), "--base-agent", base, "--action-scale", "0.3",
            "--observer", observer]
    args = parse_args(SCRIPTS[algo].Args, argv)
    venv = make_train_env(args)
    model = SCRIPTS[algo].build(args)(venv)
    zero_init_policy(model, algo, log_std_init=-1.0 if algo == "sac" else None)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(250):  # statistics away from their initial values
        venv.step(rng.uniform(-1, 1, (n_envs, 1)))
    norm = ObsNormaliser.from_vecnormalize(venv)
    save_artifacts(tmp_path / "run", model, norm, args, algo)
    return model, tmp_path / "run" / "model.zip"


# -- a = 0 is the base law -------------------------------------------------------------


@pytest.mark.parametrize(("algo", "env_id", "base", "observer"), [
    ("ppo", REAL, "mpc-ukf", ""),
    ("sac", REAL, "fl-physics-ukf", "ukf"),
    ("td3", IDEAL, "fl-physics", ""),
    ("ppo", BEAM, "mpc-ukf", "ukf+history"),
])
def test_zero_residual_is_the_base_law_bitwise(tmp_path, algo, env_id, base, observer):
    model, path = _run(tmp_path, algo, env_id, base, observer)
    # the initial deterministic action is exactly 0
    obs = np.random.default_rng(1).normal(size=(5, model.observation_space.shape[0]))
    a, _ = model.predict(obs.astype(np.float32), deterministic=True)
    assert np.all(np.asarray(a) == 0.0)
    proto = _small(env_id)
    ref = evaluate(lambda spec, n: make_agent(base, spec, n), env_id, proto)
    got = evaluate(lambda spec, n: make_agent("sb3", spec, n, model=str(path)), env_id, proto)
    assert _comparable(got.record) == _comparable(ref.record)
    np.testing.assert_array_equal(got.agent_rollout.u, ref.agent_rollout.u)
    assert np.any(got.agent_rollout.u != got.agent_rollout.v)  # the base law acts
    cfg = json.loads((path.parent / "config.json").read_text())
    assert cfg["base"] == {"agent": base, "model": None, "config": {}}


def test_residual_on_base_single_env_wrapper_is_the_base_law():
    spec = env_spec(REAL)
    env = ResidualOnBase(gym.make(REAL, n_points=20), lambda s, n: make_agent("mpc-ukf", s, n),
                         0.2)
    ref = make_agent("mpc-ukf", spec, 1)
    raw = gym.make(REAL, n_points=20)
    for ep in range(2):  # the second episode restarts the base law
        o1, _ = env.reset(seed=4 + ep)
        o2, _ = raw.reset(seed=4 + ep)
        start = np.ones(1, bool)
        for _ in range(220):
            u, _ = ref.predict(o2[None, :], None, start, True)
            start[:] = False
            o1, r1, t1, tr1, i1 = env.step(np.zeros(1))
            o2, r2, t2, tr2, i2 = raw.step(u.reshape(1))
            np.testing.assert_array_equal(o1, o2)
            assert (r1, t1, tr1, i1["u"]) == (r2, t2, tr2, i2["u"])
            if t1 or tr1:
                break
    with pytest.raises(TypeError, match="below any observation wrapper"):
        ResidualOnBase(ObserverObservation(gym.make(REAL), lambda s, n: MeasurementHistory(
            s.observation_layout, n, 2)), lambda s, n: make_agent("fl-physics", s, n), 0.2)
    with pytest.raises(ValueError, match="base law applies only"):
        wrap_action(gym.make(REAL), "absolute", 0.2, base=lambda s, n: None)


def test_residual_law_is_batched_and_checks_its_base():
    spec = env_spec(REAL)
    calls = []

    class Base:
        def predict(self, obs, state, episode_start, deterministic):
            calls.append(episode_start.copy())
            return np.full((obs.shape[0], 1), 0.5), state

    law = ResidualLaw(Base(), 0.1, 3, spec.observation_layout, spec.u_max)
    u = law(np.zeros((3, spec.obs_dim)), np.array([[2.0], [-1.0], [0.0]]),
            np.array([True, False, True]))
    np.testing.assert_array_equal(u, [[0.6], [0.4], [0.5]])
    assert len(calls) == 1 and calls[0].tolist() == [True, False, True]
    with pytest.raises(TypeError, match="predict"):
        ResidualLaw(object(), 0.1, 3, spec.observation_layout, spec.u_max)


# -- the observer ----------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [REAL, BEAM])
def test_ukf_observer_state_equals_the_ukf_agents(env_id):
    spec = env_spec(env_id)
    agent = make_agent("fl-physics-ukf", spec, 1)
    obs_f = observer_factory({"kind": "ukf", "model": "exact-zoh"})
    env = ObserverObservation(gym.make(env_id, n_points=30), obs_f)
    n_raw = spec.obs_dim
    order = agent.model.order
    assert env.observation_space.shape == (n_raw + order + 1,)
    start = np.ones(1, bool)
    obs, _ = env.reset(seed=3)
    states = 0
    for _ in range(400):
        u, _ = agent.predict(obs[None, :n_raw], None, start, True)
        start[:] = False
        np.testing.assert_array_equal(obs[n_raw:n_raw + order], agent.ukf.x[0])
        assert obs[n_raw + order] == agent.record()["y_filt"][0]
        states += 1
        obs, _r, term, trunc, _ = env.step(u.reshape(1))
        if term or trunc:
            obs, _ = env.reset()
            start[:] = True
    assert states == 400


def test_measurement_history_and_stacking():
    lay = env_spec(REAL).observation_layout
    h = MeasurementHistory(lay, 2, 3)
    obs = np.zeros((2, 14))
    seen = []
    for t in range(5):
        obs[:, 0] = [t + 1.0, -(t + 1.0)]
        obs[:, 1] = 10 * (t + 1.0)
        seen.append(h.observe(obs, np.array([t == 0, t in (0, 3)])))
    np.testing.assert_array_equal(seen[2][0], [2, 1, 0, 20, 10, 0])
    np.testing.assert_array_equal(seen[4][1], [-4, 0, 0, 40, 0, 0])  # row 1 restarted at t=3
    s = StackedObservers([MeasurementHistory(lay, 2, 1, inputs=False),
                          MeasurementHistory(lay, 2, 2)])
    assert s.dim == 5 and s.observe(obs, None).shape == (2, 5)
    with pytest.raises(ValueError, match="length"):
        MeasurementHistory(lay, 2, 0)


# -- the vector adapter against DummyVecEnv --------------------------------------------


def _base(spec, n):
    return make_agent("fl-physics-ukf", spec, n)


def _pair(env_id, n, mode, scale, base=None, observer=None, **kw):
    """DummyVecEnv of single wrapped envs, and the adapter, both seeded 7."""
    def one():
        env = wrap_action(gym.make(env_id, **kw), mode, scale, base=base)
        if observer is not None:
            env = ObserverObservation(env, observer)
        return Monitor(env)

    dummy = DummyVecEnv([one] * n)
    adapter = LureSB3VecEnv(env_id, n, kw, observer=observer,
                            law=lambda s, k: action_law(mode, scale, s, k, base=base))
    dummy.seed(7)
    adapter.seed(7)
    return dummy, adapter


def _compare(dummy, adapter, steps, rng, low=-1.2, high=1.2):
    o1, o2 = dummy.reset(), adapter.reset()
    np.testing.assert_array_equal(o1, o2)
    ends = 0
    for _ in range(steps):
        act = rng.uniform(low, high, (dummy.num_envs, 1)).astype(np.float32)
        o1, r1, d1, i1 = dummy.step(act)
        o2, r2, d2, i2 = adapter.step(act)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        assert r1.dtype == r2.dtype
        np.testing.assert_array_equal(d1, d2)
        for j in np.flatnonzero(d1):
            ends += 1
            np.testing.assert_array_equal(i1[j]["terminal_observation"],
                                          i2[j]["terminal_observation"])
            assert i1[j]["TimeLimit.truncated"] == i2[j]["TimeLimit.truncated"]
            assert (i1[j]["episode"]["r"], i1[j]["episode"]["l"]) == (
                i2[j]["episode"]["r"], i2[j]["episode"]["l"])
    return ends


@pytest.mark.parametrize(("env_id", "mode", "scale", "base", "observer"), [
    (REAL, "residual", 0.2, None, None),
    (IDEAL, "absolute", 0.5, None, None),
    (PERTURBED, "residual", 0.3, _base, observer_factory({"kind": "ukf+history",
                                                          "history": 3})),
    (BEAM, "residual", 0.3, lambda s, n: make_agent("mpc-ukf", s, n), None),
])
def test_adapter_matches_dummy_vec_env(env_id, mode, scale, base, observer):
    kw = {"n_points": 20}
    dummy, adapter = _pair(env_id, 3, mode, scale, base, observer, **kw)
    np_max = env_spec(env_id).np_max
    ends = _compare(dummy, adapter, 2 * 20 * np_max + 37, np.random.default_rng(0))
    assert ends == 6  # two episode ends per row, at the same steps
    # a later reset with new seeds restarts every row alike
    dummy.seed(11)
    adapter.seed(11)
    assert _compare(dummy, adapter, 50, np.random.default_rng(1)) == 0


def test_adapter_matches_dummy_on_unsafe_terminations():
    # a tight safe range: rows terminate at different steps, mid-episode
    kw = {"n_points": 40, "y_max": 2e-4}
    dummy, adapter = _pair(REAL, 4, "absolute", 2.0, **kw)
    rng = np.random.default_rng(5)
    o1, o2 = dummy.reset(), adapter.reset()
    terminated = 0
    for _ in range(800):
        act = rng.uniform(-1, 1, (4, 1)).astype(np.float32)
        o1, r1, d1, i1 = dummy.step(act)
        o2, r2, d2, i2 = adapter.step(act)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        for j in np.flatnonzero(d1):
            terminated += not i1[j]["TimeLimit.truncated"]
            assert i1[j]["TimeLimit.truncated"] == i2[j]["TimeLimit.truncated"]
            np.testing.assert_array_equal(i1[j]["terminal_observation"],
                                          i2[j]["terminal_observation"])
    assert terminated >= 3


def test_adapter_under_vecnormalize_and_attributes():
    adapter = LureSB3VecEnv(PERTURBED, 2, {"n_points": 10},
                            law=lambda s, k: action_law("residual", 0.2, s, k))
    assert adapter.get_attr("render_mode") == [None, None]
    assert adapter.get_attr("num_envs", indices=[1]) == [2]
    assert adapter.env_is_wrapped(Monitor) == [False, False]
    assert adapter.env_method("__repr__", indices=0)[0].startswith("LureVectorEnv")
    assert adapter.seed(3) == [3, 4]
    vn = VecNormalize(adapter, gamma=0.99)
    obs = vn.reset()
    assert obs.shape == (2, 14) and obs.dtype == np.float32
    assert set(adapter.reset_infos[0]["plant_params"]) >= {"kc", "kq", "k", "c"}
    kc0 = adapter.reset_infos[0]["plant_params"]["kc"]
    ends = 0
    for _ in range(100):
        obs, _rew, done, infos = vn.step(np.zeros((2, 1)))
        for j in np.flatnonzero(done):
            ends += 1
            assert infos[j]["terminal_observation"].shape == (14,)
    assert ends == 2 and adapter.reset_infos[0]["plant_params"]["kc"] != kc0  # new plant
    with pytest.raises(RuntimeError, match="reset"):
        LureSB3VecEnv(REAL, 1).step(np.zeros((1, 1)))


def test_training_through_the_adapter_and_the_dummy_env_is_identical(tmp_path):
    """The same PPO run over either vector environment: the same policy, bit for bit."""
    out = {}
    for vec in ("native", "dummy"):
        cfg = train_ppo.main(["--env-id", REAL, "--n-points", "20", "--n-envs", "2",
                              "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1",
                              "--total-timesteps", "256", "--net-arch", "8,8",
                              "--base-agent", "fl-physics-ukf", "--observer", "ukf",
                              "--eval-freq", "0", "--final-eval", "false", "--progress",
                              "false", "--vec-env", vec, "--out-dir", str(tmp_path / vec),
                              "--log-dir", str(tmp_path / f"log-{vec}")])
        assert cfg["run"] == "ppo_res-fl-physics-ukf_obs-ukf_duffing_s0"
        out[vec] = (tmp_path / vec / "vecnormalize.json").read_text()
        agent = make_agent("sb3", REAL, 1, model=str(tmp_path / vec / "model.zip"))
        ro = rollout(agent, REAL, 1, seed=0, options={"task": "sine", "n_samples": 5})
        out[vec + "_u"] = ro.u
    assert out["native"] == out["dummy"]
    np.testing.assert_array_equal(out["native_u"], out["dummy_u"])


def test_ukf_err_features_are_the_tracking_errors():
    spec = env_spec(REAL)
    agent = make_agent("fl-physics-ukf", spec, 1)
    obs_f = observer_factory({"kind": "ukf-err", "model": "exact-zoh"})
    env = ObserverObservation(gym.make(REAL, n_points=30), obs_f)
    n_raw, m = spec.obs_dim, agent.model
    p0 = spec.observation_layout["y_ref_preview"].start
    assert env.observation_space.shape == (n_raw + m.order + 3,)
    obs, _ = env.reset(seed=2)
    start, yr = np.ones(1, bool), 0.0
    for _ in range(300):
        u, _ = agent.predict(obs[None, :n_raw], None, start, True)
        start[:] = False
        x, yhat = agent.ukf.x[0], agent.record()["y_filt"][0]
        e, de = obs[n_raw + m.order + 1:]
        assert e == yr - yhat
        slope = np.asarray(m.C) @ (np.asarray(m.A) - np.eye(m.order))
        np.testing.assert_allclose(de, (obs[p0] - yr - x @ slope) / spec.dt, rtol=1e-12,
                                   atol=1e-12)
        yr = obs[p0]
        obs, *_ = env.step(u.reshape(1))


def test_planned_timesteps_and_progress_bar_count_the_steps_taken(tmp_path):
    args = parse_args(train_ppo.Args, ["--total-timesteps", "2000"])
    assert planned_timesteps("ppo", args) == 4096  # one rollout of 512 × 8 envs
    sac = parse_args(train_sac.Args, ["--total-timesteps", "1001", "--n-envs", "4",
                                      "--train-freq", "2"])
    assert planned_timesteps("sac", sac) == 1008
    bars = []

    class Spy(ProgressCallback):
        def _on_training_end(self):
            bars.append((self.pbar.n, self.pbar.total))
            super()._on_training_end()

    argv = ["--env-id", REAL, "--n-points", "20", "--n-envs", "2", "--n-steps", "64",
            "--batch-size", "64", "--n-epochs", "1", "--total-timesteps", "200",
            "--net-arch", "8,8", "--eval-freq", "0", "--final-eval", "false",
            "--progress", "false", "--out-dir", str(tmp_path / "r"), "--log-dir",
            str(tmp_path / "r")]
    args = parse_args(train_ppo.Args, argv)
    venv = make_train_env(args)
    model = train_ppo.build(args)(venv)
    model.learn(200, callback=[Spy("t", planned_timesteps("ppo", args))])
    assert bars == [(256, 256)] and model.num_timesteps == 256


def test_default_output_is_under_runs_rl(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    cfg = train_ppo.main(["--env-id", REAL, "--n-points", "20", "--n-envs", "2", "--n-steps",
                          "32", "--batch-size", "64", "--n-epochs", "1", "--total-timesteps",
                          "64", "--net-arch", "8,8", "--eval-freq", "0", "--final-eval",
                          "false", "--progress", "false", "--base-agent", "fl-physics"])
    run = tmp_path / "runs" / "rl" / "ppo_res-fl-physics_duffing_s0"
    assert {p.name for p in run.iterdir()} >= {"model.zip", "config.json",
                                               "vecnormalize.json", "progress.csv"}
    assert cfg["status"] == "done" and cfg["timesteps"] == 64
    out = capsys.readouterr().out
    assert out.count("artefacts          → runs/rl/ppo_res-fl-physics_duffing_s0/  (default)") == 1
    assert out.count("  seed               = 0  (default)") == 1
    assert "artefact: runs/rl/ppo_res-fl-physics_duffing_s0/model.zip" in out


def test_gsde_policies_reload_bitwise(tmp_path):
    import torch

    for algo in ("ppo", "sac"):
        mod = SCRIPTS[algo]
        args = parse_args(mod.Args, ["--env-id", REAL, "--n-points", "20", "--net-arch",
                                     "8,8", "--use-sde", "true", "--base-agent",
                                     "fl-physics"])
        venv = make_train_env(args)
        model = mod.build(args)(venv)
        zero_init_policy(model, algo, -2.0)
        with torch.no_grad():  # move off zero: compare a non-trivial policy
            for p in model.policy.parameters():
                p.add_(0.1 * torch.randn_like(p))
        venv.reset()
        for _ in range(50):
            venv.step(np.zeros((args.n_envs, 1)))
        norm = ObsNormaliser.from_vecnormalize(venv)
        save_artifacts(tmp_path / algo, model, norm, args, algo)
        agent = make_agent("sb3", REAL, 3, model=str(tmp_path / algo / "model.zip"))
        obs = np.random.default_rng(0).normal(size=(3, env_spec(REAL).obs_dim)) * 1e-4
        a_ref, _ = model.predict(norm(obs), deterministic=True)
        np.testing.assert_array_equal(agent.policy_action(obs), np.asarray(a_ref, np.float64))


def test_selection_keeps_only_rankable_policies():
    args = parse_args(train_ppo.Args, ["--env-id", REAL])
    cb = DistortionEvalCallback(args, None, None, "ppo")
    good = {"d_tot": -50.0, "terminated": False, "effort_rms_ratio": 1.0, "clipped_pct": 0.0,
            "linear_dynamics_deviation_db": 0.5}
    assert cb.rankable(good)
    for bad in ({"linear_dynamics_deviation_db": 3.5}, {"terminated": True},
                {"effort_rms_ratio": 11.0}, {"clipped_pct": 2.0}, {"d_tot": float("inf")}):
        assert not cb.rankable({**good, **bad})
    pert = DistortionEvalCallback(
        parse_args(train_ppo.Args, ["--env-id", PERTURBED, "--eval-plants", "2"]),
        None, None, "ppo")
    assert len(pert.plants) == 2 and pert.rankable({**good, "linear_dynamics_deviation_db": 6})
    pert.dev_ref = 5.0  # the step-0 policy (the base law) deviated by 5 dB
    assert pert.rankable({**good, "linear_dynamics_deviation_db": 5.0})
    assert not pert.rankable({**good, "linear_dynamics_deviation_db": 5.5})


def test_learning_curves_csv_png_and_leaderboard_link(tmp_path):
    from fblin_gym.benchmark.leaderboard import write_pages
    from fblin_gym.viz.curves import save_curves

    runs = []
    for seed in (0, 1):
        d = tmp_path / "trained" / f"ppo_res-fl-physics_duffing_s{seed}"
        d.mkdir(parents=True)
        evals = [{"step": s, "d_tot": -40.0 - s / 1e5 - seed, "linear_tracking_error_pct":
                  2.0 / (1 + s / 1e5), "wall_seconds": s / 1e3} for s in (0, 100000, 200000)]
        d.joinpath("config.json").write_text(json.dumps({
            "format": RUN_FORMAT, "algo": "ppo", "env_id": REAL,
            "action": {"mode": "residual", "scale": 0.05},
            "base": {"agent": "fl-physics", "model": None, "config": {}},
            "observer": {"kind": "ukf-err"}, "args": {"seed": seed}, "timesteps": 200000,
            "train_seconds": 120.0, "evaluations": evals}))
        runs.append(d)
    (tmp_path / "trained" / "not-a-run").mkdir()
    out = tmp_path / "lb"
    paths = save_curves([*runs, tmp_path / "trained" / "not-a-run"], out / "curves")
    assert sorted(p.name for p in paths) == ["Duffing-v0.csv", "Duffing-v0.png"]
    lines = (out / "curves" / "Duffing-v0.csv").read_text().splitlines()
    assert lines[0].split(",")[:3] == ["env_id", "group", "run"] and len(lines) == 7
    assert "ppo res-fl-physics obs-ukf-err" in lines[1]
    pages = {"README.md": "# r\n", "Duffing-v0.md": "# d\n\n| t |\n\n## Provenance\n",
             "Beam-v0.md": "# b\n\n## Provenance\n"}
    write_pages(pages, out)
    page = (out / "Duffing-v0.md").read_text()
    assert "[`curves/Duffing-v0.png`](curves/Duffing-v0.png)" in page
    assert page.index("curves/Duffing-v0.png") < page.index("## Provenance")
    assert (out / "Beam-v0.md").read_text() == pages["Beam-v0.md"]  # no curves: unchanged


def test_true_state_errors_on_ideal_tasks():
    spec = env_spec(IDEAL)
    obs_f = observer_factory({"kind": "err"})
    env = ObserverObservation(gym.make(IDEAL, n_points=20), obs_f)
    n_raw = spec.obs_dim
    lay = spec.observation_layout
    obs, _ = env.reset(seed=1)
    from baselines.fl_agents import assumed_plant, zoh_model

    m = zoh_model(assumed_plant(spec), spec.dt)
    slope = np.asarray(m.C) @ (np.asarray(m.A) - np.eye(2))
    yr = 0.0
    for _ in range(150):
        x = obs[lay["x_true"]]
        e, de = obs[n_raw:]
        assert e == yr - x @ np.asarray(m.C)
        np.testing.assert_allclose(de, (obs[lay["y_ref_preview"].start] - yr - x @ slope)
                                   / spec.dt, rtol=1e-12, atol=1e-12)
        yr = obs[lay["y_ref_preview"].start]
        obs, *_ = env.step(np.array([obs[lay["v"]][0]]))
    with pytest.raises(TypeError, match="true state"):
        build_observer({"kind": "err"}, env_spec(REAL), 1)


def test_learning_curve_groups_keep_configurations_apart():
    """Runs on the exact and on a mis-modelled base law, and tagged (searched) runs, are
    different groups; seeds of one configuration share theirs."""
    from fblin_gym.viz.curves import run_group

    def cfg(config=None, tag="", seed=0):
        return {"algo": "td3", "action": {"mode": "residual"},
                "base": {"agent": "fl-physics-ukf", "config": config or {}},
                "observer": {"kind": "ukf-err"}, "args": {"seed": seed, "tag": tag}}

    exact = run_group(cfg())
    assert exact == "td3 res-fl-physics-ukf obs-ukf-err" == run_group(cfg(seed=2))
    assert run_group(cfg({"kq_scale": 0.8, "kc_scale": 0.8})) == \
        "td3 res-fl-physics-ukf-kc0.8-kq0.8 obs-ukf-err"
    assert run_group(cfg(tag="tuned")) == "td3-tuned res-fl-physics-ukf obs-ukf-err"
    assert run_group({"algo": "ppo", "action": {"mode": "absolute"}}) == "ppo abs"


def test_committed_learning_curves_are_those_of_the_committed_runs(tmp_path):
    """leaderboards/curves/*.csv equal what the committed run folders give (not stale).

    Only the CSV files are compared (the PNG files are drawn from the same rows); after
    training, `python -m fblin_gym.viz.curves baselines/trained/*/ --out leaderboards/curves`.
    """
    from fblin_gym.viz.curves import curves_by_env, curves_stem, write_curves_csv

    repo = Path(__file__).resolve().parents[1]
    by_env = curves_by_env(sorted((repo / "baselines" / "trained").iterdir()))
    committed = sorted(p.name for p in (repo / "leaderboards" / "curves").glob("*.csv"))
    assert committed == sorted(f"{curves_stem(e)}.csv" for e in by_env)
    for env_id, rows in by_env.items():
        name = f"{curves_stem(env_id)}.csv"
        fresh = write_curves_csv(rows, tmp_path / name).read_text()
        assert fresh == (repo / "leaderboards" / "curves" / name).read_text(), \
            f"leaderboards/curves/{name} is stale: run python -m fblin_gym.viz.curves " \
            "baselines/trained/*/ --out leaderboards/curves"
