"""The evaluation protocol that scores any agent (SPEC.md section 4).

``evaluate`` runs the distortion protocol — R realisations × P periods of the
environment's odd random-phase multisine, one realisation per sub-environment of the
native vector environment — for the agent and, on the same seeds, open loop; then the
sine test.  It returns a result record (JSON-ready dict, schema in the README) and the
raw artefacts (rollouts and analyses) for plots and rerun logging.

Alignment: the rollout records ``y[:, t] = y(t+1)`` against ``v[:, t]``, a one-sample
advance, so the target FRF used for the linear-dynamics deviation is
``z·C (zI − Ad)⁻¹ Bd`` with ``z = e^{jωΔt}``.
"""

from __future__ import annotations

import dataclasses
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
from ..envs.registration import ENVS
from .agents import OpenLoopAgent
from .results import RESULT_FORMAT, provenance
from .rollout import Rollout, make_vec, rollout

__all__ = ["PROTOCOL_NAMES", "Evaluation", "Protocol", "evaluate", "get_protocol"]

PROTOCOL_NAMES = ("thesis", "quick")


@dataclass(frozen=True)
class Protocol:
    """A distortion-analysis protocol.

    Attributes
    ----------
    name : str
        ``"thesis"`` (the thesis' sizes) or ``"quick"`` (reduced, for tests).
    n_realisations, n_periods, n_transient : int
        R, P and the leading periods dropped as transient.
    seed : int
        Sub-environment ``j`` is reset with ``seed + j`` (agent and open loop alike).
    band : tuple of float
        Scoring band (f_lo, f_hi] [Hz].
    extended_band : tuple of float or None
        A second band reported beside the scoring band.
    resonance_band : tuple of float or None
        A band around the (stiffened) first resonance, reported as ``resonance``.
    n_points : int or None
        Outer samples per period (None: the environment default).
    rms : float or None
        Multisine RMS (None: the environment default).
    sine_seconds, sine_transient_seconds : float
        Duration of the sine test and the leading part excluded from its error.
    """

    name: str
    n_realisations: int
    n_periods: int
    band: tuple[float, float]
    n_transient: int = 1
    seed: int = 0
    extended_band: tuple[float, float] | None = None
    resonance_band: tuple[float, float] | None = None
    n_points: int | None = None
    rms: float | None = None
    # The target's rigid mode has 2.24 % damping (time constant ≈ 2 s): the first 5 s
    # of the sine test are a transient, measured to add ≈ 4 % to the steady-state error.
    sine_seconds: float = 10.0
    sine_transient_seconds: float = 5.0

    def __post_init__(self):
        if self.n_realisations < 1:
            raise ValueError(f"n_realisations must be >= 1, got {self.n_realisations}")
        if self.n_periods - self.n_transient < 2:
            raise ValueError("need n_periods - n_transient >= 2 for a noise estimate, got "
                             f"n_periods={self.n_periods}, n_transient={self.n_transient}")

    def replace(self, **changes) -> Protocol:
        """Copy with fields replaced."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return dataclasses.asdict(self)

    def reset_options(self) -> dict:
        """``reset`` options of the multisine task."""
        opts = {"task": "multisine", "n_periods": self.n_periods}
        if self.n_points is not None:
            opts["n_points"] = self.n_points
        if self.rms is not None:
            opts["rms"] = self.rms
        return opts


# Benchmark task per environment: the thesis protocol and its scoring bands.
_THESIS = {
    "duffing": dict(n_realisations=10, n_periods=5, band=(0.0, 14.0)),
    # beam: the rigid-body mode sits at 3.6 Hz (linear) / ≈ 5.4 Hz (stiffened, open loop)
    "beam": dict(n_realisations=5, n_periods=4, band=(0.0, 15.0), extended_band=(0.0, 50.0),
                 resonance_band=(3.0, 8.0)),
}
_QUICK = {
    "duffing": dict(n_realisations=3, n_periods=3, n_points=1000, sine_seconds=4.0,
                    sine_transient_seconds=2.0),
    "beam": dict(n_realisations=3, n_periods=3, n_points=820, sine_seconds=4.0,
                 sine_transient_seconds=2.0),
}


def _family(env_id: str) -> str:
    if env_id not in ENVS:
        raise ValueError(f"unknown environment id {env_id!r}; registered: {sorted(ENVS)}")
    return "beam" if "Beam" in env_id else "duffing"


def get_protocol(env_id: str, name: str = "thesis", **overrides) -> Protocol:
    """The named protocol for ``env_id`` (``"thesis"`` or ``"quick"``), with overrides."""
    if name not in PROTOCOL_NAMES:
        raise ValueError(f"protocol must be one of {PROTOCOL_NAMES}, got {name!r}")
    fam = _family(env_id)
    kw = dict(_THESIS[fam])
    if name == "quick":
        kw.update(_QUICK[fam])
    kw.update(overrides)
    return Protocol(name=name, **kw)


@dataclass
class Evaluation:
    """Result record plus the artefacts behind it (for plots and rerun)."""

    record: dict
    agent_rollout: Rollout
    open_loop_rollout: Rollout | None
    agent_analysis: object
    open_loop_analysis: object | None
    sine_rollout: Rollout | None
    sine_open_loop: Rollout | None


def _periods(x: np.ndarray, P: int) -> np.ndarray:
    R, T = x.shape
    return x.reshape(R, P, T // P)


def _std_ratio_pct(num: np.ndarray, den: np.ndarray) -> float:
    return float(100.0 * np.std(num) / np.std(den))


def _spectra(analysis, f_max: float) -> dict:
    """Per-line levels (dB, 4 decimals) up to ``f_max`` for the record."""
    out = {}
    for kind in ("excited", "odd", "even"):
        _bins, freq, level, noise = analysis.line_data(kind, band=(0.0, f_max))
        out[kind] = {"freq": np.round(freq, 6).tolist(),
                     "level_db": np.round(10 * np.log10(np.maximum(level, 1e-300)), 4).tolist(),
                     "noise_db": np.round(10 * np.log10(np.maximum(noise, 1e-300)), 4).tolist()}
    return out


def _analyse(ro: Rollout, lines, P: int, n_transient: int):
    return distortion_analysis(_periods(ro.v, P), _periods(ro.y_meas, P), lines,
                               n_transient=n_transient)


def _summary_block(an, band, an_ol, target_frf) -> dict:
    s = summarise(an, band).to_dict()
    if an_ol is not None:
        s["open_loop"] = summarise(an_ol, band).to_dict()
        sup = suppression(summarise(an_ol, band), summarise(an, band))
        s["suppression_odd"], s["suppression_even"], s["suppression_tot"] = (
            sup["odd"], sup["even"], sup["tot"])
    s["linear_dynamics_deviation_db"] = linear_dynamics_deviation(an, target_frf, band)
    return s


def _signal_metrics(ro: Rollout, P: int, n_transient: int) -> dict:
    N = ro.n_steps // P
    sl = slice(n_transient * N, None)
    u, v = ro.u[:, sl], ro.v[:, sl]
    yt, yr, ym = ro.y_true[:, sl], ro.y_ref[:, sl], ro.y_meas[:, sl]
    m = {"linear_tracking_error_pct": _std_ratio_pct(yt - yr, yr),
         "output_rms_m": float(np.sqrt(np.mean(ym**2))),
         "true_output_rms_m": float(np.sqrt(np.mean(yt**2))),
         "effort_rms_ratio": float(np.sqrt(np.mean(u**2)) / np.sqrt(np.mean(v**2))),
         "u_max_abs": float(np.max(np.abs(u))),
         "n_clipped": int(ro.n_clipped.sum()),
         "clipped_pct": float(100 * ro.n_clipped.sum() / ro.u.size),
         "terminated": bool(ro.terminated.any())}
    yf = ro.extra.get("y_filt")
    if yf is not None:
        # extra[:, t] is at sample t while y_true/y_ref[:, t] are at t+1: shift by one
        yf_, yr_, yt_ = _align_filtered(yf, ro.y_ref, ro.y_true, n_transient * N)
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
    sl = slice(transient_steps, None)
    yt, yr = ro.y_true[:, sl], ro.y_ref[:, sl]
    out = {"tracking_error_pct": _std_ratio_pct(yt - yr, yt),
           "u_max_abs": float(np.max(np.abs(ro.u[:, sl]))),
           "output_rms_m": float(np.sqrt(np.mean(yt**2)))}
    yf = ro.extra.get("y_filt")
    if yf is not None:
        yf_, yr_, yt_ = _align_filtered(yf, ro.y_ref, ro.y_true, transient_steps)
        out["filtered_tracking_error_pct"] = _std_ratio_pct(yf_ - yr_, yt_)
        out["observer_error_pct"] = _std_ratio_pct(yf_ - yt_, yt_)
    return out


def evaluate(agent_factory, env_id: str, protocol: Protocol | str = "thesis",
             agent_info: dict | None = None, open_loop: bool = True, sine: bool = True,
             progress: bool = False, command: list[str] | None = None,
             env_kwargs: dict | None = None) -> Evaluation:
    """Score an agent on ``env_id`` with the distortion protocol and the sine test.

    Parameters
    ----------
    agent_factory : callable
        ``agent_factory(n_envs) -> agent``; a fresh agent (SB3 ``predict`` protocol) for
        each rollout.
    env_id : str
        Registered environment id.
    protocol : Protocol or str
        A :class:`Protocol` or a name for :func:`get_protocol`.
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
        ``gym.make_vec`` overrides (e.g. another ``plant``); stored in the record.

    Returns
    -------
    Evaluation
    """
    t0 = time.perf_counter()
    proto = get_protocol(env_id, protocol) if isinstance(protocol, str) else protocol
    env_kwargs = dict(env_kwargs or {})
    R, P = proto.n_realisations, proto.n_periods
    opts = proto.reset_options()
    venv = make_vec(env_id, R, **env_kwargs)
    spec = venv.unwrapped.spec_

    def run(agent, options, n_envs=R):
        env = venv if n_envs == R else make_vec(env_id, n_envs, **env_kwargs)
        return rollout(agent, env_id, n_envs, proto.seed, options=options, env=env,
                       progress=progress)

    ro = run(agent_factory(R), opts)
    lines = venv.unwrapped.task_lines[0].at_rate(1.0 / spec.dt)
    an = _analyse(ro, lines, P, proto.n_transient)
    ro_ol = an_ol = None
    if open_loop:
        ro_ol = run(OpenLoopAgent(spec.observation_layout), opts)
        an_ol = _analyse(ro_ol, lines, P, proto.n_transient)
    Ad, Bd, Cr = spec.target()
    z = np.exp(2j * np.pi * an.freqs[lines.excited] * spec.dt)
    target = z * state_space_frf(Ad, Bd, Cr, 0.0, spec.dt, an.freqs[lines.excited])

    bands = {"scoring": proto.band}
    if proto.extended_band is not None:
        bands["extended"] = proto.extended_band
    if proto.resonance_band is not None:
        bands["resonance"] = proto.resonance_band
    summary = {k: _summary_block(an, b, an_ol, target) for k, b in bands.items()}
    metrics = _signal_metrics(ro, P, proto.n_transient)
    n_steps = ro.n_steps * R
    metrics["agent_us_per_step"] = 1e6 * ro.agent_seconds / n_steps
    metrics["agent_seconds"] = ro.agent_seconds
    metrics["rollout_seconds"] = ro.wall_seconds
    f_max = 1.5 * max(b[1] for b in bands.values())
    record = {
        **RESULT_FORMAT,
        "env_id": env_id,
        "agent": dict(agent_info or {"name": getattr(agent_factory, "__name__", "agent")}),
        "protocol": proto.to_dict(),
        "env_kwargs": {k: repr(v) for k, v in env_kwargs.items()},
        "summary": summary,
        "metrics": metrics,
        "spectra": {"agent": _spectra(an, f_max),
                    "open_loop": _spectra(an_ol, f_max) if an_ol is not None else None},
    }
    if open_loop:
        record["open_loop_metrics"] = _signal_metrics(ro_ol, P, proto.n_transient)
    ro_s = ro_s_ol = None
    if sine:
        n_out = round(proto.sine_seconds * spec.task.fs_outer)
        s_opts = {"task": "sine", "n_samples": n_out}
        tr = round(proto.sine_transient_seconds / spec.dt)
        ro_s = run(agent_factory(1), s_opts, n_envs=1)
        record["sine"] = {"amplitude": spec.task.sine_amplitude,
                          "frequency": spec.task.sine_frequency,
                          "seconds": proto.sine_seconds, **_sine_metrics(ro_s, tr)}
        if open_loop:
            ro_s_ol = run(OpenLoopAgent(spec.observation_layout), s_opts, n_envs=1)
            record["sine"]["open_loop"] = _sine_metrics(ro_s_ol, tr)
    venv.close()
    record["wall_seconds"] = time.perf_counter() - t0
    record["provenance"] = provenance(command)
    return Evaluation(record, ro, ro_ol, an, an_ol, ro_s, ro_s_ol)
