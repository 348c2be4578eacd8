"""Frontier tasks whose plants lie outside the PNLSS model class of the benchmark.

``fblin_gym/DuffingHysteretic-v0``: the Duffing-v0 task with half of the linear spring
replaced by a Bouc–Wen hysteretic element (:mod:`fblin_gym.systems.bouc_wen`; α = 0.5,
A_bw = 1, n = 1, β = γ = 1000 1/m, so the hysteretic displacement saturates at 0.5 mm, about
the task's RMS displacement).  The restoring force depends on the displacement's history,
which no static output nonlinearity represents; the target is the small-amplitude plant
(stiffness k = 500 N/m, the Duffing target).  Noise, rates, input, protocols and baseline
tuning are those of ``fblin_gym/Duffing-v0``, with an actuator of ±1 N
(:data:`ACTUATOR_BOUND`) instead of ±20 N; every plant parameter is a ``gym.make``
keyword (``gym.make("fblin_gym/DuffingHysteretic-v0", alpha=0.8)``).  Identification:
Duffing-v0's protocols with model order 2 and basis ``[y², y³]`` (the mechanical order; the
hysteretic state is what the model class lacks).

``fblin_gym/DuffingDeadzone-v0``: the Duffing-v0 task behind a 0.05 N actuator dead zone
(:mod:`fblin_gym.systems.deadzone`), with the same ±1 N actuator.

``fblin_gym/DuffingBacklash-v0``: the Duffing-v0 task behind an actuator whose transmission
has 0.05 N of backlash (a play of half-width b = 0.05 N, :mod:`fblin_gym.systems.backlash`),
with the same ±1 N actuator.  The transmitted force is the plant's third state (its kernel
``step_backlash`` applies the play once per held agent sample); identification: Duffing-v0's
protocols with model order 2 and basis ``[y², y³]``.

``fblin_gym/BeamDelay-v0``: the Beam-v0 task on a beam with a third mode (46.4 Hz, ζ = 1.554 %,
r = 0.3 m/(V s²): the first flexible mode of the lateral plane, seen through an 11°
misalignment of the collocated pair) whose commands reach the actuator one agent sample
late (the outer controller's computation latency; :mod:`fblin_gym.systems.input_delay`).
The state is the 6 modal states and the command in flight; the target is the plant's linear
part with its delay (:meth:`~fblin_gym.systems.input_delay.InputDelayPlant.discrete_target`).
Noise, rates, input, protocols and baseline tuning are those of ``fblin_gym/Beam-v0``; every
plant parameter is a ``gym.make`` keyword (``f3, zeta3, r3, input_delay`` besides the beam's).
Identification: Beam-v0's protocols with model order 4 and basis ``[y³]`` (the model class
has neither the delay nor the third mode).

Version history: v0 — initial release.
"""

from __future__ import annotations

import inspect

import numpy as np
from numba import njit

from ..systems.backlash import BacklashPlant, backlash_duffing, backlash_rk4, play
from ..systems.beam import beam_fast_soa
from ..systems.bouc_wen import BoucWenPlant, bouc_wen, bouc_wen_rk4, rk4_bouc_wen_soa
from ..systems.deadzone import DeadZonePlant, dead_zone, dead_zone_duffing, dead_zone_rk4
from ..systems.family import PlantFamily
from ..systems.input_delay import InputDelayPlant, beam_delay, delayed_beam_fast
from ..systems.simulate import rk4_hold_soa
from ._kernels import (
    I_CLIP,
    I_U,
    I_V,
    I_YMEAS,
    I_YREF,
    I_YTRUE,
    clip_inputs,
    obs_row,
    preview,
    register_plant_kernel,
    status_code,
    tick,
)
from .beam import BEAM
from .duffing import DUFFING
from .layout import IT_I, IT_K, IT_K_OUTER, IT_NCLIP, IT_NOISE, IT_T, ST_U_PREV, ST_Y_FB, ST_Y_MEAS

__all__ = ["ACTUATOR_BOUND", "BACKLASH_FAMILY", "BEAM_DELAY", "BEAM_DELAY_FAMILY",
           "BOUC_WEN_FAMILY", "DEAD_ZONE_FAMILY", "DUFFING_BACKLASH", "DUFFING_DEADZONE",
           "DUFFING_HYSTERETIC", "FRONTIER_PLANT_SPECS", "backlash_kernel",
           "beam_delay_kernel", "bouc_wen_kernel", "dead_zone_kernel", "step_backlash",
           "step_beam_delay", "step_bouc_wen", "step_dead_zone"]


