"""Closed-loop speed: the thesis-size MPC+UKF protocol, against open loop and filterpy.

Prints, measured in one run (the machine should be idle; ratios are what to compare):

1. the thesis-size protocol (``evaluate``: 10 realisations × 5 periods × 40 000 agent steps,
   open loop on the same seeds, the sine test) for open loop and for MPC+UKF, and their
   ratio (target: MPC+UKF ≤ 1.5 × open loop);
2. the MPC+UKF rollout alone, compiled together with the environment (the default) and
   through Python ``predict`` calls, with the ratio (the two give identical records);
3. the agent's time per plant-step with filterpy's ``UnscentedKalmanFilter`` as the
   observer (one filter per plant, Python loop) on a sub-sample of steps, and the ratio;
4. with ``--cold``: the main job (``fblin-gym evaluate fblin_gym/Duffing-v0``) in a fresh
   process on an empty numba cache, with the cache warmed by ``fblin-gym compile`` first,
   and warm (target: cold after compile ≤ 1.5 × warm).  This deletes the numba cache of the
   package.

Run: ``python benchmarks/closed_loop_speed.py [--filterpy-steps 2000] [--cold]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

import fblin_gym
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.benchmark.warmup import warm_up
from fblin_gym.control import ukf_noise
from fblin_gym_baselines.mpc_ukf import MPCUKFAgent, load_model_arg

ENV = "fblin_gym/Duffing-v0"
ROOT = Path(__file__).resolve().parents[1]


class FilterpyObserverAgent(MPCUKFAgent):
    """MPC+UKF agent whose observer is filterpy's UKF (one per plant, Python loop)."""

    def __init__(self, model, spec, n_envs):
        super().__init__(model, spec, n_envs)
        Qu, Ru = ukf_noise(model.order, spec.noise_std, self.q_ratio)
        m = model
        self._fp = []
        for _ in range(n_envs):
            pts = MerweScaledSigmaPoints(m.order, alpha=1e-3, beta=2.0, kappa=0.0)

            def fx(x, dt, u=0.0):
                y = m.C @ x + m.D * u
                return m.A @ x + m.B * u + m.E @ m.zeta(y)

            def hx(x, u=0.0):
                return np.array([m.C @ x + m.D * u])

            f = UnscentedKalmanFilter(m.order, 1, m.dt, hx, fx, pts)
            f.Q, f.R, f.P = Qu, np.array([[Ru]]), Qu.copy()
            self._fp.append(f)
        self.ukf = None
        self._first = True

    def closed_loop_state(self):
        """Not compiled: filterpy runs in Python."""
        return None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Run filterpy predict/update per plant, then the compiled MPC law."""
        obs = np.asarray(observation)
        lay = self.lay
        y_meas, u_prev = obs[:, lay["y_meas"].start], obs[:, lay["u_prev"].start]
        x_hat = np.empty((self.n_envs, self.model.order))
        for r, f in enumerate(self._fp):
            if not self._first:
                f.predict(u=u_prev[r])
            f.update(np.array([y_meas[r]]), u=u_prev[r])
            x_hat[r] = f.x
        self._first = False
        y_hat = x_hat @ self.model.C + self.model.D * u_prev
        i = obs[:, lay["i"].start].astype(np.int64)
        u = self.mpc.step(x_hat, y_hat, np.ascontiguousarray(obs[:, lay["y_ref_preview"]]), i,
                          np.ascontiguousarray(u_prev))
        return u[:, None], state


def _protocol_seconds(agent: str) -> float:
    t = time.perf_counter()
    evaluate(lambda s, n: make_agent(agent, s, n), ENV, "thesis")
    return time.perf_counter() - t


def _cold(out: Path) -> None:
    def run(*cmd):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t

    def clear():
        for p in Path(fblin_gym.__file__).parent.rglob("*.nb[ic]"):
            p.unlink()

    job = ["fblin-gym", "evaluate", ENV, "--no-progress", "--force", "--out", str(out)]
    clear()
    cold_raw = run(*job)
    clear()
    compile_s = run("fblin-gym", "compile", "--no-progress")
    cold_after = run(*job)
    warm = run(*job)
    print(f"main job, empty cache: {cold_raw:.1f} s; fblin-gym compile: {compile_s:.1f} s; "
          f"main job after it: {cold_after:.1f} s; warm: {warm:.1f} s")
    print(f"ratio cold (after compile) / warm: {cold_after / warm:.2f} (target <= 1.5); "
          f"without compile: {cold_raw / warm:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--filterpy-steps", type=int, default=2000)
    ap.add_argument("--cold", action="store_true",
                    help="also time the main job on an empty numba cache (deletes the cache)")
    args = ap.parse_args()
    spec = fblin_gym.env_spec(ENV)
    model = load_model_arg(None, spec)
    proto = spec.protocol("thesis")
    R = proto.n_realisations
    warm_up(lambda s, n: make_agent("mpc-ukf", s, n), spec, notice=False)
    ol = _protocol_seconds("open-loop")
    mpc = _protocol_seconds("mpc-ukf")
    print(f"thesis protocol ({R} x {proto.n_periods} x 40000 steps, open loop on the same "
          f"seeds, sine test): open loop {ol:.2f} s, MPC+UKF {mpc:.2f} s, ratio "
          f"{mpc / ol:.2f} (target <= 1.5)")
    venv = make_vec(spec, R)
    walls = {}
    for fused in (True, False):
        t = time.perf_counter()
        ro = rollout(MPCUKFAgent(model, spec, R), venv, seed=proto.seed,
                     options=proto.reset_options(), use_fused=fused)
        walls[fused] = time.perf_counter() - t
    steps = ro.n_steps * R
    us_py = 1e6 * ro.agent_seconds / steps
    print(f"MPC+UKF rollout: compiled with the env {walls[True]:.2f} s, through predict "
          f"{walls[False]:.2f} s (agent {us_py:.2f} µs per plant-step); ratio "
          f"{walls[False] / walls[True]:.1f}x")
    n_out = max(1, args.filterpy_steps // spec.np_max)
    ro_f = rollout(FilterpyObserverAgent(model, spec, R), venv, seed=proto.seed,
                   options={"task": np.zeros(n_out)})
    us_f = 1e6 * ro_f.agent_seconds / (ro_f.n_steps * R)
    print(f"filterpy UKF + compiled MPC, {ro_f.n_steps} steps x {R} plants: agent "
          f"{us_f:.1f} µs per plant-step; extrapolated to the protocol's rollout "
          f"{us_f * steps / 1e6:.0f} s; ratio filterpy / compiled (predict path) "
          f"{us_f / us_py:.0f}x")
    venv.close()
    if args.cold:
        with tempfile.TemporaryDirectory() as d:
            _cold(Path(d) / "run")


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    sys.exit(main())
