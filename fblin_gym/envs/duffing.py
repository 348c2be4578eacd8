"""Duffing oscillator tasks (thesis chapter 3).

Plant (Table 3.1, :func:`fblin_gym.systems.duffing`): ``m ÿ + c ẏ + k y + kq y² + kc y³ = u``
with m = 1 kg, c = 1 N s/m, k = 500 N/m, kq = 5e4 N/m², kc = 1e8 N/m³; input force u [N],
output displacement y [m].  Every parameter is a ``gym.make`` keyword
(``gym.make("fblin_gym/Duffing-v0", kc=3e8, kq=0.0)``).

====================================  ========================================================
``fblin_gym/Duffing-v0``              realistic (thesis 3.2): only the noisy displacement is
                                      measured, white Gaussian noise σ = 3.8e-6 m (≈ 40 dB SNR)
``fblin_gym/DuffingIdeal-v0``         no noise; the true state [y, ẏ] is observed (thesis 3.1)
``fblin_gym/DuffingFeedthrough-v0``   Ideal with direct feedthrough D = 2e-4 m/N
                                      (thesis 3.1.2); the target excludes D
``fblin_gym/DuffingPerturbed-v0``     Duffing-v0 whose plant is drawn at every reset: kc, kq
                                      ±20 %, k, c ±10 % (uniform); agents see the nominal
                                      plant; the target is the drawn plant's linear part
``fblin_gym/DuffingStrong-v0``        frontier: Duffing-v0 driven at 0.4 N RMS (the cubic
                                      force rivals the linear spring)
``fblin_gym/DuffingWide-v0``          frontier: scored over (0, 50] Hz, sensor σ = 3.8e-9 m
``fblin_gym/DuffingLowNoise-v0``      frontier: Duffing-v0 with a sensor σ = 3.8e-9 m
====================================  ========================================================

Rates: agent 1000 Hz, outer input held for 10 samples (100 Hz).  Action: plant input
u [N] in [-20, 20] (clipped beyond, counted in ``info``).  Reward
``-((y - y_ref)/1e-4 m)²``.  Safe range ``|y| ≤ 0.02 m``.  Default task: odd random-phase
multisine, 4000 points per period at 100 Hz (f_res = 0.025 Hz), RMS 0.12 N, all odd lines
up to 50 Hz, one of every 4 rejected; one period per episode (``n_periods=`` to change).

Protocols: thesis — 10 realisations × 5 periods (first dropped), scored over (0, 14] Hz, and
a 10 s, 0.5 N, 2 Hz sine test; quick — 3 × 3 periods of 1000 points, a 4 s sine.
Identification: 20 realisations × 5 periods of 40 000 samples of a full multisine, 0.12 N
RMS, every line up to 50 Hz (thesis 3.2.1); quick — 6 × 3 periods of 10 000 samples; model
order and basis from the plant (n = 2, ζ = [y², y³]).  Baseline tuning (Table 3.2):
Q = 1e12, R_Δ = 1, Q_UKF = 0.05·R_UKF·I.

Frontier track (``track="frontier"``; why each is hard: docs/protocol.md, "The frontier
track"): tasks on which the reference baseline is not on the noise floor, each with its own
identified default model.

Version history: v0 — initial release.
"""

from __future__ import annotations

from .._thesis import DUFFING_TUNING
from ..systems.family import DUFFING_FAMILY
from .spec import (
    BaselineTuning,
    IdentProtocol,
    Perturbation,
    Protocol,
    RobustnessProtocol,
    TaskSpec,
)
from .tasks import TaskDefaults

__all__ = ["DUFFING", "DUFFING_FEEDTHROUGH", "DUFFING_IDEAL", "DUFFING_LOW_NOISE",
           "DUFFING_PERTURBED", "DUFFING_STRONG", "DUFFING_TASK", "DUFFING_WIDE"]

DUFFING_TASK = TaskDefaults(fs_outer=100.0, n_points=4000, rms=0.12, f_max=None, n_f=4,
                            n_periods=1, lines_seed=0, sine_amplitude=0.5, sine_frequency=2.0)

PROTOCOLS = {
    "thesis": Protocol("thesis", n_realisations=10, n_periods=5, band=(0.0, 14.0)),
    "quick": Protocol("quick", n_realisations=3, n_periods=3, band=(0.0, 14.0), n_points=1000,
                      sine_seconds=4.0, sine_transient_seconds=2.0),
}
IDENT = {
    "thesis": IdentProtocol(20, 5, 40000, 0.12, f_max=50.0),
    # 5 estimation realisations + 1 for validation, 10 s periods (5 time constants of the
    # rigid mode, so one dropped period leaves the data steady): 1.5 % validation error
    # against a fresh noiseless multisine in about 1.5 s (4 s periods gave 12-30 %)
    "quick": IdentProtocol(6, 3, 10000, 0.12, f_max=50.0, name="quick"),
}
TUNING = BaselineTuning(**DUFFING_TUNING)
REFERENCE = {"ident_bla_pct": 59.2, "ident_pnlss_pct": 6.64, "ident_model": "table_b1"}
"""Thesis figures the identification is compared with (validation error, %), and the
thesis model (Table B.1) re-scored on the same data."""

