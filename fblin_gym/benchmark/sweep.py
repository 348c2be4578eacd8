"""Parameter sweeps: every (env × agent × env-grid point × seed) cell evaluated once.

A sweep file (JSON, or YAML when PyYAML is installed; documented in ``docs/sweeps.md``)::

    {"format": "fblin_gym.sweep", "version": 1,
     "protocol": "quick",
     "envs": ["fblin_gym/Duffing-v0"],
     "agents": [{"agent": "fl-physics", "model": null, "config": {}}],
     "env": {},
     "env_grid": {"kc": [8e7, 1e8, 1.2e8], "noise_std": [1e-6, 3.8e-6]},
     "seeds": [0]}

names the cells: the Cartesian product of ``envs``, ``agents``, the ``env_grid`` values
(environment keywords, ``gym.make``/``--env`` overrides, on top of the fixed ``env``
overrides) and ``seeds`` (the protocol's base seed).  :func:`load_sweep` validates the whole
file before anything runs: unknown keys, unknown ids or agents, configuration keys the agent
does not take, and every cell's overrides (``env_spec(id).with_overrides(**cell)``); each
agent is built once per (env, agent) on the first cell's spec.

:func:`run_sweep` evaluates every cell with :func:`fblin_gym.benchmark.protocol.evaluate`,
exactly as ``fblin-gym evaluate ENV --agent A --env K=V … --seed S [--quick] --no-plots``
(:func:`run_cell`; the record is that command's record, with the provenance saying where it
ran), through :func:`fblin_gym.benchmark.executor.run_tasks` (Ray, or one after another).
Results land in the output folder as they arrive:

``<env>_<agent>_<hash>.json``
    The result record of a cell.  ``hash`` is :func:`~fblin_gym.benchmark.outputs.config_hash`
    of the cell's settings (env id, overrides, agent, config, model file SHA-256, protocol
    with its seed): the name ``fblin-gym evaluate`` gives the same run's default folder.
    ``provenance.sweep.config_hash`` holds the full hash; a cell whose record exists with it
    is skipped (resume).
``<env>_<agent>_<hash>.failed.json``
    A cell that raised: ``status: "failed"``, the error's type, message and traceback.
    Failed cells are retried by the next run (unless ``retry_failed=False``); a success
    removes the failure file.
``summary.csv``, ``summary_<figure>.png``, ``sweep.json``
    One row per cell (settings, status, the main figures; rewritten after every cell), a
    plot of the main figure over the grid, and the validated sweep.
``logs/<name>.log``
    What the cell printed, with its settings, status, attempts and where it ran.
``claims/<name>.lock``
    A cell being evaluated (:class:`Claims`): several drivers can share one folder, and
    ``shard=(I, N)`` runs every N-th cell without Ray, for batch arrays.

The records are written by the process that runs the sweep, not by the workers, so a Ray
cluster needs no shared file system (model files must exist at the same path on every node).
A cell whose worker died is run again by Ray (``retries``); an error of the cell is not.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import itertools
import json
import math
import os
import re
import shlex
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from .executor import RAY_INSTALL_HINT, executor_info, ray_available, run_tasks
from .metrics import view
from .outputs import config_hash, default_run_dir, file_sha256
from .protocol import PROTOCOL_NAMES
from .results import provenance, read_json, to_jsonable, write_json_atomic

__all__ = ["FAILURE_FORMAT", "SUMMARY_COLUMNS", "SWEEP_FORMAT", "Cell", "Sweep", "SweepResult",
           "cell_settings", "load_sweep", "parse_sweep", "prepare_sweep_dir", "run_cell",
           "run_sweep", "summary_rows", "write_summary"]

SWEEP_FORMAT = "fblin_gym.sweep"
FAILURE_FORMAT = "fblin_gym.sweep_failure"
MAX_CELLS = 100_000
_ANSI = re.compile(r"\x1b\[[0-9;]*m")

_KEYS = ("format", "version", "description", "protocol", "envs", "agents", "env", "env_grid",
         "seeds")
_REQUIRED = ("protocol", "envs", "agents")
_AGENT_KEYS = ("agent", "model", "config")

SUMMARY_COLUMNS = tuple(m.column for m in view("sweep"))
"""The figures of ``summary.csv`` (scoring band; dB, %; see ``docs/sweeps.md``): the
``sweep`` metrics of :mod:`fblin_gym.benchmark.metrics` at import (a metric registered later
is a column of the summaries written after it)."""


# -- cells -------------------------------------------------------------------------------


def cell_settings(spec_o, agent: str, config: dict, model_sha256: str | None, proto) -> dict:
    """What determines a cell's record (its configuration hash input).

    The same dictionary ``fblin-gym evaluate`` hashes for its default run folder:
    ``spec_o`` is the overridden spec, ``proto`` the protocol with its seed.  The overrides
    are :func:`canonical_overrides`, so equal settings hash equally however they are
    written.
    """
    return {"env_id": spec_o.env_id, "env_overrides": canonical_overrides(spec_o),
            "agent": agent, "config": config, "protocol": proto.to_dict(),
            "model_sha256": model_sha256}


_NO_DEFAULT = object()


def _default_of(base, key):
    """The value ``key`` has on the un-overridden spec (plant parameter, task or spec field)."""
    if key == "plant":
        return _NO_DEFAULT
    if key in (base.plant_params or {}):
        return base.plant_params[key]
    for obj in (base.task, base):
        if dataclasses.is_dataclass(obj) and key in {f.name for f in dataclasses.fields(obj)}:
            return getattr(obj, key)
    return _NO_DEFAULT


def _same(v, d) -> bool:
    if _is_number(v) and _is_number(d):
        return float(v) == float(d)
    return type(v) is type(d) and v == d


def canonical_overrides(spec_o) -> dict:
    """``spec_o``'s overrides as hashed: explicit defaults dropped, numbers in the default's type.

    An override equal to the value the environment has without it is no override
    (``kc=1e8`` on a task whose ``kc`` is ``1e8`` hashes as no ``kc``), and a number takes
    the type of the field's default when that loses nothing (``kc=110000000`` hashes as
    ``1.1e8``), so the same settings always give the same hash.  Overrides already in that
    form are unchanged.
    """
    ov = spec_o.overrides_json()
    if not ov:
        return ov
    from ..envs import env_spec

    try:
        base = env_spec(spec_o.env_id)
    except Exception:  # a spec of no registered id: its overrides as they are
        return ov
    out = {}
    for k, v in ov.items():
        d = _default_of(base, k)
        if d is not _NO_DEFAULT and _same(v, d):
            continue
        if _is_number(v) and _is_number(d) and type(v) is not type(d):
            if isinstance(d, float) and float(v) == v:
                v = float(v)
            elif isinstance(d, int) and float(v).is_integer():
                v = int(v)
        out[k] = v
    return out


def _kv(k, v) -> str:
    if isinstance(v, str):
        try:
            json.loads(v)
        except json.JSONDecodeError:
            return f"{k}={v}"  # plain text stays text for the CLI
    return f"{k}={json.dumps(v)}"


@dataclass(frozen=True)
class Cell:
    """One cell of a sweep (all plain data: it is sent to the workers).

    Attributes
    ----------
    index : int
        Position in the sweep (env, agent, grid point, seed order).
    env_id, agent : str
    model : str or None
        The model as written in the sweep file; ``model_path`` is the resolved file.
    config : dict
        Agent configuration.
    env : dict
        Every environment override of the cell (the fixed ``env`` and the grid point).
    grid : dict
        The grid point alone.
    seed : int
    protocol : str
    settings : dict
        :func:`cell_settings` (hash input).
    """

    index: int
    env_id: str
    agent: str
    model: str | None
    model_path: str | None
    model_sha256: str | None
    config: dict
    env: dict
    grid: dict
    seed: int
    protocol: str
    settings: dict = field(repr=False)

    @property
    def hash(self) -> str:
        """Short configuration hash (10 hex digits, as in file names)."""
        return config_hash(self.settings)

    @property
    def full_hash(self) -> str:
        """Full SHA-256 configuration hash (stored in the record)."""
        return config_hash(self.settings, n=64)

    @property
    def name(self) -> str:
        """``<env>_<agent>_<hash>``: the default run name of the same ``evaluate``."""
        return default_run_dir("evaluate", self.env_id, self.agent, self.settings, root="").name

    @property
    def record_name(self) -> str:
        """File name of the cell's result record."""
        return f"{self.name}.json"

    @property
    def failure_name(self) -> str:
        """File name of the cell's failure record."""
        return f"{self.name}.failed.json"

    def reproduce_command(self) -> str:
        """The ``fblin-gym evaluate`` command giving the same record."""
        parts = ["fblin-gym", "evaluate", self.env_id, "--agent", self.agent]
        if self.model_path:
            parts += ["--model", self.model_path]
        if self.config:
            parts += ["--config", *[_kv(k, v) for k, v in self.config.items()]]
        if self.env:
            parts += ["--env", *[_kv(k, v) for k, v in self.env.items()]]
        parts += ["--seed", str(self.seed)]
        if self.protocol == "quick":
            parts.append("--quick")
        parts.append("--no-plots")
        return " ".join(shlex.quote(p) for p in parts)

    def describe(self) -> dict:
        """JSON-ready description (failure records, provenance)."""
        return {"index": self.index, "env_id": self.env_id, "agent": self.agent,
                "model": self.model, "model_sha256": self.model_sha256,
                "config": self.config, "env": self.env, "grid": self.grid, "seed": self.seed,
                "protocol": self.protocol, "config_hash": self.full_hash}


