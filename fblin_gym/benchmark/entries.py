"""The leaderboard entries and how a record is made for each (``fblin-gym leaderboard --rerun``).

The list of entries is data, ``leaderboards/entries.json``: one object per row or training
seed with ``env_id``, ``agent`` (a registered agent, :mod:`fblin_gym.agents`), ``config``,
``model`` (repository-relative file, or null for the agent's default), ``env`` (environment
overrides), ``label`` (unique per environment; names the record file), ``group`` (training
seeds of one configuration share a leaderboard row) and ``robustness`` (true: score the entry
on a perturbed task's fixed set of plants with
:func:`fblin_gym.benchmark.robustness.evaluate_robustness`; such an entry takes no ``env``
overrides).  Each entry is evaluated with the thesis
protocol (``--quick``: the quick one) by :func:`fblin_gym.benchmark.protocol.evaluate` and
written atomically to ``<results>/<env-short>__<label>.json`` (``…__quick.json`` with
``--quick``, so quick runs never overwrite thesis records).

An entry is skipped, with a printed note, when its agent is not registered, its model file is
missing or still being trained (an ``fblin_gym.sb3`` ``config.json`` beside it whose
``status`` is not ``"done"``), or the agent rejects the environment/configuration.

Besides the :func:`~fblin_gym.benchmark.protocol.evaluate` record, each file holds

``agent.label``, ``agent.group``
    Entry label; seed group.
``agent.model``, ``agent.model_sha256``
    Repository-relative model path and its SHA-256.
``agent.resolved_config``
    The agent's own ``config`` attribute (resolved weights, model metadata).
``agent.information``
    A learned agent's ``information`` attribute, if it has one: the plant models its
    observer and base law use (:mod:`fblin_gym.benchmark.conditions`).
``training``
    ``algo``, ``total_timesteps``, ``seed`` … of a learned agent, read from its ``config`` or
    from the ``config.json`` beside its model (``None`` otherwise); ``privileged``: what
    the run used in training only (its ``privileged_training``).
``reproduce.command``
    The equivalent ``fblin-gym evaluate`` command.
``quick_check``
    ``protocol`` and ``values`` (:func:`fblin_gym.benchmark.leaderboard.quick_check_values`)
    of a quick-protocol evaluation of the same agent and seed (for a robustness entry: the
    robustness protocol with the quick protocol on every plant), re-run by the tests to
    check that the record is reproduced.
"""

from __future__ import annotations

import functools
import json
import re
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from ..agents import get_agent, make_agent
from ..envs.registration import env_name
from .outputs import file_sha256
from .results import read_json, to_jsonable, write_json_atomic

__all__ = ["Entry", "entry_settings", "load_entries", "record_path", "run_entries",
           "run_entry", "training_info", "training_objective"]

ENTRIES_FORMAT = "fblin_gym.entries"
_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


@dataclass(frozen=True)
class Entry:
    """One leaderboard entry (see the module docstring)."""

    env_id: str
    agent: str
    config: Mapping = field(default_factory=dict)
    model: str | None = None
    label: str = ""
    group: str | None = None
    env: Mapping = field(default_factory=dict)
    robustness: bool = False

    def __post_init__(self):
        object.__setattr__(self, "config", MappingProxyType(dict(self.config)))
        object.__setattr__(self, "env", MappingProxyType(dict(self.env)))
        if not self.label:
            raise ValueError(f"entry {self.agent} on {self.env_id} needs a label")
        if not (isinstance(self.label, str) and _LABEL.fullmatch(self.label)
                and ".." not in self.label):  # it names the record file
            raise ValueError(f"entry {self.agent} on {self.env_id}: label must be letters, "
                             f"digits, '.', '_', '+' and '-' (no '..'; it names the record "
                             f"file), got {self.label!r}"[:300])

    def to_dict(self) -> dict:
        """JSON form (as in ``entries.json``)."""
        d = {"env_id": self.env_id, "agent": self.agent, "label": self.label}
        if self.config:
            d["config"] = dict(self.config)
        if self.model:
            d["model"] = self.model
        if self.group:
            d["group"] = self.group
        if self.env:
            d["env"] = dict(self.env)
        if self.robustness:
            d["robustness"] = True
        return d