DUFFING = TaskSpec(
    plant=None, dt=1e-3, np_max=10, noise_std=3.8e-6, ideal=False, u_max=20.0,
    y_max=0.02, y_scale=1e-4, task=DUFFING_TASK, env_id="fblin_gym/Duffing-v0",
    family=DUFFING_FAMILY, protocols=PROTOCOLS,
    ident=IDENT, tuning=TUNING, default_model="data/models/duffing_pnlss.json",
    tags={"benchmark", "realistic", "duffing"}, reference=REFERENCE,
    description="Duffing oscillator, noisy displacement only (thesis 3.2)")
DUFFING_IDEAL = DUFFING.replace(
    noise_std=0.0, ideal=True, env_id="fblin_gym/DuffingIdeal-v0",
    tags={"benchmark", "ideal", "duffing"},
    description="Duffing oscillator, noiseless, true state observed (thesis 3.1)")
DUFFING_FEEDTHROUGH = DUFFING_IDEAL.replace(
    plant=None, plant_params={"D": 2e-4},
    env_id="fblin_gym/DuffingFeedthrough-v0", default_model=None,
    tags={"ideal", "duffing", "feedthrough"},
    description="Ideal Duffing with direct feedthrough D = 2e-4 m/N (thesis 3.1.2)")

PERTURBATION = Perturbation({"kc": (0.8, 1.2), "kq": (0.8, 1.2), "k": (0.9, 1.1),
                             "c": (0.9, 1.1)})
"""Robustness track: kc, kq ±20 %, k, c ±10 %, uniform, drawn at every reset."""

DUFFING_PERTURBED = DUFFING.replace(
    env_id="fblin_gym/DuffingPerturbed-v0", perturbation=PERTURBATION,
    robustness=RobustnessProtocol(base="thesis", n_random=8, seed=2024,
                                  corners=({"kc": 0.8}, {"kc": 1.2})),
    track="robustness", tags={"robustness", "realistic", "duffing", "perturbed"},
    description="Duffing-v0 with kc, kq ±20 % and k, c ±10 % drawn at every reset")

# -- frontier track: variants the reference baseline has not solved -----------------------

STRONG_RMS = 0.4
"""DuffingStrong-v0 multisine RMS [N]: 3.3× the default and 1.8× the thesis' largest level
(0.22 N); the linear target then reaches ≈ 1.2 mm RMS, ≈ 4 mm peak, where the cubic force
kc·y² rivals and exceeds the linear spring (see the module's frontier notes)."""

LOW_NOISE = 3.8e-9
"""Sensor noise of DuffingLowNoise-v0 and DuffingWide-v0 [m]: 1000× below Duffing-v0's (at
100× below, mpc-ukf-robust came within 7.2 dB (LowNoise) and 2.9 dB (Wide) of the noise
floor: solved)."""


def _frontier(name: str, protocols: dict, description: str, **changes):
    return DUFFING.replace(
        env_id=f"fblin_gym/{name}", protocols=protocols, track="frontier",
        tags={"frontier", "realistic", "duffing"}, reference={}, description=description,
        **changes)


def _protocols(band: tuple[float, float], rms: float | None = None) -> dict:
    return {"thesis": PROTOCOLS["thesis"].replace(band=band, rms=rms),
            "quick": PROTOCOLS["quick"].replace(band=band, rms=rms)}


DUFFING_STRONG = _frontier(
    "DuffingStrong-v0", _protocols((0.0, 14.0)),
    "Duffing-v0 driven at 0.4 N RMS: the cubic force rivals the linear spring",
    task=DUFFING_TASK.replace(rms=STRONG_RMS),
    ident={k: p.replace(rms=STRONG_RMS) for k, p in IDENT.items()},
    default_model="data/models/duffing_strong_pnlss.json")
DUFFING_WIDE = _frontier(
    "DuffingWide-v0", _protocols((0.0, 50.0)),
    "Duffing-v0 scored over every excited line, (0, 50] Hz, with a 1000× quieter sensor",
    noise_std=LOW_NOISE, default_model="data/models/duffing_wide_pnlss.json")
DUFFING_LOW_NOISE = _frontier(
    "DuffingLowNoise-v0", _protocols((0.0, 14.0)),
    "Duffing-v0 with a 1000× quieter sensor (σ = 3.8e-9 m)",
    noise_std=LOW_NOISE, default_model="data/models/duffing_lownoise_pnlss.json")