@dataclass
class Sweep:
    """A validated sweep file (:func:`load_sweep`)."""

    path: Path | None
    protocol: str
    envs: list
    agents: list
    env: dict
    grid: dict
    seeds: list
    description: str
    cells: list

    def to_dict(self) -> dict:
        """The normalised sweep file (written as ``sweep.json`` beside the results)."""
        return {"format": SWEEP_FORMAT, "version": 1, "description": self.description,
                "protocol": self.protocol, "envs": list(self.envs),
                "agents": [dict(a) for a in self.agents], "env": dict(self.env),
                "env_grid": {k: list(v) for k, v in self.grid.items()},
                "seeds": list(self.seeds)}


# -- loading and validation ---------------------------------------------------------------


def _read_sweep_file(path: Path):
    from .._files import MAX_JSON_BYTES, read_limited

    if not path.exists():
        raise ValueError(f"sweep file {path} does not exist")
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ValueError(f"sweep file {path}: reading YAML needs PyYAML (pip install "
                             "pyyaml); or write the sweep as JSON") from None
        raw = read_limited(path, MAX_JSON_BYTES, what="sweep file")
        try:
            return yaml.safe_load(raw.decode("utf-8"))
        except (UnicodeDecodeError, yaml.YAMLError) as e:
            raise ValueError(f"sweep file {path}: not valid YAML ({e})") from None
    return read_json(path)


