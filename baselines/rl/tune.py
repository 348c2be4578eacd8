"""Hyperparameter search with Optuna, as the RL Zoo does it.

One study per (algorithm, training configuration): ``n_trials`` trials of
``trial_timesteps`` environment steps each, a TPE sampler with a fixed seed and a median
pruner that prunes on the benchmark's own validation ``D_tot`` — the figure
:class:`baselines.rl.callbacks.DistortionEvalCallback` computes every ``eval_freq`` steps
(the worst case over the validation plants on a perturbed task) and reports to the trial
as its intermediate value.  The objective is the best validation ``D_tot`` of the trial
(the policy ``keep_best`` would keep; lower is better).

Usage::

    python -m baselines.rl.tune --algo ppo --env-id fblin_gym/DuffingPerturbed-v0
        --n-trials 16 --trial-timesteps 300000 --final-timesteps 2000000
        --out baselines/configs/rl_ppo_perturbed.json -- --base-agent mpc-ukf --observer ukf

(one command line).

Parallel and distributed search: ``--workers N`` runs N workers on one study (Optuna's own
scheme: every worker samples, trains and reports into the shared storage), as tasks of the
suite's executor (:func:`fblin_gym.benchmark.executor.run_tasks`): one after another in this
process, or at once with ``--ray`` (a local Ray with all cores; ``--address`` joins a
cluster, whose workers must reach ``--storage``: an RDB URL such as
``postgresql://…``, or a SQLite file on a shared file system).  The study stops once
``--n-trials`` trials have finished in total (complete, pruned, or failed and not retried);
trials already running in other workers then finish too, so up to ``workers - 1`` more are
run.  A trial whose worker died stops sending heartbeats (``--heartbeat``); it is marked
failed and its parameters are tried once more, by whichever worker asks next.
Worker ``i`` seeds its TPE sampler with ``seed + i``, so each worker's proposals are
reproducible; which worker finishes first, and so what the others' samplers have seen,
depends on timing.

``--config`` (and any further ``--KEY VALUE`` options after ``--``) fix the training fields
that are not searched.  The chosen configuration (the best trial's fields, with
``total_timesteps = --final-timesteps``) is written to ``--out``, and the search record —
budget, sampler, pruner, search space and the table of every trial (parameters,
intermediate validations, value, state, wall time) — to ``--record`` (default: beside
``--out``, ``rl_X.json`` → ``tune_X.json``, a name the ``rl_*.json`` configs do not
match).  Trials train in ``runs/rl/tune/{study}/``; the study is kept in
``runs/rl/tune/{study}.db`` (SQLite), so an interrupted search resumes with the same
command; with nothing left of the budget, no worker (and no Ray) is started.

Where the files go: every relative path (``--out``, ``--record``, ``runs/rl/tune``, a
relative SQLite ``--storage``) is resolved against the directory of this command (the
driver) before any work, and the workers are given the absolute paths.  Each worker also
returns the trials it finished; the driver adds those its own storage does not hold (each
trial carries a ``uid``), so the chosen configuration and the record are complete even when
the workers' nodes do not share the driver's file system (the workers then search
independently, each on its own copy of the study).

``--storage`` is checked before any work: an SQLite file must be an SQLite database (or
not exist yet, in a folder where files can be created), another URL must name an
installed SQLAlchemy dialect and driver and be reachable.  Any problem is one line naming
the argument, with exit status 2.  ``--study`` is a plain name (letters, digits, ``._-``),
so its folder stays inside ``runs/rl/tune``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
import uuid
from pathlib import Path

from fblin_gym._atomic import atomic_output
from fblin_gym._files import check_regular_file, parse_json, read_limited
from fblin_gym._validate import as_float, as_int
from fblin_gym.benchmark.executor import ClusterError, run_tasks

from ..cli import (
    ArgumentParser,
    UsageError,
    check_address,
    check_can_create_files,
    one_line,
    require,
)
from . import train_ppo, train_sac, train_td3
from .config import MAX_CONFIG_BYTES, MAX_ENVS, MAX_SEED, MAX_TIMESTEPS, RUNS_DIR, parse_args
from .training import train

SCRIPTS = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3}
NETS = {"small": [64, 64], "medium": [128, 128], "large": [256, 256]}
PENALTY = 100.0
"""Intermediate value reported for a validation whose episode left the safe range [dB]."""


def search_space(algo: str, scale0: float) -> dict:
    """The searched fields: name → ``(kind, args)``; ``scale0`` centres the action scale."""
    common_space = {
        "learning_rate": ("log", (1e-5, 1e-3)),
        "gamma": ("cat", (0.98, 0.99, 0.995, 0.999)),
        "action_scale": ("log", (scale0 / 4, scale0 * 2)),
        "net_arch": ("cat", tuple(NETS)),
    }
    if algo == "ppo":
        return {**common_space,
                "n_steps": ("cat", (256, 512, 1024, 2048)),
                "batch_size": ("cat", (64, 128, 256, 512)),
                "n_epochs": ("cat", (3, 5, 10)),
                "gae_lambda": ("cat", (0.9, 0.95, 0.98)),
                "clip_range": ("cat", (0.1, 0.2, 0.3)),
                "log_std_init": ("float", (-3.0, -0.5)),
                "use_sde": ("cat", (False, True)),
                "sde_sample_freq": ("cat", (4, 16, 64))}
    off = {"tau": ("cat", (0.005, 0.01, 0.02)),
           "batch_size": ("cat", (128, 256, 512)),
           "gradient_steps": ("cat", (1, 2, 4)),
           "learning_starts": ("cat", (1000, 5000, 10000))}
    if algo == "sac":
        return {**common_space, **off, "log_std_init": ("float", (-3.0, -0.5)),
                "use_sde": ("cat", (False, True))}
    return {**common_space, **off, "action_noise": ("log", (0.02, 0.3)),
            "target_policy_noise": ("cat", (0.05, 0.1, 0.2))}


def _suggest(trial, space: dict) -> dict:
    out = {}
    for name, (kind, a) in space.items():
        if kind == "log":
            out[name] = trial.suggest_float(name, a[0], a[1], log=True)
        elif kind == "float":
            out[name] = trial.suggest_float(name, a[0], a[1])
        else:
            out[name] = trial.suggest_categorical(name, list(a))
    return out


def _storage(url: str, heartbeat: int):
    """The study's storage (Optuna reads every URL as an RDB storage), with heartbeats.

    A trial whose worker died (killed, machine lost, session ended) stops beating, is
    marked failed once ``3 · heartbeat`` seconds have passed, and is queued again with its
    parameters (``RetryHeartbeatStaleTrialCallback``, one retry).  ``heartbeat <= 0``:
    the plain URL, no heartbeats.
    """
    import warnings

    import optuna

    if heartbeat <= 0:
        return url
    with warnings.catch_warnings():  # heartbeats are marked experimental in Optuna 5
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry = optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=1)
        return optuna.storages.RDBStorage(
            url, heartbeat_interval=int(heartbeat), grace_period=3 * int(heartbeat),
            heartbeat_stale_trial_callback=retry)


def _spent(trials) -> int:
    """How many trials used the budget.

    Complete, pruned, or failed and not run again: a failed trial whose parameters a later
    trial has (the heartbeat's retry, or a trial queued by hand) does not count.  Optuna's
    ``MaxTrialsCallback`` counts by state only, so a failure and its retry would count
    twice; hence this count and the callback in :func:`main`.
    """
    import optuna

    TS = optuna.trial.TrialState
    return sum(t.state in (TS.COMPLETE, TS.PRUNED)
               or (t.state == TS.FAIL
                   and not any(u.number > t.number and u.params == t.params for u in trials))
               for t in trials)


def _fields(params: dict) -> dict:
    """Sampled parameters as training fields (``net_arch`` names → layer sizes)."""
    out = dict(params)
    if "net_arch" in out:
        out["net_arch"] = list(NETS[out["net_arch"]])
    return out


def _with_options(argv: list[str], extra: list[str]) -> list[str]:
    """``argv`` with ``extra`` options before its ``--`` (later options win in argparse)."""
    if "--" in argv:
        i = argv.index("--")
        return [*argv[:i], *extra, *argv[i:]]
    return [*argv, *extra]


def _run_workers(a, argv: list[str] | None, resolved: list[str]) -> list:
    """The driver of ``--workers``/``--ray``: ``a.workers`` workers optimise the study.

    ``resolved``: the options with absolute paths every worker gets.  Returns the trials
    the workers report (to be merged into the driver's storage).
    """
    base_argv = _with_options(list(argv if argv is not None else sys.argv[1:]), resolved)
    tasks = [["--worker-index", str(i), *base_argv] for i in range(a.workers)]
    trials = []
    runtime_env = None
    if a.runtime_env:
        from fblin_gym.benchmark.executor import load_runtime_env

        try:
            runtime_env = load_runtime_env(a.runtime_env)
        except ValueError as exc:
            raise _Refused(str(exc)) from None
    for oc in run_tasks(_worker, tasks, parallel=a.ray, address=a.address,
                        max_parallel=a.workers if a.ray else None, desc="workers",
                        retries=a.retries, runtime_env=runtime_env,
                        allow_mixed=a.allow_mixed):
        if not oc.ok:
            print(f"worker {oc.index} failed: {oc.error_type}: {oc.error_message}", flush=True)
        else:
            trials += oc.value.get("trials") or []
    return trials


def _merge_trials(study, trials: list) -> int:
    """Add the finished trials the study does not hold (by their ``uid``); how many."""
    have = {t.user_attrs.get("uid") for t in study.get_trials(deepcopy=False)}
    new = [t for t in trials if t.user_attrs.get("uid") not in have]
    if new:
        study.add_trials(new)
    return len(new)


class _Refused(UsageError):
    """A bad argument, found before any work (one line, exit status 2)."""


_STUDY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_SQLITE_MAGIC = b"SQLite format 3\x00"


def _check_study(name: str, root: Path) -> Path:
    """The study's folder ``root/name``; ``name`` must be a plain name inside ``root``."""
    if not _STUDY_NAME.fullmatch(name) or ".." in name:
        raise _Refused(f"--study must be a plain name (letters, digits, '.', '_', '-'; no "
                       f"'..' or '/'), got {name!r}")
    work = root / name
    if not work.resolve().is_relative_to(root.resolve()):
        raise _Refused(f"--study {name!r}: {work} leads outside {root}")
    return work


def _writable_file(path: Path, what: str) -> Path:
    """``path`` (absolute) as a file that can be written: refuse folders, devices, /proc."""
    p = path.expanduser().absolute()
    if p.is_dir():
        raise _Refused(f"{what} {p} is a directory; give a file name")
    if p.exists() and not p.is_file():
        raise _Refused(f"{what} {p} is a device or special file")
    check_can_create_files(p.parent, what)
    return p


def _shown(url: str) -> str:
    """A storage URL as printed (password hidden)."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return re.sub(r"//([^:/@]*):[^@/]*@", r"//\1:***@", url)


def _check_storage(url: str) -> str:
    """``--storage`` checked before any work; an SQLite URL made absolute (the driver's).

    Raises
    ------
    _Refused
        Not a URL, an SQLite file that is not a database (or a folder, a device, a path
        where no file can be created), an unknown dialect, a driver that is not installed.
    """
    if not isinstance(url, str) or "://" not in url:
        raise _Refused(f"--storage must be a database URL such as sqlite:///runs/study.db or "
                       f"postgresql://user@host/db, got {url!r}")
    if url.startswith("sqlite:"):
        m = re.fullmatch(r"sqlite:///(.+)", url)
        if not m or m[1] == ":memory:":
            raise _Refused(f"--storage {url}: an SQLite storage needs a file "
                           "(sqlite:///PATH.db); an in-memory database is not shared")
        db = _writable_file(Path(m[1]), "--storage")
        if db.is_file() and db.stat().st_size:
            try:
                with open(db, "rb") as fh:
                    head = fh.read(len(_SQLITE_MAGIC))
            except OSError as exc:
                raise _Refused(f"--storage {db}: cannot be read ({exc.strerror})") from None
            if head != _SQLITE_MAGIC:
                raise _Refused(f"--storage {db}: not an SQLite database (a file of another "
                               "kind); give a new file name or an existing study's .db")
        return f"sqlite:///{db}"
    try:
        import sqlalchemy

        sqlalchemy.create_engine(url).dispose()  # parses the URL, imports the driver
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise _Refused(f"--storage {_shown(url)}: cannot be used ({type(exc).__name__}"
                       f"{': ' + msg if msg else ''}); install its driver or fix the URL") \
            from None
    return url


def _check_config_file(path: str) -> None:
    """``--config``: a JSON object of training fields (never echoes the file)."""
    try:
        check_regular_file(path, "--config", MAX_CONFIG_BYTES)
    except FileNotFoundError:
        raise _Refused(f"--config {path}: no such file") from None
    except ValueError as exc:  # a directory, device, FIFO, /proc file, too big
        raise _Refused(str(exc)) from None
    try:
        data = parse_json(read_limited(path, MAX_CONFIG_BYTES, "--config").decode("utf-8"),
                          f"--config {path}")
    except (UnicodeDecodeError, ValueError) as exc:
        why = "nested too deeply" if "nested" in str(exc) else (
            "duplicate key" if "duplicate key" in str(exc) else "")
        raise _Refused(f"--config {path}: not a JSON training configuration"
                       f"{' (' + why + ')' if why else ''}") from None
    except OSError as exc:
        raise _Refused(f"--config {path}: cannot be read ({exc.strerror})") from None
    if not isinstance(data, dict) or not isinstance(data.get("args", data), dict):
        raise _Refused(f"--config {path}: must be a JSON object of training fields (or "
                       "{\"args\": {...}})")


_LIMITS = {  # option → (as_int/as_float keywords) of the numbers tune takes
    "n_trials": {"ge": 1, "le": 100_000}, "trial_timesteps": {"ge": 1, "le": MAX_TIMESTEPS},
    "eval_freq": {"ge": 1, "le": MAX_TIMESTEPS},
    "final_timesteps": {"ge": 1, "le": MAX_TIMESTEPS}, "seed": {"ge": 0, "le": MAX_SEED},
    "startup_trials": {"ge": 0, "le": 100_000}, "workers": {"ge": 1, "le": MAX_ENVS},
    "heartbeat": {"ge": 0, "le": 86_400}, "retries": {"ge": 0, "le": 100},
}


def _check_numbers(a) -> None:
    """Every number option in its range (``--scale-centre``: finite and > 0)."""
    try:
        for name, rng in _LIMITS.items():
            as_int(f"--{name.replace('_', '-')}", getattr(a, name), **rng)
        if a.scale_centre is not None:
            as_float("--scale-centre", a.scale_centre, gt=0, le=1e6)
        if a.worker_index is not None:
            as_int("--worker-index", a.worker_index, ge=0, le=MAX_ENVS)
    except (TypeError, ValueError) as exc:
        raise _Refused(str(exc)) from None


def _searched_space(a, base) -> dict:
    """The search space of ``a.algo``, reduced to ``--only``'s fields if given."""
    space = search_space(a.algo, float(a.scale_centre or base.action_scale))
    if not a.only:
        return space
    keep = [k.strip() for k in a.only.split(",") if k.strip()]
    unknown = sorted(set(keep) - set(space))
    if unknown:
        raise _Refused(f"--only: {unknown} not in the search space {sorted(space)}")
    return {k: v for k, v in space.items() if k in keep}


def _trial_record(t) -> dict:
    """One trial of the search record."""
    return {"number": t.number, "state": t.state.name, "value": t.value, "params": t.params,
            "validations": {str(k): v for k, v in sorted(t.intermediate_values.items())},
            "user_attrs": t.user_attrs,
            "seconds": (t.datetime_complete - t.datetime_start).total_seconds()
            if t.datetime_complete and t.datetime_start else None}


def main(argv: list[str] | None = None) -> dict:
    """Run (or resume) a study and write the chosen configuration and the search record."""
    ap = ArgumentParser(prog="python -m baselines.rl.tune",
                                 description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--algo", choices=sorted(SCRIPTS), required=True)
    ap.add_argument("--config", help="JSON of fixed training fields (a baselines/configs file)")
    ap.add_argument("--env-id", help="environment (overrides the config's)")
    ap.add_argument("--n-trials", type=int, default=16, help="trial budget of the study")
    ap.add_argument("--trial-timesteps", type=int, default=300_000,
                    help="environment steps of one trial")
    ap.add_argument("--eval-freq", type=int, default=50_000,
                    help="steps between the validations reported to the pruner")
    ap.add_argument("--final-timesteps", type=int, default=2_000_000,
                    help="total_timesteps of the chosen configuration")
    ap.add_argument("--seed", type=int, default=0, help="seed of the TPE sampler and trials")
    ap.add_argument("--startup-trials", type=int, default=5,
                    help="random trials before TPE models the space (and before pruning)")
    ap.add_argument("--study", help="study name (default: from --out)")
    ap.add_argument("--out", required=True, help="chosen configuration (JSON) to write")
    ap.add_argument("--record", help="search record (default: tune_X.json beside rl_X.json)")
    ap.add_argument("--description", default="", help="description of the chosen config")
    ap.add_argument("--only", default="", help="comma-separated subset of the search space "
                    "to search (the other fields stay as --config/-- give them)")
    ap.add_argument("--scale-centre", type=float, default=None,
                    help="centre of the action_scale range (default: the config's scale)")
    ap.add_argument("--trial-eval-at-start", choices=["true", "false"], default=None,
                    help="validate the trials at step 0 (default: as the configuration says). "
                    "'false' leaves the base law out of a residual trial's objective, so "
                    "trials that never beat their base law still rank by how close they "
                    "came instead of all tying at the base law's D_tot; the chosen "
                    "configuration keeps the configuration's own eval_at_start")
    ap.add_argument("--storage", help="Optuna storage URL shared by the workers (default: "
                    "sqlite:///runs/rl/tune/{study}.db)")
    ap.add_argument("--workers", type=int, default=1,
                    help="workers on the study (sequential, or at once with --ray)")
    ap.add_argument("--ray", action="store_true", help="run the workers as Ray tasks")
    ap.add_argument("--address", help="with --ray: join this Ray cluster ('auto' or HOST:PORT)")
    ap.add_argument("--heartbeat", type=int, default=60,
                    help="seconds between a running trial's heartbeats in an RDB storage; a "
                    "trial silent for 3 heartbeats is failed and retried once (0: off)")
    ap.add_argument("--retries", type=int, default=2,
                    help="with --ray: times a worker whose process or node died is run again")
    ap.add_argument("--runtime-env", help="with --ray: JSON/YAML runtime_env of the workers")
    ap.add_argument("--allow-mixed", action="store_true",
                    help="with --ray: run even if nodes import other fblin_gym code")
    ap.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--work-dir", default=None, help=argparse.SUPPRESS)
    a, rest = ap.parse_known_args(argv)
    # from the start of the call: with --workers/--ray the trials run in the workers
    # before this (driver) process writes the record
    t_start = time.time()
    try:
        return _main(a, rest, argv, t_start)
    except UsageError as exc:  # (_Refused, a missing module, a bad training field)
        print(f"{ap.prog}: error: {one_line(exc)}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def _inputs(a, rest) -> tuple:
    """Every argument checked and every path made absolute (the driver's), before any work.

    Returns ``(mod, base, out, record_path, study_name, work, url)``.
    """
    _check_numbers(a)
    for module in ("optuna", "stable_baselines3", "torch"):
        require(module, "python -m baselines.rl.tune")
    if a.ray:
        require("ray", "--ray")
    check_address(a.address)
    if (a.address or a.runtime_env or a.allow_mixed) and not a.ray:
        raise _Refused("--address, --runtime-env and --allow-mixed need --ray")
    mod = SCRIPTS[a.algo]
    if a.config:
        _check_config_file(a.config)
    fixed = ["--config", a.config] if a.config else []
    fixed += ["--env-id", a.env_id] if a.env_id else []
    try:
        base = parse_args(mod.Args, fixed + list(rest), prog="python -m baselines.rl.tune")
    except (TypeError, ValueError) as exc:
        raise _Refused(f"training configuration: {exc}") from None
    _searched_space(a, base)  # --only (before any folder or storage is made)
    out = Path(a.out).expanduser().absolute()
    record_path = Path(a.record).expanduser().absolute() if a.record else out.with_name(
        "tune_" + out.name.removeprefix("rl_"))
    study_name = a.study or out.stem
    tune_root = (RUNS_DIR / "tune").absolute()
    work = Path(a.work_dir) if a.work_dir else _check_study(study_name, tune_root)
    if a.worker_index is None:
        _writable_file(out, "--out")
        _writable_file(record_path, "--record")
        url = _check_storage(a.storage or f"sqlite:///{tune_root / (study_name + '.db')}")
    else:
        url = a.storage
    return mod, base, out, record_path, study_name, work, url


def _dispatch(a, argv, study, study_name: str, resolved: list[str]) -> None:
    """The driver of several workers: start them if budget is left, merge their trials."""
    left = a.n_trials - _spent(study.get_trials(deepcopy=False))
    if left <= 0:
        print(f"study {study_name}: the budget of {a.n_trials} trial(s) is spent; no worker "
              "started", flush=True)
        return
    try:
        trials = _run_workers(a, argv, resolved)
    except ClusterError as exc:
        raise _Refused(str(exc)) from None
    n_new = _merge_trials(study, trials)
    if n_new:
        print(f"{n_new} trial(s) reported by workers that do not share this storage were "
              "added to it", flush=True)


def _main(a, rest, argv, t_start) -> dict:
    trial_start = None if a.trial_eval_at_start is None else a.trial_eval_at_start == "true"
    driver = a.worker_index is None
    if rest and rest[0] == "--":
        rest = rest[1:]
    mod, base, out, record_path, study_name, work, url = _inputs(a, rest)
    space = _searched_space(a, base)
    import optuna  # (checked by _inputs: installed)

    work.mkdir(parents=True, exist_ok=True)
    sampler = optuna.samplers.TPESampler(seed=a.seed + (a.worker_index or 0),
                                         n_startup_trials=a.startup_trials)
    # no pruning at the first two validations (step 0 is the base law for every trial, and
    # the first updates often make things worse before better), nor within the random
    # start-up trials
    warmup = 2 * a.eval_freq
    pruner = optuna.pruners.MedianPruner(n_startup_trials=a.startup_trials,
                                         n_warmup_steps=warmup, interval_steps=1)
    try:
        study = optuna.create_study(study_name=study_name, direction="minimize",
                                    sampler=sampler, pruner=pruner, load_if_exists=True,
                                    storage=_storage(url, a.heartbeat))
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise _Refused(f"--storage {_shown(url)}: cannot be used ({type(exc).__name__}"
                       f"{': ' + msg[:300] if msg else ''})") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if driver and (a.workers > 1 or a.ray):
        resolved = ["--storage", url, "--work-dir", str(work), "--out", str(out),
                    "--record", str(record_path)]
        if a.config:
            resolved += ["--config", str(Path(a.config).absolute())]
        _dispatch(a, argv, study, study_name, resolved)

    def objective(trial):
        trial.set_user_attr("uid", uuid.uuid4().hex)  # to merge trials of other storages
        params = _suggest(trial, space)
        args = dataclasses.replace(
            base, **_fields(params), total_timesteps=int(a.trial_timesteps),
            eval_freq=int(a.eval_freq), seed=int(a.seed), final_eval=False, progress=False,
            keep_best=True, out_dir=str(work / f"trial_{trial.number:03d}"),
            log_dir=str(work / f"trial_{trial.number:03d}"))
        if trial_start is not None:
            args = dataclasses.replace(args, eval_at_start=trial_start)
        if a.algo == "ppo" and args.batch_size > args.n_steps * args.n_envs:
            raise optuna.TrialPruned("batch_size > n_steps · n_envs")

        def on_eval(sc):
            value = sc["d_tot"] if math.isfinite(sc["d_tot"]) else PENALTY
            trial.report(value, sc["step"])
            trial.set_user_attr(f"tracking@{sc['step']}", sc["linear_tracking_error_pct"])
            if trial.should_prune():
                raise optuna.TrialPruned(f"validation D_tot {value:.2f} dB at step {sc['step']}")

        cfg = train(a.algo, args, mod.build(args), on_eval=on_eval,
                    log_std_init=getattr(args, "log_std_init", None))
        best = cfg["selected"]
        trial.set_user_attr("selected_step", best.get("step"))
        trial.set_user_attr("train_seconds", cfg["train_seconds"])
        return float(best["d_tot"]) if math.isfinite(best.get("d_tot", math.inf)) else PENALTY

    def stop_at_budget(study, trial):
        if _spent(study.get_trials(deepcopy=False)) >= a.n_trials:
            study.stop()

    remaining = a.n_trials - _spent(study.get_trials(deepcopy=False))
    if remaining > 0 and (not driver or not (a.workers > 1 or a.ray)):
        study.optimize(objective, n_trials=remaining, catch=(ValueError,),
                       callbacks=[stop_at_budget])
    if not driver:  # its finished trials travel home with the result
        finished = [t for t in study.get_trials(deepcopy=True)
                    if t.state.is_finished() and "uid" in t.user_attrs]
        return {"worker": a.worker_index, "trials": finished}
    trials = [_trial_record(t) for t in study.trials]
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise SystemExit("no trial completed")
    best = study.best_trial
    chosen = {**{k: v for k, v in dataclasses.asdict(base).items()
                 if k not in ("out_dir", "log_dir", "progress", "final_eval", "verbose")},
              **_fields(best.params), "total_timesteps": int(a.final_timesteps),
              "seed": 0}
    desc = a.description or (
        f"{a.algo.upper()} on {base.env_id}: best of an Optuna search "
        f"({len(study.trials)} trials × {a.trial_timesteps} steps, TPE seed {a.seed}, median "
        f"pruner on the validation D_tot; record {record_path.name}); "
        f"total_timesteps {a.final_timesteps}. Pass --seed.")
    with atomic_output(out, "w") as fh:
        fh.write(json.dumps({"description": desc, "args": chosen}, indent=1) + "\n")
    record = {
        "format": "fblin_gym.tune/1", "study": study_name, "algo": a.algo,
        "env_id": base.env_id, "chosen_config": out.name,
        "budget": {"n_trials": a.n_trials, "trial_timesteps": a.trial_timesteps,
                   "eval_freq": a.eval_freq, "final_timesteps": a.final_timesteps,
                   "trial_eval_at_start": base.eval_at_start if trial_start is None
                   else trial_start},
        "sampler": {"name": "TPESampler", "seed": a.seed,
                    "n_startup_trials": a.startup_trials, "workers": a.workers,
                    "worker_seeds": [a.seed + i for i in range(a.workers)]},
        "pruner": {"name": "MedianPruner", "n_startup_trials": a.startup_trials,
                   "n_warmup_steps": warmup, "interval_steps": 1,
                   "reported": "validation D_tot [dB] (worst case over the validation "
                               "plants on perturbed tasks)"},
        "objective": "best validation D_tot of the trial [dB], minimised",
        "search_space": {k: {"kind": kind, "values": list(v)} for k, (kind, v) in
                         space.items()},
        "fixed": {k: v for k, v in dataclasses.asdict(base).items() if k not in space},
        "best": {"number": best.number, "value": best.value, "params": best.params},
        "wall_seconds_this_session": time.time() - t_start,
        "trial_seconds_total": sum(t["seconds"] or 0.0 for t in trials),
        "trials": trials}
    with atomic_output(record_path, "w") as fh:
        fh.write(json.dumps(record, indent=1) + "\n")
    n_pruned = sum(t["state"] == "PRUNED" for t in trials)
    print(f"study {study_name}: {len(trials)} trials ({len(done)} complete, {n_pruned} pruned); "
          f"best #{best.number}: validation D_tot {best.value:.2f} dB, {best.params}")
    print(f"chosen configuration: {out}\nsearch record:        {record_path}")
    return record


def _worker(argv: list) -> dict:
    """Executor task: one worker of the study (``main`` with ``--worker-index``)."""
    return main(list(argv))


if __name__ == "__main__":
    main()
