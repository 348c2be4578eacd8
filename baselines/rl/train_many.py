"""Train several seeds (and configurations) at once, through the suite's task executor.

Usage::

    python -m baselines.rl.train_many --algo ppo
        --config baselines/configs/rl_ppo_res_duffingperturbed.json --seeds 0 1 2
        --out-root baselines/trained --ray

(one command line).

Every (configuration, seed) pair is one task of :func:`fblin_gym.benchmark.executor.run_tasks`
— the executor behind ``fblin-gym sweep`` and ``fblin-gym leaderboard --rerun --ray``: one
after another in this process by default, as Ray tasks with ``--ray`` (a local Ray with all
cores, or the cluster at ``--address``; ``--max-parallel`` bounds the tasks at once).  A task
runs the algorithm's own script (``train_ppo.main`` …) with ``--config FILE --seed S
--out-dir OUT_ROOT/RUN`` plus the options after ``--``, so each run is exactly what the
one-run command makes (same artefacts, same ``config.json``).  Each training uses one torch
thread, so ``--max-parallel`` should not exceed the cores.

Where the files go: ``--out-root`` is resolved against the directory of this command (the
driver) before anything runs, so a relative ``--out-root`` means the same folder on every
node; each task also returns its run folder's files, and the driver writes them there (on a
cluster without a shared file system the run folders come home).

Resume: a run whose ``config.json`` says ``"status": "done"`` with the same configuration
(its hash: every training field but the output and display ones) is skipped.  Every run
keeps a checkpoint in its folder (:mod:`baselines.rl.checkpoint`: every
``--checkpoint-freq`` steps and on Ctrl-C; removed when the run is done), so an
interrupted or failed run (``"training"``, ``"interrupted"``) resumes from its last
checkpoint, continuing to the same total of steps; without a checkpoint of the same
configuration it is trained again from step 0, and the output says which.  A resumed run
has the same steps and validation steps as an uninterrupted one, but not the same numbers
after the checkpoint (new training episodes start there); resuming the same checkpoint
twice gives the same numbers.  A finished run of another configuration in the same folder
is refused unless ``--force`` (which trains every run from step 0).  With nothing left to
do, Ray is not started.  Resuming unpickles the checkpoint: a run folder must be trusted.

On Ray, a training whose worker died or whose node was lost is run again up to
``--retries`` times (default 2); an error raised by the training itself is not retried.

Exit status: 0 if every run is done, 1 if a run failed, 2 for bad options or a cluster
that cannot be used (before any training).  The summary lists every run's selected
validation ``D_tot``, its wall time and its artefact folder.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
from pathlib import Path

from fblin_gym._validate import as_int
from fblin_gym.benchmark.executor import ClusterError, run_tasks
from fblin_gym.benchmark.runs import read_run_json

from ..cli import ArgumentParser, UsageError, check_address, check_can_create_files, require
from .checkpoint import checkpointing, describe_checkpoint, run_config_hash
from .config import MAX_ENVS, MAX_SEED

PROG = "python -m baselines.rl.train_many"

__all__ = ["DEFAULT_CHECKPOINT_FREQ", "main", "run_config_hash", "run_state", "train_one"]

DEFAULT_CHECKPOINT_FREQ = 50_000
"""Environment steps between the checkpoints of a run (``--checkpoint-freq``)."""


def _script(algo: str):
    from . import train_ppo, train_sac, train_td3

    scripts = {"ppo": train_ppo, "sac": train_sac, "td3": train_td3}
    if algo == "rppo":  # sb3-contrib, imported only when used
        from baselines.rl import train_rppo

        scripts["rppo"] = train_rppo
    if algo not in scripts:
        raise ValueError(f"--algo must be one of {sorted(scripts)}, got {algo!r}")
    return scripts[algo]


def run_dir(algo: str, argv: list[str], out_root: str) -> Path:
    """Artefact folder of one run: ``OUT_ROOT/{run name}`` (the one-run command's name)."""
    from .config import parse_args, run_name

    mod = _script(algo)
    args = parse_args(mod.Args, argv, prog=PROG)
    return Path(out_root) / run_name(algo, args)


def run_state(folder: Path, algo: str, want: str) -> tuple[str, str]:
    """``(state, what)`` of a run folder against the configuration hash ``want``.

    ``state``: ``"new"`` (no run), ``"done"`` (finished, same configuration), ``"other"``
    (finished, another configuration), ``"unfinished"`` (interrupted, failed or still
    being written); ``what`` says it in words.
    """
    cfg_path = Path(folder) / "config.json"
    if not cfg_path.exists() and not cfg_path.is_symlink():
        return "new", "new"
    try:  # (size cap, special files, nesting depth: never a traceback)
        cfg = read_run_json(cfg_path, "run configuration")
    except (OSError, ValueError):
        return "unfinished", "unreadable config.json"
    status = cfg.get("status")
    if status != "done":
        sel = cfg.get("selected") or {}
        return "unfinished", f"status {status!r} (best validation at step {sel.get('step')})"
    if run_config_hash(cfg.get("algo", algo), cfg.get("args") or {}) == want:
        return "done", "done with the same configuration"
    return "other", "done with another configuration"


def _run_files(folder: Path) -> dict:
    """Every file of a run folder (relative name -> bytes), to send home to the driver."""
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _bring_home(folder: Path, files: dict) -> int:
    """Write the files a task returned where they are missing or differ; how many."""
    n = 0
    for rel, data in files.items():
        dest = folder / rel
        try:
            if dest.is_file() and dest.read_bytes() == data:
                continue
        except OSError:
            pass
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".home-", dir=dest.parent)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, dest)
        n += 1
    return n


