"""The frontier track: tasks the reference baseline has not solved (registered, modelled, run)."""

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

import fblin_gym
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.identification import identify_task
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.envs.duffing import DUFFING
from fblin_gym.ident import load_model

REPO = Path(__file__).resolve().parents[1]
FRONTIER = {"fblin_gym/DuffingStrong-v0", "fblin_gym/DuffingWide-v0",
            "fblin_gym/DuffingLowNoise-v0", "fblin_gym/BeamWide-v0", "fblin_gym/BeamDelay-v0"}
"""Frontier tasks with leaderboard entries: variants of the thesis plants and the delayed
three-mode beam (tests/test_beam_delay.py)."""
FRONTIER_PLANTS = {"fblin_gym/DuffingHysteretic-v0", "fblin_gym/DuffingDeadzone-v0",
                   "fblin_gym/DuffingBacklash-v0"}
"""Frontier tasks on plants outside the model class (plants: tests/test_frontier_plants.py)."""


def test_every_task_is_on_one_track():
    tracks = {i: fblin_gym.env_spec(i).track for i in fblin_gym.registered_ids()}
    assert {i for i, t in tracks.items() if t == "frontier"} == FRONTIER | FRONTIER_PLANTS
    assert {i for i, t in tracks.items() if t == "robustness"} == {
        "fblin_gym/DuffingPerturbed-v0", "fblin_gym/BeamPerturbed-v0"}
    assert tracks["fblin_gym/Duffing-v0"] == tracks["fblin_gym/Beam-v0"] == "thesis"
    with pytest.raises(ValueError, match="track must be one of"):
        DUFFING.replace(track="hard")


def test_frontier_tasks_differ_from_their_parent_only_in_the_stated_knob():
    base = fblin_gym.env_spec("fblin_gym/Duffing-v0")
    strong = fblin_gym.env_spec("fblin_gym/DuffingStrong-v0")
    wide = fblin_gym.env_spec("fblin_gym/DuffingWide-v0")
    low = fblin_gym.env_spec("fblin_gym/DuffingLowNoise-v0")
    beam = fblin_gym.env_spec("fblin_gym/Beam-v0")
    bwide = fblin_gym.env_spec("fblin_gym/BeamWide-v0")
    for s in (strong, wide, low):
        assert dict(s.plant_params) == dict(base.plant_params) and s.dt == base.dt
    assert (strong.task.rms, strong.ident["thesis"].rms, strong.noise_std) == (0.4, 0.4, 3.8e-6)
    assert low.noise_std == wide.noise_std == pytest.approx(base.noise_std / 1000)
    assert low.protocol("thesis").band == strong.protocol("thesis").band == (0.0, 14.0)
    assert wide.protocol("thesis").band == wide.protocol("quick").band == (0.0, 50.0)
    assert bwide.protocol("thesis").band == (0.0, 50.0) and bwide.noise_std == beam.noise_std
    assert (bwide.task.rms, bwide.ident["thesis"].rms) == (0.02, 0.02)
    # the scored band stays below the outer Nyquist frequency, where the task has lines
    assert wide.task.fs_outer / 2 >= 50.0 and bwide.task.fs_outer / 2 >= 50.0


