"""The conditions of the leaderboard entries: privileged observers, kept base laws, timing.

Checked from the committed records against independent facts: the filters the observer and
the base law actually build, the step each committed run selected (its ``config.json``), the
pages as committed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from fblin_gym.benchmark import conditions as cond
from fblin_gym.benchmark.leaderboard import group_rows, load_records
from fblin_gym.benchmark.results import format_record

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "leaderboards" / "results"


@pytest.fixture(scope="module")
def records():
    return load_records(RESULTS)


@pytest.fixture(scope="module")
def rows(records):
    return group_rows(records)


def _learned(records):
    return {f: r for f, r in records.items() if r.get("training")}


def test_no_ranked_entry_uses_a_privileged_observer(rows):
    ranked = [r for r in rows if not r.flagged]
    assert ranked
    for row in ranked:
        assert all(cond.privileged_observer(rec) is None for rec in row.records), row.label
    flagged = {(r.env_id.split("/")[-1], r.label) for r in rows
               if cond.PRIVILEGED_OBSERVER in r.flags}
    # the residuals whose UKF observer runs on the exact nominal plant while the base law
    # knows only its mis-modelled plant (Duffing-v0) or the identified model (BeamPerturbed)
    assert flagged == {
        ("Duffing-v0", f"{a}-res-fl-physics-ukf-kc0.8-kq0.8") for a in ("ppo", "sac", "td3")
    } | {("BeamPerturbed-v0", f"{a}-res-mpc-ukf") for a in ("ppo", "sac", "td3")}


def _ukf_model(agent):
    """The PNLSS model of the UKF inside an agent or observer (None without one)."""
    for obj in (agent, getattr(agent, "observer", None), getattr(agent, "ukf", None)):
        ukf = getattr(obj, "ukf", None) if obj is not None else None
        if ukf is not None and hasattr(ukf, "model"):
            return ukf.model
    return None


def test_the_rule_matches_the_filters_the_agents_build(records):
    """Privileged ⇔ the observer's filter model differs from every model the base law has.

    Independent of the rule's labels: the observer and the base law are rebuilt from the
    record's configuration, and their filter models compared numerically.
    """
    from baselines.rl.observers import build_observer
    from fblin_gym.agents import make_agent
    from fblin_gym.envs import env_spec

    seen = {}
    for rec in _learned(records).values():
        rc = rec["agent"]["resolved_config"]
        obs, base = rc.get("observer_spec"), rc.get("base_spec")
        if not obs or "ukf" not in obs["kind"] or not base:
            assert cond.privileged_observer(rec) is None
            continue
        key = (rec["env_id"], json.dumps(obs, sort_keys=True), json.dumps(base, sort_keys=True))
        if key not in seen:
            spec = env_spec(rec["env_id"])
            o = build_observer(obs, spec, 1)
            b = make_agent(base["agent"], spec, 1, **(base.get("config") or {}))
            # a stacked observer (ukf-err+history): the filter of its UKF part
            ukf = next(x.ukf for x in getattr(o, "observers", [o]) if hasattr(x, "ukf"))
            mo, mb = ukf.model, _ukf_model(b)
            assert mo is not None and mb is not None, key
            same = (mo.A.shape == mb.A.shape and np.allclose(mo.A, mb.A, rtol=1e-12, atol=0)
                    and np.allclose(mo.E, mb.E, rtol=1e-12, atol=0))
            seen[key] = same
        assert (cond.privileged_observer(rec) is None) == seen[key], key
    assert set(seen.values()) == {True, False}  # both cases occur among the records


def _selected_step(rec) -> int:
    cfg = json.loads((REPO / rec["training"]["run_config"]).read_text())
    return int(cfg["selected"]["step"])


def test_seeds_that_kept_their_base_law_are_those_that_selected_step_0(records, rows):
    """kept_base (records equal within 1e-12) ⇔ the run saved its step-0 policy."""
    checked = 0
    for row in rows:
        if not row.records[0].get("training"):
            continue
        for rec in row.records:
            base = cond.base_record(records, rec)
            if base is None:
                continue
            kept = cond.kept_base(records, [rec])
            assert kept is not None
            zero_init = (json.loads((REPO / rec["training"]["run_config"]).read_text())
                         .get("args", {}).get("zero_init"))
            if zero_init:
                assert bool(kept[0]) == (_selected_step(rec) == 0), rec["agent"]["label"]
                checked += 1
    assert checked >= 30
    row = next(r for r in rows if r.env_id.endswith("/Duffing-v0")
               and r.label == "td3-res-fl-physics-ukf-kc0.8-kq0.8")
    assert cond.kept_base(records, row.records) == (2, 3)
    row = next(r for r in rows if r.env_id.endswith("/Beam-v0")
               and r.label == "sac-res-fl-physics-ukf")
    assert cond.kept_base(records, row.records) == (2, 3)


def test_new_records_store_what_old_records_derive(records):
    """The ``information`` a loaded policy reports equals the one derived from its record."""
    pytest.importorskip("stable_baselines3")
    from baselines.rl.policy import load_sb3_agent

    for name in ("Duffing-v0__td3-res-fl-physics-ukf-kc0.8-kq0.8-s0.json",
                 "BeamPerturbed-v0__ppo-res-mpc-ukf-s0.json",
                 "DuffingIdeal-v0__sac-res-fl-physics-kc0.8-kq0.8-s0.json",
                 "Beam-v0__ppo-s0.json"):
        rec = records[name]
        agent = load_sb3_agent(REPO / rec["agent"]["model"], rec["env_id"], 1)
        stored = {**rec, "agent": {**rec["agent"], "information": agent.information}}
        derived = cond.run_time_information(rec)
        assert cond.run_time_information(stored) == derived, name
        assert cond.privileged_observer(stored) == cond.privileged_observer(rec)


def test_training_only_information_is_labelled(records):
    for rec in records.values():
        got = cond.training_privileges(rec)
        assert got == ((cond.Y_TRUE_REWARD,) if rec.get("training") else ())
    stored = {"training": {"privileged": ["a critic that sees the true state"]}}
    assert cond.training_privileges(stored) == ("a critic that sees the true state",)


def _rows_of(page: str) -> list[dict]:
    out = []
    lines = page.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("| rank |"):
            head = [c.strip() for c in lines[i].strip("|").split("|")]
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip() for c in re.split(r"(?<!\\)\|", lines[i].strip("|"))]
                out.append(dict(zip(head, cells, strict=True)))
                i += 1
        i += 1
    return out


def test_pages_carry_conditions_seed_counts_and_labelled_timing(records, rows):
    board = REPO / "leaderboards"
    pages = sorted(board.glob("*-v0.md"))
    assert pages
    n_learned = 0
    for page in pages:
        table = _rows_of(page.read_text(encoding="utf-8"))
        assert table, page.name
        for r in table:
            assert r["conditions"], (page.name, r["agent"])
            assert cond.TIMING_HEADERS[cond.PREDICT] in r
            assert cond.TIMING_HEADERS[cond.COMPILED] in r
            assert "µs/step" not in r  # no column mixing the two methods
            assert r[cond.TIMING_HEADERS[cond.COMPILED]] not in ("0", "0 ± 0")
            if r["training budget"] != "—":
                n_learned += 1
                assert re.search(r"\d of 3 seeds kept their base law", r["conditions"])
                assert "base law:" in r["conditions"] and "observer:" in r["conditions"]
                assert cond.TRAINING_ONLY in r["conditions"]
            if cond.PRIVILEGED_OBSERVER in r["conditions"]:
                assert r["rank"] == "—"
    assert n_learned == sum(1 for r in rows if r.records[0].get("training"))
    duff = (board / "Duffing-v0.md").read_text(encoding="utf-8")
    assert "with kc, kq 20 % low" in duff


def test_the_summary_never_prints_a_clamped_zero(records):
    fused = records["Duffing-v0__mpc-ukf-cubic-only.json"]
    assert fused["metrics"]["agent_us_per_step"] == 0.0  # the clamped difference
    text = format_record(fused)
    assert "0.00 µs" not in text and "below resolution" in text
    timed = records["Duffing-v0__mpc-ukf.json"]
    us = timed["metrics"]["agent_us_per_step"]
    assert us > 0.0
    assert f"{us:.2f} µs per plant-step (compiled with the environment" in format_record(timed)
    text = format_record(records["Duffing-v0__fl-physics.json"])
    assert "1.51 µs per plant-step (predict calls)" in text
    old = json.loads(json.dumps(records["Duffing-v0__fl-physics.json"]))
    del old["metrics"]["agent_time"]  # as in the robustness records: method not recorded
    assert "1.51 µs per plant-step (timing method not recorded)" in format_record(old)


def _outside_blocks(text: str) -> str:
    return re.sub(r"<!-- ([\w-]+):start -->.*?<!-- \1:end -->", "", text, flags=re.S)


@pytest.mark.parametrize("doc", ["docs/rl.md", "README.md"])
def test_no_rank_is_typed_outside_the_generated_blocks(doc):
    text = _outside_blocks((REPO / doc).read_text(encoding="utf-8"))
    assert not re.search(r"\branks? (?:=|#)?\d", text), doc
    assert not re.search(r"#\d+ on \[", text), doc


def test_committed_training_configs_are_judged_by_the_same_rule():
    """The rule applied to a run's configuration before training (no record needed)."""
    from baselines.rl import train_ppo, train_rppo, train_sac, train_td3
    from baselines.rl.config import TRAINED_DIR, parse_args
    from fblin_gym.agents import make_agent
    from fblin_gym.envs import env_spec

    scripts = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3, "rppo": train_rppo}
    verdict = {}
    for path in sorted((TRAINED_DIR.parent / "configs").glob("rl_*.json")):
        args = parse_args(scripts[path.stem.split("_")[1]].Args, ["--config", str(path)])
        spec = args.base_spec()
        if not spec:
            continue
        base = make_agent(spec["agent"], env_spec(args.env_id), 1, **spec["config"])
        info = {"observer_model": cond.observer_model(args.observer_spec()),
                "base_model": cond.base_model({"base": base.config, "base_spec": spec})}
        rec = {"training": {"algo": "x"}, "agent": {"information": info}}
        verdict[path.name] = cond.privileged_observer(rec) is not None
    assert verdict["rl_ppo_res_duffing_mismodelled.json"]
    assert verdict["rl_ppo_res_beamperturbed.json"]
    assert not verdict["rl_ppo_res_duffingperturbed.json"]
    assert not verdict["rl_ppo_res_mpcukf_duffing.json"]
    assert not verdict["rl_ppo_res_mpcukfrobust_duffing.json"]
    assert not verdict["rl_rppo_res_duffingperturbed.json"]


