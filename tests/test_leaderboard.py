"""Leaderboard rendering from result records, run_all, and reproduction of committed records."""

import argparse
import hashlib
import json
import random
import re
import statistics
from pathlib import Path

import pytest

from baselines.registry import AGENTS, make_agent
from baselines.run_all import ENTRIES, REPO, Entry, record_path, run_all, training_info
from fblin_gym.benchmark.leaderboard import (
    LINEAR_DYNAMICS_TOLERANCE_DB,
    QUICK_CHECK_FIELDS,
    REQUIRED_FIELDS,
    compare_quick_check,
    get_field,
    load_records,
    quick_check_values,
    render,
    run_leaderboard,
    validate_record,
)
from fblin_gym.benchmark.protocol import Protocol, evaluate
from fblin_gym.benchmark.results import write_json_atomic
from fblin_gym.envs import BENCHMARK_ENVS

ENV = "fblin_gym/Duffing-v0"
RESULTS = REPO / "leaderboards" / "results"


def _rec(label, d_tot, ldd=0.5, env=ENV, agent="agent-x", group=None, seed=None,
         config=None, protocol="thesis", steps=None):
    """A complete synthetic record (every REQUIRED_FIELDS entry present)."""
    scoring = {"band": [0.0, 14.0], "d_tot": d_tot, "d_odd": d_tot + 1.0,
               "d_even": d_tot - 1.0, "dnr_tot": 3.0, "suppression_tot": -23.0 - d_tot,
               "linear_dynamics_deviation_db": ldd}
    training = None if seed is None else {"algo": "ppo", "seed": seed,
                                          "total_timesteps": steps or 200_000}
    rec = {"format": "fblin_gym.result", "version": 1, "env_id": env,
           "agent": {"name": agent, "config": dict(config or {}), "model": None,
                     "label": label, "group": group},
           "protocol": {"name": protocol, "n_realisations": 10, "n_periods": 5,
                        "n_transient": 1, "seed": 0, "band": [0.0, 14.0], "n_points": None},
           "summary": {"scoring": scoring},
           "metrics": {"linear_tracking_error_pct": 1.5, "effort_rms_ratio": 1.01,
                       "agent_us_per_step": 12.0, "u_max_abs": 0.4, "output_rms_m": 3e-4},
           "training": training,
           "provenance": {"git_commit": "0123456789abcdef", "git_dirty": False,
                          "date": "2026-01-02T03:04:05+00:00", "versions": {"numpy": "2"},
                          "command": ["python", "baselines/run_all.py"]},
           "quick_check": {"protocol": {"name": "quick"}, "values": {}},
           "wall_seconds": 1.0}
    return rec


def _table_rows(page: str, after: str = "## thesis protocol"):
    """Rows (header → cell) of the first Markdown table after the text ``after``."""
    section = page.split(after, 1)[1].splitlines()
    start = next(i for i, ln in enumerate(section) if ln.startswith("|"))
    end = next((i for i in range(start, len(section)) if not section[i].startswith("|")),
               len(section))
    lines = section[start:end]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = []
    for ln in lines[2:]:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip().strip("|"))]
        rows.append(dict(zip(header, cells, strict=True)))
    return rows


def _label(cell):
    return re.match(r"\[([^\]]+)\]", cell).group(1)


