"""Sine-test traces: y, y_ref and u over the last period of the sine test.

A result record keeps the sine test's figures (tracking error, peak input), not its time
series.  A trace is the small JSON file (format ``fblin_gym.sine_trace``) that holds the
series of the sine test's last period, decimated to at most :data:`MAX_POINTS` points, for
the agent and open loop.  It is made from the sine test's rollouts in two places:

* ``fblin-gym evaluate`` writes it beside every new record (the run's ``sine_trace``
  artefact, whose SHA-256 is in the record's manifest);
* ``fblin-gym leaderboard --sine-traces`` makes it for records that are already committed
  (records hold no series, and they stay byte for byte as they are): it re-runs only the
  record's sine test, with the agent, model, configuration, environment overrides and seed
  of the record's ``reproduce`` command, and writes the trace only if the re-run
  reproduces the record's sine-test figures (to a relative :data:`RTOL`).  The trace
  names the record and its SHA-256, so a record that changed afterwards has no current
  trace (:func:`trace_is_current`).

The static site (:mod:`fblin_gym.benchmark.site`) draws the trace of a record as a time
plot; a record without a current trace keeps the bar chart of its figures.

Decimation: the last period (``1 / (f · dt)`` samples) is kept at every ``stride``-th
sample with ``stride = ceil(period / MAX_POINTS)``, values rounded to 6 significant
digits.  The trace's ``figures`` are computed from the undecimated rollouts (the record's
sine block, same code).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .._atomic import atomic_output
from .outputs import file_sha256
from .results import to_jsonable

__all__ = ["MAX_POINTS", "RTOL", "TRACES_DIR", "TRACE_FORMAT", "SineTrace", "check_trace",
           "figures_match", "find_traces", "record_sha256", "rerun_trace", "sine_trace",
           "trace_is_current", "trace_name", "validate_trace", "write_trace"]

TRACE_FORMAT = "fblin_gym.sine_trace"
"""The ``format`` field of a trace file."""
TRACE_VERSION = 1
MAX_POINTS = 200
"""Most points of a trace's series (the last period is decimated to fit)."""
TRACES_DIR = "traces"
"""The folder of the committed records' traces, beside the pages (``leaderboards/traces``)."""
_DIGITS = 6
_FIGURE_KEYS = ("tracking_error_pct", "u_max_abs", "output_rms_m", "terminated",
                "terminated_at_step", "filtered_tracking_error_pct", "observer_error_pct")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Series(_Strict):
    y: list[float] = Field(description="true plant output at t + dt [output unit]")
    u: list[float] = Field(description="plant input applied over [t, t + dt) [input unit]")
    y_ref: list[float] | None = Field(None, description="linear target at t + dt")


class _Source(_Strict):
    record: str = Field(description="file name of the record the trace belongs to")
    record_sha256: str = Field(pattern="^[0-9a-f]{64}$")
    command: str = Field(description="the record's reproduce command")


class SineTrace(_Strict):
    """A sine-test trace file (the schema :func:`validate_trace` checks)."""

    format: Literal["fblin_gym.sine_trace"]
    version: Literal[1]
    env_id: str
    frequency: float = Field(gt=0, description="sine frequency [Hz]")
    amplitude: float = Field(ge=0)
    input_unit: str
    output_unit: str
    dt: float = Field(gt=0, description="agent sample time [s]")
    period_samples: int = Field(gt=0)
    stride: int = Field(gt=0, description="every stride-th sample of the last period is kept")
    t0: float = Field(ge=0, description="time of the first kept sample [s] (sine test start = 0)")
    agent: _Series
    open_loop: _Series | None = None
    figures: dict = Field(description="the sine block's figures of the rollouts the trace "
                                      "was cut from (as in the record)")
    source: _Source | None = Field(None, description="the committed record re-run for this "
                                                     "trace (leaderboard --sine-traces)")

    @model_validator(mode="after")
    def _lengths(self):
        n = math.ceil(self.period_samples / self.stride)
        for name, s in (("agent", self.agent), ("open_loop", self.open_loop)):
            if s is None:
                continue
            for key in ("y", "u", "y_ref"):
                vals = getattr(s, key)
                if vals is not None and len(vals) != n:
                    raise ValueError(f"{name}.{key} has {len(vals)} points, expected {n} "
                                     f"(period_samples / stride)")
        if self.agent.y_ref is None:
            raise ValueError("agent.y_ref is required")
        return self


def _round(x: np.ndarray) -> list[float]:
    return [float(f"{v:.{_DIGITS}g}") for v in np.asarray(x, dtype=float)]