@njit(cache=True)
def step_bouc_wen(plant, consts, state, io):
    """One agent sample of a batch of Bouc–Wen plants (RK4, ZOH input).

    Same calling convention, bundles and return code as
    :func:`fblin_gym.envs._kernels.step_lure` with a
    :class:`~fblin_gym.systems.bouc_wen.BoucWenRK4` plant; the output is the displacement
    ``XS[0]``.
    """
    Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
    XS, XR, ST, IT, V, YR, NB = state
    U, active, OBS, REW, TERM, TRUNC, INFO, UE, _, FIN = io
    if not clip_inputs(U, u_max, UE, INFO):
        return -1
    tmp = np.empty(XR.shape[1])
    inv_scale = 1.0 / y_scale
    rk4_bouc_wen_soa(plant, XS, UE, active, FIN)
    # the bookkeeping of envs/_kernels.py::step_lure_kernel, kept in step with it: a
    # shared njit function (inline or not) made step_lure 3x slower at 1000 envs (measured)
    for b in range(XS.shape[1]):
        if not active[b]:
            continue
        u = UE[b]
        if INFO[I_CLIP, b] > 0.0:
            IT[IT_NCLIP, b] += 1
        y = XS[0, b]
        t = IT[IT_T, b]
        i = IT[IT_I, b]
        k = IT[IT_K_OUTER, b]
        v = V[k, b] if k < IT[IT_K, b] else 0.0
        y_ref = YR[b, i]
        e = (y - y_ref) * inv_scale
        t += 1
        IT[IT_T, b] = t
        i = tick(IT, b, i, k, np_max)
        if i == 0:
            k_new = k + 1
            v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
            preview(Ad, Bd, Cr, XR[b], YR[b], v_new, tmp)
        ym = y + noise_std * NB[IT[IT_NOISE, b], b]
        IT[IT_NOISE, b] += 1
        ST[b, ST_U_PREV] = u
        ST[b, ST_Y_MEAS] = ym
        ST[b, ST_Y_FB] = ym
        unsafe = (not FIN[b]) or abs(y) > y_max
        TERM[b] = unsafe
        TRUNC[b] = t >= IT[IT_K, b] * np_max
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = ym
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        obs_row(b, state, np_max, ideal, OBS)
    return status_code(IT, NB, 1, TERM, TRUNC)


def bouc_wen_kernel(spec):
    """``(step_bouc_wen, BoucWenRK4, 1, step_bouc_wen)`` for a :class:`BoucWenPlant` spec."""
    return step_bouc_wen, bouc_wen_rk4(spec.plant, spec.dt, spec.substeps()), 1, step_bouc_wen


register_plant_kernel(BoucWenPlant, bouc_wen_kernel)

@njit(cache=True)
def step_dead_zone(plant, consts, state, io):
    """One agent sample of a batch of Lur'e plants behind an actuator dead zone.

    Same calling convention, bundles and return code as
    :func:`fblin_gym.envs._kernels.step_lure` with a
    :class:`~fblin_gym.systems.deadzone.DeadZoneRK4` plant: the clipped command (observed
    as ``u_prev``, reported as ``info["u"]``) passes the dead zone, then the inner plant is
    integrated with :func:`~fblin_gym.systems.rk4_hold_soa`.
    """
    inner, width = plant
    Cp, Dp = inner.C, inner.D
    Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
    XS, XR, ST, IT, V, YR, NB = state
    U, active, OBS, REW, TERM, TRUNC, INFO, UE, _, FIN = io
    if not clip_inputs(U, u_max, UE, INFO):
        return -1
    n, nb = XS.shape
    UA = np.empty(nb)
    for b in range(nb):
        UA[b] = dead_zone(UE[b], width)
    rk4_hold_soa(inner, XS, UA, 0, nb, active, FIN)
    tmp = np.empty(XR.shape[1])
    inv_scale = 1.0 / y_scale
    # the bookkeeping of envs/_kernels.py::step_lure_kernel, kept in step with it: a
    # shared njit function (inline or not) made step_lure 3x slower at 1000 envs (measured)
    for b in range(nb):
        if not active[b]:
            continue
        u = UE[b]
        if INFO[I_CLIP, b] > 0.0:
            IT[IT_NCLIP, b] += 1
        y = Dp * UA[b]
        for a in range(n):
            y += Cp[a] * XS[a, b]
        t = IT[IT_T, b]
        i = IT[IT_I, b]
        k = IT[IT_K_OUTER, b]
        v = V[k, b] if k < IT[IT_K, b] else 0.0
        y_ref = YR[b, i]
        e = (y - y_ref) * inv_scale
        t += 1
        IT[IT_T, b] = t
        i = tick(IT, b, i, k, np_max)
        if i == 0:
            k_new = k + 1
            v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
            preview(Ad, Bd, Cr, XR[b], YR[b], v_new, tmp)
        ym = y + noise_std * NB[IT[IT_NOISE, b], b]
        IT[IT_NOISE, b] += 1
        ST[b, ST_U_PREV] = u
        ST[b, ST_Y_MEAS] = ym
        ST[b, ST_Y_FB] = ym
        unsafe = (not FIN[b]) or abs(y) > y_max
        TERM[b] = unsafe
        TRUNC[b] = t >= IT[IT_K, b] * np_max
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = ym
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        obs_row(b, state, np_max, ideal, OBS)
    return status_code(IT, NB, 1, TERM, TRUNC)


