"""Result records: provenance, JSON-safe conversion and atomic writes.

A result record is a JSON object (schema ``fblin_gym.result``, version 1; documented in
the README, section "Result records").  Records are written atomically (temporary
file in the target folder, then :func:`os.replace`) so a crash never leaves a
half-written file.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from .._atomic import atomic_output

__all__ = ["RESULT_FORMAT", "provenance", "read_json", "to_jsonable", "write_json_atomic"]

RESULT_FORMAT = {"format": "fblin_gym.result", "version": 1}
_PACKAGES = ("fblin-gym", "numpy", "scipy", "gymnasium", "numba", "filterpy",
             "stable-baselines3", "torch", "rerun-sdk")


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance(command: list[str] | None = None) -> dict:
    """What produced a result: command, git commit, package versions, machine, time."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    commit = _git("rev-parse", "HEAD")
    # generated outputs (records, rendered pages, run folders) do not make the code dirty:
    # regenerating the leaderboard rewrites tracked records while it runs
    dirty = _git("status", "--porcelain", "--untracked-files=no", "--", ".",
                 ":(exclude)leaderboards", ":(exclude)runs")
    return {
        "command": list(sys.argv if command is None else command),
        "git_commit": commit,
        "git_dirty": bool(dirty) if dirty is not None else None,
        "versions": versions,
        "python": platform.python_version(),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def to_jsonable(obj):
    """Convert numpy scalars/arrays, tuples and non-finite floats (→ None) for JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def write_json_atomic(obj, path) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; returns the path."""
    path = Path(path)
    text = json.dumps(to_jsonable(obj), indent=1, allow_nan=False)
    with atomic_output(path, "w") as fh:
        fh.write(text + "\n")
    return path


def read_json(path, expect_format: str | None = None) -> dict:
    """Read a JSON file; raise ``ValueError`` naming the file if it is corrupt or foreign."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if expect_format is not None and (not isinstance(data, dict)
                                      or data.get("format") != expect_format):
        raise ValueError(f"{path}: expected a {expect_format!r} file, found format "
                         f"{data.get('format') if isinstance(data, dict) else type(data)!r}")
    return data