def load_sweep(path) -> Sweep:
    """Read and validate a sweep file (JSON, or YAML with PyYAML); see :func:`parse_sweep`."""
    path = Path(path)
    return parse_sweep(_read_sweep_file(path), path=path)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _scalar(v) -> bool:
    return isinstance(v, str | bool) or (_is_number(v) and math.isfinite(v))


def _yaml_hint(values) -> str:
    for v in values:
        if isinstance(v, str):
            try:
                float(v)
            except ValueError:
                continue
            return " (a number written as text: PyYAML reads 1e8 as text, write 1.0e+8)"
    return ""


def _model_sha256(path: Path) -> str | None:
    """SHA-256 of a model, hashed as ``fblin-gym evaluate`` does.

    A trained policy's run folder is hashed by its ``model.zip``.
    """
    mp = path / "model.zip" if path.is_dir() else path
    return file_sha256(mp) if mp.exists() else None


def _load_agent_model(model_path: Path | None):
    """The model argument ``fblin-gym evaluate --model`` would pass (PNLSS files loaded)."""
    if model_path is None:
        return None
    if model_path.suffix.lower() == ".json":
        from ..ident.io import load_model

        return load_model(model_path)
    return str(model_path)


class _Invalid(Exception):
    """A sweep file error (the message without the file's name)."""


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise _Invalid(message)


def _rule(ok, message):
    """A field check: ``ok(value)`` or :class:`_Invalid` with ``message(value)``."""
    def check(value, ctx):
        if not ok(value):
            raise _Invalid(message(value))
        return value
    return check


def _check_envs(envs, ctx) -> list:
    _require(isinstance(envs, list) and bool(envs) and all(isinstance(e, str) for e in envs),
             f"envs must be a non-empty list of environment ids, got {envs!r}")
    _require(len(set(envs)) == len(envs), f"envs lists an id twice: {envs}")
    from ..envs import env_spec

    for env_id in envs:
        try:
            ctx["specs"][env_id] = env_spec(env_id)
        except (ValueError, TypeError, ModuleNotFoundError) as e:
            raise _Invalid(f"envs: {e}") from None
    return envs


def _grid_errors(k, values, fixed):
    """The first thing wrong with ``env_grid[k]`` (checks in order), or None."""
    checks = (
        (lambda: isinstance(values, list) and bool(values),
         lambda: f"env_grid[{k!r}] must be a non-empty list of values, got {values!r}"),
        (lambda: all(_scalar(v) for v in values),
         lambda: f"env_grid[{k!r}]: values must be finite numbers, text or booleans, got "
                 f"{values!r}"),
        (lambda: len({json.dumps(v) for v in values}) == len(values),
         lambda: f"env_grid[{k!r}] lists a value twice: {values!r}"),
        (lambda: k not in fixed, lambda: f"{k!r} is both in env and in env_grid"),
    )
    return next((msg() for ok, msg in checks if not ok()), None)


def _check_grid(grid, ctx) -> dict:
    _require(isinstance(grid, dict),
             f"env_grid must be an object (keyword -> list of values), got {grid!r}")
    for k, values in grid.items():
        msg = _grid_errors(k, values, ctx["env"])
        _require(msg is None, msg)
    return grid


def _check_seeds(seeds, ctx) -> list:
    _require(isinstance(seeds, list) and bool(seeds)
             and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds),
             f"seeds must be a non-empty list of integers >= 0, got {seeds!r}")
    _require(len(set(seeds)) == len(seeds), f"seeds lists a seed twice: {seeds}")
    return seeds


def _model_file(tag: str, name: str, model: str, base: Path) -> Path:
    model_path = Path(model) if Path(model).is_absolute() else base / model
    _require(model_path.exists(), f"{tag} ({name}): model file {model} does not exist "
                                  f"(looked for {model_path})")
    return model_path.resolve()


