"""Closed-loop speed: the thesis-size MPC+UKF protocol through the vector env, vs filterpy.

Prints, measured in one run:
1. wall time of the full thesis-size protocol (10 realisations × 5 periods × 40 000
   controlled steps) with the compiled MPC+UKF agent through the native vector env
   (target <= 10 s), and the agent's µs per plant-step;
2. the same loop with filterpy's ``UnscentedKalmanFilter`` as the observer (one filter
   per plant, Python loop) on a sub-sample of steps, its µs per plant-step, and the
   extrapolated wall time and ratio.

Run: ``python benchmarks/closed_loop_speed.py [--filterpy-steps 2000]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

import fblin_gym  # noqa: F401
from baselines.mpc_ukf import DEFAULT_MODELS, MPCUKFAgent
from fblin_gym.benchmark.protocol import get_protocol
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.control import ukf_noise
from fblin_gym.envs import env_spec
from fblin_gym.ident.io import load_model

ENV = "fblin_gym/Duffing-v0"


class FilterpyObserverAgent(MPCUKFAgent):
    """MPC+UKF agent whose observer is filterpy's UKF (one per plant, Python loop)."""

    def __init__(self, model, env_id, n_envs):
        super().__init__(model, env_id, n_envs)
        Qu, Ru = ukf_noise(model.order, env_spec(env_id).noise_std, self.q_ratio)
        m = model
        self._fp = []
        for _ in range(n_envs):
            pts = MerweScaledSigmaPoints(m.order, alpha=1e-3, beta=2.0, kappa=0.0)

            def fx(x, dt, u=0.0):
                y = m.C @ x + m.D * u
                return m.A @ x + m.B * u + m.E @ np.array([y**p for p in m.exponents])

            def hx(x, u=0.0):
                return np.array([m.C @ x + m.D * u])

            f = UnscentedKalmanFilter(m.order, 1, m.dt, hx, fx, pts)
            f.Q, f.R, f.P = Qu, np.array([[Ru]]), Qu.copy()
            self._fp.append(f)
        self.ukf = None
        self._first = True

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Run filterpy predict/update per plant, then the compiled MPC law."""
        obs = np.asarray(observation)
        lay = self.lay
        y_meas, u_prev = obs[:, 0], obs[:, 1]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--filterpy-steps", type=int, default=2000)
    args = ap.parse_args()
    model = load_model(DEFAULT_MODELS[ENV])
    proto = get_protocol(ENV, "thesis")
    R = proto.n_realisations
    venv = make_vec(ENV, R)
    # warm-up (numba compilation) on a short task
    rollout(MPCUKFAgent(model, ENV, R), ENV, R, 0, options={"task": np.zeros(20)}, env=venv)
    t = time.perf_counter()
    ro = rollout(MPCUKFAgent(model, ENV, R), ENV, R, proto.seed,
                 options=proto.reset_options(), env=venv)
    wall = time.perf_counter() - t
    steps = ro.n_steps * R
    us_c = 1e6 * ro.agent_seconds / steps
    n_out = max(1, args.filterpy_steps // env_spec(ENV).np_max)
    t = time.perf_counter()
    ro_f = rollout(FilterpyObserverAgent(model, ENV, R), ENV, R, proto.seed,
                   options={"task": np.zeros(n_out)}, env=venv)
    wall_f = time.perf_counter() - t
    us_f = 1e6 * ro_f.agent_seconds / (ro_f.n_steps * R)
    print(f"compiled MPC+UKF, thesis protocol ({R} x {proto.n_periods} x 40000 steps): "
          f"{wall:.2f} s (target <= 10 s), agent {us_c:.2f} µs per plant-step")
    print(f"filterpy UKF + compiled MPC, {ro_f.n_steps} steps x {R} plants: {wall_f:.2f} s, "
          f"agent {us_f:.1f} µs per plant-step; extrapolated to the protocol "
          f"{wall_f * steps / (ro_f.n_steps * R):.0f} s")
    print(f"ratio filterpy / compiled agent time per step: {us_f / us_c:.0f}x")


if __name__ == "__main__":
    main()
