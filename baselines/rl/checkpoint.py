"""Checkpoints of a training run, so that an interrupted run resumes where it stopped.

A run trained under :func:`checkpointing` (as ``python -m baselines.rl.train_many`` trains
every run) keeps its last checkpoint in ``{run folder}/checkpoint/``::

    model.zip               SB3's full save: policy, optimiser states, step counters
    replay_buffer.pkl       SAC / TD3: the replay buffer (SB3's save_replay_buffer)
    vecnormalize_stats.json observation and return statistics of the training VecNormalize
    state.json              written last: format, configuration hash, step, seconds
                            trained, the validation history and best-so-far, the torch,
                            numpy and Python RNG states

:class:`baselines.rl.callbacks.CheckpointCallback` writes a checkpoint at the start of a
rollout (after the policy update of the one before, so nothing half-collected is saved)
once ``every`` steps have passed since the last one, and on Ctrl-C.  It replaces the
previous one as a whole (written beside it, then swapped in), and it is removed when the
run finishes.

Resuming (:func:`load_checkpoint`) rebuilds the model from the checkpoint, the replay
buffer, the normalisation statistics, the validation history and the RNG states, and
continues ``learn`` with ``reset_num_timesteps=False`` to the run's ``total_timesteps``.
The training environments start new episodes at the resume point (their in-progress
episodes are not saved), so a resumed run is not bitwise the run that was not
interrupted; resuming the same checkpoint twice gives the same run.

Trust: ``model.zip`` and ``replay_buffer.pkl`` are pickles, so loading them runs code
from the run folder.  Only checkpoints this code wrote into the run's own folder are
loaded, and only when their ``state.json`` (JSON, read first) names the configuration
hash of the run being resumed; a run folder must be as trusted as the code itself.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import os
import random
import shutil
from collections.abc import Iterator
from contextvars import ContextVar
from pathlib import Path

import numpy as np

from fblin_gym.benchmark.outputs import config_hash

__all__ = ["CHECKPOINT_DIR", "CHECKPOINT_FORMAT", "OUTPUT_FIELDS", "Checkpointing",
           "checkpointing", "current_checkpointing", "describe_checkpoint", "load_checkpoint",
           "remove_checkpoint", "run_config_hash", "save_checkpoint"]

CHECKPOINT_DIR = "checkpoint"
"""Folder of a run's last checkpoint (inside the run folder)."""
CHECKPOINT_FORMAT = "fblin_gym.rl_checkpoint/1"
STATE_FILE = "state.json"
MODEL_FILE = "model.zip"
BUFFER_FILE = "replay_buffer.pkl"
STATS_FILE = "vecnormalize_stats.json"
OUTPUT_FIELDS = ("out_dir", "log_dir", "progress", "verbose")
"""Fields that change where a run's files go or what it prints, not what it trains."""


def run_config_hash(algo: str, args: dict) -> str:
    """Hash of what a run trains: the algorithm and every field but the output ones."""
    return config_hash({"algo": algo, "args": {k: v for k, v in args.items()
                                                if k not in OUTPUT_FIELDS}}, n=64)


@dataclasses.dataclass(frozen=True)
class Checkpointing:
    """How the runs trained in this context keep checkpoints.

    Attributes
    ----------
    every : int
        Environment steps between checkpoints (0: only on Ctrl-C).
    resume : bool
        Resume from a checkpoint of the same configuration found in the run folder
        (False: remove it and train from step 0).
    """

    every: int
    resume: bool = True


_CURRENT: ContextVar[Checkpointing | None] = ContextVar("fblin_gym_checkpointing",
                                                        default=None)


@contextlib.contextmanager
def checkpointing(every: int, resume: bool = True) -> Iterator[Checkpointing]:
    """Train the runs started inside this ``with`` block with checkpoints (see module)."""
    if isinstance(every, bool) or not isinstance(every, int) or every < 0:
        raise ValueError(f"checkpoint frequency must be an int >= 0 (steps), got {every!r}")
    token = _CURRENT.set(Checkpointing(every, bool(resume)))
    try:
        yield _CURRENT.get()
    finally:
        _CURRENT.reset(token)


def current_checkpointing() -> Checkpointing | None:
    """The :class:`Checkpointing` of the enclosing :func:`checkpointing` block, or None."""
    return _CURRENT.get()


def _folder(run_dir: Path) -> Path | None:
    """The checkpoint folder holding a state file (the previous one if a swap was cut)."""
    for name in (CHECKPOINT_DIR, CHECKPOINT_DIR + ".old"):
        if (Path(run_dir) / name / STATE_FILE).is_file():
            return Path(run_dir) / name
    return None


