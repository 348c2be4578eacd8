"""Flexible-beam tasks with an artificial hardening spring (thesis chapter 4).

Plant (:func:`fblin_gym.systems.beam`): two-mode collocated modal model of the
middle voice-coil / fibre-optic pair, rigid-body mode 3.565 Hz (ζ = 16.06 %), first flexible
mode 38.68 Hz (ζ = 1.554 %), DC gain 0.0207 m/V; the hardening spring is a digital feedback
in the 4096 Hz sensor–actuator loop, ``u_act(j) = u(j) − kc·y_meas(j−1)³`` with
kc = 2e9 V/m³ and the noisy sensor reading (Figure 4.3).  Input: actuator voltage [V];
output: displacement [m].  Between sensor samples the plant is linear and is stepped exactly
(ZOH at 1/4096 s, 8 sensor samples per agent sample).

===============================  ========================================================
``fblin_gym/Beam-v0``            realistic: only the noisy displacement is measured, white
                                 Gaussian sensor noise σ = 1e-6 m (also in the feedback loop)
``fblin_gym/BeamIdeal-v0``       no sensor noise (neither in the observation nor in the
                                 feedback); the true modal state [q₁, q̇₁, q₂, q̇₂] of the
                                 linear part is observed (y = q₁ + q₂)
``fblin_gym/BeamPerturbed-v0``   Beam-v0 whose plant is drawn at every reset: kc ±20 %,
                                 mode frequencies ±5 %, damping ±20 %
``fblin_gym/BeamWide-v0``        frontier: Beam-v0 at 0.02 V RMS scored over (0, 50] Hz
                                 (docs/protocol.md, "The frontier track")
===============================  ========================================================

Rates: agent 512 Hz, outer input held for 5 samples (102.4 Hz).  The observation at agent
sample t holds the sensor sample at t; the reward compares the true output at t+1 with the
target, the linear part without the feedback, ZOH-discretised at 1/512 s and driven by the
held v (layout and timing: :mod:`fblin_gym.envs.core`).

Action: the commanded voltage u [V] in [-2, 2] (clipped beyond, counted in ``info``); the
actuator receives ``u − kc·y_meas³``, which is not clipped.  A linearising controller needs
≈ 0.35 V peak on the default task (the cubic term at the target's 0.64 mm peak is 0.51 V) and
≈ 0.4 V on the sine test (thesis: "more than a factor 10" above the 0.02 V sine); ±2 V leaves
margin for transients.  Reward ``-((y - y_ref)/2e-4 m)²``: the open loop (u = v) scores
≈ −0.85 per step on the default task (tracking-error RMS ≈ 1.9e-4 m against an output RMS of
1.2e-4 m).  Safe range ``|y| ≤ 5e-3 m``, about 8× the target's peak on the default task.  Note:
linearised about a displacement y the digital spring has stiffness 3·kc·y²; above 1591 V/m
(``|y|`` ≈ 0.5 mm held, ≈ 1 mm sine amplitude) the one-sample delay destabilises the flexible
mode (≈ 44 Hz): the bare loop self-excites at large amplitudes, and an agent tracking the
linear target must keep cancelling the spring.

Default task: odd random-phase multisine, 3280 points per period at 102.4 Hz (T ≈ 32 s,
f_res ≈ 0.031 Hz), RMS 0.015 V, all odd lines up to 51.2 Hz, one of every 4 rejected; one
period per episode (``n_periods=`` to change).  Sine test: 0.02 V, 2 Hz.

Every parameter of :func:`fblin_gym.systems.beam` but the sensor noise (``noise_std``) is a
``gym.make`` keyword (``gym.make("fblin_gym/Beam-v0", kc=2.4e9, f1=3.7)``).

Protocols: thesis — 5 realisations × 4 periods (first dropped), scored over (0, 15] Hz, also
reported over (0, 50] Hz and around the rigid-body resonance (3, 8] Hz; quick — 3 × 3
periods of 820 points.  Identification: 10 × 5 periods of 8192 samples at 512 Hz, 0.015 V,
every line up to 51.2 Hz; the model basis is the spring's, ζ = [y³], of order 4.  Baseline
tuning (Table 4.1): Q = 3e8, R_Δ = 1, Q_UKF = 10·R_UKF·I.

Version history: v0 — initial release.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .._thesis import BEAM_TUNING
from ..systems.beam import (
    BEAM_SENSOR_NOISE,
    BeamFastPlant,
    BeamPlant,
    beam_fast_soa,
    beam_fast_soa_rows,
    fast_plant,
)
from ..systems.family import BEAM_FAMILY
from ._kernels import (
    I_CLIP,
    I_U,
    I_V,
    I_YMEAS,
    I_YREF,
    I_YTRUE,
    PARALLEL_BLOCKS,
    bookkeep_rows,
    clip_inputs,
    obs_row,
    preview,
    register_parallel_kernel,
    register_plant_kernel,
    register_row_kernel,
    status_code,
    tick,
)
from .layout import IT_I, IT_K, IT_K_OUTER, IT_NCLIP, IT_NOISE, IT_T, ST_U_PREV, ST_Y_FB, ST_Y_MEAS
from .spec import (
    BaselineTuning,
    IdentProtocol,
    Perturbation,
    Protocol,
    RobustnessProtocol,
    TaskSpec,
)
from .tasks import TaskDefaults

__all__ = ["BEAM", "BEAM_IDEAL", "BEAM_PERTURBED", "BEAM_TASK", "BEAM_WIDE", "beam_kernel",
           "step_beam", "step_beam_kernel", "step_beam_rows"]


def step_beam_kernel(parallel: bool = False):  # noqa: C901 (the compiled loop nest)
    """The beam step kernel :func:`step_beam`, or its row-parallel twin (``parallel``).

    The parallel kernel splits the rows into
    :data:`~fblin_gym.envs._kernels.PARALLEL_BLOCKS` blocks over numba's threads; every
    row's operations are those of the serial kernel, so the results are bitwise equal.
    """
    PARALLEL = bool(parallel)
    NBLK = PARALLEL_BLOCKS if PARALLEL else 1

    # A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
    @njit(cache=True, parallel=PARALLEL)
    def step_beam(plant, consts, state, io):  # noqa: C901
        """One agent sample of a batch of beams: ``n_fast`` exact sensor-rate steps per row.

        Same calling convention and bundles as :func:`fblin_gym.envs._kernels.step_lure`
        with a :class:`~fblin_gym.systems.beam.BeamFastPlant` plant.  ``ST[b, ST_Y_FB]`` is
        ``y_meas(t·n_fast − 1)``, the sensor sample the delayed feedback uses next.  With
        ``noise_std > 0`` each active row consumes ``n_fast`` noise draws (row
        ``IT[IT_NOISE, b] + s`` of ``NB`` is the noise of sensor sample
        ``t·n_fast + s + 1``); a noiseless environment consumes none.

        Returns
        -------
        int
            0 on success; -1 if an input was not finite (nothing changed); 1 if some row has
            fewer than ``n_fast`` noise draws left (refill before the next step).
        """
        Cp, n_fast = plant.C, plant.n_fast
        Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
        XS, XR, ST, IT, V, YR, NB = state
        U, active, OBS, REW, TERM, TRUNC, INFO, UE, XSAVE, _ = io
        nb = XS.shape[1]
        n = XS.shape[0]
        for b in range(nb):
            if not np.isfinite(U[b]):
                return -1
        W = np.zeros((n_fast, nb))
        YFB = np.empty(nb)
        YM = np.empty(nb)
        noisy = noise_std != 0.0  # a noiseless environment consumes no draws
        nblk = min(NBLK, nb)
        for blk in prange(nblk):
            lo = blk * nb // nblk
            hi = (blk + 1) * nb // nblk
            for b in range(lo, hi):
                u = U[b]
                clipped = 0.0
                if u > u_max:
                    u = u_max
                    clipped = 1.0
                elif u < -u_max:
                    u = -u_max
                    clipped = 1.0
                UE[b] = u
                INFO[I_CLIP, b] = clipped
                YFB[b] = ST[b, ST_Y_FB]
                YM[b] = ST[b, ST_Y_MEAS]
                for a in range(n):
                    XSAVE[a, b] = XS[a, b]
            if noisy:
                for s in range(n_fast):
                    for b in range(lo, hi):
                        if active[b]:
                            W[s, b] = NB[IT[IT_NOISE, b] + s, b]
            beam_fast_soa(plant, noise_std, XS, (YFB, YM), UE, W, lo, hi)
            # Same per-row bookkeeping as envs/_kernels.py::step_lure_kernel, deliberately
            # repeated (a shared njit function was measured 3x slower); change both
            # together.
            for b in range(lo, hi):
                if not active[b]:
                    for a in range(n):
                        XS[a, b] = XSAVE[a, b]
                    continue
                u = UE[b]
                if INFO[I_CLIP, b] > 0.0:
                    IT[IT_NCLIP, b] += 1
                finite = np.isfinite(YM[b]) and np.isfinite(YFB[b])
                for a in range(n):
                    if not np.isfinite(XS[a, b]):
                        finite = False
                if not finite:  # keep the last finite state; the episode terminates
                    for a in range(n):
                        XS[a, b] = XSAVE[a, b]
                y = 0.0
                for a in range(n):
                    y += Cp[a] * XS[a, b]
                ym = YM[b] if finite else y
                yfb = YFB[b] if finite else y
                t = IT[IT_T, b]
                i = IT[IT_I, b]
                k = IT[IT_K_OUTER, b]
                v = V[k, b] if k < IT[IT_K, b] else 0.0
                y_ref = YR[b, i]
                e = (y - y_ref) / y_scale
                t += 1
                IT[IT_T, b] = t
                i = tick(IT, b, i, k, np_max)
                if i == 0:
                    k_new = k + 1
                    v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
                    preview(Ad, Bd, Cr, XR[b], YR[b], v_new)
                if noisy:
                    IT[IT_NOISE, b] += n_fast
                ST[b, ST_U_PREV] = u
                ST[b, ST_Y_MEAS] = ym
                ST[b, ST_Y_FB] = yfb
                unsafe = (not finite) or abs(y) > y_max
                TERM[b] = unsafe
                TRUNC[b] = t >= IT[IT_K, b] * np_max
                # An unsafe sample is charged as an error of 2·y_max, as for the Duffing
                # plants.
                REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
                INFO[I_YTRUE, b] = y
                INFO[I_YMEAS, b] = ym
                INFO[I_YREF, b] = y_ref
                INFO[I_V, b] = v
                INFO[I_U, b] = u
                obs_row(b, state, np_max, ideal, OBS)
        return status_code(IT, NB, n_fast if noisy else 0, TERM, TRUNC)

    return step_beam


step_beam = step_beam_kernel()


def beam_kernel(spec: TaskSpec):
    """Kernel, plant arguments and noise draws per step for a :class:`BeamPlant` spec.

    Returns
    -------
    tuple
        ``(step_beam, BeamFastPlant, n_fast, step_beam)``; ``spec.noise_std`` (not
        ``plant.sensor_noise``) is the sensor noise of the environment, in the observation
        and in the feedback.

    Raises
    ------
    ValueError
        If the agent rate ``1/spec.dt`` does not divide ``plant.fs_sensor``.
    """
    args = fast_plant(spec.plant, 1.0 / spec.dt)
    return step_beam, args, args.n_fast, step_beam


register_plant_kernel(BeamPlant, beam_kernel)
register_parallel_kernel(BeamPlant, lambda spec: step_beam_kernel(parallel=True))


@njit(cache=True)
def step_beam_rows(plant, consts, state, io):
    """:func:`step_beam` with a beam per row (perturbed tasks).

    ``plant`` (:class:`~fblin_gym.systems.beam.BeamFastPlant`) holds each row's sensor-rate
    matrices, output vector and cubic gain, ``consts`` each row's target.
    """
    PC, n_fast = plant.C, plant.n_fast
    noise_std = consts.noise_std
    XS, ST, IT, NB = state.XS, state.ST, state.IT, state.NB
    U, active, UE, INFO, XSAVE, FIN = io.U, io.active, io.UE, io.INFO, io.XSAVE, io.FIN
    if not clip_inputs(U, consts.u_max, UE, INFO):
        return -1
    nb = XS.shape[1]
    n = XS.shape[0]
    W = np.zeros((n_fast, nb))
    YFB = np.empty(nb)
    YM = np.empty(nb)
    Y = np.empty(nb)
    noisy = noise_std != 0.0
    for b in range(nb):
        YFB[b] = ST[b, ST_Y_FB]
        YM[b] = ST[b, ST_Y_MEAS]
        for a in range(n):
            XSAVE[a, b] = XS[a, b]
        if noisy and active[b]:
            for s_ in range(n_fast):
                W[s_, b] = NB[IT[IT_NOISE, b] + s_, b]
    beam_fast_soa_rows(plant, noise_std, XS, (YFB, YM), UE, W)
    for b in range(nb):
        if not active[b]:  # every column was advanced: inactive rows keep their state
            for a in range(n):
                XS[a, b] = XSAVE[a, b]
            continue
        finite = np.isfinite(YM[b]) and np.isfinite(YFB[b])
        for a in range(n):
            if not np.isfinite(XS[a, b]):
                finite = False
        if not finite:  # keep the last finite state; the episode terminates
            for a in range(n):
                XS[a, b] = XSAVE[a, b]
        y = 0.0
        for a in range(n):
            y += PC[b, a] * XS[a, b]
        Y[b] = y
        if not finite:
            YM[b] = y
            YFB[b] = y
        FIN[b] = finite
    return bookkeep_rows(Y, YM, YFB, n_fast if noisy else 0, consts, state, io)


class BeamRows:
    """Per-row plant and target arrays of a perturbed beam task."""

    def __init__(self, spec, n: int):
        p = spec.plant
        nx = p.order
        self.spec = spec
        self.n_fast = p.n_fast(1.0 / spec.dt)
        self.delay = int(p.delay)
        self.PAf = np.zeros((n, nx, nx))
        self.PBf = np.zeros((n, nx))
        self.PC = np.zeros((n, nx))
        self.PKC = np.zeros(n)
        self.RA = np.zeros((n, nx, nx))
        self.RB = np.zeros((n, nx))
        self.RC = np.zeros((n, nx))
        for r in range(n):
            self.set_row(r, p)

    def set_row(self, r: int, plant) -> None:
        """Put ``plant`` (same order, rates and delay as the nominal one) in row ``r``."""
        from ..systems import zoh

        nom = self.spec.plant
        if plant.order != nom.order or plant.fs_sensor != nom.fs_sensor or \
                plant.delay != nom.delay:
            raise ValueError("a perturbed beam must keep the nominal order, rate and delay")
        self.PAf[r], self.PBf[r] = plant.fast_matrices()
        self.PC[r] = plant.C
        self.PKC[r] = plant.kc
        Ad, Bd = zoh(plant.A, plant.B, self.spec.dt)
        self.RA[r], self.RB[r], self.RC[r] = Ad, Bd, plant.C

    @property
    def plant_args(self) -> BeamFastPlant:
        """The plant bundle (each row's beam)."""
        return BeamFastPlant(self.PAf, self.PBf, self.PC, self.PKC, self.delay,
                             int(self.n_fast))

    @property
    def ref_args(self) -> tuple:
        """Per-row target ``(Ad, Bd, Cr)`` of :class:`~fblin_gym.envs._kernels.EnvConsts`."""
        return (self.RA, self.RB, self.RC)

    @property
    def out_vector(self) -> np.ndarray:
        """Each row's output vector ``PC`` (B, n), for ``reset_rows_per_row``."""
        return self.PC


register_row_kernel(BeamPlant, BeamRows, step_beam_rows,
                    lambda spec: spec.plant.n_fast(1.0 / spec.dt))

BEAM_TASK = TaskDefaults(fs_outer=102.4, n_points=3280, rms=0.015, f_max=None, n_f=4,
                         n_periods=1, lines_seed=0, sine_amplitude=0.02, sine_frequency=2.0)

PROTOCOLS = {
    # the rigid-body mode sits at 3.6 Hz (linear) / ≈ 5.4 Hz (stiffened, open loop)
    "thesis": Protocol("thesis", n_realisations=5, n_periods=4, band=(0.0, 15.0),
                       extended_band=(0.0, 50.0), resonance_band=(3.0, 8.0)),
    "quick": Protocol("quick", n_realisations=3, n_periods=3, band=(0.0, 15.0),
                      extended_band=(0.0, 50.0), resonance_band=(3.0, 8.0), n_points=820,
                      sine_seconds=4.0, sine_transient_seconds=2.0),
}
IDENT = {
    "thesis": IdentProtocol(10, 5, 8192, 0.015, f_max=51.2),
    "quick": IdentProtocol(4, 3, 2048, 0.015, f_max=51.2, name="quick"),
}
TUNING = BaselineTuning(**BEAM_TUNING)
REFERENCE = {"ident_bla_pct": 57.4, "ident_pnlss_pct": 7.34}

BEAM = TaskSpec(
    plant=None, dt=1.0 / 512.0, np_max=5, noise_std=BEAM_SENSOR_NOISE, ideal=False,
    u_max=2.0, y_max=5e-3, y_scale=2e-4, task=BEAM_TASK, env_id="fblin_gym/Beam-v0",
    family=BEAM_FAMILY, protocols=PROTOCOLS,
    ident=IDENT, tuning=TUNING, default_model="data/models/beam_pnlss.json",
    tags={"benchmark", "realistic", "beam"}, reference=REFERENCE,
    description="flexible beam with a digital cubic spring, noisy displacement (thesis ch. 4)")
BEAM_IDEAL = BEAM.replace(
    noise_std=0.0, ideal=True, env_id="fblin_gym/BeamIdeal-v0", tags={"ideal", "beam"},
    description="flexible beam, no sensor noise, true modal state observed")

PERTURBATION = Perturbation({"kc": (0.8, 1.2), "f1": (0.95, 1.05), "f2": (0.95, 1.05),
                             "zeta1": (0.8, 1.2), "zeta2": (0.8, 1.2)})
"""Robustness track: cubic gain ±20 %, mode frequencies ±5 %, damping ±20 %."""

BEAM_PERTURBED = BEAM.replace(
    env_id="fblin_gym/BeamPerturbed-v0", perturbation=PERTURBATION,
    robustness=RobustnessProtocol(base="thesis", n_random=8, seed=2024,
                                  corners=({"kc": 0.8}, {"kc": 1.2})),
    track="robustness", tags={"robustness", "realistic", "beam", "perturbed"},
    description="Beam-v0 with kc ±20 %, mode frequencies ±5 %, damping ±20 % drawn at every "
                "reset")

WIDE_RMS = 0.02
"""BeamWide-v0 multisine RMS [V] (4/3 of Beam-v0's): the level at which the wide band is not
solved by the reference baseline (at 0.015 V it sits on the noise floor over (0, 50] Hz)."""

BEAM_WIDE = BEAM.replace(
    env_id="fblin_gym/BeamWide-v0", track="frontier", tags={"frontier", "realistic", "beam"},
    protocols={k: p.replace(band=(0.0, 50.0)) for k, p in PROTOCOLS.items()}, reference={},
    task=BEAM_TASK.replace(rms=WIDE_RMS),
    ident={k: p.replace(rms=WIDE_RMS) for k, p in IDENT.items()},
    default_model="data/models/beam_wide_pnlss.json",
    description="Beam-v0 at 0.02 V RMS scored over (0, 50] Hz, the first flexible mode "
                "included")
"""Frontier track: the scoring band holds the first flexible mode (38.7 Hz), which the
digital spring's one-sample delay destabilises at large displacements."""