def _parse_agent(j: int, a, base: Path) -> dict:
    """One ``agents`` entry, validated: name, model (resolved, hashed) and configuration."""
    from ..agents import check_config, get_agent

    tag = f"agents[{j}]"
    a = {"agent": a} if isinstance(a, str) else a
    _require(isinstance(a, dict),
             f"{tag} must be an object {{\"agent\", \"model\", \"config\"}}, got {a!r}")
    bad = sorted(set(a) - set(_AGENT_KEYS))
    _require(not bad, f"{tag} has unknown key(s) {bad}; accepted: {list(_AGENT_KEYS)}")
    name = a.get("agent")
    _require(isinstance(name, str), f"{tag} needs \"agent\": a registered agent name")
    config = a.get("config") or {}
    _require(isinstance(config, dict), f"{tag} ({name}): config must be an object, got "
                                       f"{config!r}")
    model = a.get("model")
    _require(model is None or isinstance(model, str),
             f"{tag} ({name}): model must be a file path or null, got {model!r}")
    try:
        entry = get_agent(name)
        check_config(name, config)
    except (ValueError, ImportError) as e:
        raise _Invalid(f"{tag}: {e}") from None
    _require(not (entry.needs_model and model is None),
             f"{tag}: agent {name!r} needs a model file (\"model\": \"FILE\")")
    model_path = None if model is None else _model_file(tag, name, model, base)
    return {"agent": name, "model": model, "config": dict(config), "_path": model_path,
            "_sha": _model_sha256(model_path) if model_path else None}


def _check_agents(agents_in, ctx) -> list:
    _require(isinstance(agents_in, list) and bool(agents_in),
             "agents must be a non-empty list of {\"agent\", \"model\", \"config\"} objects")
    return [_parse_agent(j, a, ctx["base"]) for j, a in enumerate(agents_in)]


_REQUIRED_VALUE = object()

# (key, default when absent, check(value, ctx) -> parsed value), checked in this order;
# ctx holds the values parsed so far (and "specs", "base")
_FIELDS = (
    ("format", SWEEP_FORMAT,
     _rule(lambda v: v == SWEEP_FORMAT, lambda v: f"format must be {SWEEP_FORMAT!r}, got {v!r}")),
    ("version", 1, _rule(lambda v: v == 1, lambda v: f"version must be 1, got {v!r}")),
    ("description", "", _rule(lambda v: isinstance(v, str), lambda v: "description must be text")),
    ("protocol", _REQUIRED_VALUE,
     _rule(lambda v: v in PROTOCOL_NAMES,
           lambda v: f"protocol must be one of {list(PROTOCOL_NAMES)}, got {v!r}")),
    ("envs", _REQUIRED_VALUE, _check_envs),
    ("env", {}, _rule(lambda v: isinstance(v, dict),
                      lambda v: f"env must be an object of environment overrides, got {v!r}")),
    ("env_grid", {}, _check_grid),
    ("seeds", [0], _check_seeds),
    ("agents", _REQUIRED_VALUE, _check_agents),
)


def _parse_fields(data, path) -> dict:
    _require(isinstance(data, dict),
             f"must be an object with keys {list(_KEYS)}, got {type(data).__name__}")
    bad = sorted(set(data) - set(_KEYS))
    _require(not bad, f"unknown key(s) {bad}; accepted: {list(_KEYS)}")
    missing = [k for k in _REQUIRED if k not in data]
    _require(not missing, f"missing key(s) {missing}")
    ctx = {"specs": {}, "base": path.parent if path is not None else Path.cwd()}
    for key, default, check in _FIELDS:
        ctx[key] = check(data.get(key, default), ctx)
    return ctx


def _overridden_specs(env_id: str, spec, fixed: dict, points: list) -> list:
    """``(point, overrides, spec with them)`` of every grid point on one environment."""
    out = []
    for point in points:
        kw = {**fixed, **point}
        try:
            out.append((point, kw, spec.with_overrides(**kw)))
        except (TypeError, ValueError) as e:
            what = f"env_grid point {point}" if point else "env"
            raise _Invalid(f"{what} on {env_id}: {e}{_yaml_hint(kw.values())}") from None
    return out


def _check_agent_on(j: int, a: dict, env_id: str, spec) -> None:
    """Build the agent once on ``spec`` (the first cell's): it must accept env and config."""
    from ..agents import make_agent

    try:
        make_agent(a["agent"], spec, 1, model=_load_agent_model(a["_path"]), **a["config"])
    except (TypeError, ValueError, ImportError) as e:
        raise _Invalid(f"agents[{j}] ({a['agent']}) on {env_id}: {e}") from None


def _build_cells(ctx: dict) -> list:
    grid, seeds, agents = ctx["env_grid"], ctx["seeds"], ctx["agents"]
    keys = list(grid)
    # from the axes' lengths, before anything is expanded (a grid of 1e20 cells is a small file)
    n_cells = len(ctx["envs"]) * len(agents) * math.prod(len(grid[k]) for k in keys) * len(seeds)
    _require(n_cells <= MAX_CELLS,
             f"{n_cells} cells ({len(ctx['envs'])} env(s) x {len(agents)} agent(s) x "
             f"{' x '.join(str(len(grid[k])) for k in keys) or '1'} grid point(s) x "
             f"{len(seeds)} seed(s)) is more than the limit of MAX_CELLS = {MAX_CELLS} cells "
             "per sweep; split the sweep")
    points = [dict(zip(keys, combo, strict=True))
              for combo in itertools.product(*(grid[k] for k in keys))]
    cells, seen = [], {}
    for env_id in ctx["envs"]:
        overridden = _overridden_specs(env_id, ctx["specs"][env_id], ctx["env"], points)
        for j, a in enumerate(agents):
            _check_agent_on(j, a, env_id, overridden[0][2])
            for (point, kw, spec_o), seed in itertools.product(overridden, seeds):
                proto = spec_o.protocol(ctx["protocol"], seed=seed)
                settings = cell_settings(spec_o, a["agent"], a["config"], a["_sha"], proto)
                cell = Cell(len(cells), env_id, a["agent"], a["model"],
                            str(a["_path"]) if a["_path"] else None, a["_sha"],
                            a["config"], kw, point, seed, ctx["protocol"],
                            json.loads(json.dumps(to_jsonable(settings))))
                if cell.full_hash in seen:
                    raise _Invalid(f"cells {seen[cell.full_hash]} and {cell.index} have the "
                                   f"same settings ({cell.reproduce_command()}); remove the "
                                   "duplicate")
                seen[cell.full_hash] = cell.index
                cells.append(cell)
    return cells


