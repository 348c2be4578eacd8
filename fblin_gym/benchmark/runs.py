"""The folder of one trained RL run (``fblin_gym.sb3`` format): its files, fields, reader.

``baselines/rl`` writes these folders (``runs/rl/{run}/``; committed ones in
``baselines/trained/{run}/``); the ``sb3`` agent loads its policy from them and
:mod:`fblin_gym.viz.curves` reads the learning curves, all through this module, so the
format is defined once.  Every file but the model is JSON (nothing is unpickled)::

    model.zip           SB3 model: only its policy.pth tensors are ever read
    vecnormalize.json   observation statistics: mean, var, clip_obs, epsilon, count
    config.json         the run (fields below), written last: "status": "done" marks a
                        complete folder
    progress.csv        SB3's training log (in the log folder, by default the run folder)

Fields of ``config.json``:

``format``
    :data:`RUN_FORMAT` (:data:`RUN_FORMATS` load; version 2 added ``base`` and
    ``observer``).
``algo``, ``env_id``, ``env_kwargs``, ``obs_dim``
    Algorithm (``ppo``/``sac``/``td3``), training task and its ``gym.make`` keywords, length
    of the policy's observation.
``action``, ``base``, ``observer``, ``policy``
    Action mapping ``{mode, scale}``, base law ``{agent, model, config}`` or null, observer
    ``{kind, model, history}`` or null, policy class and ``policy_kwargs``: what the policy
    is rebuilt from.
``args``, ``versions``
    Every training option; library versions.
``status``
    ``"training"`` while the best policy so far is being saved, ``"done"`` at the end.
``run``, ``timesteps``, ``train_seconds``, ``wall_seconds``, ``steps_per_second``
    Run name, environment steps taken, times [s].
``evaluations``
    Every validation during training (the learning curve): ``step``, ``d_tot`` [dBc],
    ``linear_tracking_error_pct``, ``linear_dynamics_deviation_db``, ``wall_seconds``, ….
``selected``, ``final_eval_quick``
    The validation of the saved policy, and its quick-protocol score.
"""

from __future__ import annotations

import json
from pathlib import Path

from .._atomic import atomic_output
from .._files import parse_json, read_limited

__all__ = ["CONFIG_FILE", "MAX_JSON_BYTES", "MODEL_FILE", "NORMALISER_FILE", "PROGRESS_FILE",
           "RUN_FORMAT", "RUN_FORMATS", "find_run_config", "is_run_config", "read_run_config",
           "read_run_json", "write_normaliser", "write_run_config"]

RUN_FORMAT = "fblin_gym.sb3/2"
"""``config.json`` format written."""
RUN_FORMATS = ("fblin_gym.sb3/1", RUN_FORMAT)
"""``config.json`` formats a policy loads from."""
MODEL_FILE = "model.zip"
NORMALISER_FILE = "vecnormalize.json"
CONFIG_FILE = "config.json"
PROGRESS_FILE = "progress.csv"
MAX_JSON_BYTES = 16 * 1024 * 1024
"""Largest JSON file of a run that is read."""


def is_run_config(data) -> bool:
    """Whether parsed JSON is the ``config.json`` of a run (any ``fblin_gym.sb3`` version)."""
    return isinstance(data, dict) and str(data.get("format", "")).startswith("fblin_gym.sb3")


def read_run_json(path, what: str) -> dict:
    """A JSON object of a run folder, read strictly.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for messages ("run configuration", "observation statistics").

    Raises
    ------
    ValueError
        Missing, not a regular file, larger than :data:`MAX_JSON_BYTES`, not UTF-8, not
        valid JSON or not an object.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{what} not found: {path} (expected beside {MODEL_FILE})")
    raw = read_limited(path, MAX_JSON_BYTES, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} {path} is not UTF-8 text: {exc}") from None
    data = parse_json(text, f"{what} {path}")
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} must hold a JSON object")
    return data


def read_run_config(folder) -> dict:
    """``config.json`` of a run folder, read strictly, of a format in :data:`RUN_FORMATS`.

    Raises
    ------
    ValueError
        As :func:`read_run_json`, or another format.
    """
    path = Path(folder) / CONFIG_FILE
    cfg = read_run_json(path, "run configuration")
    if cfg.get("format") not in RUN_FORMATS:
        raise ValueError(f"{path}: format {cfg.get('format')!r} is not one of "
                         f"{list(RUN_FORMATS)}")
    return cfg


def find_run_config(folder) -> dict | None:
    """``config.json`` of a run folder (or of the folder of a file in it), or None.

    For scanning folders: anything that is not a readable run configuration (no file, too
    large, not JSON, another format) is None rather than an error.
    """
    path = Path(folder)
    if path.is_file():
        path = path.parent
    cfg_path = path / CONFIG_FILE
    if not cfg_path.is_file() or cfg_path.stat().st_size > MAX_JSON_BYTES:
        return None
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return cfg if is_run_config(cfg) else None


def _write_text(path: Path, text: str) -> None:
    with atomic_output(path, "w") as fh:
        fh.write(text)


def write_normaliser(folder, stats: dict) -> None:
    """Write ``vecnormalize.json`` (atomically)."""
    _write_text(Path(folder) / NORMALISER_FILE, json.dumps(stats))


def write_run_config(folder, cfg: dict) -> None:
    """Write ``config.json`` (atomically, one-space indent, final newline)."""
    _write_text(Path(folder) / CONFIG_FILE, json.dumps(cfg, indent=1) + "\n")
