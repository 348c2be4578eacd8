"""fblin-gym sweep: validation, records on local Ray, summary, resume, failures, equality
with a direct `fblin-gym evaluate`; the executor (sequential and Ray)."""

import csv
import json
import os
import shlex
from pathlib import Path

import pytest

from fblin_gym import cli
from fblin_gym.benchmark import executor, sweep
from fblin_gym.benchmark.executor import ray_available, run_tasks
from fblin_gym.benchmark.outputs import default_run_dir
from fblin_gym.benchmark.sweep import load_sweep, parse_sweep, run_sweep

ENV = "fblin_gym/Duffing-v0"
needs_ray = pytest.mark.skipif(not ray_available(), reason='Ray not installed (.[scale])')

# 4 cells: the UKF needs σ > 0, so the two noise_std = 0 cells fail when they are built at
# run time (the agent is validated once, on the first cell); the other two complete.
SWEEP = {"format": "fblin_gym.sweep", "version": 1, "description": "test sweep",
         "protocol": "quick", "envs": [ENV],
         "agents": [{"agent": "fl-physics-ukf", "model": None, "config": {}}],
         "env_grid": {"noise_std": [3.8e-6, 0.0], "kc": [1e8, 1.2e8]}, "seeds": [0]}
TIMING = ("agent_us_per_step", "agent_seconds", "rollout_seconds")


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def _results_only(rec: dict) -> dict:
    """A record without its timings, provenance and the files written beside it (a direct
    ``evaluate`` also writes the sine-test trace, a sweep cell does not): what must be
    reproduced exactly."""
    out = {k: v for k, v in rec.items() if k not in ("wall_seconds", "provenance", "artefacts")}
    out["metrics"] = {k: v for k, v in rec["metrics"].items() if k not in TIMING}
    return out


def _files(folder) -> dict:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())
            if p.is_file()}


@pytest.fixture(scope="module")
def ray_session():
    import ray

    started = not ray.is_initialized()
    if started:  # a Ray of its own, as the executor starts it, even if a cluster runs here
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                 logging_level="WARNING")
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def ray_sweep(ray_session, tmp_path_factory):
    """The 4-cell sweep run once through the CLI on the module's Ray (2 workers)."""
    d = tmp_path_factory.mktemp("sweep")
    path = _write(d / "sweep.json", SWEEP)
    out = d / "out"
    rc = cli.main(["sweep", str(path), "--out", str(out), "--max-parallel", "2",
                   "--no-progress"])
    return path, out, rc


# -- validation (nothing runs) ---------------------------------------------------------------


def _bad(**changes):
    d = {k: v for k, v in SWEEP.items() if changes.get(k, 0) is not None}
    d.update({k: v for k, v in changes.items() if v is not None})
    return d


BAD = [
    (_bad(bogus=1), r"unknown key\(s\) \['bogus'\]"),
    (_bad(envs=["fblin_gym/NoSuch-v0"]), r"unknown environment id 'fblin_gym/NoSuch-v0'"),
    (_bad(env_grid={"kc": [1e8, "stiff"]}), r"env_grid point \{'kc': 'stiff'\}.*kc must be"),
    (_bad(env_grid={"kcc": [1e8]}), r"unknown environment argument\(s\) \['kcc'\]"),
    (_bad(env_grid={"kc": []}), r"env_grid\['kc'\] must be a non-empty list"),
    (_bad(agents=[{"agent": "no-such-agent"}]), r"unknown agent 'no-such-agent'"),
    (_bad(agents=[{"agent": "fl-physics", "config": {"gain": 2}}]),
     r"does not accept configuration key\(s\) \['gain'\]"),
    (_bad(agents=[{"agent": "fl-physics", "modle": "x.json"}]),
     r"agents\[0\] has unknown key\(s\) \['modle'\]"),
    (_bad(protocol="slow"), r"protocol must be one of \['thesis', 'quick'\]"),
    (_bad(seeds=[0, -1]), r"seeds must be a non-empty list of integers >= 0"),
    (_bad(env={"noise_std": 0.0}, env_grid={"kc": [1e8]}),
     r"agents\[0\] \(fl-physics-ukf\) on fblin_gym/Duffing-v0: .*noiseless"),
    (_bad(protocol=None), r"missing key\(s\) \['protocol'\]"),
]