def dead_zone_kernel(spec):
    """``(step_dead_zone, DeadZoneRK4, 1, step_dead_zone)`` for a :class:`DeadZonePlant`."""
    return (step_dead_zone, dead_zone_rk4(spec.plant, spec.dt, spec.substeps()), 1,
            step_dead_zone)


register_plant_kernel(DeadZonePlant, dead_zone_kernel)


@njit(cache=True)
def step_backlash(plant, consts, state, io):
    """One agent sample of a batch of Lur'e plants behind an actuator with backlash.

    Same calling convention, bundles and return code as
    :func:`fblin_gym.envs._kernels.step_lure` with a
    :class:`~fblin_gym.systems.backlash.BacklashRK4` plant: the clipped command (observed
    as ``u_prev``, reported as ``info["u"]``) passes the play
    (:func:`~fblin_gym.systems.backlash.play`) from the transmitted force in row
    ``n_inner`` of ``XS``, the inner plant (rows ``0 … n_inner − 1``) is integrated with
    :func:`~fblin_gym.systems.rk4_hold_soa` on that force held over the sample, and the
    force is stored back (a row whose step is not finite keeps its previous state).
    """
    inner, width, n = plant
    Cp, Dp = inner.C, inner.D
    Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
    XS, XR, ST, IT, V, YR, NB = state
    U, active, OBS, REW, TERM, TRUNC, INFO, UE, _, FIN = io
    if not clip_inputs(U, u_max, UE, INFO):
        return -1
    nb = XS.shape[1]
    UA = np.empty(nb)
    for b in range(nb):
        UA[b] = play(UE[b], width, XS[n, b])
    rk4_hold_soa(inner, XS[:n], UA, 0, nb, active, FIN)
    tmp = np.empty(XR.shape[1])
    inv_scale = 1.0 / y_scale
    # the bookkeeping of envs/_kernels.py::step_lure_kernel, kept in step with it: a
    # shared njit function (inline or not) made step_lure 3x slower at 1000 envs (measured)
    for b in range(nb):
        if not active[b]:
            continue
        if FIN[b]:
            XS[n, b] = UA[b]
        u = UE[b]
        if INFO[I_CLIP, b] > 0.0:
            IT[IT_NCLIP, b] += 1
        y = Dp * XS[n, b]
        for a in range(n):
            y += Cp[a] * XS[a, b]
        t = IT[IT_T, b]
        i = IT[IT_I, b]
        k = IT[IT_K_OUTER, b]
        v = V[k, b] if k < IT[IT_K, b] else 0.0
        y_ref = YR[b, i]
        e = (y - y_ref) * inv_scale
        t += 1
        IT[IT_T, b] = t
        i = tick(IT, b, i, k, np_max)
        if i == 0:
            k_new = k + 1
            v_new = V[k_new, b] if k_new < IT[IT_K, b] else 0.0
            preview(Ad, Bd, Cr, XR[b], YR[b], v_new, tmp)
        ym = y + noise_std * NB[IT[IT_NOISE, b], b]
        IT[IT_NOISE, b] += 1
        ST[b, ST_U_PREV] = u
        ST[b, ST_Y_MEAS] = ym
        ST[b, ST_Y_FB] = ym
        unsafe = (not FIN[b]) or abs(y) > y_max
        TERM[b] = unsafe
        TRUNC[b] = t >= IT[IT_K, b] * np_max
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = ym
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        obs_row(b, state, np_max, ideal, OBS)
    return status_code(IT, NB, 1, TERM, TRUNC)


