"""The identification protocol of thesis 2.2.3 / 3.2.1 run through an environment.

Data are collected in open loop through the native vector environment: each
sub-environment replays one realisation of a full random-phase multisine as the plant
input (:class:`~fblin_gym.benchmark.agents.ReplayAgent`); the measured output is the
environment's noisy measurement.  The pure chain :func:`fblin_gym.ident.identify`
turns the data into a PNLSS model.

======================  ===================================  ==================================
                        ``fblin_gym/Duffing-v0`` (3.2.1)     ``fblin_gym/Beam-v0`` (4.1)
======================  ===================================  ==================================
realisations × periods  20 × 5 (one kept for validation)     10 × 5 (one kept for validation)
input                   full multisine, every line ≤ 50 Hz   full multisine, every line ≤ 51.2 Hz
RMS, samples/period     0.12 N, 40 000 at 1 kHz              0.015 V, 8192 at 512 Hz
model                   n = 2, ζ = [y², y³]                  n = 4, ζ = [y³]
thesis figures          BLA 59.2 % → PNLSS 6.64 %            BLA 57.4 % → PNLSS 7.34 %
======================  ===================================  ==================================
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from ..envs.registration import ENVS
from ..signals import full_lines, multisine
from .agents import ReplayAgent
from .rollout import make_vec, rollout

__all__ = ["THESIS_IDENT", "IdentProtocol", "collect", "ident_protocol", "run_identify"]


@dataclass(frozen=True)
class IdentProtocol:
    """Identification experiment and model structure."""

    n_realisations: int
    n_periods: int
    n_points: int
    rms: float
    f_max: float
    order: int
    exponents: tuple[int, ...]
    n_transient: int = 1
    seed: int = 0
    name: str = "thesis"


THESIS_IDENT = {
    "duffing": IdentProtocol(20, 5, 40000, 0.12, 50.0, 2, (2, 3)),
    "beam": IdentProtocol(10, 5, 8192, 0.015, 51.2, 4, (3,)),
}
# Thesis figures (validation error std(y − ŷ)/std(y) in %).
THESIS_ERRORS = {"duffing": {"bla": 59.2, "pnlss": 6.64}, "beam": {"bla": 57.4, "pnlss": 7.34}}


def ident_protocol(env_id: str, quick: bool = False, seed: int = 0) -> IdentProtocol:
    """The thesis protocol for ``env_id`` (or a reduced ``quick`` one for tests)."""
    if env_id not in ENVS:
        raise ValueError(f"unknown environment id {env_id!r}; registered: {sorted(ENVS)}")
    fam = "beam" if "Beam" in env_id else "duffing"
    p = THESIS_IDENT[fam]
    if quick:
        p = IdentProtocol(4, 3, p.n_points // 8 if fam == "duffing" else p.n_points // 4,
                          p.rms, p.f_max, p.order, p.exponents, name="quick")
    import dataclasses

    return dataclasses.replace(p, seed=seed)


def collect(env_id: str, proto: IdentProtocol, progress: bool = False):
    """Run the open-loop experiment; returns ``(u, y, lines, fs)``, u/y of shape (R, P, N)."""
    venv = make_vec(env_id, proto.n_realisations)
    spec = venv.unwrapped.spec_
    fs = 1.0 / spec.dt
    N = proto.n_points
    if (proto.n_periods * N) % spec.np_max:
        raise ValueError(f"n_periods × n_points must be a multiple of {spec.np_max} for "
                         f"{env_id} (the episode is a whole number of outer samples)")
    lines = full_lines(N, fs, f_max=proto.f_max)
    rng = np.random.default_rng(proto.seed)
    u_period = multisine(lines, proto.rms, rng, n_realisations=proto.n_realisations)
    u = np.tile(u_period, (1, proto.n_periods))
    # the task v is irrelevant here (open loop: the replayed input is the plant input);
    # its length sets the episode length
    task = np.zeros(proto.n_periods * N // spec.np_max)
    ro = rollout(ReplayAgent(u), env_id, proto.n_realisations, proto.seed,
                 options={"task": task}, env=venv, progress=progress)
    venv.close()
    if ro.n_clipped.any():
        raise ValueError(f"the identification input was clipped at ±{spec.u_max}")
    R, P = proto.n_realisations, proto.n_periods
    return (u.reshape(R, P, N), ro.y_meas_aligned().reshape(R, P, N), lines, fs)


def _validation_error_pct(model, u_val, y_val) -> float:
    from ..ident.pnlss import simulate

    y_hat = simulate(model, u_val.reshape(1, -1))[0]
    N = u_val.shape[-1]
    y = y_val.reshape(-1)[-N:]
    return float(100 * np.std(y - y_hat[-N:]) / np.std(y))


def run_identify(args) -> int:
    """``fblin-gym identify``: collect, identify, save the model, print and plot."""
    from pathlib import Path

    from ..ident import identify
    from ..ident.io import save_model
    from ..ident.thesis_models import table_b1_model
    from .results import provenance

    env_id = args.env_id
    proto = ident_protocol(env_id, quick=args.quick, seed=args.seed)
    fam = "beam" if "Beam" in env_id else "duffing"
    t0 = time.perf_counter()
    print(f"collecting {proto.n_realisations} × {proto.n_periods} periods × "
          f"{proto.n_points} samples through {env_id} …", flush=True)
    u, y, lines, fs = collect(env_id, proto, progress=not args.no_progress)
    t_collect = time.perf_counter() - t0
    R = proto.n_realisations
    meta = {"env_id": env_id, "protocol": asdict(proto), "seed": proto.seed,
            "validation_realisation": R - 1, "provenance": provenance()}
    model, rep = identify(u[: R - 1], y[: R - 1], u[R - 1], y[R - 1], fs, lines.excited,
                          proto.order, proto.exponents, n_transient=proto.n_transient,
                          progress=None if args.no_progress else True, meta=meta)
    thesis = THESIS_ERRORS[fam]
    rows = [("parametric BLA", rep["err_bla_pct"], thesis["bla"]),
            ("PNLSS (this fit)", rep["err_nl_pct"], thesis["pnlss"])]
    b1 = None
    if fam == "duffing":
        b1 = _validation_error_pct(table_b1_model(), u[R - 1], y[R - 1])
        rows.append(("thesis Table B.1 model, same data", b1, None))
    stats = {"validation_error_pct": {"bla": rep["err_bla_pct"], "pnlss": rep["err_nl_pct"],
                                      "table_b1": b1},
             "thesis_validation_error_pct": thesis,
             "resonance_hz": rep["resonance"], "timing_s": {**rep["timing"],
                                                            "collect": t_collect}}
    model = model.replace(meta={**model.meta, "report": stats})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, out)
    print(f"\nvalidation error std(y − ŷ)/std(y), last period of realisation {R - 1}:")
    print(f"  {'model':36s} {'ours':>9s} {'thesis':>9s}")
    for name, ours, th in rows:
        print(f"  {name:36s} {ours:8.2f}% {'' if th is None else f'{th:8.2f}%':>9s}")
    res = rep["resonance"]
    print(f"resonance: BLA peak {res['f_bla_peak']:.4f} Hz (9-line smoothed "
          f"{res['f_bla_peak_smooth']:.4f} Hz), parametric BLA modes "
          f"{', '.join(f'{f:.4f}' for f in np.atleast_1d(res['f_modes']))} Hz")
    print(f"time: collect {t_collect:.1f} s, "
          + ", ".join(f"{k} {v:.2f} s" for k, v in rep["timing"].items()))
    plot_dir = Path(args.plots) if args.plots else out.parent
    from ..viz import save_figure
    from ..viz.identification import plot_bla, plot_validation

    stem = out.stem
    save_figure(plot_bla(rep, title=f"{env_id}: BLA (Figure 3.8 style)"),
                       plot_dir / f"{stem}_bla.png")
    save_figure(plot_validation(rep, fs, title=f"{env_id}: validation (Figure 3.9 "
                                                      "style)"),
                       plot_dir / f"{stem}_validation.png")
    print(f"model: {out}\nplots: {plot_dir}/{stem}_bla.png, {stem}_validation.png")
    return 0
