"""Per-step cost of the nonlinear MPC (CasADi RTI) against the linearising MPC.

One closed loop per agent on one sub-environment, the 0.12 N RMS multisine of the task,
timing every ``predict`` call: ``nmpc-oracle`` against ``mpc-oracle`` on
``fblin_gym/DuffingIdeal-v0`` (exact model, true state: the controllers alone), then
``nmpc`` against ``mpc-ukf`` on ``fblin_gym/Duffing-v0`` (identified model + UKF).  Horizon
``Np_max = 10``, one core.  Prints the median and 90th percentile per step, the build time
(the NMPC compiles its problem with the C compiler) and the ratios NMPC / linearising MPC;
then the two controllers' ``step`` alone, without observer and observation handling.
The agents run through ``predict`` (not the fused env loop of ``mpc-ukf``), so both pay
the same Python observation handling.

With ``--all-tasks`` it times the same pairs, on their predict path, on every task where
the nonlinear MPC has a leaderboard entry (the table "Nonlinear against linearising MPC,
per task" in docs/benchmarks.md): ``nmpc`` against ``mpc-ukf`` with the task's own default
model, ``nmpc-oracle`` against ``mpc-oracle`` on the ideal task.

Usage::

    python benchmarks/nmpc_speed.py [--steps 20000] [--all-tasks]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import fblin_gym  # noqa: F401  (registers the environments)
from fblin_gym import env_spec
from fblin_gym.control import LinearisingMPC
from fblin_gym.control.nmpc import NonlinearMPC
from fblin_gym_baselines.mpc_ukf import exact_zoh_model, make_mpc_ukf, make_oracle
from fblin_gym_baselines.nmpc import make_nmpc, make_nmpc_oracle


def per_step(make, env_id, n_steps):
    """Build time [s] and per-``predict`` times [s] of one closed loop."""
    spec = env_spec(env_id)
    env = gym.make(env_id)
    t0 = time.perf_counter()
    agent = make(spec, 1)
    build = time.perf_counter() - t0
    obs, _ = env.reset(seed=0)
    start = np.ones(1, dtype=bool)
    times = np.empty(n_steps)
    for k in range(n_steps):
        t0 = time.perf_counter()
        a, _ = agent.predict(obs[None], episode_start=start)
        times[k] = time.perf_counter() - t0
        start = np.zeros(1, dtype=bool)
        obs, _, term, trunc, _ = env.step(a[0])
        if term or trunc:
            raise RuntimeError(f"{env_id}: episode ended at step {k}")
    env.close()
    return build, times[n_steps // 10:]  # skip the first 10 % (warm-up)


def law_only(n_steps):
    """Median time [s] of one controller step alone, NMPC and linearising MPC, same data."""
    spec = env_spec("fblin_gym/DuffingIdeal-v0")
    m = exact_zoh_model(spec)
    t = spec.tuning
    nm = NonlinearMPC(m, t.Q, t.R_delta, spec.np_max, spec.u_max)
    lm = LinearisingMPC(m, t.Q, t.R_delta, spec.np_max)
    rng = np.random.default_rng(0)
    x = 1e-4 * rng.standard_normal((n_steps, 1, m.order))
    ref = 1e-4 * rng.standard_normal((n_steps, 1, spec.np_max))
    u = 0.1 * rng.standard_normal((n_steps, 1))
    out = {}
    for name, ctl, call in (
            ("NonlinearMPC.step", nm, lambda k: nm.step(x[k], ref[k], k % 10, u[k])),
            ("LinearisingMPC.step", lm, lambda k: lm.step(x[k], x[k, :, 0], ref[k], k % 10,
                                                          u[k]))):
        ctl.reset(1)
        times = np.empty(n_steps)
        for k in range(n_steps):
            t0 = time.perf_counter()
            call(k)
            times[k] = time.perf_counter() - t0
        out[name] = np.median(times[n_steps // 10:])
    return out


ALL_TASKS = ("Duffing-v0", "Beam-v0", "DuffingPerturbed-v0", "BeamPerturbed-v0",
             "DuffingStrong-v0", "DuffingWide-v0", "DuffingLowNoise-v0", "BeamWide-v0",
             "DuffingHysteretic-v0", "DuffingDeadzone-v0", "BeamDelay-v0")
"""Tasks with an ``nmpc`` leaderboard entry besides the ideal Duffing."""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--all-tasks", action="store_true",
                    help="every task with an nmpc entry, not only the two Duffing tasks")
    args = ap.parse_args()
    pairs = [("fblin_gym/DuffingIdeal-v0", ("nmpc-oracle", make_nmpc_oracle),
              ("mpc-oracle", make_oracle)),
             ("fblin_gym/Duffing-v0", ("nmpc", make_nmpc), ("mpc-ukf", make_mpc_ukf))]
    if args.all_tasks:
        pairs += [(f"fblin_gym/{t}", ("nmpc", make_nmpc), ("mpc-ukf", make_mpc_ukf))
                  for t in ALL_TASKS[1:]]
    for env_id, *agents in pairs:
        med = {}
        for name, make in agents:
            build, t = per_step(make, env_id, args.steps)
            med[name] = np.median(t)
            print(f"{env_id:28s} {name:12s} median {1e6 * med[name]:8.1f} µs/step   "
                  f"p90 {1e6 * np.percentile(t, 90):8.1f} µs   build {build:5.2f} s")
        (a, _), (b, _) = agents
        print(f"{'':28s} ratio {a} / {b}: {med[a] / med[b]:.1f}x   "
              f"(target: NMPC median <= 500 µs: {'met' if med[a] <= 5e-4 else 'NOT met'})")
    law = law_only(args.steps)
    print("controller alone (exact ZOH model, random states and previews): " + ",  ".join(
        f"{k} {1e6 * v:.1f} µs" for k, v in law.items()) +
        f",  ratio {law['NonlinearMPC.step'] / law['LinearisingMPC.step']:.1f}x")


if __name__ == "__main__":
    main()