def test_strong_excitation_makes_the_cubic_force_rival_the_linear_spring():
    """Linear target at 0.4 N RMS (every kept odd line ≤ 50 Hz): kc·y²/k at its RMS and at
    3.5 σ, from the continuous transfer function 1/(m s² + c s + k) (independent of the
    simulator)."""
    s = fblin_gym.env_spec("fblin_gym/DuffingStrong-v0")
    p = s.plant_params
    n, fs = s.task.n_points, s.task.fs_outer
    k_odd = np.arange(1, n // 2, 2)
    k_lines = k_odd[np.arange(k_odd.size) % 4 != 3]  # about one odd line in 4 rejected
    f = k_lines * fs / n
    _, h = signal.freqs([1.0], [p["m"], p["c"], p["k"]], worN=2 * np.pi * f)
    y_rms = s.task.rms * np.sqrt(np.mean(np.abs(h) ** 2))
    assert y_rms == pytest.approx(1.23e-3, rel=0.03)
    assert p["kc"] * y_rms ** 2 / p["k"] == pytest.approx(0.30, abs=0.02)
    assert p["kc"] * (3.5 * y_rms) ** 2 / p["k"] > 3.0
    # cancelling the cubic force at 3.5 σ leaves more than half the action bound
    assert p["kc"] * (3.5 * y_rms) ** 3 < 0.5 * s.u_max


@pytest.mark.parametrize("env_id", sorted(FRONTIER))
def test_default_model_is_identified_on_the_task_itself(env_id):
    spec = fblin_gym.env_spec(env_id)
    path = spec.default_model_path()
    m = load_model(path)
    # the model class's order (the plant's, but for a plant outside the class)
    assert m.dt == spec.dt and m.order == spec.ident_protocol().order
    assert m.basis.labels == spec.model_basis().labels
    data = m.meta["data"]
    assert data["env_id"] == env_id and data["u_rms"] == pytest.approx(spec.ident["thesis"].rms)
    assert data["protocol"]["name"] == "thesis" and m.is_stable()
    cmd = data["provenance"]["command"]
    assert cmd[1:3] == ["identify", env_id]
    assert Path(cmd[cmd.index("--out") + 1]).name == path.name


@pytest.mark.parametrize("env_id", sorted(FRONTIER | FRONTIER_PLANTS))
def test_committed_records_cover_the_required_entries(env_id):
    name = env_id.split("/")[1]
    entries = [e for e in json.loads((REPO / "leaderboards/entries.json").read_text())["entries"]
               if e["env_id"] == env_id]
    agents = {e["agent"] for e in entries}
    assert {"open-loop", "mpc-ukf", "mpc-ukf-robust", "fl-physics", "fl-physics-ukf",
            "fl-inverse"} <= agents
    default = str(Path("fblin_gym") / fblin_gym.env_spec(env_id).default_model)
    # a model file of a baseline is the task's own identified model (sb3: a trained policy)
    assert all(e["model"] == default for e in entries if "model" in e and e["agent"] != "sb3")
    for e in entries:
        rec = json.loads((REPO / "leaderboards/results" / f"{name}__{e['label']}.json")
                         .read_text())
        assert rec["env_id"] == env_id and rec["provenance"]["git_dirty"] is False



@functools.cache
def _thesis_rows():
    from fblin_gym.benchmark.leaderboard import group_rows, load_records

    return [r for r in group_rows(load_records(REPO / "leaderboards/results"))
            if r.protocol == "thesis"]


_NO_ROOM = {"fblin_gym/DuffingDeadzone-v0": "its best ranked entry (mpc-ukf-robust with an "
            "input-disturbance walk) lies 8.8 dB above its noise floor; a wider dead zone or a "
            "tighter bound breaks the clipping or deviation rule before it opens 10 dB of room "
            "(docs/protocol.md, 'The dead-zone task has no room')",
            "fblin_gym/DuffingBacklash-v0": "its best ranked entry (nmpc) lies 2.5 dB above its "
            "noise floor: the model-based loops through the play move in a way not periodic with "
            "the excitation, which lifts their noise by 24-43 dB; narrower plays "
            "(0.02 and 0.01 N) leave the best entry within 0.5 dB of its noise floor "
            "(docs/protocol.md, 'The backlash task has no room')"}
"""Frontier tasks that fail the room rule (strict: the test fails once they pass)."""


@pytest.mark.parametrize("env_id", [
    pytest.param(i, marks=pytest.mark.xfail(strict=True, reason=_NO_ROOM[i])) if i in _NO_ROOM
    else i for i in sorted(FRONTIER | FRONTIER_PLANTS)])
def test_every_frontier_task_keeps_room_and_is_not_hopeless(env_id):
    """From the committed records: the best ranked entry lies >= 10 dB above the noise
    floor (dnr_tot, power mean) and some ranked entry beats open loop by >= 15 dB."""
    rows = [r for r in _thesis_rows()
            if r.env_id == env_id and not r.flagged
            and r.label != "open-loop"]
    assert rows, env_id
    best = rows[0]  # ranking order: highest score first
    assert best.score[0] == max(r.score[0] for r in rows)
    assert best.stats["summary.scoring.dnr_tot"][0] >= 10.0, best.label
    assert max(r.stats["summary.scoring.suppression_tot"][0] for r in rows) >= 15.0

def test_quick_identification_and_evaluation_run_on_a_frontier_task():
    spec = fblin_gym.env_spec("fblin_gym/DuffingWide-v0")
    model, _, _ = identify_task(spec, quick=True)
    assert model.is_stable() and model.meta["data"]["env_id"] == spec.env_id
    assert model.meta["data"]["protocol"]["name"] == "quick"
    ev = evaluate(lambda s, n: make_agent("open-loop", s, n), spec, "quick", open_loop=False,
                  sine=False)
    sc = ev.record["summary"]["scoring"]
    assert sc["band"] == [0.0, 50.0]
    # open loop on the quiet sensor: the distortion stands far above the noise
    assert sc["dnr_tot"] > 20.0
