"""Evaluation protocol and the reference MPC agents against known answers."""

import numpy as np
import pytest

import fblin_gym  # noqa: F401
from baselines.mpc_ukf import exact_zoh_model, make_oracle
from baselines.registry import make_agent
from fblin_gym.benchmark.agents import OpenLoopAgent
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.benchmark.results import read_json, write_json_atomic
from fblin_gym.envs import env_spec
from fblin_gym.systems import duffing


def _open_loop(env_id):
    lay = env_spec(env_id).observation_layout
    return lambda n: OpenLoopAgent(lay)


def test_linear_plant_reports_distortions_at_numerical_zero():
    """A linear plant (kq = kc = 0) in steady state has empty detection lines."""
    env_id = "fblin_gym/DuffingIdeal-v0"
    proto = get_protocol(env_id, "quick", n_points=4000, n_realisations=2)
    ev = evaluate(_open_loop(env_id), env_id, proto, open_loop=False, sine=False,
                  env_kwargs={"plant": duffing(kq=0.0, kc=0.0)})
    s = ev.record["summary"]["scoring"]
    assert s["d_tot"] < -150 and s["d_odd"] < -150 and s["d_even"] < -150
    assert s["linear_dynamics_deviation_db"] < 1e-6
    assert ev.record["metrics"]["linear_tracking_error_pct"] < 1e-6


def test_open_loop_duffing_distortions_match_thesis_figure():
    """Figure 3.3a/3.7: odd distortions large around resonance, suppression zero."""
    env_id = "fblin_gym/Duffing-v0"
    ev = evaluate(_open_loop(env_id), env_id, "quick", sine=False)
    s = ev.record["summary"]["scoring"]
    assert -25 < s["d_odd"] < -12 and s["d_even"] < s["d_odd"]
    assert s["suppression_tot"] == pytest.approx(0.0, abs=1e-9)
    assert s["dnr_tot"] > 20  # distortions well above the 40 dB-SNR noise floor


def test_oracle_quick_suppresses_and_tracks():
    env_id = "fblin_gym/DuffingIdeal-v0"
    ev = evaluate(lambda n: make_oracle(env_id, n), env_id, "quick")
    s = ev.record["summary"]["scoring"]
    # quick periods are 10 s: the target's 2 s transient limits the figure to ~40 dB
    assert s["suppression_odd"] > 35 and s["suppression_even"] > 30
    assert s["linear_dynamics_deviation_db"] < 0.05
    assert ev.record["sine"]["tracking_error_pct"] < 4e-4


@pytest.mark.slow
def test_oracle_thesis_protocol_reaches_thesis_figures():
    """Thesis 3.1.1: ≈ 100 dB suppression over (0, 14] Hz, sine error 2.16e-4 %."""
    env_id = "fblin_gym/DuffingIdeal-v0"
    ev = evaluate(lambda n: make_oracle(env_id, n), env_id, "thesis")
    s = ev.record["summary"]["scoring"]
    assert s["suppression_odd"] >= 95 and s["suppression_even"] >= 95
    assert ev.record["sine"]["tracking_error_pct"] <= 4e-4


def test_exact_zoh_model_matches_plant_linear_part():
    m = exact_zoh_model("fblin_gym/DuffingIdeal-v0")
    Ad, Bd, _ = env_spec("fblin_gym/DuffingIdeal-v0").target()
    np.testing.assert_array_equal(m.A, Ad)
    np.testing.assert_array_equal(m.B, Bd)
    assert m.exponents == (2, 3) and m.E[1, 1] < 0


def test_agent_registry_errors():
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("nope", "fblin_gym/Duffing-v0", 1)
    with pytest.raises(ValueError, match="true-state"):
        make_agent("mpc-oracle", "fblin_gym/Duffing-v0", 1)


def test_record_roundtrip_atomic(tmp_path):
    env_id = "fblin_gym/Duffing-v0"
    ev = evaluate(_open_loop(env_id), env_id, get_protocol(env_id, "quick", n_realisations=2),
                  sine=False)
    path = write_json_atomic(ev.record, tmp_path / "r.json")
    rec = read_json(path, expect_format="fblin_gym.result")
    assert rec["summary"]["scoring"]["d_odd"] == pytest.approx(
        ev.record["summary"]["scoring"]["d_odd"])
    assert rec["provenance"]["versions"]["numpy"] == np.__version__
    assert not list(tmp_path.glob(".*.tmp"))
    (tmp_path / "bad.json").write_text('{"format": "fblin_gym.result", ')
    with pytest.raises(ValueError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")