def test_ranked_by_d_tot_and_3db_flag_ranks_last():
    recs = {"a.json": _rec("mid", -50.0), "b.json": _rec("best", -60.0),
            "c.json": _rec("worst", -40.0),
            "d.json": _rec("gamed", -90.0, ldd=LINEAR_DYNAMICS_TOLERANCE_DB + 0.01),
            "e.json": _rec("edge", -45.0, ldd=LINEAR_DYNAMICS_TOLERANCE_DB)}  # not > 3 dB
    page = render(recs)["Duffing-v0.md"]
    rows = _table_rows(page)
    assert [_label(r["agent"]) for r in rows] == ["best", "mid", "edge", "worst", "gamed"]
    assert [r["rank"] for r in rows] == ["1", "2", "3", "4", "—"]
    assert rows[-1]["lin.-dyn. deviation [dB]"] == "3.01 ⚠"
    assert "⚠" not in rows[2]["lin.-dyn. deviation [dB]"]
    assert rows[0]["D_tot [dBc]"] == "-60.00" and rows[0]["D_odd [dBc]"] == "-59.00"
    assert "does not preserve the target dynamics" in page
    # overview: same order, link into the env page
    top = _table_rows(render(recs)["README.md"], after="## fblin_gym/Duffing-v0")
    assert [_label(r["agent"]) for r in top] == ["best", "mid", "edge", "worst", "gamed"]
    assert "(Duffing-v0.md#best-thesis)" in top[0]["agent"]


def test_seed_group_shows_mean_and_sample_std():
    d = [-50.0, -52.5, -56.0]
    recs = {f"Duffing-v0__ppo-s{s}.json": _rec(f"ppo-s{s}", d[s], ldd=0.1 * (s + 1),
                                               agent="sb3", group="ppo", seed=s)
            for s in (2, 0, 1)}
    recs["Duffing-v0__mpc.json"] = _rec("mpc", -51.0)
    rows = _table_rows(render(recs)["Duffing-v0.md"])
    assert [_label(r["agent"]) for r in rows] == ["ppo", "mpc"]  # mean −52.83 < −51
    ppo = rows[0]
    assert ppo["D_tot [dBc]"] == f"{statistics.mean(d):.2f} ± {statistics.stdev(d):.2f}"
    assert ppo["lin.-dyn. deviation [dB]"] == "0.20 ± 0.10"
    assert ppo["seeds"] == "3 (0, 1, 2)"
    assert ppo["training budget"] == "200k steps"
    assert rows[1]["seeds"] == "—" and rows[1]["D_tot [dBc]"] == "-51.00"


def test_seed_group_flag_uses_the_mean_deviation():
    recs = {f"s{s}.json": _rec(f"s{s}", -70.0, ldd=ldd, group="g", seed=s)
            for s, ldd in enumerate((1.0, 2.0, 7.0))}  # mean 3.33 dB > 3 dB
    recs["ok.json"] = _rec("ok", -40.0)
    rows = _table_rows(render(recs)["Duffing-v0.md"])
    assert [(_label(r["agent"]), r["rank"]) for r in rows] == [("ok", "1"), ("g", "—")]


def test_group_members_must_share_agent_and_configuration():
    recs = {"a.json": _rec("a", -50.0, group="g", seed=0, config={"lr": 1}),
            "b.json": _rec("b", -50.0, group="g", seed=1, config={"lr": 2})}
    with pytest.raises(ValueError, match="share group 'g'"):
        render(recs)


def test_rendering_is_deterministic_and_separates_envs_and_protocols():
    recs = {f"r{k}.json": _rec(f"r{k}", -40.0 - k, env=BENCHMARK_ENVS[k % 2],
                               protocol=("thesis", "quick")[k % 3 == 0]) for k in range(9)}
    first = render(recs)
    items = list(recs.items())
    random.Random(1).shuffle(items)
    assert render(dict(items)) == first
    assert sorted(first) == ["Duffing-v0.md", "DuffingIdeal-v0.md", "README.md"]
    page = first["DuffingIdeal-v0.md"]
    assert page.index("## thesis protocol") < page.index("## quick protocol")
    thesis = {_label(r["agent"]) for r in _table_rows(page, "## thesis protocol")}
    quick = {_label(r["agent"]) for r in _table_rows(page, "## quick protocol")}
    assert thesis == {"r1", "r5", "r7"} and quick == {"r3"}


def test_submission_guide_lists_every_required_field():
    readme = render({"a.json": _rec("a", -50.0)})["README.md"]
    assert "## How to submit your agent" in readme
    assert "predict(obs, state=None, episode_start=None" in readme
    for path in REQUIRED_FIELDS:
        assert f"`{path.rpartition('.')[2]}`" in readme