def train_one(task: tuple) -> dict:
    """Executor task: ``(algo, argv, every, resume)`` → ``{"config", "files"}``.

    Trains the run with checkpoints every ``every`` steps, resuming from one of the same
    configuration if ``resume`` (:mod:`baselines.rl.checkpoint`); returns its
    ``config.json`` and every file of its folder.
    """
    algo, argv, every, resume = task
    with checkpointing(every, resume=resume):
        cfg = _script(algo).main(list(argv))
    out = Path(argv[argv.index("--out-dir") + 1])
    return {"config": cfg, "files": _run_files(out) if out.is_dir() else {}}


def _check_out_root(root: str) -> Path:
    """``--out-root`` as an absolute folder in which files can be created (else exit 2)."""
    if not str(root).strip():
        raise ValueError("--out-root must name a folder, got ''")
    p = Path(root).expanduser().absolute()
    if p.exists() and not p.is_dir():
        raise ValueError(f"--out-root {p} exists and is not a folder")
    check_can_create_files(p, "--out-root")
    return p


def _plan(a, rest, ap):
    """The runs to train: ``(tasks, dirs, notes)`` (finished ones left out)."""
    from baselines.rl.config import parse_args

    mod = _script(a.algo)
    tasks, dirs, notes, seen = [], [], [], set()
    for cfg in a.config:
        for seed in a.seeds:
            run_argv = ["--config", cfg, "--seed", str(seed), "--progress", "false", *rest]
            try:
                out = run_dir(a.algo, run_argv, str(a.out_root))
                args = parse_args(mod.Args, run_argv, prog=PROG)
            except (TypeError, ValueError, OSError) as exc:
                ap.error(f"{cfg}, seed {seed}: {exc}")
            if out in seen:
                ap.error("two runs would write the same folder (same configuration and seed)")
            seen.add(out)
            want = run_config_hash(a.algo, dataclasses.asdict(args))
            state, what = run_state(out, a.algo, want)
            if state == "done" and not a.force:
                notes.append(f"skip   {out}: {what}")
                continue
            if state == "other" and not a.force:
                ap.error(f"{out} holds a run {what}; pass --force to train it again, or "
                         "choose another --out-root")
            resume = not a.force
            if state == "unfinished" and resume:
                step, why = describe_checkpoint(out, want)
                notes.append(f"resume {out}: {what}: resuming from its checkpoint at step "
                             f"{step}" if step is not None else
                             f"again  {out}: {what}: restarting from step 0 ({why})")
            elif state != "new":
                notes.append(f"again  {out}: {what}: --force, training it again from step 0")
            tasks.append((a.algo, [*run_argv, "--out-dir", str(out), "--log-dir", str(out)],
                          a.checkpoint_freq, resume))
            dirs.append(out)
    return tasks, dirs, notes


