"""Environment throughput against Gymnasium's own environments, measured in one run.

Prints:
1. single-env steps/s of fblin_gym/Duffing-v0 vs Pendulum-v1 (both via gym.make,
   pre-sampled actions) and their ratio (target >= 1.0);
2. env-steps/s of the native vector env at 1000 envs vs Gymnasium's native CartPole
   vector env at 1000 envs, and their ratio (target >= 1.0);
3. wall time of the full thesis-size open-loop distortion protocol
   (10 realisations × 5 periods × 40 000 samples) through the vector env (target <= 3 s);
4. env-steps/s of the native vector env at 10³, 10⁴ and 10⁵ envs, serial (``parallel=False``)
   against rows split over numba's threads (``parallel=True``), interleaved in one run, and
   their ratio (target >= 1.6 at 10⁴ envs on 2 cores); and the default, automatic choice
   (``parallel=None``: timed probes pick the faster kernel), which should be near the
   better of the two.

Run: ``python benchmarks/env_throughput.py [--repeat 3] [--threads-only]`` (best of the
repeats).  The thread comparison needs an otherwise idle machine: a thread that waits for a
core stalls every step of the parallel env.  The threading layer is numba's choice
(``NUMBA_THREADING_LAYER`` selects one: ``omp``, ``tbb`` or ``workqueue``); the line printed
names it.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import fblin_gym  # noqa: F401
from fblin_gym.benchmark.open_loop import OpenLoopAgent
from fblin_gym.benchmark.protocol import get_protocol
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.envs import env_spec


def single_steps_per_s(env_id: str, n: int, rng) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    lo, hi = env.action_space.low, env.action_space.high
    acts = [np.clip(rng.normal(0, 0.1, lo.shape), lo, hi).astype(env.action_space.dtype)
            for _ in range(n)]
    env.step(acts[0])
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t)


def vector_steps_per_s(env_id: str, n_envs: int, n: int, actions) -> float:
    env = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    env.step(actions)
    t = time.perf_counter()
    for _ in range(n):
        env.step(actions)
    return n * n_envs / (time.perf_counter() - t)


def threads_vs_serial(env_id: str, n_envs: int, repeat: int,
                      automatic: bool = True) -> tuple[float, float, float | None]:
    """Best env-steps/s of the serial, row-parallel and automatic vector env, alternately.

    The automatic env is left out with ``automatic=False`` (None): at 10⁵ envs each env holds
    3.3 GB of noise buffers.
    """
    envs = {}
    for parallel in (False, True, None) if automatic else (False, True):
        env = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                           parallel=parallel)
        env.reset(seed=0)
        envs[parallel] = env
    actions = np.random.default_rng(0).normal(0, 0.1, (n_envs, 1))
    steps = max(20, int(2e6 / n_envs))
    best = dict.fromkeys(envs, 0.0)
    for _ in range(repeat):
        for parallel, env in envs.items():
            env.step(actions)
            t = time.perf_counter()
            for _ in range(steps):
                env.step(actions)
            best[parallel] = max(best[parallel], steps * n_envs / (time.perf_counter() - t))
    for env in envs.values():
        env.close()
    return best[False], best[True], best.get(None)


def open_loop_protocol_seconds() -> float:
    """One open-loop rollout of the thesis-size protocol (10 x 5 x 40000 samples)."""
    env_id = "fblin_gym/Duffing-v0"
    proto = get_protocol(env_id, "thesis")
    spec = env_spec(env_id)
    t = time.perf_counter()
    venv = make_vec(env_id, proto.n_realisations)
    rollout(OpenLoopAgent(spec.observation_layout), venv, seed=proto.seed,
            options=proto.reset_options())
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--threads-only", action="store_true",
                    help="only the serial vs row-parallel vector env comparison")
    args = ap.parse_args()
    if not args.threads_only:
        singles_and_protocol(args)
    import numba

    load = os.getloadavg()[0]
    lines = []
    for n in (1_000, 10_000, 100_000):
        lines.append((n, *threads_vs_serial("fblin_gym/Duffing-v0", n, max(args.repeat, 3),
                                            automatic=n <= 10_000)))
    print(f"vector env, serial vs rows split over {numba.config.NUMBA_NUM_THREADS} numba "
          f"threads, threading layer {numba.threading_layer()} (fblin_gym/Duffing-v0, 1-min "
          f"load average {load:.2f} before):")
    for n, ser, par, auto in lines:
        print(f"  {n:>7,} envs  serial {ser:12,.0f}  parallel {par:12,.0f} env-steps/s   "
              f"ratio {par / ser:.2f}" + ("  (target >= 1.6)" if n == 10_000 else "  "
                                          "             ")
              + (f"   automatic {auto:12,.0f} ({auto / max(ser, par):.2f} of the better)"
                 if auto is not None else ""))
    print(f"1-min load average after: {os.getloadavg()[0]:.2f}")


def singles_and_protocol(args) -> None:
    """Parts 1-3 of the benchmark (see the module docstring)."""
    rng = np.random.default_rng(0)
    best = {}
    for _ in range(args.repeat):
        res = {
            "duffing_single": single_steps_per_s("fblin_gym/Duffing-v0", args.steps, rng),
            "pendulum_single": single_steps_per_s("Pendulum-v1", args.steps, rng),
            "duffing_vec1000": vector_steps_per_s("fblin_gym/Duffing-v0", 1000, 2000,
                                                  rng.normal(0, 0.1, (1000, 1))),
            "cartpole_vec1000": vector_steps_per_s("CartPole-v1", 1000, 2000,
                                                   np.ones(1000, dtype=np.int64)),
        }
        for k, v in res.items():
            best[k] = max(best.get(k, 0.0), v)
    wall = min(open_loop_protocol_seconds() for _ in range(args.repeat))
    print(f"single env   fblin_gym/Duffing-v0 {best['duffing_single']:12,.0f} steps/s   "
          f"Pendulum-v1 {best['pendulum_single']:12,.0f} steps/s   "
          f"ratio {best['duffing_single'] / best['pendulum_single']:.2f} (target >= 1.0)")
    print(f"vector 1000  fblin_gym/Duffing-v0 {best['duffing_vec1000']:12,.0f} env-steps/s   "
          f"CartPole-v1 {best['cartpole_vec1000']:12,.0f} env-steps/s   "
          f"ratio {best['duffing_vec1000'] / best['cartpole_vec1000']:.2f} (target >= 1.0)")
    print(f"thesis-size open-loop protocol (10 x 5 x 40000 samples): {wall:.2f} s "
          f"(target <= 3 s)")


if __name__ == "__main__":
    main()
