"""RL wrappers, the SB3 agent adapter and tiny training smoke runs (docs/rl.md)."""

import base64
import dataclasses
import io
import json
import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import fblin_gym.envs  # noqa: F401
from baselines.rl import train_ppo, train_sac, train_td3
from baselines.rl.config import TRAINED_DIR, parse_args, run_name
from baselines.rl.observers import ObsNormaliser
from baselines.rl.policy import save_artifacts
from baselines.rl.train_env import make_train_env
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.rollout import rollout
from fblin_gym.envs import env_spec
from fblin_gym.envs.wrappers import LimitAction, ResidualAction, absolute_action, wrap_action

IDEAL = "fblin_gym/DuffingIdeal-v0"
REAL = "fblin_gym/Duffing-v0"
SHORT = {"n_points": 20}  # 200-step episodes
TRAINED = sorted(p.parent for p in TRAINED_DIR.glob("*/model.zip"))


# -- wrappers -----------------------------------------------------------------------


def _inputs_match(env_id, wrapped_action, raw_action, steps=300, seed=3):
    """Step a wrapped and a raw env on the same seed; compare every observation."""
    mode, scale, a = wrapped_action
    env_w = wrap_action(gym.make(env_id, **SHORT), mode, scale)
    env_r = gym.make(env_id, **SHORT)
    ow, _ = env_w.reset(seed=seed)
    orw, _ = env_r.reset(seed=seed)
    us = []
    for _ in range(steps):
        u = raw_action(orw)
        ow, rw, tw, trw, iw = env_w.step(np.array([a]))
        orw, rr, tr, trr, ir = env_r.step(u)
        np.testing.assert_array_equal(ow, orw)
        assert rw == rr and tw == tr and trw == trr
        assert iw["u"] == ir["u"]
        us.append(iw["u"])
        if tw or trw:
            ow, _ = env_w.reset()
            orw, _ = env_r.reset()
    return np.array(us)


@pytest.mark.parametrize("env_id", [REAL, IDEAL])
def test_residual_zero_action_is_open_loop_exactly(env_id):
    v = env_spec(env_id).observation_layout["v"]
    us = _inputs_match(env_id, ("residual", 0.2, 0.0), lambda o: o[v].copy())
    assert np.any(us != 0)  # the task actually drives the plant


def test_residual_adds_scaled_correction_to_current_v_and_clips():
    v = env_spec(IDEAL).observation_layout["v"]
    _inputs_match(IDEAL, ("residual", 0.2, 0.5), lambda o: o[v] + 0.1)
    # beyond ±1 the action is clipped: same as a = 1
    _inputs_match(IDEAL, ("residual", 0.2, 7.0), lambda o: o[v] + 0.2, steps=50)
    env = ResidualAction(gym.make(IDEAL, **SHORT), 0.05)
    obs, _ = env.reset(seed=0)
    assert env.plant_input(np.array([-1.0]))[0] == obs[v][0] - 0.05
    assert env.action_space.low[0] == -1.0 and env.action_space.high[0] == 1.0


def test_absolute_rescaling_bounds():
    env = absolute_action(gym.make(IDEAL, **SHORT), 0.5)
    assert isinstance(env, gym.wrappers.RescaleAction)
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    for a, u in [(1.0, 0.5), (-1.0, -0.5), (0.0, 0.0), (0.25, 0.125)]:
        assert env.action(np.array([a]))[0] == pytest.approx(u, rel=1e-15, abs=1e-17)
    # the plant really receives scale·a
    _inputs_match(IDEAL, ("absolute", 0.5, -0.5), lambda o: np.array([-0.25]), steps=50)
    lim = LimitAction(gym.make(IDEAL), 0.3)
    assert lim.action(np.array([5.0]))[0] == 0.3 and lim.action(np.array([-5.0]))[0] == -0.3


@pytest.mark.parametrize("mode", ["absolute", "residual"])
def test_wrappers_are_deterministic(mode):
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (250, 1))

    def run():
        env = wrap_action(gym.make(REAL, n_points=30), mode, 0.3)  # 300-step episode
        obs, _ = env.reset(seed=11)
        out = [obs]
        for a in acts:
            obs, *_ = env.step(a)
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(run(), run())


