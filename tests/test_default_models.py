"""The committed default models are what their own identification command gives today.

Each task's default model file (``fblin_gym/data/models``) stores its identification
protocol and seed; identifying the task again with them must give the committed model, to
the bit: its matrices, its validation errors and its selected subspace dimension. Records
name their model by its SHA-256, so a model that changed would orphan every record made with
it. Thesis-size identifications take up to a minute each, so the test is slow.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fblin_gym import env_spec
from fblin_gym.envs import benchmark_ids


def _tasks_with_committed_models():
    seen, out = set(), []
    for env_id in benchmark_ids():
        spec = env_spec(env_id)
        path = spec.default_model_path() if spec.default_model else None
        if path is None or Path(path) in seen:
            continue
        meta = json.loads(Path(path).read_text())["meta"]["data"]
        if meta.get("env_id") != env_id:
            continue  # a task that borrows another task's model: checked with that task
        seen.add(Path(path))
        out.append(pytest.param(env_id, Path(path), id=env_id))
    return out


def _run_its_command(committed: dict, out: Path) -> dict:
    """The model file's own ``fblin-gym identify`` command, run in a fresh process into ``out``.

    A fresh process, as the command was run: in a process that has already identified another
    task, the same call can differ in the last bits (Beam-v0 after Duffing-v0, 1e-8 of the
    matrices' scale, measured).
    """
    cmd = list(committed["meta"]["data"]["provenance"]["command"])
    assert Path(cmd[0]).name == "fblin-gym" and cmd[1] == "identify", cmd
    args = cmd[2:]
    args[args.index("--out") + 1] = str(out)
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    subprocess.run([sys.executable, "-m", "fblin_gym.cli", "identify", *args, "--force",
                    "--no-plots", "--no-progress"], cwd=root, env=env, check=True,
                   stdin=subprocess.DEVNULL, capture_output=True)
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "path"), _tasks_with_committed_models())
def test_default_model_is_reidentified(env_id, path, tmp_path):
    committed = json.loads(path.read_text())
    fresh = _run_its_command(committed, tmp_path / path.name)
    assert fresh["meta"]["data"]["env_id"] == env_id
    assert fresh["order"] == committed["order"] and fresh["dt"] == committed["dt"]
    assert fresh.get("exponents") == committed.get("exponents")
    for key in ("A", "B", "C", "D", "E"):
        a, b = np.asarray(fresh[key], dtype=float), np.asarray(committed[key], dtype=float)
        assert a.shape == b.shape, f"{path.name}: {key} shape"
        assert np.array_equal(a, b), f"{path.name}: {key} differs"
    for key in ("err_bla_pct", "err_nl_pct", "r", "cost_nl"):
        assert fresh["fit"][key] == committed["fit"][key], f"{path.name}: {key}"
    assert fresh["fit"]["accepted"] and committed["fit"]["accepted"]