def load_entries(path) -> tuple[Entry, ...]:
    """Read and validate an entries file (format ``fblin_gym.entries``)."""
    data = read_json(path, expect_format=ENTRIES_FORMAT)
    items = data.get("entries")
    if not isinstance(items, list):
        raise ValueError(f"{path}: 'entries' must be a list")
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise ValueError(f"{path}: entries[{i}] must be an object")
        bad = set(it) - {"env_id", "agent", "config", "model", "label", "group", "env",
                         "robustness"}
        if bad:
            raise ValueError(f"{path}: entries[{i}] has unknown field(s) {sorted(bad)}")
        try:
            out.append(Entry(**it))
        except TypeError as e:
            raise ValueError(f"{path}: entries[{i}]: {e}") from None
    labels = [(e.env_id, e.label) for e in out]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"{path}: duplicate (env_id, label) entries: {dup}")
    return tuple(out)


def record_path(entry: Entry, results, quick: bool = False) -> Path:
    """``<results>/<env-short>__<label>[__quick].json``."""
    return Path(results) / f"{env_name(entry.env_id)}__{entry.label}" \
        f"{'__quick' if quick else ''}.json"


def _rel(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path)


def training_objective(args: Mapping, policy) -> dict:
    """What a run was trained on, where it differs from the plain setting.

    ``reward`` (``"relative-to-base"``; the environment's tracking reward is left out),
    ``smooth_penalty`` and ``gain_penalty`` (when > 0) and ``policy`` (a recurrent policy
    class; the feed-forward ``MlpPolicy`` is left out): a record without them was trained
    on the environment's reward with a feed-forward policy.
    """
    out: dict = {}
    reward = args.get("reward")
    if isinstance(reward, str) and reward not in ("", "tracking"):
        out["reward"] = reward
    for k in ("smooth_penalty", "gain_penalty"):
        v = args.get(k)
        if isinstance(v, int | float) and not isinstance(v, bool) and v > 0:
            out[k] = float(v)
    cls = policy.get("class") if isinstance(policy, Mapping) else None
    if isinstance(cls, str) and cls not in ("", "MlpPolicy"):
        out["policy"] = cls
        hidden = (policy.get("policy_kwargs") or {}).get("lstm_hidden_size") \
            if isinstance(policy.get("policy_kwargs"), Mapping) else None
        if isinstance(hidden, int) and not isinstance(hidden, bool):
            out["lstm_hidden_size"] = hidden
    return out


def training_info(agent, model_path: Path | None, root: Path) -> dict | None:
    """Training metadata of a learned agent (``None`` for agents that are not trained)."""
    cfg = getattr(agent, "config", None)
    cfg = cfg if isinstance(cfg, Mapping) else {}
    info = {k: cfg[k] for k in ("algo", "total_timesteps", "seed") if cfg.get(k) is not None}
    if model_path is not None and model_path.is_file():
        run_cfg = model_path.parent / "config.json"
        if run_cfg.is_file():
            data = read_json(run_cfg)
            if str(data.get("format", "")).startswith("fblin_gym.sb3"):
                args = data.get("args") if isinstance(data.get("args"), Mapping) else {}
                for k, v in (("algo", data.get("algo")),
                             ("total_timesteps", args.get("total_timesteps")),
                             ("seed", args.get("seed"))):
                    if v is not None:
                        info.setdefault(k, v)
                for k in ("status", "wall_seconds", "train_seconds"):
                    if data.get(k) is not None:
                        info[k] = data[k]
                if isinstance(data.get("privileged_training"), list):
                    info["privileged"] = [str(x) for x in data["privileged_training"]]
                objective = training_objective(args, data.get("policy"))
                if objective:
                    info["objective"] = objective
                info["run_config"] = _rel(run_cfg, root)
    return info or None


def _jsonable_config(cfg) -> dict | None:
    if not isinstance(cfg, Mapping):
        return None
    # round-trip through JSON: numpy values converted, anything exotic as its repr
    return json.loads(json.dumps(to_jsonable(dict(cfg)), default=repr))


def _kv(k, v) -> str:
    return f"{k}={v if isinstance(v, str) else json.dumps(v)}"


def reproduce_command(entry: Entry, quick: bool, seed: int) -> str:
    """The ``fblin-gym evaluate`` command equivalent to evaluating ``entry``."""
    parts = ["fblin-gym", "evaluate", entry.env_id, "--agent", entry.agent]
    if entry.model:
        parts += ["--model", entry.model]
    if entry.config:
        parts += ["--config", *[_kv(k, v) for k, v in sorted(entry.config.items())]]
    if entry.env:
        parts += ["--env", *[_kv(k, v) for k, v in sorted(entry.env.items())]]
    if seed:
        parts += ["--seed", str(seed)]
    if entry.robustness:
        parts.append("--robustness")
    if quick:
        parts.append("--quick")
    return " ".join(parts)