def describe_checkpoint(run_dir, want_hash: str) -> tuple[int | None, str]:
    """``(step, what)`` of the checkpoint in ``run_dir`` (step None: none to resume from).

    Reads only ``state.json`` (JSON), never the pickled files.
    """
    folder = _folder(Path(run_dir))
    if folder is None:
        return None, "no checkpoint"
    try:
        state = json.loads((folder / STATE_FILE).read_text())
    except (OSError, ValueError):
        return None, "unreadable checkpoint (ignored)"
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        return None, "checkpoint of another format (ignored)"
    if state.get("config_hash") != want_hash:
        return None, "checkpoint of another configuration (ignored)"
    if not (folder / MODEL_FILE).is_file() or (
            state.get("replay_buffer") and not (folder / BUFFER_FILE).is_file()):
        return None, "incomplete checkpoint (ignored)"
    return int(state["step"]), f"checkpoint at step {int(state['step'])}"


def _rng_state() -> dict:
    import torch

    # SB3 draws from the legacy global numpy RNG (minibatches, replay samples)
    kind, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002
    version, internal, nxt = random.getstate()
    return {"torch": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
            "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
            "python": [version, list(internal), nxt]}


def _set_rng_state(st: dict) -> None:
    import torch

    torch.set_rng_state(torch.from_numpy(
        np.frombuffer(base64.b64decode(st["torch"]), dtype=np.uint8).copy()))
    kind, keys, pos, has_gauss, gauss = st["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos,  # noqa: NPY002
                         has_gauss, gauss))
    version, internal, nxt = st["python"]
    random.setstate((version, tuple(internal), nxt))


def _stats(venv) -> dict:
    out = {}
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(venv, name)
        out[name] = {"mean": np.asarray(rms.mean).tolist(), "var": np.asarray(rms.var).tolist(),
                     "count": float(rms.count)}
    return out


def _set_stats(venv, stats: dict) -> None:
    for name, d in stats.items():
        rms = getattr(venv, name)
        rms.mean = np.asarray(d["mean"], dtype=np.float64)
        rms.var = np.asarray(d["var"], dtype=np.float64)
        rms.count = float(d["count"])


def save_checkpoint(run_dir, model, venv, callback_state: dict, step: int, want_hash: str,
                    algo: str, seconds: float) -> Path:
    """Write the checkpoint of ``model`` at ``step`` into ``run_dir`` (replacing the last).

    ``callback_state``: :meth:`baselines.rl.callbacks.DistortionEvalCallback.state_dict`;
    ``seconds``: training time so far.
    """
    run_dir = Path(run_dir)
    new, cur, old = (run_dir / (CHECKPOINT_DIR + s) for s in (".new", "", ".old"))
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir(parents=True)
    model.save(new / MODEL_FILE)
    buffer = getattr(model, "replay_buffer", None) is not None
    if buffer:
        model.save_replay_buffer(new / BUFFER_FILE)
    (new / STATS_FILE).write_text(json.dumps(_stats(venv)))
    state = {"format": CHECKPOINT_FORMAT, "algo": algo, "config_hash": want_hash,
             "step": int(step), "seconds": float(seconds), "replay_buffer": buffer,
             "callback": callback_state, "rng": _rng_state()}
    (new / STATE_FILE).write_text(json.dumps(state))  # last: marks a complete checkpoint
    shutil.rmtree(old, ignore_errors=True)
    if cur.exists():
        os.replace(cur, old)
    os.replace(new, cur)
    shutil.rmtree(old, ignore_errors=True)
    return cur


def load_checkpoint(run_dir, model_class, venv, want_hash: str):
    """``(model, state)`` from the checkpoint in ``run_dir``, or ``(None, why not)``.

    ``model_class``: the run's SB3 class (``PPO``, ``SAC`` …).  The model is loaded on
    ``venv`` (its statistics are restored too) with its replay buffer, its step counter
    set to the checkpoint's step and SB3's ``force_reset`` (new episodes); the torch, numpy
    and Python RNG states are restored last.  ``state`` is the checkpoint's
    ``state.json``.
    """
    step, why = describe_checkpoint(run_dir, want_hash)
    if step is None:
        return None, why
    folder = _folder(Path(run_dir))
    state = json.loads((folder / STATE_FILE).read_text())
    model = model_class.load(folder / MODEL_FILE, env=venv, device="cpu", force_reset=True)
    if state.get("replay_buffer"):
        model.load_replay_buffer(folder / BUFFER_FILE)
    _set_stats(venv, json.loads((folder / STATS_FILE).read_text()))
    model.num_timesteps = int(state["step"])
    _set_rng_state(state["rng"])
    return model, state


def remove_checkpoint(run_dir) -> None:
    """Remove a run folder's checkpoint (and any half-written one)."""
    for s in ("", ".new", ".old"):
        shutil.rmtree(Path(run_dir) / (CHECKPOINT_DIR + s), ignore_errors=True)