def parse_sweep(data, path=None) -> Sweep:
    """Validate a sweep (the parsed file) and build its cells.

    Every key is checked in the order of a table of (key, default, check) rules, then the
    grid points on every environment, each agent on its first cell, and the cells.

    Parameters
    ----------
    data : dict
        The sweep file's content.
    path : Path, optional
        The file (for messages; relative model paths are resolved against its folder,
        else against the current directory).

    Raises
    ------
    ValueError
        Anything wrong, named in the message (unknown key, env id or agent, bad value, an
        override an env rejects, an agent that rejects its env or configuration).
    """
    where = f"sweep file {path}" if path is not None else "sweep"
    try:
        ctx = _parse_fields(data, path)
        cells = _build_cells(ctx)
    except _Invalid as e:
        raise ValueError(f"{where}: {e}") from None
    return Sweep(path, ctx["protocol"], list(ctx["envs"]),
                 [{k: a[k] for k in _AGENT_KEYS} for a in ctx["agents"]], dict(ctx["env"]),
                 {k: list(v) for k, v in ctx["env_grid"].items()}, list(ctx["seeds"]),
                 ctx["description"], cells)


def prepare_sweep_dir(out) -> Path:
    """Validate (and create) the output folder of a sweep; returns it, absolute.

    An existing folder is fine (finished cells in it are skipped); a file, a device or a
    folder in which files cannot be created is refused with ``ValueError``.
    """
    import tempfile

    if not isinstance(out, str | os.PathLike) or not str(out).strip():
        raise ValueError(f"--out must name a folder, got {str(out)!r}")
    p = Path(out).expanduser()
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out {p} exists and is not a folder")
    anc = p
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ValueError(f"--out: {anc} is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".fblin_gym-probe-", dir=p)
    except OSError as exc:
        raise ValueError(f"--out: cannot create files in {p} ({exc.strerror})") from None
    os.close(fd)
    os.unlink(tmp)
    return p.resolve()


# -- running -------------------------------------------------------------------------------


def run_cell(task: dict) -> dict:
    """Evaluate one cell (a :meth:`Cell.describe`-like dict plus ``command``); the record.

    Runs exactly what ``fblin-gym evaluate`` runs for the same settings (``--no-plots``):
    the record differs from that command's only in timings and provenance, which says
    where it ran (``provenance.executor``) and which cell it is (``provenance.sweep``).
    """
    from ..agents import make_agent
    from ..envs import env_spec
    from .protocol import evaluate

    model_path = Path(task["model_path"]) if task["model_path"] else None
    if model_path is not None:
        if not model_path.exists():
            raise FileNotFoundError(f"model file {model_path} not found on this node")
        if _model_sha256(model_path) != task["model_sha256"]:
            raise ValueError(f"model file {model_path} differs from the one the sweep "
                             "was validated with (SHA-256 mismatch)")
    model = _load_agent_model(model_path)
    agent, config, env_kw = task["agent"], dict(task["config"]), dict(task["env"])
    spec = env_spec(task["env_id"]).with_overrides(**env_kw)  # once: only the spec travels
    proto = spec.protocol(task["protocol"], seed=task["seed"])
    info = {"name": agent, "model": str(Path(task["model"])) if task["model"] else None,
            "config": config}

    def factory(spec_, n):
        return make_agent(agent, spec_, n, model=model, **config)

    ev = evaluate(factory, spec, proto, agent_info=info, open_loop=True, sine=True,
                  progress=False, command=task["command"])
    rec = ev.record
    rec["provenance"]["executor"] = (executor_info() if task.get("executor") == "ray"
                                     else {"kind": "local"})
    rec["provenance"]["sweep"] = {"config_hash": task["config_hash"], "cell": task["index"],
                                  "grid": task["grid"], "sweep_file": task.get("sweep_file"),
                                  "reproduce": task["reproduce"]}
    rec["artefacts"] = {}  # what `fblin-gym evaluate --no-plots` writes
    return to_jsonable(rec)


def _existing_status(cell: Cell, out: Path) -> str | None:
    """``"ok"`` (a record of this cell exists), ``"failed"`` or None."""
    rec = out / cell.record_name
    if rec.is_file():
        try:
            data = read_json(rec)
        except ValueError:
            data = None
        if (isinstance(data, dict)
                and ((data.get("provenance") or {}).get("sweep") or {}).get("config_hash")
                == cell.full_hash):
            return "ok"
    if (out / cell.failure_name).is_file():
        return "failed"
    return None


def _failure_record(cell: Cell, error_type: str, message: str, tb: str | None,
                    command, executor: dict, seconds: float, attempts: int | None) -> dict:
    tb = _ANSI.sub("", tb or "")
    if len(tb) > 8000:
        tb = "…" + tb[-8000:]
    prov = provenance(command)
    prov["executor"] = dict(executor)
    return {"format": FAILURE_FORMAT, "version": 1, "status": "failed",
            "error": {"type": error_type, "message": message, "traceback": tb},
            "attempts": attempts, "cell": cell.describe(),
            "reproduce": {"command": cell.reproduce_command()},
            "wall_seconds": seconds, "provenance": prov}


def _get(d, path: str):
    for k in path.split("."):
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def _summary_row(sweep: Sweep, c: Cell, out: Path) -> dict:
    row = {"cell": c.index, "env_id": c.env_id, "agent": c.agent, "model": c.model or "",
           "config": json.dumps(c.config, sort_keys=True) if c.config else "",
           **{k: c.grid.get(k) for k in sweep.grid}, "seed": c.seed}
    status, rec, err = _existing_status(c, out), None, ""
    if status == "ok":
        rec = read_json(out / c.record_name)
    elif status == "failed":
        try:
            f = read_json(out / c.failure_name)
            err = f"{f['error']['type']}: {f['error']['message']}"
        except (ValueError, KeyError, TypeError):
            err = "unreadable failure record"
    row["status"] = status or "pending"
    for m in view("sweep"):
        row[m.column] = _get(rec, m.path) if rec is not None else None
    row["record"] = c.record_name if status == "ok" else (
        c.failure_name if status == "failed" else "")
    row["error"] = err
    return row


def summary_rows(sweep: Sweep, out) -> list[dict]:
    """One row per cell from what the output folder holds (``status``: ok/failed/pending)."""
    out = Path(out)
    return [_summary_row(sweep, c, out) for c in sweep.cells]


def write_summary(rows: list[dict], path) -> Path:
    """Write ``rows`` as CSV (atomically); empty cells for missing values."""
    from .._atomic import atomic_output

    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else v for k, v in r.items()})
    with atomic_output(path, "w") as fh:
        fh.write(buf.getvalue())
    return Path(path)