@pytest.mark.parametrize("scale", [0.0, -1.0, np.nan, 21.0])
def test_wrappers_reject_bad_scale(scale):
    with pytest.raises(ValueError, match="scale"):
        wrap_action(gym.make(IDEAL), "residual", scale)
    with pytest.raises(ValueError, match="scale"):
        wrap_action(gym.make(IDEAL), "absolute", scale)


def test_wrap_action_rejects_unknown_mode():
    with pytest.raises(ValueError, match="mode"):
        wrap_action(gym.make(IDEAL), "relative", 0.2)


# -- configuration ------------------------------------------------------------------


def test_parse_args_reads_config_and_cli_overrides(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"args": {"seed": 4, "n_steps": 64, "net_arch": [8, 8]}}))
    args = parse_args(train_ppo.Args, ["--config", str(cfg), "--seed", "7",
                                       "--norm-reward", "false", "--net-arch", "16,4"])
    assert (args.seed, args.n_steps, args.norm_reward, args.net_arch) == (7, 64, False, [16, 4])
    assert args.total_timesteps == 1_000_000  # PPO's own default
    with pytest.raises(ValueError, match="action_mode"):
        parse_args(train_ppo.Args, ["--action-mode", "relative"])
    cfg.write_text(json.dumps({"bogus": 1}))
    with pytest.raises(ValueError, match="bogus"):
        parse_args(train_sac.Args, ["--config", str(cfg)])


def test_run_name_carries_the_base_configuration():
    """Runs on differently configured base laws never share a directory."""
    base = ["--env-id", REAL, "--base-agent", "fl-physics-ukf", "--observer", "ukf-err"]
    plain = parse_args(train_ppo.Args, base)
    assert run_name("ppo", plain) == "ppo_res-fl-physics-ukf_obs-ukf-err_duffing_s0"
    mis = parse_args(train_ppo.Args, [*base, "--seed", "2", "--base-config",
                                      '{"kq_scale": 0.8, "kc_scale": 1.25}'])
    assert (run_name("ppo", mis)
            == "ppo_res-fl-physics-ukf-kc1.25-kq0.8_obs-ukf-err_duffing_s2")
    # (parse_args refuses keys the agent does not accept; the name alone is checked here)
    odd = dataclasses.replace(plain, base_config='{"a/b": "../x"}')
    assert "/" not in run_name("ppo", odd)  # never a path outside the run root
    tagged = parse_args(train_ppo.Args, [*base, "--tag", "tuned"])
    assert run_name("ppo", tagged) == \
        "ppo-tuned_res-fl-physics-ukf_obs-ukf-err_duffing_s0"
    for bad in ("../x", "Tuned", "a_b", "-x"):
        with pytest.raises(ValueError, match="tag must be"):
            parse_args(train_ppo.Args, [*base, f"--tag={bad}"])


def test_committed_configs_parse():
    cfgs = sorted((TRAINED_DIR.parent / "configs").glob("rl_*.json"))
    from baselines.rl import train_rppo

    scripts = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3, "rppo": train_rppo}
    for path in cfgs:
        algo = path.stem.split("_")[1]
        args = parse_args(scripts[algo].Args, ["--config", str(path)])
        assert args.torch_threads == 1


# -- smoke training -----------------------------------------------------------------

TINY = ["--n-points", "20", "--eval-freq", "128", "--eval-points", "20", "--progress", "false",
        "--final-eval", "false", "--net-arch", "16,16", "--total-timesteps", "256"]
ALGO_TINY = {
    "ppo": (train_ppo, ["--n-envs", "2", "--n-steps", "64", "--batch-size", "32",
                        "--n-epochs", "2"]),
    "sac": (train_sac, ["--learning-starts", "64", "--batch-size", "32", "--train-freq", "8"]),
    "td3": (train_td3, ["--learning-starts", "64", "--batch-size", "32", "--train-freq", "8"]),
}


