"""Leaderboard rendering from result records, the entries, and reproduction of committed
records."""

import hashlib
import json
import random
import re
import statistics
from pathlib import Path

import pytest

from baselines.run_all import ENTRIES_FILE, REPO, RESULTS_DIR
from fblin_gym.agents import agent_names, make_agent
from fblin_gym.benchmark.entries import (
    Entry,
    load_entries,
    record_path,
    reproduce_command,
    run_entries,
    run_entry,
    skip_reason,
    training_info,
    write_entries,
)
from fblin_gym.benchmark.leaderboard import (
    LINEAR_DYNAMICS_TOLERANCE_DB,
    MAX_CLIPPED_PCT,
    MAX_EFFORT_RATIO,
    QUICK_CHECK_FIELDS,
    REQUIRED_FIELDS,
    compare_quick_check,
    get_field,
    group_rows,
    load_records,
    page_name,
    quick_check_values,
    render,
    validate_record,
)
from fblin_gym.benchmark.protocol import Protocol, evaluate
from fblin_gym.benchmark.results import write_json_atomic
from fblin_gym.benchmark.robustness import evaluate_robustness
from fblin_gym.cli import main
from fblin_gym.envs import benchmark_ids, registered_ids

ENV = "fblin_gym/Duffing-v0"
RESULTS = RESULTS_DIR


