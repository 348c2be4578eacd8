"""SB3 training throughput: ``DummyVecEnv`` of single envs against the native adapter.

Trains PPO and SAC (stable-baselines3, one torch thread) for a fixed number of
environment steps over both vector environments of ``baselines.rl.train_env.make_train_env``
— ``vec_env="dummy"`` (SB3's ``DummyVecEnv`` of ``gym.make`` envs, each under the action
wrapper, the observer wrapper and ``Monitor``) and ``vec_env="native"``
(``baselines/rl/vec_env.py``: one compiled call, one base-law call and one observer call
per batch step) — and prints steps/s for each and their ratio, measured in the same run.
Validation and the final evaluation are off: only ``learn`` is timed.  The first lines
time ``VecEnv.step`` alone (random actions), the part of training the adapter speeds up.

Two configurations per algorithm:

* ``residual-v``: the original RL configuration (u = v + scale·a, raw observation);
* ``residual-mpc-ukf+ukf``: residual on the ``mpc-ukf`` base law with the UKF observer's
  features in the observation (the configuration of the new entries).

Usage::

    python benchmarks/rl_throughput.py [--env fblin_gym/Duffing-v0] [--ppo-steps 65536]
        [--sac-steps 8192] [--repeat 1]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from fblin_gym_baselines.rl import train_ppo, train_sac
from fblin_gym_baselines.rl.config import parse_args, train_seed
from fblin_gym_baselines.rl.train_env import make_train_env
from fblin_gym_baselines.rl.training import zero_init_policy

SETUPS = {"residual-v": [], "residual-mpc-ukf+ukf": ["--base-agent", "mpc-ukf",
                                                      "--observer", "ukf"]}


def steps_per_second(mod, algo: str, argv: list[str], repeat: int) -> float:
    """Best steps/s of ``repeat`` ``learn`` calls (env build excluded)."""
    best = 0.0
    for _ in range(repeat):
        args = parse_args(mod.Args, argv)
        venv = make_train_env(args)
        model = mod.build(args)(venv)
        if args.zero_init:
            zero_init_policy(model, algo, getattr(args, "log_std_init", None))
        venv.seed(train_seed(args))
        t0 = time.perf_counter()
        model.learn(total_timesteps=args.total_timesteps)
        dt = time.perf_counter() - t0
        best = max(best, model.num_timesteps / dt)
        venv.close()
    return best


def env_steps_per_second(argv: list[str], steps: int) -> float:
    """steps/s of ``VecEnv.step`` alone (random actions, under VecNormalize), no learning."""
    args = parse_args(train_ppo.Args, argv)
    venv = make_train_env(args)
    venv.reset()
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, args.n_envs, 1)).astype(np.float32)
    t0 = time.perf_counter()
    for a in acts:
        venv.step(a)
    dt = time.perf_counter() - t0
    venv.close()
    return steps * args.n_envs / dt


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="fblin_gym/Duffing-v0")
    ap.add_argument("--ppo-steps", type=int, default=65_536)
    ap.add_argument("--sac-steps", type=int, default=8_192)
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{a.env}, torch threads 1, load average {os.getloadavg()[0]:.2f} at start")
    algos = {
        "ppo": (train_ppo, ["--n-envs", "8", "--n-steps", "512", "--batch-size", "256",
                            "--n-epochs", "10", "--total-timesteps", str(a.ppo_steps)],
                "8 envs, n_steps 512, batch 256, 10 epochs"),
        "sac": (train_sac, ["--n-envs", "8", "--train-freq", "1", "--gradient-steps", "2",
                            "--batch-size", "256", "--learning-starts", "1000",
                            "--total-timesteps", str(a.sac_steps)],
                "8 envs, 2 gradient steps per 8 env steps, batch 256"),
    }
    for setup, sargv in SETUPS.items():
        res = {}
        for vec in ("dummy", "native"):
            argv = ["--env-id", a.env, "--n-points", "1000", "--n-envs", "8",
                    "--vec-env", vec, *sargv]
            res[vec] = env_steps_per_second(argv, 4000)
        print(f"env  {setup:22s} (VecEnv.step only, 8 envs, random actions): DummyVecEnv "
              f"{res['dummy']:8,.0f} steps/s   native adapter {res['native']:8,.0f} "
              f"steps/s   ratio {res['native'] / res['dummy']:.2f}", flush=True)
    for algo, (mod, extra, what) in algos.items():
        for setup, sargv in SETUPS.items():
            res = {}
            for vec in ("dummy", "native"):
                argv = ["--env-id", a.env, "--n-points", "1000", "--net-arch", "64,64",
                        "--eval-freq", "0", "--final-eval", "false", "--progress", "false",
                        "--vec-env", vec, *extra, *sargv]
                res[vec] = steps_per_second(mod, algo, argv, a.repeat)
            print(f"{algo.upper():3s} {setup:22s} ({what}): DummyVecEnv "
                  f"{res['dummy']:8,.0f} steps/s   native adapter {res['native']:8,.0f} "
                  f"steps/s   ratio {res['native'] / res['dummy']:.2f}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
