"""``leaderboard --rerun`` writes under runs/ and compares with the committed records;
``--rerun --update`` replaces them."""

import json
import shutil
from pathlib import Path

from fblin_gym.cli import main

ROOT = Path(__file__).resolve().parents[1]
RECORD = "Duffing-v0__open-loop.json"


def _checkout(tmp_path: Path) -> Path:
    """A minimal repository layout: one entry (open loop) and its committed record."""
    (tmp_path / "leaderboards" / "results").mkdir(parents=True)
    (tmp_path / "leaderboards" / "entries.json").write_text(json.dumps({
        "format": "fblin_gym.entries", "version": 1,
        "entries": [{"env_id": "fblin_gym/Duffing-v0", "agent": "open-loop",
                     "label": "open-loop"}]}))
    shutil.copy2(ROOT / "leaderboards" / "results" / RECORD,
                 tmp_path / "leaderboards" / "results" / RECORD)
    return tmp_path / "leaderboards" / "results" / RECORD


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_rerun_writes_under_runs_and_compares_with_the_committed_record(
        tmp_path, monkeypatch, capsys):
    committed = _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    before = _snapshot(tmp_path / "leaderboards")
    args = ["leaderboard", "--rerun", "--quick", "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert _snapshot(tmp_path / "leaderboards") == before  # the repository is untouched
    fresh = tmp_path / "runs" / "leaderboard" / "results" / "Duffing-v0__open-loop__quick.json"
    assert fresh.is_file()
    assert (tmp_path / "runs" / "leaderboard" / "Duffing-v0.md").is_file()
    assert f"Duffing-v0__open-loop__quick.json: reproduces {RECORD}" in out
    # the fresh quick run holds the committed record's stored quick check
    stored = json.loads(committed.read_text())["quick_check"]["values"]
    rec = json.loads(fresh.read_text())
    assert rec["summary"]["scoring"]["d_tot"] == stored["summary.scoring.d_tot"]

    # a committed record that the code no longer reproduces: named, exit status 1
    old = json.loads(committed.read_text())
    old["quick_check"]["values"]["summary.scoring.d_tot"] += 0.5
    committed.write_text(json.dumps(old))
    assert main(args) == 1
    cap = capsys.readouterr()
    assert f"differs from {RECORD}: summary.scoring.d_tot" in cap.out
    assert "--rerun --update" in cap.err

    # --update writes the records and pages into leaderboards/
    assert main([*args, "--update"]) == 0
    assert (tmp_path / "leaderboards" / "results" / fresh.name).read_bytes() != b""
    assert (tmp_path / "leaderboards" / "Duffing-v0.md").is_file()
    assert "against the committed records" not in capsys.readouterr().out


def test_update_needs_rerun(tmp_path, monkeypatch, capsys):
    _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert main(["leaderboard", "--update"]) == 2
    assert "--update" in capsys.readouterr().err and not (tmp_path / "runs").exists()


def test_run_all_writes_under_runs_unless_update(tmp_path, monkeypatch):
    from baselines import run_all

    seen = []
    monkeypatch.setattr(run_all, "run_entries", lambda entries, results, **kw:
                        seen.append(Path(results)) or [])
    assert run_all.main([]) == 0
    assert run_all.main(["--update"]) == 0
    assert run_all.main(["--results", str(tmp_path)]) == 0
    assert seen == [run_all.REPO / "runs" / "leaderboard" / "results",
                    run_all.REPO / "leaderboards" / "results", tmp_path]