def _series(ro, sl, with_ref: bool) -> dict:
    out = {"y": _round(ro.y_true[0, sl]), "u": _round(ro.u[0, sl])}
    if with_ref:
        out["y_ref"] = _round(ro.y_ref[0, sl])
    return out


def sine_trace(block: Mapping, ro, ro_open_loop, spec, max_points: int = MAX_POINTS) -> dict:
    """The trace of a sine test's last period.

    Parameters
    ----------
    block : dict
        The record's ``sine`` block of these rollouts
        (:func:`~fblin_gym.benchmark.protocol.sine_test`).
    ro, ro_open_loop : Rollout
        The sine test's rollouts (one sub-environment each); ``ro_open_loop`` may be None.
    spec : TaskSpec
        The task the test ran on.
    max_points : int
        Most points per series (>= 2).

    Returns
    -------
    dict
        A trace (:class:`SineTrace` form).
    """
    if not isinstance(max_points, int) or max_points < 2:
        raise ValueError(f"max_points must be an integer >= 2, got {max_points!r}")
    freq = float(block["frequency"])
    period = round(1.0 / (freq * spec.dt))
    T = ro.n_steps
    period = min(period, T)
    stride = math.ceil(period / max_points)
    sl = slice(T - period, T, stride)
    trace = {"format": TRACE_FORMAT, "version": TRACE_VERSION, "env_id": spec.env_id,
             "frequency": freq, "amplitude": float(block["amplitude"]),
             "input_unit": spec.input_unit, "output_unit": spec.plant.output_unit,
             "dt": float(spec.dt), "period_samples": period, "stride": stride,
             "t0": float((T - period) * spec.dt), "agent": _series(ro, sl, True),
             "open_loop": (_series(ro_open_loop, sl, False)
                           if ro_open_loop is not None and ro_open_loop.n_steps == T else None),
             "figures": _figures(block)}
    return validate_trace(trace)


def _figures(block: Mapping) -> dict:
    out = {k: block[k] for k in _FIGURE_KEYS if k in block}
    if isinstance(block.get("open_loop"), Mapping):
        out["open_loop"] = {k: block["open_loop"][k] for k in _FIGURE_KEYS
                            if k in block["open_loop"]}
    return json.loads(json.dumps(to_jsonable(out)))


def validate_trace(data: Mapping) -> dict:
    """Check a trace against :class:`SineTrace`; returns it as a plain dict.

    Raises
    ------
    ValueError
        Naming the first field that is wrong.
    """
    try:
        SineTrace.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        where = ".".join(str(x) for x in err["loc"]) or "trace"
        raise ValueError(f"not a valid sine trace: {where}: {err['msg']}") from None
    return dict(data)


RTOL = 1e-6
"""Relative tolerance of :func:`figures_match` (that of the leaderboard's reproduction check,
:func:`~fblin_gym.benchmark.leaderboard.compare_quick_check`)."""


def _same(a, b, rtol: float) -> bool:
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        return abs(b - a) <= rtol * abs(a)
    return a == b


def figures_match(trace: Mapping, record: Mapping, rtol: float = RTOL) -> list[str]:
    """Figures of the trace that differ from the record's sine block (empty: all agree).

    A number agrees if ``|trace − record| <= rtol·|record|``; flags, step numbers and missing
    figures must be equal.  A re-run on another machine can differ in the last digits (the
    order of floating-point sums in a BLAS or in torch's threads), never more.
    """
    sine = record.get("sine")
    if not isinstance(sine, Mapping):
        return ["the record has no sine test"]
    want = _figures(sine)
    got = trace.get("figures") or {}
    bad = []
    for who, a, b in (("agent", want, got),
                      ("open loop", want.get("open_loop") or {}, got.get("open_loop") or {})):
        for k in sorted(set(a) | set(b)):
            if k != "open_loop" and not _same(a.get(k), b.get(k), rtol):
                bad.append(f"{who} {k}: record {a.get(k)!r}, re-run {b.get(k)!r}")
    return bad


def record_sha256(path) -> str:
    """SHA-256 of a record file (the trace's ``source.record_sha256``)."""
    return file_sha256(path, what="record")


def trace_name(record_name: str) -> str:
    """``<record stem>.sine.json``: a committed record's trace file name."""
    return f"{Path(record_name).stem}.sine.json"


