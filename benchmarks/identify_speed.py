"""Time the identification chain on the thesis' Duffing protocol (section 3.2.1) and score it.

Generates the protocol data with the RK4 plant simulator (seeded): 20 realisations × 5
periods of a full random-phase multisine (every line up to 50 Hz), RMS 0.12 N, 40 000 samples
per period at 1 kHz, white Gaussian output noise σ = 3.8e-6 m (input noiseless).  Realisation
20 is kept for validation, the first period is dropped.  Runs :func:`fblin_gym.ident.identify`
(order 2, ζ = [y², y³]) and prints the time per stage and the validation errors beside the
thesis' figures, Table B.1 and the exact-ZOH discretisation of the true physics on the same
data, plus a stability check at 0.22 N RMS.

Usage::

    python benchmarks/identify_speed.py [--seed 0] [--realisations 20] [--points 40000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fblin_gym.ident import identify, simulate, table_b1_model
from fblin_gym.ident.model import PNLSSModel
from fblin_gym.signals import full_lines, multisine
from fblin_gym.systems import duffing, zoh, zoh_input_matrix
from fblin_gym.systems import simulate as plant_simulate

FS = 1000.0
SIGMA = 3.8e-6


def protocol_data(rng, R, P, N, rms=0.12):
    lines = full_lines(N, FS, f_max=50.0)
    u1 = multisine(lines, rms, rng, n_realisations=R)
    u = np.tile(u1[:, None, :], (1, P, 1))
    y_clean = plant_simulate(duffing(), u.reshape(R, P * N), dt=1 / FS).reshape(R, P, N)
    y = y_clean + SIGMA * rng.standard_normal(y_clean.shape)
    return lines, u, y, y_clean


def val_error(model, u_val, y_ref):
    N = y_ref.shape[-1]
    yh = simulate(model, u_val.reshape(-1))[-N:]
    return 100 * np.std(y_ref - yh) / np.std(y_ref)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--realisations", type=int, default=20)
    ap.add_argument("--periods", type=int, default=5)
    ap.add_argument("--points", type=int, default=40000)
    ap.add_argument("--progress", action="store_true", help="tqdm bar over the LM iterations")
    args = ap.parse_args()
    R, P, N = args.realisations, args.periods, args.points
    rng = np.random.default_rng(args.seed)

    t0 = time.perf_counter()
    lines, u, y, y_clean = protocol_data(rng, R, P, N)
    t_data = time.perf_counter() - t0
    print(f"data: {R} x {P} x {N} samples generated in {t_data:.1f} s "
          f"(std y = {np.std(y[:, 1:]):.3e} m)")

    model, rep = identify(u[:-1], y[:-1], FS, (2, 3), 2, u_val=u[-1], y_val=y[-1],
                          excited=lines.excited, n_transient=1,
                          progress=True if args.progress else None)
    print("\nstage timing [s]")
    for k, v in rep["timing"].items():
        print(f"  {k:<11} {v:8.2f}")

    sys = duffing()
    Ad, Bd = zoh(sys.A, sys.B, 1 / FS)
    truth = PNLSSModel(Ad, Bd, sys.C, 0.0, zoh_input_matrix(sys.A, sys.E, 1 / FS), (2, 3),
                       1 / FS)
    b1 = table_b1_model()
    y_meas, y_true = y[-1, -1], y_clean[-1, -1]
    print("\nvalidation error std(y - ŷ)/std(y) [%], last period of the validation realisation")
    print(f"  {'model':<28} {'measured y':>10} {'noise-free y':>13} {'thesis':>7}")
    rows = [("parametric BLA", rep["linear_model"], "59.2"), ("PNLSS (this fit)", model, "6.64"),
            ("thesis Table B.1", b1, "-"), ("exact ZOH of true physics", truth, "-")]
    for name, m, th in rows:
        print(f"  {name:<28} {val_error(m, u[-1], y_meas):10.2f} "
              f"{val_error(m, u[-1], y_true):13.2f} {th:>7}")
    print(f"  (noise floor: {100 * SIGMA / np.std(y_meas):.2f} %)")

    res = rep["resonance"]
    dev = 100 * (res["f_param_peak"] / res["f_bla_peak"] - 1)
    dev_s = 100 * (res["f_param_peak"] / res["f_bla_peak_smooth"] - 1)
    print(f"\nresonance: parametric BLA peak {res['f_param_peak']:.3f} Hz "
          f"(mode {res['f_modes'][0]:.3f} Hz); nonparametric BLA peak line "
          f"{res['f_bla_peak']:.3f} Hz ({dev:+.2f} %), 9-line smoothed "
          f"{res['f_bla_peak_smooth']:.3f} Hz ({dev_s:+.2f} %)")
    print(f"linear: order {rep['linear']['order']}, r = {rep['linear']['r']}, "
          f"V_L = {rep['linear']['cost']:.4f}; nonlinear: cost {rep['pnlss']['cost0']:.4f} -> "
          f"{rep['pnlss']['cost']:.4f} in {rep['pnlss']['njev']} LM iterations")

    lines2 = full_lines(N, FS, f_max=50.0)
    u22 = np.tile(multisine(lines2, 0.22, rng), 3)
    try:
        y22 = simulate(model, u22, ylim=1.0)
        y22_true = plant_simulate(duffing(), u22, dt=1 / FS)
        e22 = 100 * np.std(y22[-N:] - y22_true[-N:]) / np.std(y22_true[-N:])
        print(f"0.22 N RMS multisine: stable, max |y| = {np.max(np.abs(y22)):.2e} m, "
              f"error vs plant {e22:.2f} %")
    except FloatingPointError:
        print("0.22 N RMS multisine: the identified model BLOWS UP")
    print(f"\ntotal identify time {rep['timing']['total']:.1f} s "
          f"(budget 120 s; data generation excluded)")
    quick()


def quick():
    """``fblin-gym identify fblin_gym/Duffing-v0 --quick``: compute time and fresh error."""
    from fblin_gym.benchmark.identification import identify_task

    identify_task("fblin_gym/Duffing-v0", quick=True)  # compiled kernels in place
    t0 = time.perf_counter()
    model, rep, spec = identify_task("fblin_gym/Duffing-v0", quick=True)
    wall = time.perf_counter() - t0
    N = 10000
    lines = full_lines(N, FS, f_max=50.0)
    u = np.tile(multisine(lines, 0.12, np.random.default_rng(7)), 4)
    y = plant_simulate(spec.plant, u, dt=1 / FS)
    err = 100 * np.std(y[-N:] - simulate(model, u)[-N:]) / np.std(y[-N:])
    t = rep["timing"]
    print(f"quick identification (6 x 3 x 10000 through Duffing-v0): {wall:.2f} s "
          f"(collect {t['collect']:.2f} s, fit {t['pnlss']:.2f} s; target <= 3 s); "
          f"validation error {rep['err_nl_pct']:.2f} % (held-out realisation), "
          f"{err:.2f} % against a fresh noiseless multisine (target <= 3 %)")


if __name__ == "__main__":
    main()