def backlash_kernel(spec):
    """``(step_backlash, BacklashRK4, 1, step_backlash)`` for a :class:`BacklashPlant`."""
    return (step_backlash, backlash_rk4(spec.plant, spec.dt, spec.substeps()), 1,
            step_backlash)


register_plant_kernel(BacklashPlant, backlash_kernel)


# A compiled kernel: its loop nest stays whole (numba; complexity rule is for Python).
@njit(cache=True)
def step_beam_delay(plant, consts, state, io):  # noqa: C901
    """One agent sample of a batch of beams whose commands arrive ``delay`` samples late.

    Same calling convention, bundles and return code as
    :func:`fblin_gym.envs.beam.step_beam` with a
    :class:`~fblin_gym.systems.input_delay.DelayedBeamFast` plant.  Rows ``n_beam …
    n_beam + delay − 1`` of ``XS`` are the command FIFO ``u(t−1), …, u(t−d)`` (newest
    first): the beam is stepped with the oldest, :func:`~fblin_gym.systems.beam_fast_soa`
    on the first ``n_beam`` rows, and the clipped command (observed as ``u_prev``, reported
    as ``info["u"]``) enters the FIFO.
    """
    fast, nbeam, delay = plant
    Cp, n_fast = fast.C, fast.n_fast
    Ad, Bd, Cr, np_max, u_max, y_max, y_scale, noise_std, ideal = consts
    XS, XR, ST, IT, V, YR, NB = state
    U, active, OBS, REW, TERM, TRUNC, INFO, UE, XSAVE, _ = io
    if not clip_inputs(U, u_max, UE, INFO):
        return -1
    nb = XS.shape[1]
    n = XS.shape[0]
    W = np.zeros((n_fast, nb))
    YFB = np.empty(nb)
    YM = np.empty(nb)
    UA = np.empty(nb)
    for b in range(nb):
        YFB[b] = ST[b, ST_Y_FB]
        YM[b] = ST[b, ST_Y_MEAS]
        for a in range(n):
            XSAVE[a, b] = XS[a, b]
        if delay == 0:
            UA[b] = UE[b]
        else:  # the oldest command in flight reaches the actuator
            UA[b] = XS[nbeam + delay - 1, b]
            if active[b]:
                for j in range(delay - 1, 0, -1):
                    XS[nbeam + j, b] = XS[nbeam + j - 1, b]
                XS[nbeam, b] = UE[b]
    noisy = noise_std != 0.0  # a noiseless environment consumes no draws
    if noisy:
        for s in range(n_fast):
            for b in range(nb):
                if active[b]:
                    W[s, b] = NB[IT[IT_NOISE, b] + s, b]
    beam_fast_soa(fast, noise_std, XS[:nbeam], (YFB, YM), UA, W, 0, nb)
    # the bookkeeping of envs/beam.py::step_beam, kept in step with it: a shared njit
    # function (inline or not) made step_lure 3x slower at 1000 envs (measured)
    for b in range(nb):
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
        for a in range(nbeam):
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
        REW[b] = -e * e if not unsafe else -(2.0 * y_max / y_scale) ** 2
        INFO[I_YTRUE, b] = y
        INFO[I_YMEAS, b] = ym
        INFO[I_YREF, b] = y_ref
        INFO[I_V, b] = v
        INFO[I_U, b] = u
        obs_row(b, state, np_max, ideal, OBS)
    return status_code(IT, NB, n_fast if noisy else 0, TERM, TRUNC)


def beam_delay_kernel(spec):
    """``(step_beam_delay, DelayedBeamFast, n_fast, step_beam_delay)`` for a delayed beam.

    A ``ValueError`` if ``1/spec.dt`` does not divide the sensor rate.
    """
    args = delayed_beam_fast(spec.plant, 1.0 / spec.dt)
    return step_beam_delay, args, args.beam.n_fast, step_beam_delay


register_plant_kernel(InputDelayPlant, beam_delay_kernel)