@pytest.mark.parametrize(("data", "match"), BAD, ids=[m[:24] for _, m in BAD])
def test_invalid_sweeps_are_refused_before_anything_runs(tmp_path, monkeypatch, capsys,
                                                         data, match):
    path = _write(tmp_path / "bad.json", data)
    with pytest.raises(ValueError, match=match):
        load_sweep(path)

    def boom(*a, **k):
        raise AssertionError("the executor must not start on an invalid sweep")

    monkeypatch.setattr(sweep, "run_tasks", boom)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fblin-gym sweep: error: sweep file") and "\n" not in err
    assert not out.exists()  # not even the output folder


def test_output_folder_and_options_are_checked(tmp_path, capsys):
    path = _write(tmp_path / "s.json", _bad(env_grid={"kc": [1e8]}))
    (tmp_path / "file").write_text("x")
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "file")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--no-ray",
                     "--address", "auto"]) == 2
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "o"),
                     "--max-parallel", "0"]) == 2
    assert cli.main(["sweep", str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_cells_are_the_product_and_named_like_evaluate_runs():
    sw = parse_sweep({**SWEEP, "seeds": [0, 3]})
    assert len(sw.cells) == 2 * 2 * 2
    c = sw.cells[-1]
    assert (c.grid, c.seed) == ({"noise_std": 0.0, "kc": 1.2e8}, 3)
    # the hash is the one `fblin-gym evaluate` uses for its default run folder
    spec_o = cli._spec(ENV).with_overrides(**c.env)
    settings = cli._settings(spec_o, c.agent, c.config, None,
                             spec_o.protocol("quick", seed=3))
    assert c.name == default_run_dir("evaluate", ENV, c.agent, settings).name
    assert len({x.full_hash for x in sw.cells}) == len(sw.cells)
    with pytest.raises(ValueError, match="same settings"):
        parse_sweep({**SWEEP, "agents": [SWEEP["agents"][0]] * 2})


def test_model_files_are_read_from_the_sweep_folder_and_hashed(tmp_path):
    import shutil

    import fblin_gym

    src = Path(fblin_gym.__file__).parent / "data" / "models" / "duffing_pnlss.json"
    shutil.copy(src, tmp_path / "m.json")
    data = {"protocol": "quick", "envs": [ENV],
            "agents": [{"agent": "mpc-ukf", "model": "m.json"}]}
    (c,) = load_sweep(_write(tmp_path / "s.json", data)).cells
    assert c.model_path == str((tmp_path / "m.json").resolve())
    spec_o = cli._spec(ENV)
    settings = cli._settings(spec_o, "mpc-ukf", {}, tmp_path / "m.json",
                             spec_o.protocol("quick", seed=0))
    assert c.settings == settings and c.model_sha256 == settings["model_sha256"]
    data["agents"][0]["model"] = "missing.json"
    with pytest.raises(ValueError, match=r"agents\[0\] \(mpc-ukf\): model file missing.json"):
        load_sweep(_write(tmp_path / "s.json", data))


def test_yaml_sweep_files_read_like_json(tmp_path):
    pytest.importorskip("yaml")
    text = ("protocol: quick\nenvs: [fblin_gym/Duffing-v0]\nagents:\n  - agent: fl-physics-ukf\n"
            "env_grid:\n  noise_std: [3.8e-6, 0.0]\n  kc: [1.0e+8, 1.2e+8]\n")
    (tmp_path / "s.yaml").write_text(text)
    cells = load_sweep(tmp_path / "s.yaml").cells
    assert [c.full_hash for c in cells] == [c.full_hash for c in parse_sweep(SWEEP).cells]
    (tmp_path / "t.yml").write_text(text.replace("1.0e+8", "1e8"))
    with pytest.raises(ValueError, match="PyYAML reads 1e8 as text"):
        load_sweep(tmp_path / "t.yml")


def test_without_ray_the_sweep_says_how_to_install_it_and_runs_with_no_ray(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(executor, "ray_available", lambda: False)
    monkeypatch.setattr(sweep, "ray_available", lambda: False)
    data = {"protocol": "quick", "envs": [ENV], "agents": ["open-loop"]}
    path = _write(tmp_path / "ol.json", data)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[scale]"' in err and "--no-ray" in err and not out.exists()
    assert cli.main(["sweep", str(path), "--out", str(out), "--no-ray", "--no-progress",
                     "--no-plots"]) == 0
    (rec_path,) = out.glob("Duffing-v0_open-loop_*.json")
    rec = json.loads(rec_path.read_text())
    assert rec["provenance"]["executor"] == {"kind": "local"}
    assert rec["agent"] == {"name": "open-loop", "model": None, "config": {}}
    assert rec["summary"]["scoring"]["suppression_tot"] == pytest.approx(0.0, abs=1e-9)


# -- executor ----------------------------------------------------------------------------------


def test_sequential_executor_reports_errors_and_goes_on():
    outs = list(run_tasks(int, ["1", "x", "3"]))
    assert [o.index for o in outs] == [0, 1, 2]
    assert [o.value for o in outs if o.ok] == [1, 3]
    assert outs[1].error_type == "ValueError" and "invalid literal" in outs[1].error_message
    with pytest.raises(ValueError, match="max_parallel"):
        list(run_tasks(int, ["1"], max_parallel=0))


@needs_ray
def test_ray_executor_one_thread_per_worker_and_errors(ray_session):
    outs = list(run_tasks(os.getenv, ["NUMBA_NUM_THREADS", "OMP_NUM_THREADS"], parallel=True,
                          max_parallel=2))
    assert sorted(o.value for o in outs) == ["1", "1"]
    outs = sorted(run_tasks(int, ["1", "x", "3"], parallel=True), key=lambda o: o.index)
    assert [o.value for o in outs if o.ok] == [1, 3]
    assert isinstance(outs[1].error, ValueError) and "invalid literal" in outs[1].traceback


# -- a sweep on Ray ------------------------------------------------------------------------------


@needs_ray
def test_sweep_writes_records_failures_and_summary(ray_sweep, ray_session):
    path, out, rc = ray_sweep
    assert rc == 1  # some cells failed
    sw = load_sweep(path)
    ok, bad = sw.cells[:2], sw.cells[2:]
    assert [c.grid["noise_std"] for c in bad] == [0.0, 0.0]
    for c in ok:
        rec = json.loads((out / c.record_name).read_text())
        assert rec["env_overrides"] == c.env and rec["protocol"]["name"] == "quick"
        ex = rec["provenance"]["executor"]
        assert ex["kind"] == "ray" and ex["ray"] == ray_session.__version__
        assert rec["provenance"]["sweep"]["config_hash"] == c.full_hash
        assert not (out / c.failure_name).exists()
    for c in bad:
        assert not (out / c.record_name).exists()
        fail = json.loads((out / c.failure_name).read_text())
        assert fail["status"] == "failed" and fail["error"]["type"] == "ValueError"
        assert "noiseless" in fail["error"]["message"]
        assert fail["cell"]["grid"] == c.grid and "\x1b[" not in fail["error"]["traceback"]
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "ok", "failed", "failed"]
    assert {"kc", "noise_std", "seed", "d_tot_db", "suppression_odd_db", "suppression_even_db",
            "linear_tracking_error_pct", "effort_rms_ratio", "clipped_pct", "terminated",
            "wall_seconds", "error"} <= set(rows[0])
    for r, c in zip(rows[:2], ok, strict=True):
        rec = json.loads((out / c.record_name).read_text())
        assert float(r["d_tot_db"]) == rec["summary"]["scoring"]["d_tot"]
        assert float(r["kc"]) == c.grid["kc"] and r["terminated"] == "False"
    assert rows[2]["d_tot_db"] == "" and rows[2]["error"].startswith("ValueError: ")
    assert (out / "summary_d_tot.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "sweep.json").read_text())["env_grid"] == SWEEP["env_grid"]


@needs_ray
def test_sweep_resumes_without_reevaluating(ray_sweep):
    path, out, _ = ray_sweep
    sw = load_sweep(path)
    before = _files(out)
    res = run_sweep(sw, out, parallel=True, progress=False, retry_failed=False)
    assert (res.evaluated, res.skipped, res.failed) == (0, 4, 0)
    after = _files(out)
    records = [n for n in before if n.startswith("Duffing-v0_")]
    assert len(records) == 4 and all(after[n] == before[n] for n in records)
    # by default the failed cells (only) are tried again
    res = run_sweep(sw, out, parallel=True, max_parallel=2, progress=False, plot=False)
    assert (res.evaluated, res.skipped, res.failed) == (2, 2, 2)
    again = _files(out)
    assert all(again[c.record_name] == before[c.record_name] for c in sw.cells[:2])


@needs_ray
def test_sweep_cell_equals_a_direct_evaluate(ray_sweep, tmp_path):
    path, out, _ = ray_sweep
    cell = load_sweep(path).cells[1]
    rec = json.loads((out / cell.record_name).read_text())
    argv = shlex.split(rec["provenance"]["sweep"]["reproduce"])
    assert argv[:2] == ["fblin-gym", "evaluate"]
    direct = tmp_path / "direct.json"
    assert cli.main([*argv[1:], "--no-progress", "--out", str(direct)]) == 0
    ref = json.loads(direct.read_text())
    assert _results_only(rec) == _results_only(ref)  # bitwise: JSON floats round-trip
    assert rec["metrics"]["n_clipped"] == ref["metrics"]["n_clipped"]


def test_leaderboard_rerun_on_ray_matches_the_sequential_record(ray_session, tmp_path, capsys):
    from fblin_gym.benchmark.entries import Entry, write_entries

    entries = write_entries([Entry(ENV, "open-loop", label="open-loop")], tmp_path / "e.json")
    base = ["leaderboard", "--entries", str(entries), "--results", str(tmp_path / "x"),
            "--out", str(tmp_path / "x")]
    for args, msg in ((["--ray"], "only apply with --rerun"),
                      (["--rerun", "--max-parallel", "2"], "need --ray"),
                      (["--rerun", "--ray", "--max-parallel", "0"], "must be >= 1, got 0")):
        assert cli.main([*base, *args]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    capsys.readouterr()
    runs = {}
    env_file = _write(tmp_path / "env.json", {"env_vars": {"FBLIN_TEST": "1"}})
    for name, extra in (("seq", []), ("ray", ["--ray", "--max-parallel", "1", "--retries", "1",
                                              "--runtime-env", str(env_file)])):
        assert cli.main(["leaderboard", "--rerun", "--quick", "--no-progress", "--entries",
                         str(entries), "--results", str(tmp_path / name), "--out",
                         str(tmp_path / name / "pages"), *extra]) == 0
        (p,) = (tmp_path / name).glob("*.json")
        runs[name] = json.loads(p.read_text())
    assert runs["ray"]["provenance"]["executor"]["kind"] == "ray"
    assert runs["seq"]["provenance"]["executor"]["kind"] == "local"
    assert _results_only(runs["ray"]) == _results_only(runs["seq"])


@pytest.mark.slow  # Ray workers import torch and SB3: about a minute
@needs_ray
def test_rl_training_seeds_run_as_ray_tasks_with_the_same_numbers(ray_session, tmp_path,
                                                                   capsys):
    """``baselines.rl.train_many --ray``: each seed is a Ray task of the same executor and
    its validations equal those of the sequential run, to the bit."""
    pytest.importorskip("stable_baselines3")
    import json

    from baselines.rl import train_many

    fields = {"env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 128,
              "eval_points": 20, "final_eval": False, "net_arch": [16, 16],
              "total_timesteps": 256, "n_envs": 2, "n_steps": 64, "batch_size": 32,
              "n_epochs": 2}
    cfg = tmp_path / "rl_tiny.json"
    cfg.write_text(json.dumps({"args": fields}))
    common = ["--algo", "ppo", "--config", str(cfg), "--seeds", "0", "1", "--no-progress"]
    assert train_many.main([*common, "--out-root", str(tmp_path / "ray"), "--ray",
                            "--max-parallel", "2"]) == 0
    assert "(Ray)" in capsys.readouterr().out
    assert train_many.main([*common, "--out-root", str(tmp_path / "seq")]) == 0
    for seed in (0, 1):
        run = f"ppo_duffingideal_s{seed}"
        a, b = (json.loads((tmp_path / k / run / "config.json").read_text())
                for k in ("ray", "seq"))
        assert [(e["step"], e["d_tot"]) for e in a["evaluations"]] == \
            [(e["step"], e["d_tot"]) for e in b["evaluations"]]


@needs_ray
def test_robustness_plants_on_ray_equal_the_sequential_ones(ray_session):
    """``evaluate --robustness --ray``: the plants run as tasks of the same executor and
    every per-plant figure equals the in-process run's."""
    from fblin_gym.agents import make_agent
    from fblin_gym.benchmark.robustness import evaluate_robustness

    def factory(spec, n):
        return make_agent("fl-physics", spec, n)

    kw = {"base": "quick", "n_random": 1}
    seq = evaluate_robustness(factory, "fblin_gym/DuffingPerturbed-v0", **kw)
    par = evaluate_robustness(factory, "fblin_gym/DuffingPerturbed-v0", parallel=True,
                              max_parallel=2, **kw)
    assert [p["name"] for p in par["plants"]] == [p["name"] for p in seq["plants"]]
    for a, b in zip(seq["plants"], par["plants"], strict=True):
        assert a["scoring"] == b["scoring"] and a["params"] == b["params"]
        assert {k: v for k, v in a["metrics"].items() if k != "agent_us_per_step"} == \
            {k: v for k, v in b["metrics"].items() if k != "agent_us_per_step"}
    assert par["summary"]["scoring"] == seq["summary"]["scoring"]
    assert par["provenance"]["executor"]["kind"] == "ray"
    assert seq["provenance"]["executor"] == {"kind": "local"}


# -- the cluster options of evaluate --robustness and leaderboard --rerun ---------------------

ROBUST = "fblin_gym/DuffingPerturbed-v0"


class _Captured(Exception):
    """Raised by the spy of run_tasks once it has seen the options (nothing runs)."""


@pytest.mark.parametrize("argv, msg", [
    (["evaluate", ENV, "--retries", "1"], "only apply with --robustness"),
    (["evaluate", ROBUST, "--robustness", "--retries", "1"], "options --retries need --ray"),
    (["evaluate", ROBUST, "--robustness", "--allow-mixed", "--runtime-env", "x.json"],
     "options --runtime-env, --allow-mixed need --ray"),
    (["evaluate", ROBUST, "--robustness", "--ray", "--retries", "-1"],
     "--retries must be an integer >= 0, got -1"),
    (["evaluate", ROBUST, "--robustness", "--ray", "--runtime-env", "{d}/missing.json"],
     "missing.json: no such file"),
    (["leaderboard", "--allow-mixed"], "only apply with --rerun"),
    (["leaderboard", "--rerun", "--retries", "0"], "options --retries need --ray"),
    (["leaderboard", "--rerun", "--ray", "--retries", "-2"], "must be an integer >= 0, got -2"),
    (["sweep", "{d}/s.json", "--out", "{d}/o", "--no-ray", "--retries", "1"],
     "--retries only apply on Ray; --no-ray runs no Ray"),
])
def test_cluster_options_are_checked_before_any_work(argv, msg, tmp_path, capsys):
    if "--ray" in argv and not ray_available():
        pytest.skip("Ray not installed (.[scale])")
    d = tmp_path / "work"
    d.mkdir()
    argv = [a.format(d=d) for a in argv]
    if argv[0] == "leaderboard":
        argv = [*argv, "--results", str(d / "res"), "--out", str(d / "pages")]
    if argv[0] == "evaluate":
        argv = [*argv, "--agent", "open-loop", "--quick", "--out", str(d / "run")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert not any(d.iterdir())  # nothing was written


@needs_ray
@pytest.mark.parametrize("command", ["robustness", "leaderboard"])
def test_robustness_and_leaderboard_give_run_tasks_the_cluster_options(command, tmp_path,
                                                                       monkeypatch):
    """The same options, read by the same code as sweep's, reach the one executor."""
    seen = {}

    def spy(fn, tasks, **kw):
        seen.update(kw, n=len(list(tasks)))
        raise _Captured

    monkeypatch.setattr(executor, "run_tasks", spy)
    env_file = _write(tmp_path / "env.json", {"env_vars": {"FBLIN_TEST": "1"}})
    opts = ["--ray", "--address", "127.0.0.1:1", "--max-parallel", "3", "--retries", "5",
            "--runtime-env", str(env_file), "--allow-mixed", "--no-progress"]
    if command == "robustness":
        argv = ["evaluate", ROBUST, "--robustness", "--agent", "open-loop", "--quick",
                "--out", str(tmp_path / "run"), *opts]
    else:
        from fblin_gym.benchmark.entries import Entry, write_entries

        entries = write_entries([Entry(ENV, "open-loop", label="open-loop")],
                                tmp_path / "e.json")
        argv = ["leaderboard", "--rerun", "--quick", "--entries", str(entries), "--results",
                str(tmp_path / "res"), "--out", str(tmp_path / "pages"), *opts]
    with pytest.raises(_Captured):
        cli.main(argv)
    assert {k: seen[k] for k in ("parallel", "address", "max_parallel", "retries",
                                 "runtime_env", "allow_mixed")} == {
        "parallel": True, "address": "127.0.0.1:1", "max_parallel": 3, "retries": 5,
        "runtime_env": {"env_vars": {"FBLIN_TEST": "1"}}, "allow_mixed": True}
    assert seen["n"] == (10 if command == "robustness" else 1)  # 8 drawn plants + 2 corners
    # without the options: Ray's default retries, no runtime_env, mixed nodes refused
    seen.clear()
    with pytest.raises(_Captured):
        cli.main([a for a in argv if a not in opts[5:10]])
    assert (seen["retries"], seen["runtime_env"], seen["allow_mixed"]) == \
        (executor.DEFAULT_RETRIES, None, False)