def check_trace(path) -> dict:
    """Read and validate a trace file."""
    with open(path, encoding="utf-8") as fh:
        try:
            data = json.load(fh)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(data, dict) or data.get("format") != TRACE_FORMAT:
        raise ValueError(f"{path}: not a sine trace (format {TRACE_FORMAT!r})")
    try:
        return validate_trace(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def trace_is_current(trace: Mapping, record_path) -> bool:
    """Whether ``trace`` was made for the record file as it is now (name and SHA-256)."""
    src = trace.get("source") or {}
    p = Path(record_path)
    return (src.get("record") == p.name and p.is_file()
            and src.get("record_sha256") == record_sha256(p))


def write_trace(trace: Mapping, path) -> Path:
    """Validate and write a trace atomically (compact JSON, one line)."""
    path = Path(path)
    text = json.dumps(validate_trace(trace), separators=(",", ":"), allow_nan=False)
    with atomic_output(path, "w") as fh:
        fh.write(text + "\n")
    return path


def rerun_trace(record: Mapping, record_path, root, progress: bool = False) -> dict:
    """Re-run a committed record's sine test alone; its trace (``source`` filled in).

    The agent, model, configuration, environment overrides, protocol and seed are the
    record's; they must give back the record's ``reproduce`` command, and the re-run must
    reproduce the record's sine-test figures (:func:`figures_match`).

    Parameters
    ----------
    record : dict
        A validated leaderboard record (with ``reproduce.command`` and a ``sine`` block).
    record_path : str or Path
        Its file (named and hashed in the trace).
    root : str or Path
        Folder the record's model path is relative to (the repository root).
    progress : bool

    Raises
    ------
    ValueError
        If the record has no sine test or no reproduce command, its fields do not give its
        command, or the re-run does not reproduce its figures.
    """
    from ..agents import make_agent
    from ..envs import env_spec
    from .entries import Entry, reproduce_command
    from .protocol import sine_test

    name = Path(record_path).name
    if not isinstance(record.get("sine"), Mapping):
        raise ValueError(f"{name}: the record has no sine test")
    command = (record.get("reproduce") or {}).get("command")
    if not command:
        raise ValueError(f"{name}: the record has no reproduce command")
    agent = record.get("agent") or {}
    proto_d = record.get("protocol") or {}
    entry = Entry(env_id=record["env_id"], agent=agent.get("name"),
                  config=agent.get("config") or {}, model=agent.get("model"),
                  label=agent.get("label") or Path(name).stem,
                  env=record.get("env_overrides") or {})
    quick, seed = proto_d.get("name") == "quick", int(proto_d.get("seed") or 0)
    if reproduce_command(entry, quick, seed) != command:
        raise ValueError(f"{name}: its agent, model, configuration, overrides and seed give "
                         f"{reproduce_command(entry, quick, seed)!r}, not its reproduce "
                         f"command {command!r}")
    spec = env_spec(entry.env_id).with_overrides(**entry.env)
    proto = spec.protocol(proto_d["name"], seed=seed)
    if json.loads(json.dumps(to_jsonable(proto.to_dict()))) != proto_d:
        raise ValueError(f"{name}: the task's {proto_d['name']!r} protocol is no longer the "
                         "record's")
    model = str(Path(root) / entry.model) if entry.model else None

    def factory(spec_, n):
        return make_agent(entry.agent, spec_, n, model=model, **entry.config)

    open_loop = isinstance(record["sine"].get("open_loop"), Mapping)
    block, ro, ro_ol = sine_test(factory, spec, proto, open_loop=open_loop,
                                 reset_options=record.get("reset_options"),
                                 progress=progress)
    trace = sine_trace(block, ro, ro_ol, spec)
    bad = figures_match(trace, record)
    if bad:
        raise ValueError(f"{name}: the re-run sine test does not reproduce the record: "
                         + "; ".join(bad))
    trace["source"] = {"record": name, "record_sha256": record_sha256(record_path),
                       "command": command}
    return validate_trace(trace)


def find_traces(records: Mapping[str, Mapping], results_dir,
                traces_dir=None) -> dict[str, tuple[dict, Path]]:
    """The current trace of each record that has one: ``file name → (trace, path)``.

    A record's trace is, first, the ``sine_trace`` artefact beside it (``evaluate`` writes
    it; its SHA-256 must be the one in the record's manifest), else
    ``traces_dir/<record stem>.sine.json`` made for the record file as it is now
    (:func:`trace_is_current`).  A trace file that is not valid is an error.
    """
    results_dir = Path(results_dir)
    out: dict[str, tuple[dict, Path]] = {}
    for fname, rec in records.items():
        art = (rec.get("artefacts") or {}).get("sine_trace")
        if isinstance(art, Mapping) and isinstance(art.get("file"), str):
            p = results_dir / Path(art["file"]).name
            if p.is_file() and record_sha256(p) == art.get("sha256"):
                out[fname] = (check_trace(p), p)
                continue
        if traces_dir is not None:
            p = Path(traces_dir) / trace_name(fname)
            if p.is_file():
                trace = check_trace(p)
                if trace_is_current(trace, results_dir / fname):
                    out[fname] = (trace, p)
    return out
