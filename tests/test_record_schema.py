"""The typed result record: the committed JSON Schema and docs table are generated from it,
every committed record is valid against the schema, and the schema rejects broken records."""

import copy
import json
from pathlib import Path

import jsonschema
import pytest

from fblin_gym.benchmark import record_schema
from fblin_gym.benchmark.results import RESULT_FORMAT

REPO = Path(__file__).resolve().parents[1]


def _committed_records() -> dict:
    """Every committed ``fblin_gym.result`` file (leaderboards and baselines)."""
    out = {}
    for pattern in ("leaderboards/results/*.json", "leaderboards/studies/*.json",
                    "baselines/**/*.json"):
        for p in sorted(REPO.glob(pattern)):
            if p.stat().st_size > 20_000_000:
                continue
            data = json.loads(p.read_text(encoding="utf-8"))
            if isinstance(data, dict) and data.get("format") == RESULT_FORMAT["format"]:
                out[str(p.relative_to(REPO))] = data
    return out


@pytest.fixture(scope="module")
def validator():
    schema = record_schema.load_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_committed_schema_and_docs_table_are_generated_from_the_models():
    assert record_schema.check() == [], \
        "stale: run `python -m fblin_gym.benchmark.record_schema --update`"
    text = (REPO / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert record_schema.record_table() in text
    # every top-level key of the model is a row of the table
    for key in record_schema.Record.model_fields:
        assert f"| `{key}` |" in text, key


def test_every_committed_record_is_valid(validator):
    recs = _committed_records()
    kinds = {(r.get("kind"), "sine" in r, bool(r.get("training"))) for r in recs.values()}
    # every kind of record is among them: evaluations with and without a sine test,
    # robustness records, learned agents with training information
    assert {(None, True, False), (None, False, False), ("robustness", False, False),
            ("robustness", False, True), (None, True, True)} <= kinds
    bad = {name: [f"{list(e.path)}: {e.message[:120]}" for e in validator.iter_errors(r)][:3]
           for name, r in recs.items()}
    assert not {k: v for k, v in bad.items() if v}


def _errors(validator, rec) -> list[str]:
    """Paths of the errors, including those inside ``anyOf`` branches (``x or null``)."""
    out = []

    def walk(errs):
        for e in errs:
            out.append(".".join(map(str, e.absolute_path)) or e.message)
            walk(e.context or ())

    walk(validator.iter_errors(rec))
    return out


def test_schema_rejects_broken_records(validator):
    recs = _committed_records()
    plain = copy.deepcopy(recs["leaderboards/results/Duffing-v0__fl-physics.json"])
    robust = copy.deepcopy(recs["leaderboards/results/DuffingPerturbed-v0__mpc-ukf.json"])
    assert _errors(validator, plain) == [] and _errors(validator, robust) == []

    r = copy.deepcopy(plain)
    del r["env_id"]
    assert any("env_id" in e for e in _errors(validator, r))
    r = copy.deepcopy(plain)
    r["summary"]["scoring"]["d_tot"] = "-30 dB"
    assert "summary.scoring.d_tot" in _errors(validator, r)
    r = copy.deepcopy(plain)
    r["summary"]["scoring"]["band"] = [0.0, 14.0, 20.0]
    assert "summary.scoring.band" in _errors(validator, r)
    r = copy.deepcopy(plain)
    r["sumary"] = {}
    assert any("sumary" in e for e in _errors(validator, r))
    r = copy.deepcopy(plain)
    r["version"] = 1
    assert "version" in _errors(validator, r)
    r = copy.deepcopy(plain)
    r["metrics"]["terminated"] = "no"
    assert "metrics.terminated" in _errors(validator, r)
    r = copy.deepcopy(robust)
    del r["plants"][3]["name"]
    assert "plants.3" in _errors(validator, r)
    r = copy.deepcopy(robust)
    r["summary"]["resonance"] = {"d_tot": -3.0}  # a band block without its band
    assert "summary.resonance" in _errors(validator, r)


def test_a_fresh_record_is_valid(validator):
    from fblin_gym.benchmark.open_loop import OpenLoopAgent
    from fblin_gym.benchmark.protocol import evaluate
    from fblin_gym.benchmark.results import to_jsonable

    ev = evaluate(lambda spec, n: OpenLoopAgent(spec.observation_layout),
                  "fblin_gym/Duffing-v0", "quick", agent_info={"name": "open-loop"},
                  open_loop=True, sine=True)
    assert _errors(validator, json.loads(json.dumps(to_jsonable(ev.record)))) == []


def test_docs_markers_are_required(tmp_path):
    with pytest.raises(ValueError, match="record-table:start"):
        record_schema.updated_docs("no markers here")