@pytest.mark.parametrize("algo", sorted(ALGO_TINY))
def test_tiny_learn_saves_loadable_agent(algo, tmp_path):
    mod, extra = ALGO_TINY[algo]
    cfg = mod.main([*TINY, *extra, "--env-id", IDEAL, "--out-dir", str(tmp_path / "run"),
                    "--log-dir", str(tmp_path / "log"), "--action-mode", "residual"])
    assert cfg["status"] == "done" and cfg["algo"] == algo
    steps = [e["step"] for e in cfg["evaluations"]]
    assert steps == [0, 128, 256]  # eval_at_start: the untrained policy is validated too
    assert all(np.isfinite(e["d_tot"]) for e in cfg["evaluations"])
    run = tmp_path / "run"
    assert {p.name for p in run.iterdir()} == {"config.json", "model.zip", "vecnormalize.json"}
    agent = make_agent("sb3", IDEAL, 2, model=str(run / "model.zip"))
    ro = rollout(agent, IDEAL, 2, seed=0, options={"task": "sine", "n_samples": 3})
    assert ro.u.shape == (2, 30) and np.all(np.isfinite(ro.u))


# -- the SB3 agent adapter ----------------------------------------------------------


def _tiny_model(tmp_path, mode="residual", env_id=REAL, algo="ppo"):
    """An untrained model whose VecNormalize saw a few hundred steps, saved as a run."""
    mod = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3}[algo]
    args = parse_args(mod.Args, ["--env-id", env_id, "--n-points", "20",
                                 "--net-arch", "8,8", "--action-mode", mode,
                                 "--action-scale", "0.3", "--n-envs", "2"])
    venv = make_train_env(args)
    model = mod.build(args)(venv)
    venv.reset()
    for _ in range(300):
        venv.step(np.random.default_rng(0).uniform(-1, 1, (2, 1)))
    norm = ObsNormaliser.from_vecnormalize(venv)
    save_artifacts(tmp_path / "run", model, norm, args, algo)
    return model, venv, tmp_path / "run" / "model.zip"


@pytest.mark.parametrize(("mode", "algo"), [("residual", "ppo"), ("absolute", "sac")])
def test_sb3_agent_round_trip_matches_policy_on_normalised_obs(tmp_path, mode, algo):
    model, venv, path = _tiny_model(tmp_path, mode, algo=algo)
    agent = make_agent("sb3", REAL, 4, model=str(path))
    rng = np.random.default_rng(1)
    env = gym.make(REAL, **SHORT)
    obs = np.stack([env.reset(seed=s)[0] for s in range(4)])
    obs[:, 0] += rng.normal(0, 4e-4, 4)  # spread y_meas over its working range
    obs[:, 2] = rng.normal(0, 0.12, 4)   # and v
    u, state = agent.predict(obs, state=None, episode_start=np.ones(4, bool))
    assert u.shape == (4, 1) and u.dtype == np.float64 and state is None
    # the normaliser reproduces VecNormalize bit for bit
    np.testing.assert_array_equal(agent.normaliser(obs), venv.normalize_obs(obs))
    a_ref, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    v = obs[:, 2:3] if mode == "residual" else 0.0
    np.testing.assert_allclose(u, v + 0.3 * np.asarray(a_ref, np.float64), rtol=0, atol=0)
    assert agent.config["action_mode"] == mode