ACTUATOR_BOUND = 1.0
"""Action bound of the Duffing tasks of this module [N]: an actuator sized for the task,
2.5 times the open loop's peak force (0.4 N) instead of Duffing-v0's ±20 N.  With ±20 N an
offset-free MPC (``mpc-ukf-robust`` estimating an input disturbance) absorbed the hysteretic
force and the dead zone up to the noise floor, at 8–18 times the open loop's input effort
(docs/protocol.md, "Frontier tasks")."""

BOUC_WEN_FAMILY = PlantFamily("duffing-bouc-wen", bouc_wen, {
    "m": 1.0, "c": 1.0, "k": 500.0, "kq": 5e4, "kc": 1e8, "alpha": 0.5, "A_bw": 1.0,
    "beta": 1000.0, "gamma": 1000.0, "n": 1.0})

DUFFING_HYSTERETIC = DUFFING.replace(
    plant=None, family=BOUC_WEN_FAMILY, plant_params={},
    env_id="fblin_gym/DuffingHysteretic-v0",
    ident={k: p.replace(order=2, basis=DUFFING.model_basis()) for k, p in DUFFING.ident.items()},
    default_model="data/models/duffing_hysteretic_pnlss.json", reference={}, track="frontier",
    u_max=ACTUATOR_BOUND, tags={"frontier", "realistic", "duffing", "hysteretic"},
    description="Duffing oscillator on a Bouc–Wen hysteretic spring, noisy displacement only, "
                "1 N actuator")

DEAD_ZONE_FAMILY = PlantFamily("duffing-deadzone", dead_zone_duffing, {
    "m": 1.0, "c": 1.0, "k": 500.0, "kq": 5e4, "kc": 1e8, "width": 0.05})

DUFFING_DEADZONE = DUFFING.replace(
    plant=None, family=DEAD_ZONE_FAMILY, plant_params={},
    env_id="fblin_gym/DuffingDeadzone-v0",
    default_model="data/models/duffing_deadzone_pnlss.json", reference={},
    track="frontier", u_max=ACTUATOR_BOUND, tags={"frontier", "realistic", "duffing", "deadzone"},
    description="Duffing oscillator behind a 0.05 N actuator dead zone, noisy displacement only, "
                "1 N actuator")

BACKLASH_FAMILY = PlantFamily("duffing-backlash", backlash_duffing, {
    "m": 1.0, "c": 1.0, "k": 500.0, "kq": 5e4, "kc": 1e8, "width": 0.05})

DUFFING_BACKLASH = DUFFING.replace(
    plant=None, family=BACKLASH_FAMILY, plant_params={},
    env_id="fblin_gym/DuffingBacklash-v0",
    ident={k: p.replace(order=2, basis=DUFFING.model_basis()) for k, p in DUFFING.ident.items()},
    default_model="data/models/duffing_backlash_pnlss.json", reference={}, track="frontier",
    u_max=ACTUATOR_BOUND, tags={"frontier", "realistic", "duffing", "backlash"},
    description="Duffing oscillator behind an actuator with 0.05 N of backlash (play), noisy "
                "displacement only, 1 N actuator")

BEAM_DELAY_FAMILY = PlantFamily(
    "beam-delay", beam_delay,
    {k: p.default for k, p in inspect.signature(beam_delay).parameters.items()
     if k != "sensor_noise"},  # the environment's noise_std, not a plant parameter
    {"f1": "Hz", "zeta1": "", "r1": "m/(V s²)", "f2": "Hz", "zeta2": "", "r2": "m/(V s²)",
     "f3": "Hz", "zeta3": "", "r3": "m/(V s²)", "kc": "V/m³", "delay": "sensor samples",
     "fs_sensor": "Hz", "input_delay": "agent samples"})

BEAM_DELAY = BEAM.replace(
    plant=None, family=BEAM_DELAY_FAMILY, plant_params={},
    env_id="fblin_gym/BeamDelay-v0",
    ident={k: p.replace(order=4, basis=BEAM.model_basis()) for k, p in BEAM.ident.items()},
    default_model="data/models/beam_delay_pnlss.json", reference={}, track="frontier",
    tags={"frontier", "realistic", "beam", "delay"},
    description="Beam-v0 with a third (lateral) bending mode at 46.4 Hz and its commands "
                "one agent sample late, noisy displacement only")

FRONTIER_PLANT_SPECS = (DUFFING_HYSTERETIC, DUFFING_DEADZONE, DUFFING_BACKLASH, BEAM_DELAY)
"""The tasks of this module, in registration order."""
