"""Learned entries that earn their rank on the frontier track, checked from the records.

The claim (docs/rl.md, Results): on at least two frontier tasks a learned residual policy
without privileged run-time information is ranked and beats its own base law by at least
3 dB D_tot on the mean of its 3 seeds, with every seed better than the base law.  Checked
from the committed thesis-protocol records against facts independent of the pages: each
seed's D_tot, the base law's record (same agent and configuration, not learned), the
observer's and the base law's plant models as the record's configuration states them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fblin_gym
from fblin_gym.benchmark import conditions as cond
from fblin_gym.benchmark.leaderboard import get_field, group_rows, load_records
from fblin_gym.benchmark.metrics import get_metric

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "leaderboards" / "results"
MIN_GAIN_DB = 3.0

CLAIMS = {
    ("fblin_gym/BeamWide-v0", "ppo-res-fl-physics-ukf"): "fl-physics-ukf",
    ("fblin_gym/BeamDelay-v0", "ppo-taskobs-res-mpc-ukf"): "mpc-ukf",
    ("fblin_gym/BeamDelay-v0", "ppo-taskobs-smooth-res-mpc-ukf"): "mpc-ukf",
}
"""(frontier task, learned entry) → its base law's entry: the claims docs/rl.md makes."""


@pytest.fixture(scope="module")
def records():
    return load_records(RESULTS)


@pytest.fixture(scope="module")
def thesis_rows(records):
    return [r for r in group_rows(records) if r.protocol == "thesis"]


def _d_tot(rec) -> float:
    return float(get_field(rec, get_metric("d_tot").path))


def _observer_uses_only_what_the_base_uses(rec) -> bool:
    """From the record's configuration, independently of the rule's labels.

    The observer's UKF runs on the task's identified model, or on the exact ZOH model of
    the nominal plant while the base law assumes that same plant (no coefficient scaled).
    """
    rc = rec["agent"]["resolved_config"]
    obs, base = rc.get("observer_spec") or {}, rc.get("base") or {}
    if "ukf" not in str(obs.get("kind", "")).split("+") and \
            "ukf-err" not in str(obs.get("kind", "")).split("+"):
        return True
    if obs.get("model") == "task":
        return True
    model = base.get("model") or {}
    return (obs.get("model", "exact-zoh") == "exact-zoh"
            and model.get("source") == "exact ZOH of the assumed plant"
            and base.get("kq_scale", 1.0) == 1.0 and base.get("kc_scale", 1.0) == 1.0)


def _gain(row, records):
    """(per-seed D_tot, base law's D_tot, base record) of a learned row."""
    bases = [cond.base_record(records, m) for m in row.records]
    assert all(b is not None for b in bases), row.label
    assert len({id(b) for b in bases}) == 1, row.label  # one base law for every seed
    return np.array([_d_tot(m) for m in row.records]), _d_tot(bases[0]), bases[0]


@pytest.mark.parametrize(("env_id", "label"), sorted(CLAIMS))
def test_the_claimed_frontier_entry_beats_its_base_law(env_id, label, records, thesis_rows):
    assert fblin_gym.env_spec(env_id).track == "frontier"
    row = next(r for r in thesis_rows if r.env_id == env_id and r.label == label)
    assert not row.flagged, row.flags  # ranked: no ranking rule broken
    assert len(row.records) == 3
    assert sorted(int(m["training"]["seed"]) for m in row.records) == [0, 1, 2]
    for m in row.records:
        assert cond.privileged_observer(m) is None
        assert _observer_uses_only_what_the_base_uses(m), m["agent"]["label"]
    seeds, base_d, base = _gain(row, records)
    assert base["agent"]["label"] == CLAIMS[(env_id, label)]
    assert np.all(seeds < base_d), (seeds, base_d)  # every seed beats the base law
    assert base_d - seeds.mean() >= MIN_GAIN_DB, (seeds, base_d)
    # and the entry is listed above its base law's row on the page
    order = [r.label for r in thesis_rows if r.env_id == env_id]
    assert order.index(label) < order.index(CLAIMS[(env_id, label)])


def test_at_least_two_frontier_tasks_have_such_an_entry(records, thesis_rows):
    """Found from the records alone, not from the list of claims."""
    tasks = set()
    for row in thesis_rows:
        if (fblin_gym.env_spec(row.env_id).track != "frontier" or row.flagged
                or not all(m.get("training") for m in row.records) or len(row.records) < 3
                or not all(_observer_uses_only_what_the_base_uses(m) for m in row.records)):
            continue
        seeds, base_d, _ = _gain(row, records)
        if np.all(seeds < base_d) and base_d - seeds.mean() >= MIN_GAIN_DB:
            tasks.add(row.env_id)
    assert len(tasks) >= 2, tasks