def _check_options(a) -> None:
    """Numbers in range, Ray's address, the modules the runs need (before any work)."""
    try:
        for seed in a.seeds:
            as_int("--seeds", seed, ge=0, le=MAX_SEED)
        as_int("--retries", a.retries, ge=0, le=100)
        as_int("--checkpoint-freq", a.checkpoint_freq, ge=0, le=10**10)  # 0: no checkpoints
        if a.max_parallel is not None:
            as_int("--max-parallel", a.max_parallel, ge=1, le=MAX_ENVS)
    except (TypeError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    check_address(a.address)
    if a.ray:
        require("ray", "--ray")
    else:  # (on Ray, the workers' nodes need them, not this one)
        for module in ("stable_baselines3", "torch") + (("sb3_contrib",) if a.algo == "rppo"
                                                          else ()):
            require(module, PROG)


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring); returns the exit status."""
    ap = ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    ap.add_argument("--algo", required=True, choices=["ppo", "sac", "td3", "rppo"])
    ap.add_argument("--config", action="append", required=True,
                    help="training configuration (JSON); repeat for several")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out-root", default="runs/rl",
                    help="folder of the run folders (baselines/trained to commit them); "
                         "relative: to this command's directory, on every node")
    ap.add_argument("--force", action="store_true",
                    help="train finished runs again (default: skip runs done with the same "
                         "configuration)")
    ap.add_argument("--checkpoint-freq", type=int, default=DEFAULT_CHECKPOINT_FREQ,
                    metavar="STEPS",
                    help="environment steps between a run's checkpoints (default "
                         f"{DEFAULT_CHECKPOINT_FREQ}; 0: only on Ctrl-C); an interrupted run "
                         "resumes from its last one")
    ap.add_argument("--ray", action="store_true", help="run the trainings as Ray tasks")
    ap.add_argument("--address", help="with --ray: join this Ray cluster ('auto' or HOST:PORT)")
    ap.add_argument("--max-parallel", type=int, help="with --ray: at most N trainings at once")
    ap.add_argument("--retries", type=int, default=2,
                    help="with --ray: times a training whose worker or node died is run again")
    ap.add_argument("--runtime-env", help="with --ray: JSON/YAML runtime_env of the workers")
    ap.add_argument("--allow-mixed", action="store_true",
                    help="with --ray: run even if nodes import other fblin_gym code")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar over runs")
    a, rest = ap.parse_known_args(argv)
    if rest and rest[0] == "--":
        rest = rest[1:]
    if (a.address or a.max_parallel or a.runtime_env or a.allow_mixed) and not a.ray:
        ap.error("--address, --max-parallel, --runtime-env and --allow-mixed need --ray")
    try:
        _check_options(a)
    except UsageError as exc:
        ap.error(str(exc))
    for cfg in a.config:
        if not Path(cfg).exists():
            ap.error(f"--config: no such file: {cfg}")
    a.config = [str(Path(cfg).absolute()) for cfg in a.config]  # the same file on every node
    try:
        a.out_root = _check_out_root(a.out_root)
        runtime_env = None
        if a.runtime_env:
            from fblin_gym.benchmark.executor import load_runtime_env

            runtime_env = load_runtime_env(a.runtime_env)
    except ValueError as exc:
        ap.error(str(exc))
    tasks, dirs, notes = _plan(a, rest, ap)
    for line in notes:
        print(line, flush=True)
    if not tasks:
        print(f"nothing to train: all {len(notes)} run(s) done", flush=True)
        return 0
    print(f"{len(tasks)} training run(s) of {a.algo.upper()} "
          f"({'Ray' if a.ray else 'sequential'}):", flush=True)
    for d in dirs:
        print(f"  {d}")
    failed = 0
    try:
        for oc in run_tasks(train_one, tasks, parallel=a.ray, address=a.address,
                            max_parallel=a.max_parallel, progress=not a.no_progress,
                            desc="runs", retries=a.retries, runtime_env=runtime_env,
                            allow_mixed=a.allow_mixed):
            d = dirs[oc.index]
            tries = f" (attempt {oc.attempts})" if (oc.attempts or 1) > 1 else ""
            if oc.ok:
                _bring_home(d, oc.value["files"])
                cfg = oc.value["config"]
                sel = cfg.get("selected") or {}
                print(f"done   {d}: selected step {sel.get('step')}, validation D_tot "
                      f"{sel.get('d_tot', float('nan')):.2f} dBc, "
                      f"{cfg.get('wall_seconds', float('nan')) / 60:.1f} min{tries}",
                      flush=True)
            else:
                failed += 1
                print(f"FAILED {d}: {oc.error_type}: {oc.error_message}{tries}", flush=True)
    except ClusterError as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(tasks) - failed} of {len(tasks)} run(s) done"
          + (f", {failed} failed" if failed else "")
          + (f", {sum(n.startswith('skip') for n in notes)} skipped (done)"
             if notes else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
