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
command.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from fblin_gym._atomic import atomic_output
from fblin_gym.benchmark.executor import run_tasks

from . import train_ppo, train_sac, train_td3
from .config import RUNS_DIR, parse_args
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


def _run_workers(a, argv: list[str] | None) -> None:
    """The driver of ``--workers``/``--ray``: ``a.workers`` workers optimise the study."""
    base_argv = list(argv if argv is not None else sys.argv[1:])
    tasks = [["--worker-index", str(i), *base_argv] for i in range(a.workers)]
    for oc in run_tasks(_worker, tasks, parallel=a.ray, address=a.address,
                        max_parallel=a.workers if a.ray else None, desc="workers"):
        if not oc.ok:
            print(f"worker {oc.index} failed: {oc.error_type}: {oc.error_message}", flush=True)


def _searched_space(a, base) -> dict:
    """The search space of ``a.algo``, reduced to ``--only``'s fields if given."""
    space = search_space(a.algo, float(a.scale_centre or base.action_scale))
    if not a.only:
        return space
    keep = [k.strip() for k in a.only.split(",") if k.strip()]
    unknown = sorted(set(keep) - set(space))
    if unknown:
        raise SystemExit(f"--only: {unknown} not in the search space {sorted(space)}")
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
    import optuna

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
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
    ap.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    a, rest = ap.parse_known_args(argv)
    # from the start of the call: with --workers/--ray the trials run in the workers
    # before this (driver) process writes the record
    t_start = time.time()
    trial_start = None if a.trial_eval_at_start is None else a.trial_eval_at_start == "true"
    if a.workers < 1:
        ap.error(f"--workers must be >= 1, got {a.workers}")
    if a.address and not a.ray:
        ap.error("--address needs --ray")
    if a.worker_index is None and (a.workers > 1 or a.ray):
        _run_workers(a, argv)  # the driver: then this process writes the config and record
    if rest and rest[0] == "--":
        rest = rest[1:]
    mod = SCRIPTS[a.algo]
    fixed = ["--config", a.config] if a.config else []
    fixed += ["--env-id", a.env_id] if a.env_id else []
    base = parse_args(mod.Args, fixed + list(rest))
    out = Path(a.out)
    record_path = Path(a.record) if a.record else out.with_name(
        "tune_" + out.name.removeprefix("rl_"))
    study_name = a.study or out.stem
    work = RUNS_DIR / "tune" / study_name
    work.mkdir(parents=True, exist_ok=True)
    space = _searched_space(a, base)
    sampler = optuna.samplers.TPESampler(seed=a.seed + (a.worker_index or 0),
                                         n_startup_trials=a.startup_trials)
    # no pruning at the first two validations (step 0 is the base law for every trial, and
    # the first updates often make things worse before better), nor within the random
    # start-up trials
    warmup = 2 * a.eval_freq
    pruner = optuna.pruners.MedianPruner(n_startup_trials=a.startup_trials,
                                         n_warmup_steps=warmup, interval_steps=1)
    study = optuna.create_study(study_name=study_name, direction="minimize", sampler=sampler,
                                pruner=pruner, load_if_exists=True,
                                storage=_storage(a.storage or
                                                 f"sqlite:///{work.parent / (study_name + '.db')}",
                                                 a.heartbeat))
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    def objective(trial):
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
    if remaining > 0 and (a.worker_index is not None or not (a.workers > 1 or a.ray)):
        study.optimize(objective, n_trials=remaining, catch=(ValueError,),
                       callbacks=[stop_at_budget])
    if a.worker_index is not None:
        return {"worker": a.worker_index}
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