def test_malformed_fields_give_words_not_errors(records):
    rec = json.loads(json.dumps(records["Duffing-v0__td3-res-fl-physics-ukf-kc0.8-kq0.8-s0.json"]))
    rec["agent"]["resolved_config"] = "not an object"
    rec["training"] = {"total_timesteps": [1], "seed": 0}
    text = cond.conditions_text({"a.json": rec}, [rec])
    assert "base law: none" in text and "training budget not recorded" in text
    assert cond.privileged_observer(rec) is None  # nothing recorded that it uses


def test_what_a_policy_was_trained_with_is_stated_in_words():
    """Reward option, penalties and a recurrent policy reach the conditions; plain runs: none."""
    from fblin_gym.benchmark.entries import training_objective

    plain = training_objective({"reward": "tracking", "smooth_penalty": 0.0, "gain_penalty": 0},
                               {"class": "MlpPolicy", "policy_kwargs": {"net_arch": [64]}})
    assert plain == {}
    obj = training_objective({"reward": "relative-to-base", "smooth_penalty": 0.002,
                              "gain_penalty": 0.0},
                             {"class": "MlpLstmPolicy",
                              "policy_kwargs": {"lstm_hidden_size": 64}})
    assert obj == {"reward": "relative-to-base", "smooth_penalty": 0.002,
                   "policy": "MlpLstmPolicy", "lstm_hidden_size": 64}
    assert cond.objective_text({"training": {"objective": plain}}) == ""
    assert cond.objective_text({"training": {}}) == ""
    text = cond.objective_text({"training": {"objective": obj}})
    assert text == ("trained with: reward relative to the base law, action-smoothness penalty "
                    "0.002, recurrent policy (LSTM of 64 units)")
    # malformed values give no words rather than errors
    assert cond.objective_text({"training": {"objective": {"smooth_penalty": "x",
                                                           "gain_penalty": float("nan")}}}) == ""
