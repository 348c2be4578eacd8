"""Speed of the compiled UKF + linearising MPC against filterpy's UKF.

Prints µs per step for a batch of 10 plants (per call and per plant-step) next to
filterpy's ``UnscentedKalmanFilter.predict`` + ``update`` on one plant, with the ratio
per plant-step.  Model: thesis Table B.1 (n = 2, ζ = [y², y³]); Duffing tuning.

Usage::

    python benchmarks/ukf_speed.py [--steps 20000] [--plants 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from fblin_gym.control import DUFFING_TUNING, UKF, LinearisingMPC, ukf_filter, ukf_noise
from fblin_gym.ident.model import PNLSSModel

TABLE_B1 = PNLSSModel(
    A=[[0.9992, 0.02428], [-0.02070, 0.9994]], B=[-2.468e-3, 2.916e-4],
    C=[2.467e-3, 1.854e-2], D=5.190e-7, E=[[132.6, 2.598e5], [7.221, -4.306e4]],
    exponents=(2, 3), dt=1e-3)
SIGMA = 3.8e-6
NP_MAX = 10


def best_of(fn, repeats=3):
    """Smallest wall time of ``repeats`` calls of ``fn`` [s]."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--plants", type=int, default=10)
    args = ap.parse_args()
    n_steps, n_pl = args.steps, args.plants
    rng = np.random.default_rng(0)
    m = TABLE_B1
    Q, R = ukf_noise(m.order, SIGMA, 0.05)
    u = 0.12 * rng.standard_normal((n_pl, n_steps))
    y = 1e-4 * rng.standard_normal((n_pl, n_steps))     # timing only: data content irrelevant
    ref = 1e-4 * rng.standard_normal((n_pl, NP_MAX))

    ukf = UKF(m, Q, R)
    mpc = LinearisingMPC(m, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, NP_MAX)

    def run_ukf():
        ukf.reset(np.zeros((n_pl, m.order)))
        for k in range(n_steps):
            ukf.step(u[:, k], y[:, k])

    x_hat = np.zeros((n_pl, m.order))

    def run_mpc():
        mpc.reset(n_pl)
        for k in range(n_steps):
            mpc.step(x_hat, y[:, k], ref, k % NP_MAX, u[:, k])

    def run_both():
        ukf.reset(np.zeros((n_pl, m.order)))
        mpc.reset(n_pl)
        u_prev = np.zeros(n_pl)
        for k in range(n_steps):
            xf, yf = ukf.step(u_prev, y[:, k])
            u_prev = mpc.step(xf, yf, ref, k % NP_MAX, u_prev)

    def run_record():
        ukf_filter(m, Q, R, u, y)

    n_fp = max(1, n_steps // 10)
    pts = MerweScaledSigmaPoints(m.order, alpha=1e-3, beta=2.0, kappa=0.0)

    def fx(x, dt, u):
        ym = m.C @ x + m.D * u
        return m.A @ x + m.B * u + m.E @ np.array([ym ** p for p in m.exponents])

    def hx(x, u):
        return np.array([m.C @ x + m.D * u])

    def run_filterpy():
        f = UnscentedKalmanFilter(m.order, 1, m.dt, hx, fx, pts)
        f.Q, f.R, f.P = Q.copy(), np.array([[R]]), Q.copy()
        for k in range(n_fp):
            f.predict(u=u[0, k])
            f.update(np.array([y[0, k]]), u=u[0, k])

    for fn in (run_ukf, run_mpc, run_record):      # compile / warm up
        fn()
    t_ukf = best_of(run_ukf) / n_steps * 1e6
    t_mpc = best_of(run_mpc) / n_steps * 1e6
    t_both = best_of(run_both) / n_steps * 1e6
    t_rec = best_of(run_record) / (n_steps * n_pl) * 1e6
    t_fp = best_of(run_filterpy, 2) / n_fp * 1e6

    print(f"batch of {n_pl} plants, {n_steps} steps; filterpy: 1 plant, {n_fp} steps")
    print(f"{'':34s}{'µs/call':>10s}{'µs/plant-step':>15s}{'filterpy/this':>15s}")
    rows = [("UKF.step (predict+update)", t_ukf, t_ukf / n_pl),
            ("LinearisingMPC.step", t_mpc, t_mpc / n_pl),
            ("UKF.step + MPC.step", t_both, t_both / n_pl),
            ("ukf_filter (compiled record)", t_rec * n_pl, t_rec)]
    for name, per_call, per_plant in rows:
        print(f"{name:34s}{per_call:10.2f}{per_plant:15.3f}{t_fp / per_plant:15.0f}")
    print(f"{'filterpy UKF predict+update':34s}{t_fp:10.2f}{t_fp:15.3f}{1:15.0f}")


if __name__ == "__main__":
    main()
