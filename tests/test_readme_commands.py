"""README's commands work in the order given, in a scratch directory.

The commands are README's shell blocks (set-up, the command line, the worked example) and the
worked example's Python snippet, in document order.  The fast test runs, in this process and
on the quick protocols, the commands that use what an earlier one wrote (the model file of
``identify --out``, the main job's run folder for ``--rerun``); every other command stands
alone.  The slow test runs every command as written, in order, each in its own process, in
a copy of the repository, on a fresh numba cache, with one change: the training commands
get ``--total-timesteps 4096`` (the configs' budgets take hours).
"""

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTE = "compiling kernels (first run only"
# not commands of the sequence: the installation itself and the test suite
NOT_RUN = (("pip", "install"), ("python", "-m", "pytest"))


def readme_steps() -> list[tuple[str, object]]:
    """``("sh", argv)`` and ``("python", code)`` steps of README, in document order."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    byo = (text.index("<!-- byo:start -->"), text.index("<!-- byo:end -->"))
    steps: list[tuple[str, object]] = []
    for m in re.finditer(r"```(bash|python)\n(.*?)```", text, re.DOTALL):
        kind, code = m.groups()
        if kind == "python":
            if byo[0] < m.start() < byo[1]:  # the worked example's data
                steps.append(("python", code))
            continue
        for line in code.splitlines():
            for part in line.split(" && "):
                argv = shlex.split(part, comments=True)
                if argv and not any(tuple(argv[:len(p)]) == p for p in NOT_RUN):
                    steps.append(("sh", argv))
    return steps


def _copy_repo(dest: Path) -> Path:
    ignore = shutil.ignore_patterns(".git", "runs", "build", "dist", "__pycache__",
                                    "*.egg-info", ".pytest_cache", ".hypothesis", "*.rrd",
                                    ".ruff_cache")
    for name in [p.name for p in ROOT.iterdir()]:
        src = ROOT / name
        if name in (".git", "runs", "build", "dist") or not src.exists():
            continue
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        else:
            dest.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


def test_readme_sequence_is_what_the_tests_run():
    steps = readme_steps()
    sh = [" ".join(a) for k, a in steps if k == "sh"]
    assert sh[:2] == ["fblin-gym compile", "fblin-gym evaluate fblin_gym/Duffing-v0"]
    assert all(a[0] == "fblin-gym" or a[:3] == ["python", "-m", "baselines.rl.train_ppo"]
               or a[:3] == ["python", "-m", "baselines.rl.train_many"]
               for k, a in steps if k == "sh"), sh
    # the main job and its rerun recording: the same configuration, in that order
    assert sh.index("fblin-gym evaluate fblin_gym/Duffing-v0 --rerun run.rrd") > 1
    # nothing is written into the repository root: the data snippet writes under runs/
    (code,) = [c for k, c in steps if k == "python"]
    assert '"runs/my_data.npz"' in code and '"my_data.npz"' not in code
    assert "fblin-gym identify --data runs/my_data.npz" in " ".join(sh)


# -- fast: the sequence in this process, quick protocols --------------------------------------

def _option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def _chained(steps) -> list[list[str]]:
    """The commands that use what an earlier one wrote, with the ones that wrote it: an
    ``--out`` file that a later ``--model`` reads, and the main job's run folder that
    ``evaluate --rerun`` reuses (the others stand alone; the slow test runs them all)."""
    sh = [a for k, a in steps if k == "sh" and a[0] == "fblin-gym"]
    outs = {_option(a, "--out"): i for i, a in enumerate(sh) if _option(a, "--out")}
    keep = set()
    for i, a in enumerate(sh):
        j = outs.get(_option(a, "--model"))
        if j is not None and j < i:
            keep |= {i, j}
        if a[1] == "evaluate" and "--rerun" in a:
            base = [x for x in a if x not in ("--rerun", _option(a, "--rerun"))]
            (j,) = [k for k, b in enumerate(sh[:i]) if b == base]
            keep |= {i, j}
    return [sh[i] for i in sorted(keep)]


def _fast_argv(argv: list[str]) -> list[str]:
    out = list(argv[1:])
    assert out[0] in ("evaluate", "identify"), argv
    return [*out, *([] if "--quick" in out else ["--quick"]), "--no-plots", "--no-progress"]


def test_readme_sequence_quick(tmp_path, monkeypatch, capsys):
    from fblin_gym.cli import main

    scratch = tmp_path / "scratch"  # these commands read nothing of the repository's files
    scratch.mkdir()
    monkeypatch.chdir(scratch)
    ran = []
    chained = _chained(readme_steps())
    assert len(chained) >= 6  # main job + rerun, identify + evaluate, the two-mass pair
    for argv in chained:
        args = _fast_argv(argv)
        status = main(args)
        out = capsys.readouterr()
        assert status == 0, f"{' '.join(argv)}: exit {status}\n{out.out[-2000:]}{out.err}"
        ran.append((args, out.out))
    names = [" ".join(a) for a, _ in ran]
    assert any(n.startswith("evaluate fblin_gym/Duffing-v0 --rerun run.rrd") for n in names)
    assert (scratch / "run.rrd").stat().st_size > 0
    # the rerun recording reused the main job's run folder and kept its record
    (main_out,) = [o for a, o in ran if a[:2] == ["evaluate", "fblin_gym/Duffing-v0"]
                   and len(a) == 5]
    (rerun_out,) = [o for a, o in ran if "--rerun" in a and a[0] == "evaluate"]
    record = main_out.split("record: ")[1].split()[0]
    assert f"record: {record} (kept" in rerun_out
    # each model file an identify wrote is the one a later evaluation loaded
    models = [a[a.index("--model") + 1] for a, _ in ran if "--model" in a]
    assert len(models) >= 2 and all((scratch / m).is_file() for m in models)


# -- slow: every command as written, one process each ----------------------------------------

SLOW_EXTRA = {"baselines.rl.train_ppo": ["--total-timesteps", "4096"],
              "baselines.rl.train_many": ["--", "--total-timesteps", "4096"]}


def _command(argv: list[str]) -> list[str]:
    if argv[0] == "fblin-gym":
        return [sys.executable, "-m", "fblin_gym.cli", *argv[1:]]
    assert argv[:2] == ["python", "-m"], argv
    return [sys.executable, *argv[1:], *SLOW_EXTRA.get(argv[2], [])]


@pytest.mark.slow
def test_readme_sequence_as_written(tmp_path):
    """Every README command in order, on a fresh numba cache; after ``fblin-gym compile``,
    the robustness command compiles no kernel (numba's cache log) and prints no note."""
    scratch = _copy_repo(tmp_path / "repo")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
           "NUMBA_DEBUG_CACHE": "1"}
    compiled_after = {}
    for kind, argv in readme_steps():
        if kind == "python":
            res = subprocess.run([sys.executable, "-c", argv], cwd=scratch, env=env,
                                 capture_output=True, text=True, timeout=600)
        else:
            res = subprocess.run(_command(argv), cwd=scratch, env=env, capture_output=True,
                                 text=True, timeout=3600)
        line = argv if kind == "python" else " ".join(argv)
        assert res.returncode == 0, f"{line}: exit {res.returncode}\n" \
            f"{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
        if kind == "sh" and argv[:2] != ["fblin-gym", "compile"]:
            compiled_after[line] = ("[cache] data saved" in res.stdout, NOTE in res.stderr)
    rob = "fblin-gym evaluate fblin_gym/DuffingPerturbed-v0 --robustness --quick"
    assert compiled_after[rob] == (False, False), compiled_after
    main_job = compiled_after["fblin-gym evaluate fblin_gym/Duffing-v0"]
    assert main_job == (False, False), compiled_after
    assert (scratch / "run.rrd").stat().st_size > 0
    # leaderboard --rerun wrote under runs/ and compared (exit 0: reproduced)
    assert (scratch / "runs/leaderboard/results/Duffing-v0__mpc-ukf.json").is_file()
    assert (scratch / "runs" / "my_data.npz").is_file()
    assert not (scratch / "my_data.npz").exists()
    # the copy's committed records are untouched
    for p in (ROOT / "leaderboards" / "results").glob("*.json"):
        assert (scratch / "leaderboards" / "results" / p.name).read_bytes() == p.read_bytes()
