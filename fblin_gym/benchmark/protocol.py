"""The evaluation protocol that scores any agent.

``evaluate`` runs the distortion protocol — R realisations × P periods of the task's odd
random-phase multisine, one realisation per sub-environment of the native vector
environment — for the agent and, on the same seeds, open loop; then the sine test.  It
returns a result record (JSON-ready dict, schema in :mod:`fblin_gym.benchmark.results`) and
the raw artefacts (rollouts and analyses) for plots and rerun logging.

The protocols themselves (sizes, bands) are fields of the task's spec
(:attr:`~fblin_gym.envs.spec.TaskSpec.protocols`).  The agent is built by
``agent_factory(spec, n_envs)`` from the spec of the vector environment it acts on: the
spec passed in, which carries every ``gym.make`` override.

Alignment: the rollout records ``y[:, t] = y(t+1)`` against ``v[:, t]``, a one-sample
advance, so the target FRF used for the linear-dynamics deviation is
``z·C (zI − Ad)⁻¹ Bd`` with ``z = e^{jωΔt}``.

Unsafe episodes.  If a sub-environment leaves its safe range (the plant or the agent
diverged), the rollout stops there; the record says ``metrics.terminated`` with the sample
``metrics.terminated_at_step`` and the rows, the signal metrics cover the samples before it,
and the distortion summary uses the complete periods before it when at least
``n_transient + 2`` of them exist (``summary_periods`` says how many), and is ``null``
otherwise.  Leaderboards flag such entries and do not rank them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..analysis import (
    distortion_analysis,
    linear_dynamics_deviation,
    state_space_frf,
    summarise,
    suppression,
)
from ..envs.registration import env_spec, spec_with_env_kwargs
from ..envs.spec import Protocol, TaskSpec
from .open_loop import OpenLoopAgent
from .results import RESULT_FORMAT, provenance
from .rollout import Rollout, make_vec, rollout
from .score import SCORE_KEYS, band_score

__all__ = ["PROTOCOL_NAMES", "Evaluation", "Protocol", "evaluate", "get_protocol",
           "sine_test"]

PROTOCOL_NAMES = ("thesis", "quick")


def get_protocol(env, name: str = "thesis", **overrides) -> Protocol:
    """The named protocol of a task (an id or a TaskSpec), with fields overridden."""
    return env_spec(env).protocol(name, **overrides)


@dataclass
class Evaluation:
    """Result record plus the artefacts behind it (for plots and rerun).

    ``spec`` is the task spec the run used (overrides applied); the analyses are ``None``
    when an episode ended too early for a distortion analysis.
    """

    record: dict
    agent_rollout: Rollout
    open_loop_rollout: Rollout | None
    agent_analysis: object
    open_loop_analysis: object | None
    sine_rollout: Rollout | None
    sine_open_loop: Rollout | None
    spec: TaskSpec | None = None


def _periods(x: np.ndarray, P: int, N: int) -> np.ndarray:
    return x[:, : P * N].reshape(x.shape[0], P, N)


def _std_ratio_pct(num: np.ndarray, den: np.ndarray) -> float | None:
    d = float(np.std(den))
    return float(100.0 * np.std(num) / d) if d > 0 and np.all(np.isfinite(num)) else None


def _spectra(analysis, f_max: float) -> dict:
    """Per-line levels (dB, 4 decimals) up to ``f_max`` for the record."""
    out = {}
    for kind in ("excited", "odd", "even"):
        _bins, freq, level, noise = analysis.line_data(kind, band=(0.0, f_max))
        out[kind] = {"freq": np.round(freq, 6).tolist(),
                     "level_db": np.round(10 * np.log10(np.maximum(level, 1e-300)), 4).tolist(),
                     "noise_db": np.round(10 * np.log10(np.maximum(noise, 1e-300)), 4).tolist()}
    return out


def _analyse(ro: Rollout, lines, P: int, N: int, n_transient: int):
    return distortion_analysis(_periods(ro.v, P, N), _periods(ro.y_meas, P, N), lines,
                               n_transient=n_transient)


_SUPPRESSION_KEYS = ("odd", "even", "tot", "odd_dbmean", "even_dbmean", "tot_dbmean")


def _summary_block(an, band, an_ol, target_frf) -> dict:
    s = summarise(an, band).to_dict()
    if an_ol is not None:
        s["open_loop"] = summarise(an_ol, band).to_dict()
        sup = suppression(summarise(an_ol, band), summarise(an, band))
        for k in _SUPPRESSION_KEYS:
            s[f"suppression_{k}"] = sup[k]
        for conv, keys in SCORE_KEYS.items():  # recomputed from these figures when read
            score = band_score(s, s["open_loop"], an.n_realisations, an.n_periods, conv)
            s.update(zip(keys, score, strict=True))
    s["linear_dynamics_deviation_db"] = linear_dynamics_deviation(an, target_frf, band)
    return s


def _signal_metrics(ro: Rollout, start: int) -> dict:
    """Signal figures after sample ``start`` (the transient periods) of what was recorded."""
    sl = slice(min(start, max(ro.n_steps - 1, 0)), None)
    u, v = ro.u[:, sl], ro.v[:, sl]
    yt, yr, ym = ro.y_true[:, sl], ro.y_ref[:, sl], ro.y_meas[:, sl]
    v_rms = float(np.sqrt(np.mean(v**2)))
    m = {"linear_tracking_error_pct": _std_ratio_pct(yt - yr, yr),
         "output_rms_m": float(np.sqrt(np.mean(ym**2))),
         "true_output_rms_m": float(np.sqrt(np.mean(yt**2))),
         "effort_rms_ratio": float(np.sqrt(np.mean(u**2))) / v_rms if v_rms > 0 else None,
         "u_max_abs": float(np.max(np.abs(u))),
         "n_clipped": int(ro.n_clipped.sum()),
         "clipped_pct": float(100 * ro.n_clipped.sum() / ro.u.size),
         "terminated": bool(ro.terminated.any()),
         "terminated_at_step": ro.terminated_at,
         "terminated_rows": np.flatnonzero(ro.terminated).tolist(),
         "samples_scored": int(yt.shape[1])}
    yf = ro.extra.get("y_filt")
    if yf is not None and ro.n_steps > start + 1:
        # extra[:, t] is at sample t while y_true/y_ref[:, t] are at t+1: shift by one
        yf_, yr_, yt_ = _align_filtered(yf, ro.y_ref, ro.y_true, start)
        # thesis Table 3.3: RMS values and ratios to the measured output RMS
        rms_meas = np.sqrt(np.mean(ym**2))
        mpc = np.sqrt(np.mean((yf_ - yr_) ** 2))
        obs = np.sqrt(np.mean((yf_ - yt_) ** 2))
        m["table_3_3"] = {"measured_output_rms_m": float(rms_meas),
                          "mpc_error_rms_m": float(mpc),
                          "mpc_error_pct": float(100 * mpc / rms_meas),
                          "ukf_error_rms_m": float(obs),
                          "ukf_error_pct": float(100 * obs / rms_meas)}
    return m


def _align_filtered(yf, y_ref, y_true, start: int):
    """Filtered output at samples t+1 beside y_ref, y_true recorded at t+1 (from ``start``)."""
    return yf[:, start + 1:], y_ref[:, start:-1], y_true[:, start:-1]


def _sine_metrics(ro: Rollout, transient_steps: int) -> dict:
    start = min(transient_steps, max(ro.n_steps - 1, 0))
    sl = slice(start, None)
    yt, yr = ro.y_true[:, sl], ro.y_ref[:, sl]
    out = {"tracking_error_pct": _std_ratio_pct(yt - yr, yt),
           "u_max_abs": float(np.max(np.abs(ro.u[:, sl]))),
           "output_rms_m": float(np.sqrt(np.mean(yt**2))),
           "terminated": bool(ro.terminated.any()),
           "terminated_at_step": ro.terminated_at}
    yf = ro.extra.get("y_filt")
    if yf is not None and ro.n_steps > start + 1:
        yf_, yr_, yt_ = _align_filtered(yf, ro.y_ref, ro.y_true, start)
        out["filtered_tracking_error_pct"] = _std_ratio_pct(yf_ - yr_, yt_)
        out["observer_error_pct"] = _std_ratio_pct(yf_ - yt_, yt_)
    return out


def _complete_periods(ro: Rollout, N: int, P: int) -> int:
    """Number of whole periods recorded (all of them unless the rollout stopped early)."""
    return min(P, ro.n_steps // N)


def _target_frf(spec: TaskSpec, an, lines, plant_params=None) -> np.ndarray:
    # the target of a fixed drawn plant (reset option plant_params) is its own linear part,
    # as the environment's y_ref
    Ad, Bd, Cr = spec.target(plant_params)
    f = an.freqs[lines.excited]
    return np.exp(2j * np.pi * f * spec.dt) * state_space_frf(Ad, Bd, Cr, 0.0, spec.dt, f)


def _bands(proto: Protocol) -> dict:
    bands = {"scoring": proto.band}
    if proto.extended_band is not None:
        bands["extended"] = proto.extended_band
    if proto.resonance_band is not None:
        bands["resonance"] = proto.resonance_band
    return bands


def sine_test(agent_factory, spec: TaskSpec, proto: Protocol, open_loop: bool = True,
              reset_options: dict | None = None,
              progress: bool = False) -> tuple[dict, Rollout, Rollout | None]:
    """The sine test of :func:`evaluate` alone: its record block and its rollouts.

    One sub-environment runs the task's sine for ``proto.sine_seconds`` with a fresh agent
    from ``agent_factory(spec, 1)`` (and, with ``open_loop``, open loop), on the seed
    ``proto.seed``; the figures skip the first ``proto.sine_transient_seconds``.  The
    block is the record's ``sine`` (the same figures as a full evaluation's, bitwise).

    Returns
    -------
    (dict, Rollout, Rollout or None)
        The ``sine`` block, the agent's rollout and the open loop's (None without it).
    """
    extra = dict(reset_options or {})
    n_out = round(proto.sine_seconds * spec.task.fs_outer)
    s_opts = {"task": "sine", "n_samples": n_out, **extra}
    tr = round(proto.sine_transient_seconds / spec.dt)

    def run(agent):
        env = make_vec(spec, 1)
        try:
            return rollout(agent, env, seed=proto.seed, options=s_opts, progress=progress)
        finally:
            env.close()

    ro_s = run(agent_factory(spec, 1))
    block = {"amplitude": spec.task.sine_amplitude, "amplitude_unit": spec.input_unit,
             "frequency": spec.task.sine_frequency, "seconds": proto.sine_seconds,
             **_sine_metrics(ro_s, tr)}
    ro_s_ol = None
    if open_loop:
        ro_s_ol = run(OpenLoopAgent(spec.observation_layout))
        block["open_loop"] = _sine_metrics(ro_s_ol, tr)
    return block, ro_s, ro_s_ol


def evaluate(agent_factory, env, protocol: Protocol | str = "thesis",
             agent_info: dict | None = None, open_loop: bool = True, sine: bool = True,
             progress: bool = False, command: list[str] | None = None,
             env_kwargs: dict | None = None, reset_options: dict | None = None) -> Evaluation:
    """Score an agent on a task with the distortion protocol and the sine test.

    Parameters
    ----------
    agent_factory : callable
        ``agent_factory(spec, n_envs) -> agent``: a fresh agent (SB3 ``predict`` protocol)
        for each rollout, built from the :class:`~fblin_gym.envs.spec.TaskSpec` of the
        vector environment it will act on (overrides applied).
    env : str or TaskSpec
        Registered id (``"module:id"`` form too) or a task spec, with any ``gym.make``
        overrides already applied (``env_spec(id).with_overrides(kc=1.2e8)``): they reach
        the agent through the spec and are stored in the record as ``env_overrides``.
    protocol : Protocol or str
        A :class:`Protocol` or the name of one of the task's protocols.
    agent_info : dict, optional
        Name and configuration of the agent (stored in the record).
    open_loop : bool
        Also run open loop on the same seeds (needed for suppression figures).
    sine : bool
        Run the sine test.
    progress : bool
        Show progress bars.
    command : list of str, optional
        The command line to store in the provenance.
    env_kwargs : dict, optional
        Deprecated: ``gym.make`` overrides applied to ``env`` once (pass the overridden
        spec instead).
    reset_options : dict, optional
        Extra ``reset`` options of every rollout, e.g. ``{"plant_params": {...}}`` to fix
        the plant of a perturbed task (the agent is not told); stored in the record.

    Returns
    -------
    Evaluation
    """
    t0 = time.perf_counter()
    spec = spec_with_env_kwargs(env, env_kwargs, "evaluate")  # validated before any work
    proto = spec.protocol(protocol) if isinstance(protocol, str) else protocol
    if not isinstance(proto, Protocol):
        raise TypeError(f"protocol must be a Protocol or a name, got {type(protocol).__name__}")
    R, P = proto.n_realisations, proto.n_periods
    extra = dict(reset_options or {})
    opts = {**proto.reset_options(), **extra}
    venv = make_vec(spec, R)
    N = (proto.n_points or spec.task.n_points) * spec.np_max

    def run(agent, options, n_envs=R):
        env_ = venv if n_envs == R else make_vec(spec, n_envs)
        try:
            return rollout(agent, env_, seed=proto.seed, options=options, progress=progress)
        finally:
            if env_ is not venv:
                env_.close()

    ro = run(agent_factory(spec, R), opts)
    lines = venv.unwrapped.task_lines[0].at_rate(1.0 / spec.dt)
    ro_ol = None
    if open_loop:
        ro_ol = run(OpenLoopAgent(spec.observation_layout), opts)
    # complete periods available to the analysis (fewer if some episode terminated)
    P_used = min(_complete_periods(ro, N, P),
                 _complete_periods(ro_ol, N, P) if ro_ol is not None else P)
    analysable = P_used - proto.n_transient >= 2
    an = an_ol = None
    summary = None
    bands = _bands(proto)
    if analysable:
        an = _analyse(ro, lines, P_used, N, proto.n_transient)
        if ro_ol is not None:
            an_ol = _analyse(ro_ol, lines, P_used, N, proto.n_transient)
        target = _target_frf(spec, an, lines, extra.get("plant_params"))
        summary = {k: _summary_block(an, b, an_ol, target) for k, b in bands.items()}
    metrics = _signal_metrics(ro, proto.n_transient * N)
    n_steps = ro.n_steps * R
    agent_s = ro.agent_seconds
    if ro.fused:  # agent and env ran in one compiled loop: subtract the open loop's time
        agent_s = (max(ro.wall_seconds - ro_ol.wall_seconds * ro.n_steps
                       / max(ro_ol.n_steps, 1), 0.0) if ro_ol is not None else None)
    metrics["agent_us_per_step"] = (1e6 * agent_s / max(n_steps, 1)
                                    if agent_s is not None else None)
    metrics["agent_seconds"] = agent_s
    metrics["agent_time"] = ("closed-loop rollout minus open-loop rollout (the agent ran "
                             "compiled with the environment)" if ro.fused else "predict calls")
    metrics["rollout_seconds"] = ro.wall_seconds
    f_max = 1.5 * max(b[1] for b in bands.values())
    record = {
        **RESULT_FORMAT,
        "env_id": spec.env_id,
        "agent": dict(agent_info or {"name": getattr(agent_factory, "__name__", "agent")}),
        "protocol": proto.to_dict(),
        "env_overrides": spec.overrides_json(),
        **({"reset_options": extra} if extra else {}),
        "summary": summary,
        "summary_periods": P_used if analysable else 0,
        "metrics": metrics,
        "spectra": {"agent": _spectra(an, f_max) if an is not None else None,
                    "open_loop": _spectra(an_ol, f_max) if an_ol is not None else None},
    }
    if open_loop:
        record["open_loop_metrics"] = _signal_metrics(ro_ol, proto.n_transient * N)
    venv.close()
    ro_s = ro_s_ol = None
    if sine:
        record["sine"], ro_s, ro_s_ol = sine_test(agent_factory, spec, proto,
                                                  open_loop=open_loop, reset_options=extra,
                                                  progress=progress)
    record["wall_seconds"] = time.perf_counter() - t0
    record["provenance"] = provenance(command)
    return Evaluation(record, ro, ro_ol, an, an_ol, ro_s, ro_s_ol, spec)
