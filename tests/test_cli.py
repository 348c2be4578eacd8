"""The fblin-gym command line on quick protocols."""

import json
from pathlib import Path

import numpy as np
import pytest

from fblin_gym.cli import main
from fblin_gym.ident.io import load_model

ROOT = Path(__file__).resolve().parents[1]


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n"), err  # one line, no traceback
    assert "error" in err and "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    return err


def test_identify_quick_writes_valid_model(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["identify", "fblin_gym/Duffing-v0", "--quick", "--out", str(out),
                 "--no-progress"]) == 0
    m = load_model(out)
    assert m.is_stable() and m.exponents == (2, 3) and m.dt == pytest.approx(1e-3)
    rep = m.meta["report"]
    assert rep["reference_model"] == "table_b1"
    assert rep["validation_error_pct"]["reference_model"] is not None
    assert rep["validation_error_pct"]["pnlss"] < rep["validation_error_pct"]["bla"]
    assert rep["thesis_validation_error_pct"] == {"bla": 59.2, "pnlss": 6.64}
    assert m.meta["data"]["env_id"] == "fblin_gym/Duffing-v0"
    assert m.meta["basis"] == "balanced"
    assert "env_overrides" not in m.meta  # no overrides: none stored
    assert json.loads(out.read_text())["version"] == 2
    for suffix in ("bla", "validation"):
        assert (tmp_path / f"m_{suffix}.png").stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "thesis model (table_b1), same data" in text and "choices:" in text
    # an existing model is replaced only with --force (checked before any work)
    before = out.read_bytes()
    assert main(["identify", "fblin_gym/Duffing-v0", "--quick", "--out", str(out)]) == 2
    _one_line_error(capsys, "exists", "--force")
    assert out.read_bytes() == before


def test_identify_default_folder_env_override_basis_and_order(tmp_path, monkeypatch, capsys):
    """Without --out the model goes to runs/identify/<env>_<hash>/model.json; --env reaches
    the plant and is stored in the file; --basis and --order set the model structure."""
    monkeypatch.chdir(tmp_path)
    argv = ["identify", "fblin_gym/Duffing-v0", "--quick", "--env", "kc=1.2e8",
            "--basis", "y^2, y^3, y^5", "--order", "2", "--no-progress", "--no-plots"]
    assert main(argv) == 0
    files = list((tmp_path / "runs" / "identify").glob("Duffing-v0_*/model.json"))
    assert len(files) == 1
    m = load_model(files[0])
    assert m.exponents == (2, 3, 5) and m.order == 2
    assert m.meta["env_overrides"] == {"kc": 1.2e8}
    assert json.loads(files[0].read_text())["env_overrides"] == {"kc": 1.2e8}
    assert m.meta["data"]["protocol"]["basis"] == ["y^2", "y^3", "y^5"]
    assert not list(files[0].parent.glob("*.png"))  # --no-plots
    capsys.readouterr()
    # the same settings map to the same folder: an existing result needs --force
    assert main(argv) == 2
    _one_line_error(capsys, "exists")
    assert main(["identify", "fblin_gym/Duffing-v0", "--quick", "--basis", "y^0"]) == 2
    _one_line_error(capsys, "--basis")


def test_identify_from_data_file(tmp_path, capsys):
    """``identify --data`` on a measured-data file (no environment), with --order/--basis."""
    from fblin_gym.ident import PeriodicData, save_npz
    from fblin_gym.signals import full_lines, multisine
    from fblin_gym.systems import duffing, simulate

    rng = np.random.default_rng(6)
    R, P, N, fs = 4, 4, 1024, 200.0
    lines = full_lines(N, fs, f_max=40.0)
    u = np.tile(multisine(lines, 0.8, rng, n_realisations=R)[:, None], (1, P, 1))
    y = simulate(duffing(c=10.0), u.reshape(R, -1), dt=1 / fs).reshape(R, P, N)
    y = y + 1e-3 * np.std(y) * rng.standard_normal(y.shape)
    data = save_npz(PeriodicData(u, y, fs), tmp_path / "measured.npz")
    out = tmp_path / "fit.json"
    assert main(["identify", "--data", str(data), "--order", "2", "--basis", "y^2,y^3",
                 "--out", str(out), "--no-progress", "--no-plots"]) == 0
    m = load_model(out)
    assert m.exponents == (2, 3) and m.dt == pytest.approx(1 / fs)
    assert m.meta["data"]["data_file"] == "measured.npz"
    assert m.meta["data"]["validation"] == "realisation 3"
    rep = m.meta["report"]
    assert rep["choices"]["excited_from"] == "data"
    assert rep["choices"]["n_excited"] == lines.excited.size
    assert rep["validation_error_pct"]["pnlss"] < 0.25 * rep["validation_error_pct"]["bla"]
    capsys.readouterr()
    # without --order/--basis the structure is chosen from the data (tests/test_ident_select)
    assert main(["identify", "--data", str(tmp_path / "missing.npz"), "--order", "2",
                 "--basis", "y^3"]) == 2
    _one_line_error(capsys, "does not exist")
    assert main(["identify", "--data", str(data), "--order", "2", "--basis", "y^3",
                 "--env", "kc=1"]) == 2
    _one_line_error(capsys, "--env")
    assert not (tmp_path / "x.json").exists()


