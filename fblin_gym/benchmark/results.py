"""Result records: provenance, JSON-safe conversion and atomic writes.

A result record is a JSON object (``fblin_gym.result``, version 2), typed in
:mod:`fblin_gym.benchmark.record_schema`; its JSON Schema ``record.schema.json`` and the
record table of ``docs/protocol.md`` are generated from those definitions.  Records are
written atomically (temporary file in the target folder, then :func:`os.replace`) so a
crash never leaves a half-written file.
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
from .._files import MAX_JSON_BYTES, parse_json, read_limited
from .metrics import view

__all__ = ["RESULT_FORMAT", "format_record", "provenance", "read_json", "to_jsonable",
           "write_json_atomic"]

RESULT_FORMAT = {"format": "fblin_gym.result", "version": 2}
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
    # the whole work tree (not only this package: baselines/ holds agents); generated
    # outputs (records, rendered pages, run folders) do not make the code dirty:
    # regenerating the leaderboard rewrites tracked records while it runs
    dirty = _git("status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                 ":(top,exclude)leaderboards", ":(top,exclude)runs")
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
    raw = read_limited(path, MAX_JSON_BYTES, what="JSON file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a UTF-8 text file ({e})") from None
    data = parse_json(text, str(path))
    if expect_format is not None and (not isinstance(data, dict)
                                      or data.get("format") != expect_format):
        raise ValueError(f"{path}: expected a {expect_format!r} file, found format "
                         f"{data.get('format') if isinstance(data, dict) else type(data)!r}")
    return data


def _fmt(x, spec="8.2f"):
    return "     n/a" if x is None else format(x, spec)


def _pct(x, spec=".4g") -> str:
    return "n/a" if x is None else f"{format(x, spec)} %"


def _figure(rec: dict, metric) -> str:
    """``label value unit`` of a registry metric in a record (``n/a`` where absent)."""
    node = rec
    for part in metric.path.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    value = "n/a" if node is None else format(node, metric.fmt)
    return f"{metric.label} {value}" + (f" {metric.unit}" if metric.unit else "")


def _score(block: dict, key: str) -> str:
    """``S ± u`` of a band block's score (``key``: ``score`` or ``score_dbmean``)."""
    v, u = block.get(key), block.get(f"{key}_std")
    if v is None:
        return "n/a"
    return f"{v:.1f}" + (f" ± {u:.1f}" if u is not None else "")

def _timing(metrics) -> str:
    """The agent's time per plant step, named by how it was measured (never a clamped 0)."""
    from .conditions import COMPILED, PREDICT, timing, timing_text

    t = timing([{"metrics": metrics}])
    if t[PREDICT][2]:
        return f"{timing_text(t[PREDICT][0], None, PREDICT, '.2f')} µs per plant-step " \
               "(predict calls)"
    if t[COMPILED][2]:
        text = timing_text(t[COMPILED][0], None, COMPILED, ".2f")
        unit = "" if text == "below resolution" else " µs per plant-step"
        return (f"time {text}{unit} (compiled with the environment: closed-loop minus "
                "open-loop rollout time)")
    us = metrics.get("agent_us_per_step")
    return ("time per plant-step n/a" if us is None
            else f"{us:.2f} µs per plant-step (timing method not recorded)")


def format_record(rec: dict) -> str:
    """Human-readable summary table of a result record (what ``fblin-gym evaluate`` prints)."""
    p = rec["protocol"]
    lines = [f"{rec['env_id']}  agent={rec['agent'].get('name')}  "
             f"protocol={p['name']} (R={p['n_realisations']}, P={p['n_periods']})"]
    ov = rec.get("env_overrides") or {}
    if ov:
        lines.append("  environment overrides: " + ", ".join(
            f"{k}={v if k != 'plant' else v.get('name', 'plant')}" for k, v in sorted(ov.items())))
    m = rec["metrics"]
    if m.get("terminated"):
        lines.append(f"  UNSAFE: the episode left the safe range at agent sample "
                     f"{m.get('terminated_at_step')} (rows {m.get('terminated_rows')}); "
                     "figures below cover the samples before it")
    summary = rec.get("summary")
    if summary is None:
        lines.append("  distortion analysis: not computable (fewer than n_transient + 2 "
                     "complete periods before the episode ended)")
    for bname, s in (summary or {}).items():
        lo, hi = s["band"]
        lines.append(f"  band {bname} ({lo:g}, {hi:g}] Hz")
        lines.append("                      D_odd   D_even    D_tot  dist/noise  "
                     "(power mean over lines)")
        lines.append("                       dBc      dBc      dBc       dB")
        ol = s.get("open_loop")
        if ol is not None:
            lines.append(f"    open loop       {_fmt(ol['d_odd'])} {_fmt(ol['d_even'])} "
                         f"{_fmt(ol['d_tot'])} {_fmt(ol['dnr_tot'])}")
        lines.append(f"    agent           {_fmt(s['d_odd'])} {_fmt(s['d_even'])} "
                     f"{_fmt(s['d_tot'])} {_fmt(s['dnr_tot'])}")
        if "suppression_tot" in s:
            lines.append(f"    suppression     {_fmt(s['suppression_odd'])} "
                         f"{_fmt(s['suppression_even'])} {_fmt(s['suppression_tot'])}")
            if s.get("suppression_tot_dbmean") is not None:
                lines.append(f"    suppression     {_fmt(s.get('suppression_odd_dbmean'))} "
                             f"{_fmt(s.get('suppression_even_dbmean'))} "
                             f"{_fmt(s.get('suppression_tot_dbmean'))}            "
                             "(mean of per-line dB)")
        lines.append(f"    linear-dynamics deviation {s['linear_dynamics_deviation_db']:.2f} dB")
        if s.get("score") is not None:
            lines.append(f"    score {_score(s, 'score')} (power mean)   "
                         f"{_score(s, 'score_dbmean')} (mean of per-line dB)   "
                         "0 = open loop, 100 = noise floor")
    lines.append("  " + "   ".join(_figure(rec, mt) for mt in view("summary")))
    if "table_3_3" in m:
        t = m["table_3_3"]
        lines.append(f"  Table 3.3 row: measured output {t['measured_output_rms_m']:.3e} m, "
                     f"MPC error {t['mpc_error_rms_m']:.3e} m ({t['mpc_error_pct']:.4f} %), "
                     f"UKF error {t['ukf_error_rms_m']:.3e} m ({t['ukf_error_pct']:.2f} %)")
    lines.append(f"  agent {_timing(m)}; wall {rec.get('wall_seconds', float('nan')):.1f} s")
    if "sine" in rec:
        s = rec["sine"]
        extra = ""
        if s.get("filtered_tracking_error_pct") is not None:
            extra = f", filtered − ref {_pct(s['filtered_tracking_error_pct'])}"
        ol = s.get("open_loop", {}).get("tracking_error_pct")
        unit = s.get("amplitude_unit", "")
        lines.append(f"  sine test {s['amplitude']:g} {unit} @ {s['frequency']:g} Hz: "
                     f"tracking error "
                     f"{_pct(s['tracking_error_pct'])}{extra} (open loop {_pct(ol)})")
    return "\n".join(lines)
