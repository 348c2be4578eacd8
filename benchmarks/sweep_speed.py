"""Sweep speed: a 16-cell quick sweep in one process and on a local Ray; Ray's start-up.

Prints, measured in one run:
0. the parallel capacity of the machine now: how much faster 2 processes of pure Python
   get through twice the work of one (2.0x on an idle 2-core machine; less when other
   jobs share the cores, which bounds every speed-up below);
1. Ray's start-up: ``ray.init`` of a local instance, the first (no-op) task on a fresh
   worker, a warm task, the imports of a cell in a fresh worker, and ``ray.shutdown``;
2. the wall time of a 4 × 4 (kc × noise_std) quick sweep of one agent on
   fblin_gym/Duffing-v0 run one cell after another in this process (``--no-ray``), after a
   warm-up cell (Numba kernels loaded);
3. the same sweep on a local Ray with ``--workers`` workers started by the sweep (what one
   ``fblin-gym sweep`` sees: Ray's start-up and the workers' imports included), its
   speed-up against 2., and whether the records are identical (everything but timings and
   provenance);
4. the same sweep on a Ray already running with its workers warm (imports done), and its
   speed-up: the throughput of a long sweep.

Run: ``python benchmarks/sweep_speed.py [--agent fl-physics] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
import time
from pathlib import Path

from fblin_gym.benchmark.executor import run_tasks
from fblin_gym.benchmark.sweep import parse_sweep, run_cell, run_sweep

ENV = "fblin_gym/Duffing-v0"
GRID = {"kc": [8e7, 1e8, 1.2e8, 1.4e8], "noise_std": [1e-6, 2e-6, 3.8e-6, 6e-6]}
TIMING = ("agent_us_per_step", "agent_seconds", "rollout_seconds")


def _noop(x):
    return x


def _spin(_):
    t0 = time.perf_counter()
    s = 0
    for i in range(10_000_000):
        s += i * i
    return time.perf_counter() - t0


def parallel_capacity(n: int = 2) -> float:
    from multiprocessing import Pool

    t0 = time.perf_counter()
    _spin(0)
    one = time.perf_counter() - t0
    with Pool(n) as pool:
        pool.map(_noop, range(n))  # processes started before the clock
        t0 = time.perf_counter()
        pool.map(_spin, range(n))
        both = time.perf_counter() - t0
    return n * one / both


def _import_cell_modules(_):
    t0 = time.perf_counter()
    import fblin_gym.benchmark.protocol  # noqa: F401
    import fblin_gym_baselines.fl_agents  # noqa: F401

    return time.perf_counter() - t0


def ray_startup() -> dict:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    t1 = time.perf_counter()
    f = ray.remote(_noop)
    ray.get(f.remote(0))
    t2 = time.perf_counter()
    ray.get(f.remote(1))
    t3 = time.perf_counter()
    imports = ray.get(ray.remote(_import_cell_modules).remote(0))
    t4 = time.perf_counter()
    ray.shutdown()
    t5 = time.perf_counter()
    return {"init": t1 - t0, "first": t2 - t1, "warm": t3 - t2, "imports": imports,
            "shutdown": t5 - t4, "version": ray.__version__}


def _task(cell, command):
    return {**cell.describe(), "model_path": None, "command": command, "reproduce": "",
            "executor": "ray"}


def _results(folder: Path) -> dict:
    out = {}
    for p in sorted(folder.glob("Duffing-v0_*.json")):
        rec = json.loads(p.read_text())
        rec.pop("wall_seconds")
        rec.pop("provenance")
        for k in TIMING:
            rec["metrics"].pop(k)
        out[p.name] = rec
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", default="fl-physics")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    sweep = parse_sweep({"protocol": "quick", "envs": [ENV], "agents": [args.agent],
                         "env_grid": GRID, "seeds": [0]})
    n = len(sweep.cells)
    print(f"machine: {os.cpu_count()} CPUs; sweep: {n} cells ({args.agent} on {ENV}, "
          f"4 kc x 4 noise_std, quick protocol)")
    print(f"parallel capacity now: {args.workers} pure-Python processes do "
          f"{parallel_capacity(args.workers):.2f}x the work of one in the same time "
          f"(ideal {min(args.workers, os.cpu_count() or 1)}x)")
    s = ray_startup()
    print(f"ray {s['version']} start-up: ray.init {s['init']:.2f} s, first task on a fresh "
          f"worker {s['first']:.2f} s, warm task {1e3 * s['warm']:.1f} ms, a cell's imports in "
          f"a fresh worker {s['imports']:.2f} s, ray.shutdown {s['shutdown']:.2f} s")
    c0 = sweep.cells[0]
    t0 = time.perf_counter()
    run_cell({**_task(c0, ["warm-up"]), "executor": "local"})
    print(f"warm-up cell in this process: {time.perf_counter() - t0:.2f} s")
    with tempfile.TemporaryDirectory() as d:
        seq_dir, ray_dir = Path(d) / "seq", Path(d) / "ray"
        t0 = time.perf_counter()
        res = run_sweep(sweep, seq_dir, parallel=False, progress=False, plot=False)
        t_seq = time.perf_counter() - t0
        assert res.evaluated == n and res.failed == 0
        print(f"sequential (--no-ray, 1 process): {t_seq:.2f} s, {t_seq / n:.2f} s per cell")
        t0 = time.perf_counter()
        res = run_sweep(sweep, ray_dir, parallel=True, max_parallel=args.workers,
                        progress=False, plot=False)
        t_ray = time.perf_counter() - t0
        assert res.evaluated == n and res.failed == 0
        print(f"local Ray, {args.workers} workers (start-up included): {t_ray:.2f} s")
        same = _results(seq_dir) == _results(ray_dir)
        ideal = min(args.workers, os.cpu_count() or 1)
        print(f"speed-up sequential / Ray (start-up included): {t_seq / t_ray:.2f}x "
              f"(ideal {ideal}x); records identical (all but timings and provenance): "
              f"{'yes' if same else 'NO'}")
        import ray

        ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING)
        try:
            warm = [_task(c, ["warm-up"]) for c in sweep.cells[:args.workers]]
            list(run_tasks(run_cell, warm, parallel=True, max_parallel=args.workers))
            t0 = time.perf_counter()
            res = run_sweep(sweep, Path(d) / "warm", parallel=True, max_parallel=args.workers,
                            progress=False, plot=False)
            t_warm = time.perf_counter() - t0
        finally:
            ray.shutdown()
        assert res.evaluated == n and res.failed == 0
        print(f"Ray already running, {args.workers} warm workers: {t_warm:.2f} s; speed-up "
              f"sequential / Ray: {t_seq / t_warm:.2f}x (ideal {ideal}x)")


if __name__ == "__main__":
    main()