# -- claims: several drivers on one output folder ------------------------------------------

CLAIM_TIMEOUT = 600.0
"""Seconds after which a claim whose driver stopped refreshing it expires."""


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` → ``(I, N)`` with ``0 <= I < N`` (``--shard``; a Slurm array's task id/count).

    Raises
    ------
    ValueError
        Anything else (names ``--shard`` and the accepted form).
    """
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m or not 0 <= int(m[1]) < int(m[2]):
        raise ValueError(f"--shard must be I/N with integers 0 <= I < N (e.g. 0/4, or "
                         f"$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT), got {text!r}")
    return int(m[1]), int(m[2])


class Claims:
    """Lock-file claims of cells, so any number of drivers can share one output folder.

    A cell is claimed by creating ``claims/<cell name>.lock`` with ``O_CREAT | O_EXCL``
    (atomic, also on NFS), released by removing it once its record or failure is written.
    A background thread refreshes the modification time of every claim held, every quarter
    of ``timeout``; a claim not refreshed for ``timeout`` seconds (its driver was killed,
    its node lost) expires and may be taken over.  Taking over is serialised by a second
    lock file (``.break``), so one driver wins.
    """

    def __init__(self, out, timeout: float = CLAIM_TIMEOUT):
        self.dir = Path(out) / "claims"
        self.dir.mkdir(exist_ok=True)
        self.timeout = float(timeout)
        self.owner = {"host": socket.gethostname(), "pid": os.getpid()}
        self.held: dict[str, Path] = {}
        self._mutex = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._refresh, daemon=True,
                                        name="fblin_gym-claims")
        self._thread.start()

    def path(self, name: str) -> Path:
        """The lock file of cell ``name``."""
        return self.dir / f"{name}.lock"

    def claim(self, name: str) -> bool:
        """Claim cell ``name``; False if another driver holds a live claim on it."""
        path = self.path(name)
        for _ in range(3):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if not self._break_stale(path):
                    return False
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps({**self.owner, "since": time.time()}) + "\n")
            with self._mutex:
                self.held[name] = path
            return True
        return False

    def _age(self, path: Path) -> float | None:
        try:
            return time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return None

    def _break_stale(self, path: Path) -> bool:
        """Remove ``path`` if it expired (True: try to claim again)."""
        age = self._age(path)
        if age is None:
            return True  # released meanwhile
        if age < self.timeout:
            return False
        brk = path.with_suffix(".break")
        try:
            os.close(os.open(brk, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:  # another driver is taking it over (or crashed doing so)
            b_age = self._age(brk)
            if b_age is not None and b_age > self.timeout:
                brk.unlink(missing_ok=True)
            return False
        try:
            age = self._age(path)
            if age is not None and age >= self.timeout:
                path.unlink(missing_ok=True)
                return True
            return age is None
        finally:
            brk.unlink(missing_ok=True)

    def release(self, name: str) -> None:
        """Give up the claim on ``name`` (its record or failure is written)."""
        with self._mutex:
            path = self.held.pop(name, None)
        if path is not None:
            path.unlink(missing_ok=True)

    def _refresh(self) -> None:
        while not self._stop.wait(self.timeout / 4):
            with self._mutex:
                paths = list(self.held.values())
            for path in paths:
                with contextlib.suppress(OSError):
                    os.utime(path)

    def close(self) -> None:
        """Stop refreshing and release every claim still held."""
        self._stop.set()
        for name in list(self.held):
            self.release(name)


# -- running a sweep ---------------------------------------------------------------------------


_CAPTURE = threading.Lock()
"""Held while a cell's output is captured: ``sys.stdout`` is one per process, so cells run
in threads of one process (several drivers) take turns."""


def _cell_task(task: dict) -> dict:
    """Executor task: :func:`run_cell` with its printed output captured (the cell's log)."""
    buf = io.StringIO()
    try:
        with _CAPTURE, contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
            rec = run_cell(task)
    except Exception as e:
        e.cell_log = buf.getvalue()  # travels with the exception (pickled with its __dict__)
        raise
    return {"record": rec, "log": buf.getvalue(), "node": socket.gethostname()}


def _write_log(out: Path, cell: Cell, o, text: str, node: str | None) -> Path:
    from .._atomic import atomic_output

    head = [f"cell {cell.index}: {cell.env_id} {cell.agent} grid {json.dumps(cell.grid)} "
            f"seed {cell.seed}", f"reproduce: {cell.reproduce_command()}",
            f"status: {'ok' if o.ok else 'failed'}; attempts: {o.attempts}; "
            f"{o.seconds:.1f} s; executor: {json.dumps(o.executor)}"
            + (f"; node {node}" if node else "")]
    body = _ANSI.sub("", text or "")
    if not o.ok:
        body += "\n" + _ANSI.sub("", o.traceback or "")
    path = out / "logs" / f"{cell.name}.log"
    path.parent.mkdir(exist_ok=True)
    with atomic_output(path, "w") as fh:
        fh.write("\n".join(head) + "\n\n" + body.rstrip() + "\n")
    return path


def _claim(claims: Claims, cell: Cell, wanted) -> bool:
    """Claim ``cell`` if it is still to do (False: another driver has or had it)."""
    if not claims.claim(cell.name):
        return False
    if not wanted(cell):  # finished by another driver since the folder was read
        claims.release(cell.name)
        return False
    return True


def _store(out: Path, cell: Cell, o, command) -> bool:
    """Write a cell's outcome (record or failure, and its log); whether it succeeded."""
    if o.ok:
        rec = o.value["record"]
        rec["provenance"]["sweep"]["attempts"] = o.attempts
        write_json_atomic(rec, out / cell.record_name)
        (out / cell.failure_name).unlink(missing_ok=True)
        _write_log(out, cell, o, o.value.get("log"), o.value.get("node"))
        return True
    tb = o.traceback or "".join(traceback.format_exception(o.error))
    write_json_atomic(_failure_record(cell, o.error_type, o.error_message, tb, command,
                                      o.executor, o.seconds, o.attempts),
                      out / cell.failure_name)
    _write_log(out, cell, o, getattr(o.error, "cell_log", ""), None)
    return False


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    ``evaluated`` cells ran here (``failed`` of them raised), ``skipped`` were already done,
    ``claimed_elsewhere`` were left to (or finished by) another driver on the same folder,
    ``other_shards`` belong to the other shards.
    """

    out: Path
    rows: list
    evaluated: int
    skipped: int
    failed: int
    summary: Path
    plot: Path | None
    seconds: float
    executor: dict
    claimed_elsewhere: int = 0
    other_shards: int = 0


def run_sweep(sweep: Sweep, out, parallel: bool = True, address: str | None = None,
              max_parallel: int | None = None, progress: bool = True, force: bool = False,
              retry_failed: bool = True, command: list[str] | None = None,
              plot: bool = True, log=None, retries: int | None = None,
              runtime_env: dict | None = None, allow_mixed: bool = False,
              shard: tuple[int, int] | None = None,
              claim_timeout: float = CLAIM_TIMEOUT) -> SweepResult:
    """Evaluate every cell of ``sweep`` not finished in ``out``; write records and summary.

    Parameters
    ----------
    sweep : Sweep
        From :func:`load_sweep`.
    out : str or Path
        Output folder (validated with :func:`prepare_sweep_dir`; relative: to the current
        directory of this process, which writes every file).
    parallel : bool
        On Ray (local with all cores, or the cluster at ``address``); False: in this
        process, one after another.
    address : str, optional
        Ray cluster to join (``"auto"``, ``"HOST:PORT"``).
    max_parallel : int, optional
        At most this many cells at once.
    progress : bool
        A progress bar over the cells (with the estimated time left).
    force : bool
        Evaluate every cell again, replacing existing records.
    retry_failed : bool
        Evaluate cells recorded as failed again (default); False skips them too.
    command : list of str, optional
        The command line for the provenance.
    plot : bool
        Write the plot of the main figure over the grid.
    log : callable, optional
        Receives one line per notable event (default: nothing).
    retries : int, optional
        On Ray: times a cell whose worker or node died is run again (default
        :data:`~fblin_gym.benchmark.executor.DEFAULT_RETRIES`); errors of the cell itself
        are not retried.
    runtime_env : dict, optional
        On Ray: the workers' ``runtime_env``.
    allow_mixed : bool
        On Ray: run even if nodes import other fblin_gym code than this process.
    shard : (int, int), optional
        ``(I, N)``: only the cells whose index is ``I`` modulo ``N`` (``--shard I/N``).
    claim_timeout : float
        Seconds after which a claim of a driver that stopped expires (:class:`Claims`).

    Returns
    -------
    SweepResult
    """
    from .executor import DEFAULT_RETRIES

    if parallel and not ray_available():
        raise ValueError(f"running a sweep on Ray needs Ray: {RAY_INSTALL_HINT}; or pass "
                         "--no-ray to run the cells one after another in this process")
    t0 = time.perf_counter()
    out = prepare_sweep_dir(out)
    command = list(sys.argv if command is None else command)
    log = log or (lambda _msg: None)
    mine = [c for c in sweep.cells if shard is None or c.index % shard[1] == shard[0]]

    def wanted(c) -> bool:
        status = None if force else _existing_status(c, out)
        return status is None or (status == "failed" and retry_failed)

    todo = [c for c in mine if wanted(c)]
    skipped = len(mine) - len(todo)
    write_json_atomic(sweep.to_dict(), out / "sweep.json")
    claims = Claims(out, claim_timeout)
    elsewhere = n_failed = n_done = 0
    bar = None
    executor = {"kind": "local"}
    try:
        if parallel:  # claimed here, before Ray starts (the workers need no shared folder)
            free = [c for c in todo if _claim(claims, c, wanted)]
            elsewhere, todo = len(todo) - len(free), free
            if elsewhere:
                log(f"{elsewhere} cell(s) claimed by another driver on {out}: left to it")
        tasks = [{**c.describe(), "model_path": c.model_path, "command": command,
                  "executor": "ray" if parallel else "local", "reproduce": c.reproduce_command(),
                  "sweep_file": str(sweep.path) if sweep.path else None} for c in todo]
        fn = _cell_task
        if not parallel:  # claimed one at a time, just before each cell runs
            def fn(task):
                c = sweep.cells[task["index"]]
                return _cell_task(task) if _claim(claims, c, wanted) else {"elsewhere": True}
        if progress:
            from tqdm.auto import tqdm

            from .executor import BAR_FORMAT

            bar = tqdm(total=len(mine), initial=skipped + elsewhere, desc="sweep", unit="cell",
                       dynamic_ncols=True, bar_format=BAR_FORMAT)
        rows = summary_rows(sweep, out)
        summary = write_summary(rows, out / "summary.csv")
        for o in run_tasks(fn, tasks, parallel=parallel, address=address,
                           max_parallel=max_parallel, progress=bar,
                           retries=DEFAULT_RETRIES if retries is None else retries,
                           runtime_env=runtime_env, allow_mixed=allow_mixed):
            cell = todo[o.index]
            executor = o.executor
            if o.ok and "elsewhere" in o.value:
                elsewhere += 1
                continue
            n_done += 1
            if not _store(out, cell, o, command):
                n_failed += 1
                log(f"cell {cell.index} ({cell.env_id} {cell.agent} {cell.grid} seed "
                    f"{cell.seed}) failed after {o.attempts} attempt(s): {o.error_type}: "
                    f"{o.error_message}")
                if bar is not None:
                    bar.set_postfix(failed=n_failed)
            claims.release(cell.name)
            rows[cell.index] = _summary_row(sweep, cell, out)
            write_summary(rows, out / "summary.csv")
    finally:
        claims.close()
        if bar is not None:
            bar.close()
        rows = summary_rows(sweep, out)  # also what other drivers finished meanwhile
        summary = write_summary(rows, out / "summary.csv")
    plot_path = save_plot(sweep, rows, out) if plot else None
    return SweepResult(out, rows, n_done, skipped, n_failed, summary, plot_path,
                       time.perf_counter() - t0, executor, elsewhere,
                       len(sweep.cells) - len(mine))


def save_plot(sweep: Sweep, rows: list, out: Path) -> Path | None:
    """The plot of the main figure over the grid (``summary_d_tot.png``)."""
    from ..viz.sweep import save_sweep_plot

    return save_sweep_plot(rows, list(sweep.grid), Path(out) / "summary_d_tot.png",
                           title=sweep.description or None)


def collect_sweep(sweep: Sweep, out, plot: bool = True) -> SweepResult:
    """Write ``summary.csv`` (and the plot) from what ``out`` holds, running nothing.

    For shards (``--shard``) once they are all done: ``fblin-gym sweep FILE --out DIR
    --collect``.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if not out.is_dir():
        raise ValueError(f"--out {out} is not a folder (nothing to collect)")
    out = out.resolve()
    rows = summary_rows(sweep, out)
    summary = write_summary(rows, out / "summary.csv")
    plot_path = save_plot(sweep, rows, out) if plot else None
    n_failed = sum(r["status"] == "failed" for r in rows)
    return SweepResult(out, rows, 0, len(rows), n_failed, summary, plot_path,
                       time.perf_counter() - t0, {"kind": "local"})
