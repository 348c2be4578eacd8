"""Sine-test traces (fblin_gym/benchmark/traces.py): written beside new records by
``evaluate``, re-run for committed records by ``leaderboard --sine-traces``, schema-checked."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fblin_gym.benchmark.traces import (
    check_trace,
    figures_match,
    find_traces,
    rerun_trace,
    trace_is_current,
    validate_trace,
)
from fblin_gym.cli import main

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "leaderboards" / "results"


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    out = tmp_path_factory.mktemp("ev") / "r.json"
    assert main(["evaluate", "fblin_gym/Duffing-v0", "--agent", "fl-physics", "--quick",
                 "--out", str(out), "--no-progress", "--no-plots"]) == 0
    return out


def test_evaluate_writes_the_trace_beside_its_record(evaluated):
    rec = json.loads(evaluated.read_text())
    art = rec["artefacts"]["sine_trace"]
    path = evaluated.parent / art["file"]
    assert art["file"] == "r_sine_trace.json"
    trace = check_trace(path)
    # the same run: the trace's figures are the record's, bit for bit
    assert figures_match(trace, rec, rtol=0.0) == []
    assert trace["figures"]["tracking_error_pct"] == rec["sine"]["tracking_error_pct"]
    # the quick protocol's 4 s sine at 2 Hz: its last period is samples 3500 … 3999
    assert trace["t0"] == pytest.approx(3.5) and trace["period_samples"] == 500
    assert len(trace["agent"]["y"]) == len(trace["open_loop"]["u"]) == 167  # every 3rd
    # the peak input over the scored part bounds the last period's
    assert np.abs(trace["agent"]["u"]).max() <= rec["sine"]["u_max_abs"]
    # the site finds it through the record's manifest (its hash must match)
    records = {evaluated.name: rec}
    assert find_traces(records, evaluated.parent)[evaluated.name][1] == path
    path.write_text(path.read_text().replace('"stride":3', '"stride":3 '))
    assert find_traces(records, evaluated.parent) == {}


def test_rerun_reproduces_a_committed_record_and_refuses_a_changed_one(tmp_path):
    name = "Duffing-v0__fl-physics.json"
    shutil.copy(RESULTS / name, tmp_path / name)
    rec = json.loads((tmp_path / name).read_text())
    trace = rerun_trace(rec, tmp_path / name, ROOT)
    assert figures_match(trace, rec) == []
    assert trace["source"]["command"] == rec["reproduce"]["command"]
    assert trace_is_current(trace, tmp_path / name)
    assert not trace_is_current(trace, RESULTS / "Duffing-v0__open-loop.json")
    # a record whose figures are not those of its command gets no trace
    bad = json.loads(json.dumps(rec))
    bad["sine"]["tracking_error_pct"] *= 1.001
    with pytest.raises(ValueError, match="does not reproduce the record: agent "
                                         "tracking_error_pct"):
        rerun_trace(bad, tmp_path / name, ROOT)
    # nor one whose fields do not give its reproduce command
    bad = json.loads(json.dumps(rec))
    bad["reproduce"]["command"] += " --seed 3"
    with pytest.raises(ValueError, match="not its reproduce command"):
        rerun_trace(bad, tmp_path / name, ROOT)
    robust = json.loads((RESULTS / "BeamPerturbed-v0__mpc-ukf.json").read_text())
    with pytest.raises(ValueError, match="no sine test"):
        rerun_trace(robust, RESULTS / "BeamPerturbed-v0__mpc-ukf.json", ROOT)
    # a changed record file: the trace is no longer current
    (tmp_path / name).write_text((tmp_path / name).read_text() + " ")
    assert not trace_is_current(trace, tmp_path / name)


def test_leaderboard_sine_traces_command(tmp_path, capsys):
    res, out = tmp_path / "results", tmp_path / "pages"
    res.mkdir()
    for n in ("Duffing-v0__open-loop", "BeamPerturbed-v0__open-loop"):
        shutil.copy(RESULTS / f"{n}.json", res)
    argv = ["leaderboard", "--results", str(res), "--out", str(out), "--sine-traces"]
    assert main(argv) == 0
    made = out / "traces" / "Duffing-v0__open-loop.sine.json"
    assert sorted(p.name for p in (out / "traces").iterdir()) == [made.name]
    text = capsys.readouterr().out
    assert "1 made, 0 already current, 1 record(s) without a sine test" in text
    before = made.read_bytes()
    assert main(argv) == 0  # current traces are kept
    assert "0 made, 1 already current" in capsys.readouterr().out
    assert made.read_bytes() == before
    assert main([*argv, "--only", "nothing-like-this"]) == 2
    assert "--only" in capsys.readouterr().err


@pytest.mark.parametrize("change, fragment", [
    (lambda t: t.update(format="other"), "format"),
    (lambda t: t["agent"]["y"].pop(), "agent.y has"),
    (lambda t: t["agent"].update(y_ref=None), "y_ref is required"),
    (lambda t: t.update(dt=-1.0), "dt"),
    (lambda t: t.update(extra=1), "extra"),
    (lambda t: t["agent"]["u"].__setitem__(0, float("nan")), "agent.u.0"),
])
def test_schema_refuses_a_bad_trace(evaluated, change, fragment):
    rec = json.loads(evaluated.read_text())
    trace = json.loads((evaluated.parent / rec["artefacts"]["sine_trace"]["file"]).read_text())
    validate_trace(trace)
    change(trace)
    with pytest.raises(ValueError, match=fragment):
        validate_trace(trace)