def _training_status(model_path: Path | None) -> str | None:
    if model_path is None:
        return None
    run_cfg = model_path.parent / "config.json"
    if not run_cfg.is_file():
        return None
    data = read_json(run_cfg)
    if not str(data.get("format", "")).startswith("fblin_gym.sb3"):
        return None
    return str(data.get("status"))


def skip_reason(entry: Entry, root: Path) -> str | None:
    """Why ``entry`` cannot be evaluated now (None: it can)."""
    from ..envs import env_spec

    try:
        get_agent(entry.agent)
    except ValueError:
        return f"agent {entry.agent!r} is not registered"
    model = root / entry.model if entry.model else None
    if model is not None and not model.is_file():
        return f"model file {entry.model} is missing"
    status = _training_status(model)
    if status not in (None, "done"):
        return f"training of {entry.model} not finished (status {status!r})"
    try:
        spec = env_spec(entry.env_id).with_overrides(**entry.env)
        make_agent(entry.agent, spec, 1, model=None if model is None else str(model),
                   **entry.config)
    except (ValueError, TypeError, ImportError) as e:
        return f"agent rejected the entry: {e}"
    return None


def entry_settings(entry: Entry, quick: bool, seed: int, root: Path) -> dict:
    """What determines an entry's record (its configuration hash input)."""
    model = root / entry.model if entry.model else None
    return {"entry": entry.to_dict(), "quick": quick, "seed": seed,
            "model_sha256": file_sha256(model) if model is not None and model.is_file()
            else None}


def _entry_record(entry: Entry, root: Path, quick: bool = False, seed: int = 0,
                  progress: bool = False, command: list[str] | None = None) -> dict:
    """Evaluate one entry; its record (not written)."""
    from .protocol import evaluate

    built = []
    model = str(root / entry.model) if entry.model else None

    def factory(spec, n):
        agent = make_agent(entry.agent, spec, n, model=model, **entry.config)
        built.append(agent)
        return agent

    info = {"name": entry.agent, "model": entry.model, "config": dict(entry.config),
            "label": entry.label, "group": entry.group}
    cmd = list(sys.argv if command is None else command)
    name = "quick" if quick else "thesis"
    from ..envs import env_spec

    spec = env_spec(entry.env_id)
    if entry.robustness:
        from .robustness import evaluate_robustness

        if entry.env or seed:
            raise ValueError(f"entry {entry.label}: a robustness entry takes no env overrides "
                             "or seed (its plant set and seeds are the task's)")

        def robust(base):
            return evaluate_robustness(factory, spec, base=base, agent_info=info,
                                       progress=progress, command=cmd)
        rec = robust(name)
        qrec = rec if quick else robust("quick")
        return _finish_entry_record(rec, qrec, entry, root, built, quick, seed)
    spec = spec.with_overrides(**entry.env)  # once: only the spec travels
    proto = spec.protocol(name, seed=seed)
    ev = evaluate(factory, spec, proto, agent_info=info, progress=progress, command=cmd)
    rec = ev.record
    if quick:
        qrec = rec
    else:
        qrec = evaluate(factory, spec, spec.protocol("quick", seed=seed), agent_info=info,
                        progress=progress, command=cmd).record
    return _finish_entry_record(rec, qrec, entry, root, built, quick, seed)


def _finish_entry_record(rec, qrec, entry, root, built, quick, seed) -> dict:
    """The leaderboard fields of an entry's record (model hash, training, reproduce, check)."""
    from .leaderboard import quick_check_values

    model_path = root / entry.model if entry.model else None
    if model_path is not None:
        rec["agent"]["model_sha256"] = file_sha256(model_path)
    rec["agent"]["resolved_config"] = _jsonable_config(getattr(built[0], "config", None))
    info = _jsonable_config(getattr(built[0], "information", None))
    if info is not None:  # a learned agent: the plant models of its observer and base law
        rec["agent"]["information"] = info
    rec["training"] = training_info(built[0], model_path, root)
    rec["reproduce"] = {"command": reproduce_command(entry, quick, seed)}
    rec["quick_check"] = {"protocol": qrec["protocol"], "values": quick_check_values(qrec)}
    return rec


def run_entry(entry: Entry, results, root: Path, quick: bool = False, seed: int = 0,
              progress: bool = False, command: list[str] | None = None) -> Path:
    """Evaluate one entry and write its record; returns the record path."""
    rec = _entry_record(entry, root, quick=quick, seed=seed, progress=progress,
                        command=command)
    return write_json_atomic(rec, record_path(entry, results, quick))