def test_sb3_agent_rejects_missing_and_corrupt_files(tmp_path):
    _model, _venv, path = _tiny_model(tmp_path)
    with pytest.raises(ValueError, match="needs"):
        make_agent("sb3", REAL, 1)
    with pytest.raises(ValueError, match="not found"):
        make_agent("sb3", REAL, 1, model=str(tmp_path / "nope.zip"))
    with pytest.raises(ValueError, match="observations of length"):
        make_agent("sb3", IDEAL, 1, model=str(path))
    with pytest.raises(ValueError, match="torch_threads"):
        make_agent("sb3", REAL, 1, model=str(path), torch_threads=0)
    with pytest.raises(ValueError, match="does not accept configuration"):
        make_agent("sb3", REAL, 1, model=str(path), threads=2)
    # truncated zip
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("config.json", "vecnormalize.json"):
        (bad / name).write_bytes((path.parent / name).read_bytes())
    (bad / "model.zip").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="model"):
        make_agent("sb3", REAL, 1, model=str(bad / "model.zip"))
    # a valid zip that is not an SB3 model
    with zipfile.ZipFile(bad / "model.zip", "w") as zf:
        zf.writestr("data", "{not json")
    with pytest.raises(ValueError, match=r"no policy\.pth \(not an SB3 model zip\)"):
        make_agent("sb3", REAL, 1, model=str(bad / "model.zip"))
    # weights of another architecture than config.json describes
    import torch

    buf = io.BytesIO()
    torch.save({"mlp_extractor.policy_net.0.weight": torch.zeros(3, 3)}, buf)
    with zipfile.ZipFile(bad / "model.zip", "w") as zf:
        zf.writestr("policy.pth", buf.getvalue())
    with pytest.raises(ValueError, match="do not fit the PPO policy"):
        make_agent("sb3", REAL, 1, model=str(bad / "model.zip"))
    # missing / corrupt statistics
    (bad / "model.zip").write_bytes(path.read_bytes())
    (bad / "vecnormalize.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        make_agent("sb3", REAL, 1, model=str(bad))
    (bad / "vecnormalize.json").unlink()
    with pytest.raises(ValueError, match="observation statistics not found"):
        make_agent("sb3", REAL, 1, model=str(bad))


class _Touch:
    """Unpickling this creates a file: proof that a loader ran code from the model file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_sb3_agent_never_unpickles_the_model_file(tmp_path):
    """Only ``policy.pth`` is read, with ``torch.load(weights_only=True)``: pickled objects in
    the zip's ``data`` (SB3's ``:serialized:`` entries) or in ``policy.pth`` never run."""
    import torch

    _model, _venv, path = _tiny_model(tmp_path)
    u_ref, _ = make_agent("sb3", REAL, 1, model=str(path)).predict(
        np.zeros((1, env_spec(REAL).obs_dim)))
    sentinel = tmp_path / "pwned"
    payload = base64.b64encode(pickle.dumps(_Touch(sentinel))).decode()
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    data = json.loads(members["data"])
    data["policy_class"] = {":type:": "<class 'type'>", ":serialized:": payload}
    data["observation_space"] = {":type:": "<class 'type'>", ":serialized:": payload}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for n, raw in members.items():
            zf.writestr(n, raw)
    agent = make_agent("sb3", REAL, 1, model=str(path))  # the weights are intact: it loads
    u, _ = agent.predict(np.zeros((1, env_spec(REAL).obs_dim)))
    np.testing.assert_array_equal(u, u_ref)
    assert not sentinel.exists()
    # a pickled object in place of the weights is refused, not executed
    buf = io.BytesIO()
    torch.save({"w": _Touch(sentinel)}, buf)
    members["policy.pth"] = buf.getvalue()
    with zipfile.ZipFile(path, "w") as zf:
        for n, raw in members.items():
            zf.writestr(n, raw)
    with pytest.raises(ValueError, match="not a plain tensor state dict"):
        make_agent("sb3", REAL, 1, model=str(path))
    assert not sentinel.exists()


def test_obs_normaliser_validates():
    with pytest.raises(ValueError, match="var"):
        ObsNormaliser(np.zeros(3), -np.ones(3), 10.0, 1e-8)
    with pytest.raises(ValueError, match="shape"):
        ObsNormaliser(np.zeros(3), np.ones(2), 10.0, 1e-8)
    n = ObsNormaliser(np.arange(3.0), np.ones(3) * 4, 1.0, 1e-8)
    np.testing.assert_allclose(n(np.array([-1.0, 1.0, 10.0])), [-0.5, 0.0, 1.0], rtol=1e-6)
    assert ObsNormaliser.from_dict(n.to_dict()).to_dict() == n.to_dict()


@pytest.mark.parametrize("run", TRAINED, ids=[p.name for p in TRAINED])
def test_committed_models_load_and_act(run: Path):
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["status"] == "done"
    # the full SB3 artifact (policy, critics, target nets, Adam states: training can go on);
    # the largest, a 256 × 256 SAC, is 3.2 MB
    assert (run / "model.zip").stat().st_size < 5_000_000
    agent = make_agent("sb3", cfg["env_id"], 3, model=str(run / "model.zip"))
    ro = rollout(agent, cfg["env_id"], 3, seed=0, options={"task": "sine", "n_samples": 5})
    assert np.all(np.isfinite(ro.u)) and np.all(np.abs(ro.u) <= 20.0)


@pytest.mark.slow
def test_residual_ppo_end_to_end_keeps_at_least_the_base_law(tmp_path):
    """A short residual PPO on the perturbed Duffing track, through the native vector env:
    the selected policy's validation is never worse than step 0 (its base law), it is
    rebuilt from config.json, and its quick-protocol score is what config.json says."""
    cfg = train_ppo.main(["--env-id", "fblin_gym/DuffingPerturbed-v0", "--base-agent",
                          "fl-physics-ukf", "--observer", "ukf-err", "--action-scale", "0.05",
                          "--n-envs", "8", "--total-timesteps", "40000", "--eval-freq",
                          "20000", "--eval-plants", "2", "--progress", "false",
                          "--out-dir", str(tmp_path / "run"), "--log-dir", str(tmp_path)])
    first = cfg["evaluations"][0]
    assert first["step"] == 0 and cfg["selected"]["d_tot"] <= first["d_tot"]
    from fblin_gym.benchmark.protocol import evaluate

    ev = evaluate(lambda spec, n: make_agent("sb3", spec, n, model=str(tmp_path / "run")),
                  "fblin_gym/DuffingPerturbed-v0", "quick")
    assert ev.record["summary"]["scoring"]["d_tot"] == cfg["final_eval_quick"]["d_tot"]


# -- several seeds through the executor ---------------------------------------------


def _tiny_config(tmp_path) -> Path:
    fields = {"env_id": IDEAL, "n_points": 20, "eval_freq": 128, "eval_points": 20,
              "final_eval": False, "net_arch": [16, 16], "total_timesteps": 256,
              "n_envs": 2, "n_steps": 64, "batch_size": 32, "n_epochs": 2}
    path = tmp_path / "rl_tiny.json"
    path.write_text(json.dumps({"description": "tiny", "args": fields}))
    return path


def test_train_many_runs_each_seed_as_the_one_run_command_does(tmp_path, capsys):
    from baselines.rl import train_many

    cfg = _tiny_config(tmp_path)
    rc = train_many.main(["--algo", "ppo", "--config", str(cfg), "--seeds", "0", "1",
                          "--out-root", str(tmp_path / "many"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "2 of 2 run(s) done" in out
    runs = sorted(p.name for p in (tmp_path / "many").iterdir())
    assert runs == ["ppo_duffingideal_s0", "ppo_duffingideal_s1"]
    direct = train_ppo.main(["--config", str(cfg), "--seed", "1", "--progress", "false",
                             "--out-dir", str(tmp_path / "direct"),
                             "--log-dir", str(tmp_path / "direct")])
    many = json.loads((tmp_path / "many" / "ppo_duffingideal_s1" / "config.json").read_text())
    # the same validations, to the bit (the wall times differ)
    assert [(e["step"], e["d_tot"], e["linear_tracking_error_pct"])
            for e in many["evaluations"]] == \
        [(e["step"], e["d_tot"], e["linear_tracking_error_pct"])
         for e in direct["evaluations"]]


def test_train_many_reports_a_failed_run_and_keeps_the_others(tmp_path, capsys):
    from baselines.rl import train_many

    good = _tiny_config(tmp_path)
    bad = tmp_path / "rl_bad.json"
    (tmp_path / "not-a-model.json").write_text("{}")  # a file, but no model: fails in training
    bad.write_text(json.dumps({"args": {**json.loads(good.read_text())["args"],
                                        "env_id": "fblin_gym/Duffing-v0",
                                        "base_agent": "mpc-ukf",
                                        "base_model": str(tmp_path / "not-a-model.json")}}))
    rc = train_many.main(["--algo", "ppo", "--config", str(good), "--config", str(bad),
                          "--seeds", "0", "--out-root", str(tmp_path / "many"),
                          "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 1 and "FAILED" in out and "1 of 2 run(s) done, 1 failed" in out
    assert (tmp_path / "many" / "ppo_duffingideal_s0" / "config.json").exists()


# -- hyperparameter search ------------------------------------------------------------


def test_optuna_search_with_two_workers_stops_at_the_trial_budget_and_resumes(tmp_path,
                                                                              monkeypatch):
    """Two workers share one study (SQLite under runs/rl/tune); together they run exactly
    --n-trials trials; the chosen config is the best trial's fields; a second call adds no
    trial (resume); the record lists every trial with its validations."""
    pytest.importorskip("optuna")
    from baselines.rl import tune

    cfg = _tiny_config(tmp_path).resolve()
    monkeypatch.chdir(tmp_path)
    argv = ["--algo", "ppo", "--config", str(cfg), "--n-trials", "3", "--trial-timesteps",
            "128", "--eval-freq", "128", "--startup-trials", "1", "--workers", "2",
            "--only", "learning_rate,gamma", "--out", "rl_tiny_tuned.json"]
    rec = tune.main(argv)
    assert len(rec["trials"]) == 3 and rec["sampler"]["worker_seeds"] == [0, 1]
    assert all(t["state"] == "COMPLETE" and "0" in t["validations"] for t in rec["trials"])
    best = min(rec["trials"], key=lambda t: t["value"])
    chosen = json.loads((tmp_path / "rl_tiny_tuned.json").read_text())["args"]
    assert chosen["learning_rate"] == best["params"]["learning_rate"]
    assert chosen["gamma"] == best["params"]["gamma"]
    assert json.loads((tmp_path / "tune_tiny_tuned.json").read_text())["best"]["number"] == \
        best["number"]
    # the workers ran one after another inside this call, so its wall time covers every
    # trial's (the driver's clock starts before it dispatches the workers)
    assert rec["trial_seconds_total"] == pytest.approx(sum(t["seconds"] for t in rec["trials"]))
    assert rec["wall_seconds_this_session"] >= rec["trial_seconds_total"] > 0
    again = tune.main(argv)
    assert len(again["trials"]) == 3


def test_optuna_trials_can_leave_out_the_step_0_validation(tmp_path, monkeypatch):
    """--trial-eval-at-start false: no trial validates at step 0 (a residual trial's
    objective is then what it learned, not its base law), while the chosen configuration
    keeps the configuration's own eval_at_start and the record states the trials' setting."""
    pytest.importorskip("optuna")
    from baselines.rl import tune

    cfg = _tiny_config(tmp_path).resolve()
    data = json.loads(cfg.read_text())
    data["args"]["eval_at_start"] = True
    cfg.write_text(json.dumps(data))
    monkeypatch.chdir(tmp_path)
    rec = tune.main(["--algo", "ppo", "--config", str(cfg), "--n-trials", "2",
                     "--trial-timesteps", "256", "--eval-freq", "128", "--startup-trials", "1",
                     "--only", "learning_rate", "--trial-eval-at-start", "false",
                     "--out", "rl_tiny_nostart.json"])
    assert all(sorted(t["validations"]) == ["128", "256"] for t in rec["trials"])
    assert rec["budget"]["trial_eval_at_start"] is False
    chosen = json.loads((tmp_path / "rl_tiny_nostart.json").read_text())["args"]
    assert chosen["eval_at_start"] is True


@pytest.mark.filterwarnings("ignore:Heartbeat of storage")
@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_optuna_search_retries_a_trial_whose_worker_died(tmp_path, monkeypatch):
    """A trial left RUNNING by a killed worker stops sending heartbeats: the next search
    marks it failed, runs its parameters again, and the failed trial does not use the
    trial budget (the study ends with --n-trials complete trials)."""
    optuna = pytest.importorskip("optuna")
    import time

    from baselines.rl import tune

    cfg = _tiny_config(tmp_path).resolve()
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path / 'hb.db'}"
    storage = optuna.storages.RDBStorage(url, heartbeat_interval=1, grace_period=3)
    study = optuna.create_study(study_name="rl_tiny_hb", storage=storage, direction="minimize")
    dead = study.ask({"learning_rate": optuna.distributions.FloatDistribution(
        1e-5, 1e-3, log=True)})
    storage.record_heartbeat(dead._trial_id)
    lr = dead.params["learning_rate"]
    # its worker is gone: no heartbeat for longer than the grace period (SQLite's clock
    # counts whole seconds, hence the margin)
    time.sleep(4.5)
    rec = tune.main(["--algo", "ppo", "--config", str(cfg), "--n-trials", "2",
                     "--trial-timesteps", "128", "--eval-freq", "128", "--startup-trials", "1",
                     "--only", "learning_rate", "--storage", url, "--heartbeat", "1",
                     "--study", "rl_tiny_hb", "--out", "rl_tiny_hb.json"])
    states = [t["state"] for t in rec["trials"]]
    assert states[0] == "FAIL"
    assert states.count("COMPLETE") == 2 and len(states) == 3, states
    retry = [t for t in rec["trials"][1:] if t["params"]["learning_rate"] == lr]
    assert len(retry) == 1 and retry[0]["state"] == "COMPLETE"
