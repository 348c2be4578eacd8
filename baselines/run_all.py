"""Regenerate every leaderboard record: the one list of leaderboard entries.

Usage::

    python baselines/run_all.py [--quick] [--only SUBSTRING] [--results DIR] [--list]
    fblin-gym leaderboard --rerun [--quick]          # the same, then render the pages

:data:`ENTRIES` is the single source of truth of what the leaderboard shows: one
:class:`Entry` (environment, agent name, configuration, model file, label, seed group)
per row or per training seed.  Each entry is evaluated with the thesis protocol
(``--quick``: the quick one) by :func:`fblin_gym.benchmark.protocol.evaluate` and written
atomically to ``<results>/<env-short>__<label>.json`` (``…__quick.json`` with
``--quick``, so quick runs never overwrite thesis records).

An entry is skipped, with a printed note, when its agent is not registered in
:mod:`baselines.registry`, its model file is missing or still being trained (an
``fblin_gym.sb3`` ``config.json`` beside it whose ``status`` is not ``"done"``), or the
agent rejects the environment/configuration — so the script works at every stage of the
project.

Besides the :func:`~fblin_gym.benchmark.protocol.evaluate` record, each file holds

``agent.label``, ``agent.group``
    Entry label; seed group (training seeds of one RL configuration share a row).
``agent.model``, ``agent.model_sha256``
    Repository-relative model path and its SHA-256.
``agent.resolved_config``
    The agent's own ``config`` attribute (resolved weights, model metadata).
``training``
    ``algo``, ``total_timesteps``, ``seed`` … of a learned agent, read from its ``config``
    or from the ``config.json`` beside its model (``None`` otherwise).
``reproduce.command``
    The equivalent ``fblin-gym evaluate`` command.
``quick_check``
    ``protocol`` and ``values`` (:func:`fblin_gym.benchmark.leaderboard.quick_check_values`)
    of a quick-protocol evaluation of the same agent and seed, re-run by the tests to check
    that the record is reproduced (see :mod:`fblin_gym.benchmark.leaderboard`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from baselines.fl_agents import ROBUSTNESS_CONFIGS
from baselines.registry import AGENTS, make_agent
from fblin_gym.benchmark.leaderboard import env_short, quick_check_values
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.benchmark.results import read_json, to_jsonable, write_json_atomic

__all__ = ["ENTRIES", "REPO", "Entry", "record_path", "run_all", "run_entry", "training_info"]

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "leaderboards" / "results"


@dataclass(frozen=True)
class Entry:
    """One leaderboard entry.

    Attributes
    ----------
    env_id : str
        Registered environment id.
    agent : str
        Agent name in :data:`baselines.registry.AGENTS`.
    config : Mapping
        Agent configuration (``--config KEY=VALUE``), stored read-only.
    model : str or None
        Model file, relative to the repository root (None: the agent's default).
    label : str
        Unique per environment; names the record file.
    group : str or None
        Seed group: entries of one environment with the same group form one row
        (mean ± std over their training seeds).
    """

    env_id: str
    agent: str
    config: Mapping = field(default_factory=dict)
    model: str | None = None
    label: str = ""
    group: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "config", MappingProxyType(dict(self.config)))
        if not self.label:
            raise ValueError(f"entry {self.agent} on {self.env_id} needs a label")


_D, _DI = "fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0"
_B = "fblin_gym/Beam-v0"
_PNLSS = "baselines/models/duffing_pnlss.json"
_BEAM_PNLSS = "baselines/models/beam_pnlss.json"
_RL_SEEDS = (0, 1, 2)


def _robust(env_id: str, agent: str) -> tuple[Entry, ...]:
    return tuple(Entry(env_id, agent, cfg, label=agent + "".join(
        f"-{k.removesuffix('_scale')}{v:g}" for k, v in sorted(cfg.items())))
        for cfg in ROBUSTNESS_CONFIGS)


def _rl(env_id: str, algos=("ppo", "sac", "td3")) -> tuple[Entry, ...]:
    # run folders of baselines/rl/common.py: baselines/trained/{algo}_{env}_s{seed}/
    env = env_short(env_id).split("-")[0].lower()
    return tuple(Entry(env_id, "sb3", {}, f"baselines/trained/{algo}_{env}_s{seed}/model.zip",
                       label=f"{algo}-s{seed}", group=algo)
                 for algo in algos for seed in _RL_SEEDS)


ENTRIES: tuple[Entry, ...] = (
    # -- fblin_gym/Duffing-v0: measurement noise, output only ------------------------
    Entry(_D, "open-loop", label="open-loop"),
    Entry(_D, "fl-physics", label="fl-physics"),
    *_robust(_D, "fl-physics"),
    Entry(_D, "fl-physics-ukf", label="fl-physics-ukf"),
    *_robust(_D, "fl-physics-ukf"),
    Entry(_D, "fl-io", label="fl-io"),
    Entry(_D, "fl-inverse", {}, _PNLSS, label="fl-inverse"),
    Entry(_D, "mpc-ukf", {}, _PNLSS, label="mpc-ukf"),
    Entry(_D, "mpc-ukf", {"reference": "model"}, _PNLSS, label="mpc-ukf-model-ref"),
    Entry(_D, "mpc-ukf", {"cubic_only": True}, _PNLSS, label="mpc-ukf-cubic-only"),  # 3.3.1
    *_rl(_D),
    # -- fblin_gym/DuffingIdeal-v0: noiseless, true state observed ---------------------
    Entry(_DI, "open-loop", label="open-loop"),
    Entry(_DI, "fl-physics", label="fl-physics"),
    *_robust(_DI, "fl-physics"),
    Entry(_DI, "fl-io", label="fl-io"),
    Entry(_DI, "fl-inverse", label="fl-inverse"),
    Entry(_DI, "mpc-oracle", label="mpc-oracle"),
    *_rl(_DI),
    # -- fblin_gym/Beam-v0: flexible beam, artificial cubic spring (thesis ch. 4) ------
    Entry(_B, "open-loop", label="open-loop"),
    Entry(_B, "fl-physics", label="fl-physics"),  # u = v + kc y_meas^3
    Entry(_B, "fl-physics", {"kc_scale": 1.2}, label="fl-physics-kc1.2"),
    Entry(_B, "fl-physics", {"kc_scale": 0.8}, label="fl-physics-kc0.8"),
    Entry(_B, "fl-physics-ukf", label="fl-physics-ukf"),
    Entry(_B, "fl-inverse", {}, _BEAM_PNLSS, label="fl-inverse"),
    Entry(_B, "mpc-ukf", {}, _BEAM_PNLSS, label="mpc-ukf"),
    Entry(_B, "mpc-ukf", {"reference": "model"}, _BEAM_PNLSS, label="mpc-ukf-model-ref"),
    *_rl(_B, algos=("ppo",)),  # baselines/configs/rl_ppo_beam.json
)
"""Every leaderboard entry (the FL robustness configurations are
:data:`baselines.fl_agents.ROBUSTNESS_CONFIGS`)."""


def record_path(entry: Entry, results, quick: bool = False) -> Path:
    """``<results>/<env-short>__<label>[__quick].json``."""
    return Path(results) / f"{env_short(entry.env_id)}__{entry.label}" \
        f"{'__quick' if quick else ''}.json"


def _rel(path: Path) -> str:
    try:
        return path.resolve().relative_to(REPO).as_posix()
    except ValueError:
        return str(path)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def training_info(agent, model_path: Path | None) -> dict | None:
    """Training metadata of a learned agent (``None`` for agents that are not trained).

    Read defensively from the agent's ``config`` (``algo``, ``total_timesteps``, ``seed``)
    and, for keys it lacks, from an ``fblin_gym.sb3`` ``config.json`` beside the model.

    Parameters
    ----------
    agent : object
        An agent built by the registry.
    model_path : Path or None
    """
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
                for k in ("status", "wall_seconds"):
                    if data.get(k) is not None:
                        info[k] = data[k]
                info["run_config"] = _rel(run_cfg)
    return info or None


def _jsonable_config(cfg) -> dict | None:
    if not isinstance(cfg, Mapping):
        return None
    # round-trip through JSON: numpy values converted, anything exotic as its repr
    return json.loads(json.dumps(to_jsonable(dict(cfg)), default=repr))


def _reproduce_command(entry: Entry, model: str | None, quick: bool, seed: int) -> str:
    parts = ["fblin-gym", "evaluate", entry.env_id, "--agent", entry.agent]
    if model:
        parts += ["--model", model]
    if entry.config:
        parts.append("--config")
        parts += [f"{k}={v if isinstance(v, str) else json.dumps(v)}"
                  for k, v in sorted(entry.config.items())]
    if seed:
        parts += ["--seed", str(seed)]
    if quick:
        parts.append("--quick")
    return " ".join(parts)


def _skip_reason(entry: Entry) -> str | None:
    if entry.agent not in AGENTS:
        return f"agent {entry.agent!r} is not registered"
    if entry.model is not None and not (REPO / entry.model).is_file():
        return f"model file {entry.model} is missing"
    status = _training_status(entry)
    if status not in (None, "done"):
        return f"training of {entry.model} not finished (status {status!r})"
    try:  # validate once (clear errors before any rollout)
        make_agent(entry.agent, entry.env_id, 1, model=_model_arg(entry), **entry.config)
    except (ValueError, ImportError) as e:
        return f"agent rejected the entry: {e}"
    return None


def _training_status(entry: Entry) -> str | None:
    """``status`` of an ``fblin_gym.sb3`` run beside the model (None if not such a run)."""
    if entry.model is None:
        return None
    run_cfg = (REPO / entry.model).parent / "config.json"
    if not run_cfg.is_file():
        return None
    data = read_json(run_cfg)
    if not str(data.get("format", "")).startswith("fblin_gym.sb3"):
        return None
    return str(data.get("status"))


def _model_arg(entry: Entry) -> str | None:
    return None if entry.model is None else str(REPO / entry.model)


def run_entry(entry: Entry, results=RESULTS_DIR, quick: bool = False, seed: int = 0,
              progress: bool = False, command: list[str] | None = None) -> Path:
    """Evaluate one entry and write its record; returns the record path.

    Parameters
    ----------
    entry : Entry
    results : str or Path
        Records folder.
    quick : bool
        Quick protocol instead of the thesis protocol.
    seed : int
        Protocol base seed.
    progress : bool
        Progress bars.
    command : list of str, optional
        Command line stored in the provenance (default: ``sys.argv``).
    """
    built = []

    def factory(n):
        agent = make_agent(entry.agent, entry.env_id, n, model=_model_arg(entry),
                           **entry.config)
        built.append(agent)
        return agent

    info = {"name": entry.agent, "model": entry.model, "config": dict(entry.config),
            "label": entry.label, "group": entry.group}
    cmd = list(sys.argv if command is None else command)
    proto = get_protocol(entry.env_id, "quick" if quick else "thesis", seed=seed)
    ev = evaluate(factory, entry.env_id, proto, agent_info=info, progress=progress,
                  command=cmd)
    rec = ev.record
    model_path = REPO / entry.model if entry.model else None
    if model_path is not None:
        rec["agent"]["model_sha256"] = _sha256(model_path)
    rec["agent"]["resolved_config"] = _jsonable_config(getattr(built[0], "config", None))
    rec["training"] = training_info(built[0], model_path)
    rec["reproduce"] = {"command": _reproduce_command(entry, entry.model, quick, seed)}
    if quick:
        qrec = rec
    else:
        qrec = evaluate(factory, entry.env_id, get_protocol(entry.env_id, "quick", seed=seed),
                        agent_info=info, progress=progress, command=cmd).record
    rec["quick_check"] = {"protocol": qrec["protocol"], "values": quick_check_values(qrec)}
    return write_json_atomic(rec, record_path(entry, results, quick))


def run_all(results=RESULTS_DIR, quick: bool = False, only: str | None = None,
            seed: int = 0, progress: bool = False, command: list[str] | None = None,
            entries: tuple[Entry, ...] = ENTRIES) -> list[Path]:
    """Evaluate every (matching) entry; skip unavailable ones with a note.

    Parameters
    ----------
    results : str or Path
        Records folder.
    quick : bool
        Quick protocol (records ``…__quick.json``).
    only : str, optional
        Run only entries whose ``env_id``, agent or label contains this substring.
    seed : int
        Protocol base seed.
    progress : bool
    command : list of str, optional
        Command line for the provenance.
    entries : tuple of Entry
        Default :data:`ENTRIES`.

    Returns
    -------
    list of Path
        Records written.
    """
    labels = [(e.env_id, e.label) for e in entries]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"duplicate (env_id, label) entries: {dup}")
    chosen = [e for e in entries if not only
              or any(only in s for s in (e.env_id, e.agent, e.label))]
    if not chosen:
        raise ValueError(f"no entry matches --only {only!r}")
    written, skipped = [], 0
    for k, e in enumerate(chosen, 1):
        head = f"[{k}/{len(chosen)}] {e.env_id} {e.label}"
        reason = _skip_reason(e)
        if reason:
            print(f"{head}: SKIP ({reason})", flush=True)
            skipped += 1
            continue
        t0 = time.perf_counter()
        path = run_entry(e, results, quick=quick, seed=seed, progress=progress,
                         command=command)
        print(f"{head}: {_rel(path)} ({time.perf_counter() - t0:.0f} s)", flush=True)
        written.append(path)
    print(f"{len(written)} record(s) written, {skipped} entr{'y' if skipped == 1 else 'ies'} "
          "skipped", flush=True)
    return written


def main(argv: list[str] | None = None) -> int:
    """Command line of ``python baselines/run_all.py``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="quick protocol (…__quick.json)")
    p.add_argument("--only", metavar="SUBSTRING",
                   help="only entries whose env id, agent or label contains SUBSTRING")
    p.add_argument("--results", default=str(RESULTS_DIR), help="records folder")
    p.add_argument("--seed", type=int, default=0, help="protocol base seed")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--list", action="store_true", help="list the entries and exit")
    args = p.parse_args(argv)
    if args.list:
        for e in ENTRIES:
            status = _skip_reason(e) or "ready"
            print(f"{e.env_id:28s} {e.label:32s} {status}")
        return 0
    try:
        run_all(args.results, quick=args.quick, only=args.only, seed=args.seed,
                progress=args.progress,
                command=["python", "baselines/run_all.py", *(argv or sys.argv[1:])])
    except ValueError as e:
        print(f"run_all: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
