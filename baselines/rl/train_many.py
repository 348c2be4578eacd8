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

A failed run is reported with its error and does not stop the others; the exit status is 1
if any failed.  The summary lists every run's selected validation ``D_tot``, its wall time
and its artefact folder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fblin_gym.benchmark.executor import run_tasks

__all__ = ["main", "train_one"]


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
    args = parse_args(mod.Args, argv)
    return Path(out_root) / run_name(algo, args)


def train_one(task: tuple) -> dict:
    """Executor task: ``(algo, argv)`` → the saved ``config.json`` (a dict)."""
    algo, argv = task
    return _script(algo).main(list(argv))


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring); returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m baselines.rl.train_many",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--algo", required=True, choices=["ppo", "sac", "td3", "rppo"])
    ap.add_argument("--config", action="append", required=True,
                    help="training configuration (JSON); repeat for several")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out-root", default="runs/rl",
                    help="folder of the run folders (baselines/trained to commit them)")
    ap.add_argument("--ray", action="store_true", help="run the trainings as Ray tasks")
    ap.add_argument("--address", help="with --ray: join this Ray cluster ('auto' or HOST:PORT)")
    ap.add_argument("--max-parallel", type=int, help="with --ray: at most N trainings at once")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar over runs")
    a, rest = ap.parse_known_args(argv)
    if rest and rest[0] == "--":
        rest = rest[1:]
    if (a.address or a.max_parallel) and not a.ray:
        ap.error("--address and --max-parallel need --ray")
    for cfg in a.config:
        if not Path(cfg).is_file():
            ap.error(f"--config: no such file: {cfg}")
    tasks, dirs = [], []
    for cfg in a.config:
        for seed in a.seeds:
            run_argv = ["--config", cfg, "--seed", str(seed), "--progress", "false",
                        *rest]
            try:
                out = run_dir(a.algo, run_argv, a.out_root)
            except (TypeError, ValueError) as exc:
                ap.error(f"{cfg}, seed {seed}: {exc}")
            tasks.append((a.algo, [*run_argv, "--out-dir", str(out), "--log-dir", str(out)]))
            dirs.append(out)
    if len(set(dirs)) != len(dirs):
        ap.error("two runs would write the same folder (same configuration and seed)")
    print(f"{len(tasks)} training run(s) of {a.algo.upper()} "
          f"({'Ray' if a.ray else 'sequential'}):", flush=True)
    for d in dirs:
        print(f"  {d}")
    failed = 0
    for oc in run_tasks(train_one, tasks, parallel=a.ray, address=a.address,
                        max_parallel=a.max_parallel, progress=not a.no_progress,
                        desc="runs"):
        d = dirs[oc.index]
        if oc.ok:
            sel = oc.value.get("selected") or {}
            print(f"done   {d}: selected step {sel.get('step')}, validation D_tot "
                  f"{sel.get('d_tot', float('nan')):.2f} dBc, "
                  f"{oc.value.get('wall_seconds', float('nan')) / 60:.1f} min", flush=True)
        else:
            failed += 1
            print(f"FAILED {d}: {oc.error_type}: {oc.error_message}", flush=True)
    print(f"{len(tasks) - failed} of {len(tasks)} run(s) done"
          + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