def test_analyse_open_loop_quick(tmp_path, capsys):
    assert main(["analyse", "fblin_gym/Duffing-v0", "--quick", "--out", str(tmp_path / "a"),
                 "--no-progress"]) == 0
    rec = json.loads((tmp_path / "a" / "record.json").read_text())
    assert rec["format"] == "fblin_gym.result" and rec["version"] == 2
    assert {"excited", "odd", "even"} <= set(rec["analysis"])
    assert (tmp_path / "a" / "distortion.png").stat().st_size > 10_000
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["distortion.png",
                                                                   "record.json"]
    # a .json destination: plots beside it, named after its stem; --env is recorded
    out = tmp_path / "open.json"
    assert main(["analyse", "fblin_gym/Duffing-v0", "--quick", "--env", "kc=2e8",
                 "--out", str(out), "--no-progress"]) == 0
    rec2 = json.loads(out.read_text())
    assert rec2["env_overrides"] == {"kc": 2e8}
    assert (tmp_path / "open_distortion.png").stat().st_size > 10_000
    # the stiffer spring distorts more
    assert rec2["summary"]["scoring"]["d_odd"] > rec["summary"]["scoring"]["d_odd"]
    capsys.readouterr()
    assert main(["analyse", "fblin_gym/Duffing-v0", "--quick", "--out", str(out)]) == 2
    _one_line_error(capsys, "exists")
    assert main(["analyse", "fblin_gym/Duffing-v0", "--quick", "--out", str(out),
                 "--force", "--no-progress", "--no-plots"]) == 0


def test_evaluate_committed_model_quick(tmp_path):
    out = tmp_path / "r.json"
    assert main(["evaluate", "fblin_gym/Duffing-v0", "--agent", "mpc-ukf", "--quick",
                 "--out", str(out), "--no-progress"]) == 0
    rec = json.loads(out.read_text())
    assert rec["version"] == 2 and rec["env_overrides"] == {} and "env_kwargs" not in rec
    s = rec["summary"]["scoring"]
    assert s["suppression_odd"] > 20
    assert s["suppression_odd_dbmean"] > 20
    assert rec["metrics"]["table_3_3"]["mpc_error_pct"] < 0.058
    assert rec["metrics"]["table_3_3"]["ukf_error_pct"] < 2.98
    assert rec["metrics"]["terminated_at_step"] is None
    for name in ("distortion_scoring", "sine"):
        assert (tmp_path / f"r_{name}.png").stat().st_size > 10_000
        assert rec["artefacts"][name]["file"] == f"r_{name}.png"


@pytest.mark.parametrize("argv, words", [
    (["analyse", "fblin_gym/Nope-v0", "--quick"], ["unknown environment id"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--agent", "nope"], ["nope"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--env", "bogus=1"], ["--env", "bogus"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--env", "kc"], ["KEY=VALUE"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--env", "kc=\"stiff\""], ["--env", "kc"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--config", "bogus=1"], ["bogus"]),
    (["evaluate", "fblin_gym/Duffing-v0", "--model", "missing.json"], ["does not exist"]),
    (["analyse", "nosuchmodule_xyz:ns/Name-v0"], ["nosuchmodule_xyz"]),
    (["identify"], ["environment id or --data"]),
])
def test_bad_input_exits_2(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    _one_line_error(capsys, *words)
    assert not (tmp_path / "runs").exists()  # nothing computed or written


def test_readme_env_table_is_generated_from_specs():
    """The README's environment table is exactly `fblin-gym list --markdown`."""
    from fblin_gym.cli import env_table_markdown

    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- env-table:start -->\n")[1].split("\n<!-- env-table:end -->")[0]
    assert block == env_table_markdown()


def test_readme_commands_match_ci():
    """The README's test and install commands are the ones .ci/run executes."""
    import re

    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = 'python -m pytest -m "not slow"'
    assert cmd in readme and cmd in ci
    ci_extras = re.findall(r'pip install --quiet -e "\.\[([a-z,]+)\]"', ci)
    assert len(ci_extras) == 1, ci_extras
    assert {"rl", "viz", "test"} <= set(ci_extras[0].split(","))
    assert f'pip install -e ".[{ci_extras[0]}]"' in readme  # the same extras


def test_list_shows_tasks_families_and_agents(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for env_id in ("fblin_gym/Duffing-v0", "fblin_gym/Beam-v0"):
        assert env_id in out
    assert "duffing(m=1.0 kg" in out and "mpc-ukf" in out and "open-loop" in out
    assert main(["list", "--tag", "beam"]) == 0
    out = capsys.readouterr().out
    assert "fblin_gym/Beam-v0" in out and "fblin_gym/Duffing-v0" not in out


def test_evaluate_beam_committed_model_quick(tmp_path):
    """Thesis 4.3 on the quick protocol: the beam's odd distortions drop by > 30 dB
    around the rigid-body mode and the sine test tracks within the thesis' 1.05 %.
    A folder destination holds record.json and the plots under fixed names."""
    out = tmp_path / "beam"
    assert main(["evaluate", "fblin_gym/Beam-v0", "--agent", "mpc-ukf", "--quick",
                 "--out", str(out), "--no-progress"]) == 0
    rec = json.loads((out / "record.json").read_text())
    assert rec["summary"]["resonance"]["suppression_odd"] > 30
    # quick periods are 8 s: the leftover transient keeps distortion/noise near 10 dB
    assert rec["summary"]["scoring"]["dnr_odd"] < 15
    assert rec["sine"]["filtered_tracking_error_pct"] < 1.05
    names = {p.name for p in out.iterdir()}
    assert {"record.json", "distortion_scoring.png", "sine.png"} <= names
    # the beam has extended and resonance bands: one comparison figure each
    assert {"distortion_extended.png", "distortion_resonance.png"} <= names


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
