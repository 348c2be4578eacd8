"""The metric registry: one entry shows a metric on the leaderboard pages and in a sweep
summary; entries are validated; the robustness worst case follows each metric's direction."""

import copy
import json
import re
from pathlib import Path

import pytest

from fblin_gym.benchmark import metrics as reg
from fblin_gym.benchmark.leaderboard import render
from fblin_gym.benchmark.metrics import Metric, by_column, get_metric, register, unregister
from fblin_gym.benchmark.sweep import parse_sweep, summary_rows

REPO = Path(__file__).resolve().parents[1]
RECORD = REPO / "leaderboards" / "results" / "Duffing-v0__fl-physics.json"


@pytest.fixture
def dummy_metric():
    """A metric ``metrics.dummy_score`` registered for one test, removed afterwards."""
    before = {v: reg.view(v) for v in reg.VIEWS}
    m = register(Metric("dummy_score", "metrics.dummy_score", "dummy score [dB]",
                        "dummy score", "dB", "A test figure.", fmt=".3f",
                        views={"leaderboard": 100, "overview": 100, "sweep": 100,
                               "summary": 100}))
    yield m
    unregister("dummy_score")
    assert {v: reg.view(v) for v in reg.VIEWS} == before


def _table(page: str, after: str) -> list[dict]:
    """Rows (header → cell) of the first Markdown table after the text ``after``."""
    lines = page.split(after, 1)[1].splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    return [dict(zip(header, [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip("|"))],
                     strict=True)) for ln in lines[start + 2:end]]


def test_a_registered_metric_is_a_column_of_the_leaderboard_pages(dummy_metric):
    rec = json.loads(RECORD.read_text())
    a, b = copy.deepcopy(rec), copy.deepcopy(rec)
    a["metrics"]["dummy_score"] = 4.25
    b["agent"]["label"] = "other"
    pages = render({"Duffing-v0__a.json": a, "Duffing-v0__b.json": b})
    rows = _table(pages["Duffing-v0.md"], "## thesis protocol")
    assert [r["dummy score [dB]"] for r in rows] == ["4.250", "n/a"]
    # right of the last built-in column, before the training budget
    head = list(rows[0])
    assert head.index("dummy score [dB]") == \
        head.index("µs/step, compiled loop (rollout difference)") + 1
    top = _table(pages["README.md"], "Top entries")
    assert sorted(r["dummy score [dB]"] for r in top) == ["4.250", "n/a"]
    # and in the summary `fblin-gym evaluate` prints
    from fblin_gym.benchmark.results import format_record

    assert "   dummy score 4.250 dB\n" in format_record(a)
    assert "   dummy score n/a dB\n" in format_record(b)


def test_a_registered_metric_is_a_column_of_the_sweep_summary(dummy_metric, tmp_path):
    sw = parse_sweep({"protocol": "quick", "envs": ["fblin_gym/Duffing-v0"],
                      "agents": ["open-loop"], "env_grid": {"kc": [1e8, 1.2e8]}})
    c0 = sw.cells[0]
    rec = {"metrics": {"dummy_score": -7.5, "terminated": False},
           "summary": {"scoring": {"d_tot": -20.0}},
           "provenance": {"sweep": {"config_hash": c0.full_hash}}}
    (tmp_path / c0.record_name).write_text(json.dumps(rec))
    rows = summary_rows(sw, tmp_path)
    assert [r["status"] for r in rows] == ["ok", "pending"]
    assert rows[0]["dummy_score_db"] == -7.5 and rows[1]["dummy_score_db"] is None
    assert rows[0]["d_tot_db"] == -20.0 and rows[0]["wall_seconds"] is None
    cols = list(rows[0])
    assert cols.index("dummy_score_db") == cols.index("wall_seconds") + 1


def test_registry_refuses_bad_and_duplicate_entries():
    kw = {"name": "x", "path": "metrics.x", "header": "x", "label": "x", "unit": "",
          "doc": "x"}
    for bad, match in [({"worse": "up"}, "worse must be one of"),
                       ({"convention": "rms"}, "convention must be one of"),
                       ({"views": {"page": 1}}, r"unknown view\(s\) \['page'\]"),
                       ({"path": "metrics..x"}, "dotted path"),
                       ({"fmt": "%d"}, "[Ff]ormat")]:
        with pytest.raises(ValueError, match=match):
            Metric(**{**kw, **bad})
    with pytest.raises(ValueError, match=r"path 'summary\.scoring\.d_tot' is already"):
        register(Metric(**{**kw, "path": "summary.scoring.d_tot"}))
    with pytest.raises(KeyError, match="no metric named 'nope'"):
        get_metric("nope")
    with pytest.raises(ValueError, match="view must be one of"):
        reg.view("page")


def test_entries_know_their_column_band_path_and_worst_case():
    assert by_column("d_tot_db") is get_metric("d_tot")
    assert get_metric("suppression_odd_dbmean").in_band("resonance") == \
        "summary.resonance.suppression_odd_dbmean"
    # D is worse when higher, suppression when lower; None and NaN are ignored
    assert get_metric("d_tot").worst([-30.0, None, -20.5, float("nan")]) == -20.5
    assert get_metric("suppression_tot").worst([12.0, 3.5, None]) == 3.5
    assert get_metric("d_tot").worst([None]) is None
    with pytest.raises(ValueError, match="no direction"):
        get_metric("wall_seconds").worst([1.0])


def test_committed_robustness_record_summary_is_the_registry_worst_case():
    """The worst case of each robustness metric over the committed plants is the summary."""
    from fblin_gym.benchmark.robustness import plant_value

    rec = json.loads((REPO / "leaderboards/results/DuffingPerturbed-v0__mpc-ukf.json")
                     .read_text())
    ms = reg.view("robustness")
    from fblin_gym.benchmark.score import SCORE_KEYS

    # the noise-normalised score and its spread (the worst plant's: tests/test_score.py)
    scores = {k for keys in SCORE_KEYS.values() for k in keys}
    assert [m.key for m in ms if m.path.startswith("summary.scoring.")] == \
        [k for k in rec["summary"]["scoring"] if k != "band" and k not in scores]
    for m in ms:
        vals = [plant_value(p, m) for p in rec["plants"]]
        top = max(vals) if m.worse == "higher" else min(vals)
        block = rec["summary"]["scoring"] if m.path.startswith("summary.") else rec["metrics"]
        assert block[m.key] == top, m.name
