"""The fblin-gym command line on quick protocols."""

import json

import pytest

from fblin_gym.cli import main
from fblin_gym.ident.io import load_model


def test_identify_quick_writes_valid_model(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["identify", "fblin_gym/Duffing-v0", "--quick", "--out", str(out),
                 "--no-progress"]) == 0
    m = load_model(out)
    assert m.is_stable() and m.exponents == (2, 3) and m.dt == pytest.approx(1e-3)
    rep = m.meta["report"]
    assert rep["validation_error_pct"]["table_b1"] is not None
    assert m.meta["data"]["env_id"] == "fblin_gym/Duffing-v0"
    assert m.meta["basis"] == "balanced"
    assert (tmp_path / "m_bla.png").stat().st_size > 10_000
    assert "Table B.1" in capsys.readouterr().out


def test_analyse_open_loop_quick(tmp_path):
    assert main(["analyse", "fblin_gym/Duffing-v0", "--quick", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    rec = json.loads((tmp_path / "record.json").read_text())
    assert rec["format"] == "fblin_gym.result"
    assert {"excited", "odd", "even"} <= set(rec["analysis"])
    assert (tmp_path / "distortion.png").stat().st_size > 10_000


def test_evaluate_committed_model_quick(tmp_path):
    assert main(["evaluate", "fblin_gym/Duffing-v0", "--agent", "mpc-ukf", "--quick",
                 "--out", str(tmp_path / "r.json"), "--no-progress"]) == 0
    rec = json.loads((tmp_path / "r.json").read_text())
    s = rec["summary"]["scoring"]
    assert s["suppression_odd"] > 20
    assert rec["metrics"]["table_3_3"]["mpc_error_pct"] < 0.058
    assert rec["metrics"]["table_3_3"]["ukf_error_pct"] < 2.98


@pytest.mark.parametrize("argv", [["analyse", "fblin_gym/Nope-v0", "--quick"],
                                  ["evaluate", "fblin_gym/Duffing-v0", "--agent", "nope"]])
def test_bad_input_exits_2(argv, capsys):
    assert main(argv) == 2
    assert "error" in capsys.readouterr().err


def test_readme_env_table_is_generated_from_specs():
    """The README's environment table is exactly `fblin-gym list --markdown`."""
    from pathlib import Path

    from fblin_gym.cli import env_table_markdown

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = text.split("<!-- env-table:start -->\n")[1].split("\n<!-- env-table:end -->")[0]
    assert block == env_table_markdown()


def test_readme_commands_match_ci():
    """The README's test command is the one .ci/run executes."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    ci = (root / ".ci" / "run").read_text()
    cmd = 'python -m pytest -m "not slow"'
    assert cmd in readme and cmd in ci
    assert 'pip install -e ".[rl,viz,test]"' in readme
    assert 'pip install --quiet -e ".[rl,viz,test]"' in ci


def test_evaluate_beam_committed_model_quick(tmp_path):
    """Thesis 4.3 on the quick protocol: the beam's odd distortions drop by > 30 dB
    around the rigid-body mode and the sine test tracks within the thesis' 1.05 %."""
    assert main(["evaluate", "fblin_gym/Beam-v0", "--agent", "mpc-ukf", "--quick",
                 "--out", str(tmp_path / "r.json"), "--no-progress"]) == 0
    rec = json.loads((tmp_path / "r.json").read_text())
    assert rec["summary"]["resonance"]["suppression_odd"] > 30
    # quick periods are 8 s: the leftover transient keeps distortion/noise near 10 dB
    assert rec["summary"]["scoring"]["dnr_odd"] < 15
    assert rec["sine"]["filtered_tracking_error_pct"] < 1.05


@pytest.mark.slow
def test_evaluate_beam_thesis_protocol(tmp_path):
    """Thesis 4.3 targets on the thesis protocol (Figures 4.10, 4.11)."""
    assert main(["evaluate", "fblin_gym/Beam-v0", "--agent", "mpc-ukf",
                 "--out", str(tmp_path / "r.json"), "--no-progress"]) == 0
    rec = json.loads((tmp_path / "r.json").read_text())
    assert rec["summary"]["resonance"]["suppression_odd"] >= 30
    # "within 10 dB of the noise floor": over all detection lines it is (measured 4.7 dB);
    # the odd lines alone measure 10.4 dB with the Table 4.1 tuning (Q_UKF = 10 R I) and
    # 5.0 dB with q_ratio = 100 (docs/developer_notes.md)
    assert rec["summary"]["scoring"]["dnr_tot"] <= 10
    assert rec["summary"]["scoring"]["dnr_odd"] <= 11
    assert rec["sine"]["filtered_tracking_error_pct"] <= 1.05