def _rec(label, d_tot, ldd=0.5, env=ENV, agent="agent-x", group=None, seed=None,
         config=None, protocol="thesis", steps=None, clipped=0.0, effort=1.01,
         terminated=False):
    """A complete synthetic version-2 record (every REQUIRED_FIELDS entry present)."""
    scoring = {"band": [0.0, 14.0], "d_tot": d_tot, "d_odd": d_tot + 1.0,
               "d_even": d_tot - 1.0, "dnr_tot": 3.0, "suppression_tot": -23.0 - d_tot,
               "suppression_tot_dbmean": -20.0 - d_tot,
               "linear_dynamics_deviation_db": ldd}
    training = None if seed is None else {"algo": "ppo", "seed": seed,
                                          "total_timesteps": steps or 200_000}
    rec = {"format": "fblin_gym.result", "version": 2, "env_id": env,
           "agent": {"name": agent, "config": dict(config or {}), "model": None,
                     "label": label, "group": group},
           "protocol": {"name": protocol, "n_realisations": 10, "n_periods": 5,
                        "n_transient": 1, "seed": 0, "band": [0.0, 14.0], "n_points": None},
           "env_overrides": {},
           "summary": {"scoring": scoring},
           "summary_periods": 5,
           "metrics": {"linear_tracking_error_pct": 1.5, "effort_rms_ratio": effort,
                       "agent_us_per_step": 12.0, "u_max_abs": 0.4, "output_rms_m": 3e-4,
                       "clipped_pct": clipped, "terminated": terminated,
                       "terminated_at_step": 1234 if terminated else None,
                       "terminated_rows": [0] if terminated else []},
           "training": training,
           "provenance": {"git_commit": "0123456789abcdef", "git_dirty": False,
                          "date": "2026-01-02T03:04:05+00:00", "versions": {"numpy": "2"},
                          "command": ["fblin-gym", "leaderboard", "--rerun"],
                          "python": "3.11.7", "machine": {"platform": "Linux", "cpu_count": 2}},
           "quick_check": {"protocol": {"name": "quick", "n_realisations": 3, "n_periods": 3,
                                        "seed": 0, "band": [0.0, 14.0]}, "values": {}},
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
    return re.match(r"\[((?:\\.|[^\]\\])+)\]", cell).group(1)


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
    assert rows[0]["suppression, line-dB mean [dB]"] == "40.00"
    assert "does not preserve the target dynamics" in page
    # overview: same order, link into the env page
    top = _table_rows(render(recs)["README.md"], after="## fblin\\_gym/Duffing-v0")
    assert [_label(r["agent"]) for r in top] == ["best", "mid", "edge", "worst", "gamed"]
    assert "(Duffing-v0.md#best-thesis)" in top[0]["agent"]


def test_clipping_effort_and_unsafe_rules_flag_rows():
    """> 1 % clipped, effort > 10 or an unsafe episode: flagged and listed unranked."""
    recs = {"a.json": _rec("ok", -50.0),
            "b.json": _rec("clip-edge", -55.0, clipped=MAX_CLIPPED_PCT),       # not > 1 %
            "c.json": _rec("clips", -80.0, clipped=MAX_CLIPPED_PCT + 0.01),
            "d.json": _rec("effort-edge", -52.0, effort=MAX_EFFORT_RATIO),      # not > 10
            "e.json": _rec("chatters", -85.0, effort=MAX_EFFORT_RATIO + 0.5),
            "f.json": _rec("unsafe", -99.0, terminated=True),
            "g.json": _rec("everything", -70.0, ldd=9.0, clipped=50.0, terminated=True)}
    rows = {r.label: r for r in group_rows(recs)}
    assert rows["ok"].flags == () and not rows["ok"].flagged
    assert rows["clip-edge"].flags == () and rows["effort-edge"].flags == ()
    assert rows["clips"].flags == ("effort",) and rows["clips"].flagged
    assert rows["chatters"].flags == ("effort",)
    assert rows["unsafe"].flags == ("unsafe",)
    assert rows["everything"].flags == ("lin.-dyn.", "effort", "unsafe")
    page = render(recs)["Duffing-v0.md"]
    table = _table_rows(page)
    assert [_label(r["agent"]) for r in table] == [
        "clip-edge", "effort-edge", "ok", "unsafe", "chatters", "clips", "everything"]
    assert [r["rank"] for r in table] == ["1", "2", "3", "—", "—", "—", "—"]
    by = {_label(r["agent"]): r for r in table}
    assert by["clips"]["clipped [%]"].endswith("⚠")
    assert by["chatters"]["effort"].endswith("⚠")
    assert by["unsafe"]["D_tot [dBc]"].endswith("⚠ unsafe")
    assert "left the safe range at agent sample 1234" in page
    assert "not ranked: lin.-dyn., effort, unsafe" in page
    readme = render(recs)["README.md"]
    for rule in ("clipped at the action bound", "effort ratio", "left the safe range"):
        assert rule in readme


def test_unsafe_record_without_summary_validates_and_renders():
    """An unsafe run too short for an analysis has ``summary: null``; it is not ranked."""
    rec = _rec("diverged", -50.0, terminated=True)
    rec["summary"] = None
    rec["summary_periods"] = 0
    validate_record(rec)
    page = render({"x.json": rec, "y.json": _rec("ok", -40.0)})["Duffing-v0.md"]
    rows = _table_rows(page)
    assert [(_label(r["agent"]), r["rank"]) for r in rows] == [("ok", "1"), ("diverged", "—")]
    assert rows[1]["D_tot [dBc]"].startswith("n/a")
    # a safe record must have its summary
    rec2 = _rec("safe", -50.0)
    rec2["summary"] = None
    with pytest.raises(ValueError, match=r"summary\.scoring\.d_tot"):
        validate_record(rec2, "safe.json")


def test_version_1_records_are_refused():
    rec = _rec("old", -50.0)
    rec["version"] = 1
    with pytest.raises(ValueError, match=r"old\.json: unsupported record version 1"):
        validate_record(rec, "old.json")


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
    envs = benchmark_ids()
    recs = {f"r{k}.json": _rec(f"r{k}", -40.0 - k, env=envs[k % 2],
                               protocol=("thesis", "quick")[k % 3 == 0]) for k in range(9)}
    first = render(recs)
    items = list(recs.items())
    random.Random(1).shuffle(items)
    assert render(dict(items)) == first
    assert sorted(first) == ["Duffing-v0.md", "DuffingIdeal-v0.md", "README.md", "suite.md"]
    page = first["DuffingIdeal-v0.md"]
    assert page.index("## thesis protocol") < page.index("## quick protocol")
    thesis = {_label(r["agent"]) for r in _table_rows(page, "## thesis protocol")}
    quick = {_label(r["agent"]) for r in _table_rows(page, "## quick protocol")}
    assert thesis == {"r1", "r5", "r7"} and quick == {"r3"}


def test_page_names_are_sanitised_and_values_escaped():
    assert page_name("fblin_gym/Duffing-v0") == "Duffing-v0.md"
    other = page_name("mypkg.envs:user/My Plant<1>-v0")  # not a registered fblin_gym task
    digest = hashlib.sha256(b"mypkg.envs:user/My Plant<1>-v0").hexdigest()[:10]
    assert other == f"task-mypkg.envs_user_My_Plant_1_-v0-{digest}.md"
    assert page_name("user/../../etc-v0").startswith("task-user_.._.._etc-v0-")
    assert page_name("user/..").startswith("task-user-")
    evil = "x|y</td><script>alert(1)</script>\n## injected"
    rec = _rec(evil, -50.0, env="user/Ev|l<b>-v0", config={"k": "a|b"})
    pages = render({"e.json": rec})
    evil_page = page_name("user/Ev|l<b>-v0")
    assert evil_page.startswith("task-user_Ev_l_b_-v0-")
    assert sorted(pages) == ["README.md", "suite.md", evil_page]
    for text in pages.values():
        assert "<script>" not in text and "</td>" not in text
        assert "\n## injected" not in text
        assert "&lt;script&gt;" in text
    row = _table_rows(pages[evil_page])[0]  # the pipes did not split the row
    assert "k=a\\|b" in row["configuration"]


def test_submission_guide_lists_every_required_field():
    readme = render({"a.json": _rec("a", -50.0)})["README.md"]
    assert "## How to submit your agent" in readme
    assert "predict(obs, state=None, episode_start=None" in readme
    assert "register_agent" in readme and "entries.json" in readme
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


_FRONTIER_WITHOUT_ENTRIES: set = set()  # frontier tasks whose entries are not committed yet


def test_entries_are_consistent():
    entries = load_entries(ENTRIES_FILE)
    keys = [(e.env_id, e.label) for e in entries]
    assert len(keys) == len(set(keys))
    robust_ids = set(registered_ids("robustness"))
    # the frontier tasks on plants outside the model class have no entries yet
    frontier_ids = set(registered_ids("frontier")) - _FRONTIER_WITHOUT_ENTRIES
    assert {e.env_id for e in entries} == set(benchmark_ids()) | robust_ids | frontier_ids
    for e in entries:
        # a perturbed task is scored by its robustness protocol, and only a perturbed one
        assert e.robustness == (e.env_id in robust_ids), e
    names = set(agent_names())
    for e in entries:
        assert e.agent in names, e
        assert e.model is None or not Path(e.model).is_absolute()
        assert re.fullmatch(r"[A-Za-z0-9._-]+", e.label), e.label
    groups = {}
    for e in entries:
        if e.group:
            groups.setdefault((e.env_id, e.group), set()).add(e.agent)
    assert all(len(agents) == 1 for agents in groups.values())
    # every model-free, non-learned entry can be built now (nothing to skip)
    for e in entries:
        if e.agent != "sb3":
            assert skip_reason(e, REPO) is None, (e, skip_reason(e, REPO))


def test_entries_file_validation(tmp_path):
    e = Entry(ENV, "open-loop", label="open-loop")
    path = write_entries([e, e], tmp_path / "entries.json")
    with pytest.raises(ValueError, match="duplicate"):
        load_entries(path)
    write_json_atomic({"format": "fblin_gym.entries", "version": 1,
                       "entries": [{"env_id": ENV, "agent": "open-loop", "label": "x",
                                    "bogus": 1}]}, path)
    with pytest.raises(ValueError, match=r"entries\[0\] has unknown field\(s\) \['bogus'\]"):
        load_entries(path)
    write_entries([e], path)
    assert load_entries(path) == (e,)
    with pytest.raises(ValueError, match="needs a label"):
        Entry(ENV, "open-loop")


def test_robustness_entries_round_trip_and_reproduce_with_robustness(tmp_path):
    e = Entry("fblin_gym/DuffingPerturbed-v0", "fl-physics", label="fl", robustness=True)
    assert e.to_dict()["robustness"] is True
    assert "robustness" not in Entry(ENV, "open-loop", label="o").to_dict()
    assert load_entries(write_entries([e], tmp_path / "e.json")) == (e,)
    assert reproduce_command(e, quick=False, seed=0) == \
        "fblin-gym evaluate fblin_gym/DuffingPerturbed-v0 --agent fl-physics --robustness"
    bad = Entry("fblin_gym/DuffingPerturbed-v0", "open-loop", label="o", robustness=True,
                env={"kc": 1.0e8})
    with pytest.raises(ValueError, match="robustness entry takes no env overrides"):
        run_entry(bad, tmp_path, REPO, quick=True)


def test_run_all_is_a_thin_wrapper_over_the_entries(tmp_path, capsys):
    from baselines import run_all

    path = write_entries([Entry(ENV, "open-loop", label="open-loop"),
                          Entry(ENV, "no-such-agent", label="ghost")], tmp_path / "e.json")
    assert run_all.main(["--list", "--entries", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and out[0].split()[-1] == "ready"
    assert "agent 'no-such-agent' is not registered" in out[1]
    (tmp_path / "bad.json").write_text('{"format": "fblin_gym.entries", "entries": 3}')
    assert run_all.main(["--entries", str(tmp_path / "bad.json")]) == 2
    assert "run_all: error:" in capsys.readouterr().err


def test_run_entries_skips_unavailable_entries_and_writes_a_valid_record(tmp_path, capsys):
    entries = (Entry(ENV, "no-such-agent", label="missing-agent"),
               Entry(ENV, "mpc-ukf", {}, "fblin_gym/data/models/no_such_model.json",
                     label="missing-model"),
               Entry(ENV, "open-loop", {"bogus": 1}, label="rejected"),
               Entry(ENV, "open-loop", label="open-loop"))
    with pytest.raises(ValueError, match="no entry matches"):
        run_entries(entries, tmp_path, quick=True, only="zzz", root=REPO)
    # --only also matches the record name: one entry of one env
    assert [p.name for p in run_entries(entries, tmp_path / "one", quick=True,
                                        only="Duffing-v0__open-loop", root=REPO)] == \
        ["Duffing-v0__open-loop__quick.json"]
    capsys.readouterr()
    written = run_entries(entries, tmp_path, quick=True, command=["test"], root=REPO)
    out = capsys.readouterr().out
    assert "missing-agent: SKIP (agent 'no-such-agent' is not registered)" in out
    assert "missing-model: SKIP (model file" in out and "rejected: SKIP (agent rejected" in out
    assert "1 record(s) written, 3 entries skipped" in out
    assert written == [record_path(entries[-1], tmp_path, quick=True)]
    assert written[0].name == "Duffing-v0__open-loop__quick.json"
    rec = load_records(tmp_path)[written[0].name]
    assert rec["version"] == 2
    assert rec["agent"]["label"] == "open-loop" and rec["training"] is None
    # a quick record is its own quick check
    assert rec["quick_check"]["values"] == json.loads(json.dumps(quick_check_values(rec)))
    assert rec["reproduce"]["command"] == \
        "fblin-gym evaluate fblin_gym/Duffing-v0 --agent open-loop --quick"
    # the reproduction check used on the committed records passes on a fresh record
    assert _reproduce(rec) == []
    # the CLI renders from that folder
    assert main(["leaderboard", "--results", str(tmp_path), "--out",
                 str(tmp_path / "lb")]) == 0
    page = (tmp_path / "lb" / "Duffing-v0.md").read_text()
    assert f"{rec['summary']['scoring']['d_tot']:.2f}" in page


def test_entry_environment_overrides_reach_the_record_and_the_command(tmp_path):
    e = Entry(ENV, "fl-physics", {"kc_scale": 1.2}, label="stiff", env={"kc": 1.2e8})
    path = run_entry(e, tmp_path, REPO, quick=True, command=["test"])
    assert path.name == "Duffing-v0__stiff__quick.json"
    rec = load_records(tmp_path)[path.name]
    assert rec["env_overrides"] == {"kc": 1.2e8}
    assert rec["agent"]["resolved_config"]["kc"] == pytest.approx(1.44e8)  # 1.2 × 1.2e8
    assert rec["reproduce"]["command"] == ("fblin-gym evaluate fblin_gym/Duffing-v0 --agent "
                                           "fl-physics --config kc_scale=1.2 --env "
                                           "kc=120000000.0 --quick")
    page = render({path.name: rec})["Duffing-v0.md"]
    assert "env kc=120000000.0" in page


def test_unfinished_training_is_skipped_and_training_info_is_read(tmp_path, capsys):
    run = tmp_path / "ppo_duffing_s3"
    run.mkdir()
    (run / "model.zip").write_bytes(b"not loaded: the status check comes first")
    cfg = {"format": "fblin_gym.sb3/1", "algo": "ppo", "status": "training",
           "args": {"seed": 3, "total_timesteps": 12345}}
    write_json_atomic(cfg, run / "config.json")
    entry = Entry(ENV, "sb3", {}, "ppo_duffing_s3/model.zip", label="ppo-s3", group="ppo")
    assert run_entries((entry,), tmp_path / "out", quick=True, root=tmp_path) == []
    assert "not finished (status 'training')" in capsys.readouterr().out

    class Agent:
        config = {"agent": "sb3-ppo", "seed": 7}

    info = training_info(Agent(), run / "model.zip", tmp_path)
    # the agent's own config wins; the run's config.json fills what it lacks
    assert info["seed"] == 7 and info["total_timesteps"] == 12345 and info["algo"] == "ppo"
    assert info["status"] == "training"
    assert info["run_config"] == "ppo_duffing_s3/config.json"
    assert training_info(object(), None, tmp_path) is None


# -- committed records ------------------------------------------------------------------

def _committed_versions() -> set:
    versions = set()
    for p in RESULTS.glob("*.json") if RESULTS.is_dir() else ():
        try:
            versions.add(json.loads(p.read_text()).get("version"))
        except (OSError, ValueError):
            versions.add(None)
    return versions


_VERSIONS = _committed_versions()
needs_v2_records = pytest.mark.skipif(
    _VERSIONS != {2},
    reason=f"the committed records in leaderboards/results/ are version "
           f"{sorted(map(str, _VERSIONS)) or 'none'}, not 2: regenerate them with "
           "`fblin-gym leaderboard --rerun --update` (these tests run again once they are)")


def _committed():
    return load_records(RESULTS) if _VERSIONS == {2} else {}


def _reproducible(rec):
    ag = rec["agent"]
    return ag["name"] in agent_names() and (not ag.get("model")
                                            or (REPO / ag["model"]).is_file())


def _reproduce(rec):
    ag = rec["agent"]
    if ag.get("model_sha256"):
        sha = hashlib.sha256((REPO / ag["model"]).read_bytes()).hexdigest()
        assert sha == ag["model_sha256"], f"model {ag['model']} changed since the record"
    model = str(REPO / ag["model"]) if ag.get("model") else None

    def factory(spec, n):
        return make_agent(ag["name"], spec, n, model=model, **ag["config"])

    qproto = dict(rec["quick_check"]["protocol"])
    if rec.get("kind") == "robustness":
        # the quick check of a robustness record is the robustness protocol on the quick
        # distortion protocol (same plants)
        new = evaluate_robustness(factory, rec["env_id"], base=qproto["name"])
    else:
        new = evaluate(factory, rec["env_id"], Protocol(**qproto),
                       env_kwargs=rec.get("env_overrides") or {}).record
    return compare_quick_check(rec["quick_check"]["values"], new)


# fast and non-trivial first: the oracle (closed loop, exact model) then the others
_PREFERENCE = ("mpc-oracle", "open-loop")


@needs_v2_records
def test_committed_pages_are_rendered_from_the_committed_records():
    recs = _committed()
    from fblin_gym.benchmark.leaderboard import curve_link

    for name, text in render(recs).items():
        path = REPO / "leaderboards" / name
        text = curve_link(text, name, REPO / "leaderboards")  # as write_pages does
        assert path.is_file() and path.read_text() == text, \
            f"{path} is stale: run `fblin-gym leaderboard`"
    for rec in recs.values():
        validate_record(rec)
        assert get_field(rec, "quick_check.protocol.name") == "quick"


@needs_v2_records
def test_every_entry_has_a_committed_record():
    recs = _committed()
    for e in load_entries(ENTRIES_FILE):
        assert record_path(e, RESULTS).name in recs, e


@needs_v2_records
def test_one_committed_record_is_reproduced_by_the_quick_protocol():
    recs = [r for r in _committed().values() if _reproducible(r)]
    if not recs:
        pytest.skip("no committed record with an available agent")
    recs.sort(key=lambda r: (_PREFERENCE.index(r["agent"]["name"])
                             if r["agent"]["name"] in _PREFERENCE else len(_PREFERENCE)))
    assert _reproduce(recs[0]) == []


@pytest.mark.slow
@needs_v2_records
@pytest.mark.parametrize("fname", sorted(_committed()) or ["<none>"])
def test_every_committed_record_is_reproduced(fname):
    rec = _committed().get(fname)
    if rec is None or not _reproducible(rec):
        pytest.skip(f"{fname}: no record or agent/model unavailable")
    assert _reproduce(rec) == []


@needs_v2_records
def test_readme_results_and_versions_are_rendered_from_the_committed_files():
    from baselines import readme

    for rel, names in readme.FILE_BLOCKS.items():
        text = (REPO / rel).read_text(encoding="utf-8")
        assert readme.updated(text, readme.render(REPO, names)) == text, \
            f"{rel}: a generated block is stale: run `python -m baselines.readme --update`"


def test_rl_runs_table_has_one_row_per_committed_policy_with_its_own_figures():
    """The docs/rl.md table is read from each run's config.json, not typed in."""
    import json

    from baselines import readme

    table = readme.render_rl_runs(REPO)
    runs = [p for p in sorted((REPO / "baselines" / "trained").glob("*/config.json"))
            if json.loads(p.read_text()).get("status") == "done"]  # not runs in training
    assert table.count("\n") == len(runs) + 2
    for cfg_path in runs:
        cfg = json.loads(cfg_path.read_text())
        row = next(r for r in table.splitlines() if f"`{cfg_path.parent.name}`" in r)
        assert f"{cfg['final_eval_quick']['d_tot']:.2f}" in row
        assert f"| {cfg['selected']['step']} |" in row


def test_rl_runs_table_leaves_out_runs_still_in_training(tmp_path):
    import json

    from baselines import readme

    for name, status in (("ppo_duffing_s0", "done"), ("ppo_duffing_s1", "training")):
        d = tmp_path / "baselines" / "trained" / name
        d.mkdir(parents=True)
        d.joinpath("config.json").write_text(json.dumps({
            "env_id": "fblin_gym/Duffing-v0", "status": status, "args": {},
            "evaluations": [{"step": 0, "d_tot": -30.0}], "selected": {"step": 0,
                                                                     "d_tot": -30.0}}))
    table = readme.render_rl_runs(tmp_path)
    assert "`ppo_duffing_s0`" in table and "ppo_duffing_s1" not in table
    assert table.count("\n") == 3


def test_a_learned_entry_is_paired_with_the_record_of_its_own_configured_base_law():
    """A residual on ``fl-physics-ukf`` with kc_scale = kq_scale = 0.8 is compared with that
    configuration's record, not with the exact law's (same agent name, other config)."""
    from baselines import readme

    mis = {"kq_scale": 0.8, "kc_scale": 0.8}
    base = {"agent": "fl-physics-ukf", "model": None, "config": dict(mis)}
    rec = {"agent": {"name": "fl-physics-ukf", "model": None, "config": dict(mis)}}
    assert readme.is_base_record(rec, base)
    assert not readme.is_base_record({"agent": {"name": "fl-physics-ukf", "config": {}}}, base)
    assert not readme.is_base_record({"agent": {"name": "fl-physics", "config": mis}}, base)
    mpc = {"agent": "mpc-ukf", "model": "fblin_gym/data/models/beam_pnlss.json", "config": {}}
    assert readme.is_base_record(
        {"agent": {"name": "mpc-ukf", "model": "fblin_gym/data/models/beam_pnlss.json"}}, mpc)
    assert not readme.is_base_record(
        {"agent": {"name": "mpc-ukf", "model": "fblin_gym/data/models/duffing_pnlss.json"}},
        mpc)
