"""The committed default models reproduce bitwise from the command that made them.

Each task's default model file (``fblin_gym/data/models``) stores its identification
protocol and seed; identifying the task again with them must give exactly the committed
matrices and fit figures (the refactors of the kernels, the spec and the FRF keep every
number). Thesis-size identifications take a minute each, so the test is slow.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from fblin_gym import env_spec
from fblin_gym.benchmark.identification import identify_task
from fblin_gym.envs import benchmark_ids
from fblin_gym.ident.io import model_to_dict

ROOT = Path(__file__).resolve().parents[1]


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


@pytest.mark.slow
@pytest.mark.parametrize(("env_id", "path"), _tasks_with_committed_models())
def test_default_model_reidentifies_bitwise(env_id, path):
    committed = json.loads(path.read_text())
    data = committed["meta"]["data"]
    proto = data["protocol"]
    model, _, _ = identify_task(env_spec(env_id), quick=proto["name"] == "quick",
                                seed=data["seed"], progress=False)
    fresh = model_to_dict(model)
    for key in ("order", "exponents", "dt", "A", "B", "C", "D", "E"):
        a, b = np.asarray(fresh[key], dtype=float), np.asarray(committed[key], dtype=float)
        assert a.shape == b.shape and np.array_equal(a, b), f"{path.name}: {key} differs"
    assert fresh["fit"] == committed["fit"], f"{path.name}: fit figures differ"