def test_load_records_names_the_bad_file(tmp_path):
    write_json_atomic(_rec("a", -50.0), tmp_path / "good.json")
    assert list(load_records(tmp_path)) == ["good.json"]
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"broken\.json.*not valid JSON"):
        load_records(tmp_path)
    (tmp_path / "broken.json").unlink()
    rec = _rec("b", -50.0)
    del rec["summary"]["scoring"]["linear_dynamics_deviation_db"]
    write_json_atomic(rec, tmp_path / "incomplete.json")
    with pytest.raises(ValueError, match=r"incomplete\.json.*linear_dynamics_deviation_db"):
        load_records(tmp_path)
    write_json_atomic({"format": "fblin_gym.pnlss"}, tmp_path / "incomplete.json")
    with pytest.raises(ValueError, match=r"incomplete\.json.*fblin_gym\.result"):
        load_records(tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        load_records(tmp_path / "nope")
    with pytest.raises(ValueError, match="no result records"):
        render({})


def test_compare_quick_check_detects_a_change():
    rec = _rec("a", -50.0)
    rec["sine"] = {"tracking_error_pct": 0.1}
    vals = quick_check_values(rec)
    assert set(vals) == set(QUICK_CHECK_FIELDS) and vals["summary.scoring.d_tot"] == -50.0
    assert compare_quick_check(vals, rec) == []
    rec["summary"]["scoring"]["d_tot"] = -50.0 + 1e-3
    assert compare_quick_check(vals, rec) == [
        m for m in compare_quick_check(vals, rec) if m.startswith("summary.scoring.d_tot")]
    assert len(compare_quick_check(vals, rec)) == 1
    del rec["sine"]
    assert any(m.startswith("sine.") for m in compare_quick_check(vals, rec))


def test_entries_are_consistent():
    keys = [(e.env_id, e.label) for e in ENTRIES]
    assert len(keys) == len(set(keys))
    assert {e.env_id for e in ENTRIES} == set(BENCHMARK_ENVS)
    for e in ENTRIES:
        assert e.model is None or not Path(e.model).is_absolute()
        assert re.fullmatch(r"[A-Za-z0-9._-]+", e.label), e.label
    groups = {}
    for e in ENTRIES:
        if e.group:
            groups.setdefault((e.env_id, e.group), set()).add(e.agent)
    assert all(len(agents) == 1 for agents in groups.values())


def test_run_all_skips_unavailable_entries_and_writes_a_valid_record(tmp_path, capsys):
    entries = (Entry(ENV, "no-such-agent", label="missing-agent"),
               Entry(ENV, "mpc-ukf", {}, "baselines/models/no_such_model.json",
                     label="missing-model"),
               Entry(ENV, "open-loop", {"bogus": 1}, label="rejected"),
               Entry(ENV, "open-loop", label="open-loop"))
    with pytest.raises(ValueError, match="no entry matches"):
        run_all(tmp_path, quick=True, only="zzz", entries=entries)
    written = run_all(tmp_path, quick=True, entries=entries, command=["test"])
    out = capsys.readouterr().out
    assert "missing-agent: SKIP (agent 'no-such-agent' is not registered)" in out
    assert "missing-model: SKIP (model file" in out and "rejected: SKIP (agent rejected" in out
    assert written == [record_path(entries[-1], tmp_path, quick=True)]
    assert written[0].name == "Duffing-v0__open-loop__quick.json"
    rec = load_records(tmp_path)[written[0].name]
    assert rec["agent"]["label"] == "open-loop" and rec["training"] is None
    # a quick record is its own quick check
    assert rec["quick_check"]["values"] == json.loads(json.dumps(quick_check_values(rec)))
    assert rec["reproduce"]["command"] == \
        "fblin-gym evaluate fblin_gym/Duffing-v0 --agent open-loop --quick"
    # CLI entry point renders from that folder
    run_leaderboard(argparse.Namespace(results=str(tmp_path), out=str(tmp_path / "lb"),
                                       rerun=False, quick=False))
    page = (tmp_path / "lb" / "Duffing-v0.md").read_text()
    assert f"{rec['summary']['scoring']['d_tot']:.2f}" in page
    with pytest.raises(ValueError, match="duplicate"):
        run_all(tmp_path, quick=True, entries=entries[-1:] * 2)


def test_unfinished_training_is_skipped_and_training_info_is_read(tmp_path, capsys):
    run = tmp_path / "ppo_duffing_s3"
    run.mkdir()
    (run / "model.zip").write_bytes(b"not loaded: the status check comes first")
    cfg = {"format": "fblin_gym.sb3/1", "algo": "ppo", "status": "training",
           "args": {"seed": 3, "total_timesteps": 12345}}
    write_json_atomic(cfg, run / "config.json")
    entry = Entry(ENV, "sb3", {}, str(run / "model.zip"), label="ppo-s3", group="ppo")
    assert run_all(tmp_path / "out", quick=True, entries=(entry,)) == []
    assert "not finished (status 'training')" in capsys.readouterr().out

    class Agent:
        config = {"agent": "sb3-ppo", "seed": 7}

    info = training_info(Agent(), run / "model.zip")
    # the agent's own config wins; the run's config.json fills what it lacks
    assert info["seed"] == 7 and info["total_timesteps"] == 12345 and info["algo"] == "ppo"
    assert info["status"] == "training"
    assert training_info(object(), None) is None


# -- committed records ------------------------------------------------------------------

def _committed():
    return load_records(RESULTS) if RESULTS.is_dir() and any(RESULTS.glob("*.json")) else {}


def _reproducible(rec):
    ag = rec["agent"]
    return ag["name"] in AGENTS and (not ag.get("model") or (REPO / ag["model"]).is_file())


def _reproduce(rec):
    ag = rec["agent"]
    if ag.get("model_sha256"):
        sha = hashlib.sha256((REPO / ag["model"]).read_bytes()).hexdigest()
        assert sha == ag["model_sha256"], f"model {ag['model']} changed since the record"
    p = dict(rec["quick_check"]["protocol"])
    p["band"] = tuple(p["band"])
    if p.get("extended_band") is not None:
        p["extended_band"] = tuple(p["extended_band"])
    model = str(REPO / ag["model"]) if ag.get("model") else None
    new = evaluate(lambda n: make_agent(ag["name"], rec["env_id"], n, model=model,
                                        **ag["config"]), rec["env_id"], Protocol(**p)).record
    return compare_quick_check(rec["quick_check"]["values"], new)


# fast and non-trivial first: the oracle (closed loop, exact model) then the others
_PREFERENCE = ("mpc-oracle", "open-loop")


def test_committed_pages_are_rendered_from_the_committed_records():
    recs = _committed()
    if not recs:
        pytest.skip("no committed result records")
    for name, text in render(recs).items():
        path = REPO / "leaderboards" / name
        assert path.is_file() and path.read_text() == text, \
            f"{path} is stale: run `fblin-gym leaderboard`"
    for rec in recs.values():
        validate_record(rec)
        assert get_field(rec, "quick_check.protocol.name") == "quick"


def test_one_committed_record_is_reproduced_by_the_quick_protocol():
    recs = [r for r in _committed().values() if _reproducible(r)]
    if not recs:
        pytest.skip("no committed record with an available agent")
    recs.sort(key=lambda r: (_PREFERENCE.index(r["agent"]["name"])
                             if r["agent"]["name"] in _PREFERENCE else len(_PREFERENCE)))
    assert _reproduce(recs[0]) == []


@pytest.mark.slow
@pytest.mark.parametrize("fname", sorted(_committed()) or ["<none>"])
def test_every_committed_record_is_reproduced(fname):
    rec = _committed().get(fname)
    if rec is None or not _reproducible(rec):
        pytest.skip(f"{fname}: no record or agent/model unavailable")
    assert _reproduce(rec) == []