def _entry_task(entry: dict, root: Path, quick: bool, seed: int, progress: bool,
                command: list[str] | None, on_ray: bool) -> dict:
    """One task of :func:`run_entries`: ``{"skip": reason}`` or ``{"record", "seconds"}``."""
    from .executor import executor_info

    e = Entry(**entry)
    reason = skip_reason(e, root)
    if reason:
        return {"skip": reason}
    t0 = time.perf_counter()
    rec = _entry_record(e, root, quick=quick, seed=seed, progress=progress, command=command)
    rec["provenance"]["executor"] = executor_info() if on_ray else {"kind": "local"}
    return {"record": to_jsonable(rec), "seconds": time.perf_counter() - t0}


def run_entries(entries, results, quick: bool = False, only: str | None = None,
                seed: int = 0, progress: bool = False, command: list[str] | None = None,
                root=None, parallel: bool = False, address: str | None = None,
                max_parallel: int | None = None, retries: int | None = None,
                runtime_env: dict | None = None, allow_mixed: bool = False) -> list[Path]:
    """Evaluate every (matching) entry; skip unavailable ones with a note.

    The entries run through :func:`fblin_gym.benchmark.executor.run_tasks`: one after
    another in this process by default (an error stops the run), or as Ray tasks with
    ``parallel`` (the others go on; the first error is raised once they are done).  The
    records are written by this process as the entries finish.

    Parameters
    ----------
    entries : sequence of Entry
    results : str or Path
        Records folder.
    quick : bool
        Quick protocol (records ``…__quick.json``).
    only : str, optional
        Run only entries whose ``env_id``, agent, label or record name
        (``Duffing-v0__mpc-ukf``) contains this substring.
    seed : int
        Protocol base seed.
    progress : bool
        Progress bars of each evaluation (not on Ray).
    command : list of str, optional
        Command line for the provenance.
    root : Path, optional
        Folder the entries' model paths are relative to (default: the current directory).
    parallel : bool
        Run the entries on Ray (local with all cores, or the cluster at ``address``).
    address : str, optional
        Ray cluster to join (``"auto"``, ``"HOST:PORT"``).
    max_parallel : int, optional
        At most this many entries at once.
    retries, runtime_env, allow_mixed
        On Ray: times an entry whose worker or node died is run again (default
        :data:`fblin_gym.benchmark.executor.DEFAULT_RETRIES`), the workers'
        ``runtime_env``, and whether nodes running other code than this process are
        accepted (see :func:`fblin_gym.benchmark.executor.run_tasks`).

    Returns
    -------
    list of Path
        Records written.
    """
    from .executor import DEFAULT_RETRIES, run_tasks

    root = (Path.cwd() if root is None else Path(root)).resolve()
    chosen = [e for e in entries if not only
              or any(only in s for s in (e.env_id, e.agent, e.label,
                                         record_path(e, "", quick).stem))]
    if not chosen:
        raise ValueError(f"no entry matches --only {only!r}")
    cmd = list(sys.argv if command is None else command)
    fn = functools.partial(_entry_task, root=root, quick=quick, seed=seed,
                           progress=progress and not parallel, command=cmd, on_ray=parallel)
    written, skipped, errors = [], 0, []
    for out in run_tasks(fn, [e.to_dict() for e in chosen], parallel=parallel,
                         address=address, max_parallel=max_parallel,
                         retries=DEFAULT_RETRIES if retries is None else retries,
                         runtime_env=runtime_env, allow_mixed=allow_mixed):
        e = chosen[out.index]
        head = f"[{out.index + 1}/{len(chosen)}] {e.env_id} {e.label}"
        if not out.ok:
            if not parallel:
                raise out.error
            print(f"{head}: FAILED ({out.error_type}: {out.error_message})", flush=True)
            errors.append(out.error)
            continue
        if "skip" in out.value:
            print(f"{head}: SKIP ({out.value['skip']})", flush=True)
            skipped += 1
            continue
        path = write_json_atomic(out.value["record"], record_path(e, results, quick))
        print(f"{head}: {_rel(path, root)} ({out.value['seconds']:.0f} s)", flush=True)
        written.append(path)
    print(f"{len(written)} record(s) written, {skipped} entr{'y' if skipped == 1 else 'ies'} "
          "skipped" + (f", {len(errors)} failed" if errors else ""), flush=True)
    if errors:
        raise errors[0]
    return written


def write_entries(entries, path) -> Path:
    """Write an entries file (atomically)."""
    return write_json_atomic({"format": ENTRIES_FORMAT, "version": 1,
                              "entries": [e.to_dict() for e in entries]}, path)
