"""Scale-out without a cluster: canonical cell hashes, the grid limit, shards and lock-file
claims, exit codes, per-cell logs and summaries, tune's storage checks, train_many's resume
and an interrupted training (the multi-node runs are in test_scale_cluster.py)."""

import csv
import hashlib
import json
import os
import threading
import time
from pathlib import Path

import pytest

from fblin_gym import cli
from fblin_gym.benchmark.sweep import Claims, load_sweep, parse_shard, parse_sweep, run_sweep

ENV = "fblin_gym/Duffing-v0"
BASE = {"protocol": "quick", "envs": [ENV], "agents": ["open-loop"]}


def _hash(obj) -> str:
    """The configuration hash, computed here from its definition (SHA-256 of sorted JSON)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# -- canonical hashing ---------------------------------------------------------------------


def test_equal_settings_hash_equally_however_they_are_written():
    cells = parse_sweep({**BASE, "env_grid": {"kc": [1.1e8]}}).cells
    (as_int,) = parse_sweep({**BASE, "env_grid": {"kc": [110000000]}}).cells
    assert cells[0].full_hash == as_int.full_hash
    # an explicit default is no override
    (plain,) = parse_sweep(BASE).cells
    (explicit,) = parse_sweep({**BASE, "env": {"kc": 1e8}}).cells
    assert explicit.full_hash == plain.full_hash and explicit.name == plain.name
    assert explicit.env == {"kc": 1e8}  # the cell still evaluates what the file says
    with pytest.raises(ValueError, match="same settings"):
        parse_sweep({**BASE, "env_grid": {"kc": [1e8, 100000000]}})


def test_hashes_already_in_canonical_form_are_unchanged():
    """No override, or a float override off the default: the hash is the SHA-256 of the same
    settings dictionary as before canonicalisation."""
    from fblin_gym.envs import env_spec

    for grid, overrides in (({}, {}), ({"kc": [1.2e8]}, {"kc": 1.2e8}),
                            ({"noise_std": [1e-6]}, {"noise_std": 1e-6})):
        (c,) = parse_sweep({**BASE, "env_grid": grid}).cells
        proto = env_spec(ENV).with_overrides(**overrides).protocol("quick", seed=0)
        settings = {"env_id": ENV, "env_overrides": overrides, "agent": "open-loop",
                    "config": {}, "protocol": proto.to_dict(), "model_sha256": None}
        assert c.full_hash == _hash(settings)
        assert c.name.endswith("_" + _hash(settings)[:10])


def test_evaluate_names_its_run_folder_with_the_same_canonical_hash(tmp_path):
    (c,) = parse_sweep({**BASE, "env": {"kc": 110000000}}).cells
    spec_o = cli._spec(ENV).with_overrides(kc=1.1e8)
    settings = cli._settings(spec_o, "open-loop", {}, None, spec_o.protocol("quick", seed=0))
    assert _hash(settings) == c.full_hash


# -- limits and options checked before any work --------------------------------------------


def test_a_grid_of_1e20_cells_is_refused_from_its_axes(tmp_path):
    grid = {f"x{i}": list(range(10)) for i in range(20)}  # 20 axes of 10 values
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"100000000000000000000 cells .* more than the limit "
                                         r"of MAX_CELLS = 100000"):
        parse_sweep({**BASE, "env_grid": grid})
    assert time.perf_counter() - t0 < 5  # nothing was expanded


def test_empty_out_and_bad_shards_are_refused(tmp_path, capsys):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(BASE))
    assert cli.main(["sweep", str(path), "--out", "", "--no-ray"]) == 2
    assert "--out must name a folder" in capsys.readouterr().err
    for bad in ("2/2", "x", "-1/3", "1/0"):
        with pytest.raises(ValueError, match="--shard must be I/N"):
            parse_shard(bad)
    assert parse_shard("1/3") == (1, 3)
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--shard", "3/3"]) == 2
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--shard", "0/2",
                     "--address", "auto"]) == 2
    assert "only apply on Ray" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_an_unreachable_cluster_is_exit_status_2(tmp_path, capsys):
    pytest.importorskip("ray")
    path = tmp_path / "s.json"
    path.write_text(json.dumps(BASE))
    rc = cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--address",
                   "127.0.0.1:1", "--no-progress", "--no-plots"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "cannot reach the Ray cluster at 127.0.0.1:1" in err
    assert len(err.splitlines()) == 1
    assert not list((tmp_path / "o").glob("Duffing-v0_*.json"))


# -- claims ----------------------------------------------------------------------------------


def test_claims_are_exclusive_released_and_expire(tmp_path):
    a, b = Claims(tmp_path, timeout=60), Claims(tmp_path, timeout=60)
    try:
        assert a.claim("cell") and not b.claim("cell")
        a.release("cell")
        assert b.claim("cell") and not a.claim("cell")
        # a claim not refreshed for longer than the timeout (its driver died) expires
        old = time.time() - 120
        os.utime(b.path("cell"), (old, old))
        assert a.claim("cell") and not b.claim("cell")
        assert json.loads(a.path("cell").read_text())["pid"] == os.getpid()
    finally:
        a.close()
        b.close()
    assert not list((tmp_path / "claims").iterdir())  # closed: every claim released


def test_a_held_claim_is_refreshed_and_not_taken_over(tmp_path):
    a, b = Claims(tmp_path, timeout=0.8), Claims(tmp_path, timeout=0.8)
    try:
        assert a.claim("cell")
        time.sleep(1.5)  # longer than the timeout, but a's thread refreshes it
        assert not b.claim("cell")
    finally:
        a.close()
        b.close()


# -- shards, logs, summaries, exit codes (no Ray) ----------------------------------------------


def test_two_shard_drivers_on_one_folder_do_every_cell_exactly_once(tmp_path, capsys):
    """Two drivers (threads: the claims are files, as between processes) run the same shard
    of one folder at once and share its cells: each cell is evaluated by exactly one of them.
    The other shard's cells stay pending; --collect reports them, and exits with 0 once the
    other shard has run."""
    data = {**BASE, "env_grid": {"kc": [0.9e8, 1.1e8, 1.2e8, 1.3e8, 1.4e8]}}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "out"
    sw = load_sweep(path)
    results, errors = [], []

    def drive():
        try:
            results.append(run_sweep(sw, out, parallel=False, progress=False, plot=False,
                                     shard=(0, 2)))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    drivers = [threading.Thread(target=drive) for _ in range(2)]
    for d in drivers:
        d.start()
    for d in drivers:
        d.join(600)
    assert not errors and len(results) == 2
    assert sum(r.evaluated for r in results) == 3  # cells 0, 2, 4, each once
    assert sum(r.evaluated + r.claimed_elsewhere + r.skipped for r in results) == 6
    for c in sw.cells:
        done = (out / c.record_name).is_file()
        assert done == (c.index % 2 == 0)
        if done:
            rec = json.loads((out / c.record_name).read_text())
            assert rec["provenance"]["sweep"]["attempts"] == 1
            log = (out / "logs" / f"{c.name}.log").read_text()
            assert "status: ok" in log and c.reproduce_command() in log
    assert not list((out / "claims").iterdir())
    # --collect writes the summary from what is there
    capsys.readouterr()
    collect = ["sweep", str(path), "--out", str(out), "--collect", "--no-plots"]
    assert cli.main(collect) == 1
    assert "3 cell(s) done, 0 failed, 2 not run yet" in capsys.readouterr().out
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["ok", "pending", "ok", "pending", "ok"]
    assert cli.main(["sweep", str(path), "--out", str(out), "--shard", "1/2", "--no-progress",
                     "--no-plots"]) == 0
    assert "2 cell(s) evaluated" in capsys.readouterr().out
    assert cli.main(collect) == 0
    assert "5 cell(s) done" in capsys.readouterr().out


def test_failed_cells_are_exit_status_1_with_a_log_and_attempts(tmp_path, capsys):
    data = {"protocol": "quick", "envs": [ENV], "agents": ["fl-physics-ukf"],
            "env_grid": {"noise_std": [3.8e-6, 0.0]}}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--no-ray", "--no-progress",
                     "--no-plots"]) == 1
    ok, bad = load_sweep(path).cells
    fail = json.loads((out / bad.failure_name).read_text())
    assert fail["attempts"] == 1 and fail["error"]["type"] == "ValueError"
    log = (out / "logs" / f"{bad.name}.log").read_text()
    assert "status: failed" in log and "noiseless" in log
    assert (out / ok.record_name).is_file()
    assert "failed after 1 attempt(s)" in capsys.readouterr().err


# -- tune: storage and arguments ------------------------------------------------------------


def _tune_error(argv, capsys) -> str:
    pytest.importorskip("optuna")
    from baselines.rl import tune

    with pytest.raises(SystemExit) as e:
        tune.main(["--algo", "ppo", "--out", "rl_x.json", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(("storage", "match"), [
    ("sqlite:///notdb.db", "--storage .*notdb.db: not an SQLite database"),
    ("sqlite:////proc/cpuinfo", "--storage"),
    ("sqlite:///adir", "--storage .*adir is a directory"),
    ("sqlite://", "--storage sqlite://: an SQLite storage needs a file"),
    ("nosuch://x", "--storage nosuch://x: cannot be used"),
    ("postgresql://u:secret@127.0.0.1:1/db", "--storage postgresql://u:\\*\\*\\*@"),
    ("not a url", "--storage must be a database URL"),
])
def test_tune_refuses_bad_storage_in_one_line(tmp_path, monkeypatch, capsys, storage, match):
    import re

    monkeypatch.chdir(tmp_path)
    (tmp_path / "notdb.db").write_text("root:x:0:0:root:/root:/bin/bash\n")
    (tmp_path / "adir").mkdir()
    err = _tune_error(["--storage", storage], capsys)
    assert re.search(match, err), err
    assert "secret" not in err and "root:x" not in err
    assert not (tmp_path / "runs").exists()


def test_tune_refuses_a_foreign_config_and_an_escaping_study(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    err = _tune_error(["--config", "/etc/passwd"], capsys)
    assert "--config /etc/passwd: not a JSON training configuration" in err
    assert "root" not in err.replace("/etc/passwd", "")
    err = _tune_error(["--study", "../../x"], capsys)
    assert "--study must be a plain name" in err
    assert not (tmp_path / "runs").exists() and not (tmp_path.parent.parent / "x").exists()


# -- train_many resume and an interrupted training ------------------------------------------


def _tiny_config(folder: Path) -> Path:
    fields = {"env_id": "fblin_gym/DuffingIdeal-v0", "n_points": 20, "eval_freq": 128,
              "eval_points": 20, "final_eval": False, "net_arch": [16, 16],
              "total_timesteps": 128, "n_envs": 2, "n_steps": 64, "batch_size": 32,
              "n_epochs": 1}
    path = folder / "rl_tiny.json"
    path.write_text(json.dumps({"args": fields}))
    return path


def test_train_many_rerun_retrains_nothing_and_restarts_the_unfinished(tmp_path, capsys,
                                                                      monkeypatch):
    pytest.importorskip("stable_baselines3")
    from baselines.rl import train_many

    cfg = _tiny_config(tmp_path)
    monkeypatch.chdir(tmp_path)
    argv = ["--algo", "ppo", "--config", str(cfg), "--seeds", "0", "--out-root", "rel",
            "--no-progress"]
    assert train_many.main(argv) == 0
    run = tmp_path / "rel" / "ppo_duffingideal_s0"
    out = capsys.readouterr().out
    assert f"  {run}" in out and "[eval] step" in out  # relative: under the cwd
    stamp = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    assert train_many.main(argv) == 0
    out = capsys.readouterr().out
    assert "nothing to train" in out and "done with the same configuration" in out
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == stamp
    # another configuration in the same folder is refused (the name ignores the fields)
    with pytest.raises(SystemExit) as e:
        train_many.main([*argv, "--", "--learning-rate", "0.001"])
    assert e.value.code == 2
    assert "done with another configuration; pass --force" in capsys.readouterr().err
    # an interrupted run is trained again, and says so
    data = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**data, "status": "interrupted"}))
    assert train_many.main(argv) == 0
    out = capsys.readouterr().out
    assert "status 'interrupted'" in out and "restarting from step 0" in out
    assert json.loads((run / "config.json").read_text())["status"] == "done"


def test_ctrl_c_during_training_saves_an_interrupted_run(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    import dataclasses

    from baselines.rl import train_ppo
    from baselines.rl.config import parse_args
    from baselines.rl.training import TrainingInterrupted, train

    cfg = _tiny_config(tmp_path)
    args = parse_args(train_ppo.Args, ["--config", str(cfg), "--progress", "false",
                                       "--total-timesteps", "512"])
    args = dataclasses.replace(args, out_dir=str(tmp_path / "run"), log_dir=str(tmp_path / "run"))

    def stop(sc):
        if sc["step"] >= 128:
            raise KeyboardInterrupt

    with pytest.raises(TrainingInterrupted, match="status 'interrupted'"):
        train("ppo", args, train_ppo.build(args), on_eval=stop)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["status"] == "interrupted" and saved["timesteps"] == 128
    assert (tmp_path / "run" / "model.zip").is_file()
    assert "[eval] step 128" in capsys.readouterr().out
