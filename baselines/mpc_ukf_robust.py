"""Robust reference baseline: MPC+UKF that estimates the model's nonlinearity scales online.

The fixed baseline (:mod:`baselines.mpc_ukf`) cancels the identified ``E ζ(y)``; when the
plant's nonlinearity differs from the model's (a cubic gain 20 % off, no y² term), its UKF
and its cancellation are wrong together.  This agent augments the UKF (joint estimation,
:class:`fblin_gym.control.JointUKF`) with

* one scale ``θ_q`` per column of ``E`` (random walk, prior mean 1), used by the observer
  and by the law: the linearising MPC runs on ``E diag(θ̂)``, i.e. with the disturbance
  increments ``Δζ_q`` scaled by ``θ̂_q``;
* (``linear="matched"``, default) two relative corrections ``φ`` of the linear part, a
  stiffness-like and a damping-like feedback through ``B`` (observer only).  Without them
  a linear model error is absorbed by ``θ_y³`` and the scales are biased;
* (``disturbance=True``, off by default: no gain measured) an input disturbance.

Observer and law are one compiled call per step
(:func:`fblin_gym.control.observe_and_control_joint`).  Noise levels (:func:`robust_noise`)
come from the identification record stored with the model, not from tuning.  The MPC
weights and the state process noise are the task's tuning, as for ``mpc-ukf``; with
``theta_std=0, theta_walk=0, linear=None`` the agent is ``mpc-ukf`` (bitwise).
"""

from __future__ import annotations

import numpy as np

from fblin_gym._validate import as_float
from fblin_gym.control import (
    JointUKF,
    LinearisingMPC,
    disturbance_gain,
    observe_and_control_joint,
    ukf_noise,
)
from fblin_gym.envs import TaskSpec
from fblin_gym.ident import PNLSSModel

from .mpc_ukf import load_model_arg, observer_noise

__all__ = ["MPCUKFRobustAgent", "make_mpc_ukf_robust", "robust_noise"]


def robust_noise(model: PNLSSModel, spec: TaskSpec) -> dict:
    """Prior and random-walk levels of the scales (and the disturbance) from the model file.

    Parameters
    ----------
    model : PNLSSModel
        Identified model with ``meta["fit"]`` (``err_nl_pct``, ``err_bla_pct``: validation
        errors of the PNLSS model and of the best linear approximation, % of the output
        RMS) and ``meta["data"]`` (``y_std``, ``u_rms``, ``n_points``, ``n_periods_total``,
        ``n_transient``, ``n_realisations_est``: the identification record).
    spec : TaskSpec

    Returns
    -------
    dict
        ``theta_std`` (prior σ of every θ), ``theta_walk`` (σ of its random walk per
        sample), ``d_std``, ``d_walk`` (the same for the input disturbance [input unit]),
        and the figures they came from.

    Notes
    -----
    * The linear model leaves ``err_bla`` of the output unexplained, the PNLSS model
      ``err_nl``: the nonlinear terms explain ``err_bla`` and are wrong by at most
      ``err_nl``, so a scale θ is known to ``σ_θ = err_nl / err_bla`` (Duffing 2.6 %, beam
      2.0 %).
    * The identification record held ``N_id`` steady samples (realisations × periods after
      the transient × points); the model is one fit of it, so the scales may drift by
      ``σ_θ`` over such a record: random-walk variance ``σ_θ² / N_id`` per sample.
    * The linear part (matched corrections ``φ``, relative) is known to the model's output
      error: ``σ_φ = err_nl``; same random-walk rule.
    * The output error ``err_nl · y_std`` is, referred to the input, an input error of
      ``σ_d = err_nl · u_rms``; same random-walk rule.
    """
    fit = model.meta.get("fit") or {}
    data = model.meta.get("data") or {}
    try:
        e_nl = float(fit["err_nl_pct"]) / 100.0
        e_bla = float(fit["err_bla_pct"]) / 100.0
        n_id = (int(data["n_realisations_est"]) * int(data["n_points"])
                * (int(data["n_periods_total"]) - int(data["n_transient"])))
        u_rms = float(data["u_rms"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError("the model carries no identification record (meta['fit'] "
                         "err_nl_pct/err_bla_pct, meta['data'] n_points/...); pass theta_std, "
                         "theta_walk and lin_std, lin_walk (or linear=None)") from exc
    if not (0 < e_nl < e_bla and n_id > 0):
        raise ValueError(f"identification record not usable: err_nl={e_nl}, err_bla={e_bla}, "
                         f"N_id={n_id}")
    theta_std = e_nl / e_bla
    d_std = e_nl * u_rms
    return {"theta_std": theta_std, "theta_walk": theta_std / np.sqrt(n_id),
            "lin_std": e_nl, "lin_walk": e_nl / np.sqrt(n_id),
            "d_std": d_std, "d_walk": d_std / np.sqrt(n_id), "err_nl": e_nl, "err_bla": e_bla,
            "n_id": n_id, "u_rms": u_rms}


class MPCUKFRobustAgent:
    """Batched MPC + joint UKF (state, nonlinearity scales, linear corrections, disturbance).

    Parameters
    ----------
    model : PNLSSModel
        Prediction and observer model at the environment's agent rate.
    spec : TaskSpec
        The spec of the environment the agent acts on (rates, noise, layout, tuning).
    n_envs : int
    Q, R_delta, q_ratio : float, optional
        MPC weights and state process noise (default: the task's tuning).
    estimate : "all", "none" or sequence of str/int
        Columns of ``E`` whose scale is estimated (basis labels such as ``"y^3"``).
    theta_std, theta_walk : float, optional
        Prior σ and random-walk σ per sample of every scale (default:
        :func:`robust_noise`).  ``0`` and ``0`` freeze the scales at 1: the agent is then
        ``mpc-ukf``.
    disturbance : bool
        Also estimate an input disturbance (offset-free MPC).
    d_std, d_walk : float, optional
        Its prior σ and random-walk σ per sample (default: :func:`robust_noise`).
    disturbance_feedforward : bool
        Add the estimated disturbance increment to the MPC prediction.
    linear : {"matched", None}
        Estimate the matched linear corrections (observer only).
    lin_std, lin_walk : float, optional
        Their prior σ and random-walk σ per sample (default: :func:`robust_noise`).
    feedthrough : {"thesis", "sampled"}
    name : str
    """

    def __init__(self, model: PNLSSModel, spec: TaskSpec, n_envs: int, Q: float | None = None,
                 R_delta: float | None = None, q_ratio: float | None = None, estimate="all",
                 theta_std: float | None = None, theta_walk: float | None = None,
                 disturbance: bool = False, d_std: float | None = None,
                 d_walk: float | None = None, disturbance_feedforward: bool = False,
                 linear: str | None = "matched", lin_std: float | None = None,
                 lin_walk: float | None = None, feedthrough: str = "thesis",
                 name: str = "mpc-ukf-robust"):
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"spec must be a TaskSpec, got {type(spec).__name__}")
        spec.check_model(model)  # rate, the plant its meta names, gains
        for k, v in (("disturbance", disturbance),
                     ("disturbance_feedforward", disturbance_feedforward)):
            if not isinstance(v, bool):
                raise TypeError(f"{k} must be true or false, got {v!r}")
        if disturbance_feedforward and not disturbance:
            raise ValueError("disturbance_feedforward needs disturbance=True")
        tuning = spec.tuning
        if tuning is None and (Q is None or R_delta is None or q_ratio is None):
            raise ValueError(f"{spec.env_id} has no baseline tuning: pass Q, R_delta and q_ratio")
        self.Q = tuning.Q if Q is None else as_float("Q", Q, gt=0)
        self.R_delta = tuning.R_delta if R_delta is None else as_float("R_delta", R_delta, gt=0)
        self.q_ratio = tuning.q_ratio if q_ratio is None else as_float("q_ratio", q_ratio, gt=0)
        sigma = observer_noise(spec)
        if sigma <= 0:
            raise ValueError(f"{spec.env_id} is noiseless: the joint UKF needs measurement "
                             "noise (use mpc-oracle on Ideal envs)")
        if linear not in ("matched", None):
            raise ValueError(f"linear must be 'matched' or None, got {linear!r}")
        need = theta_std is None or theta_walk is None or (
            disturbance and (d_std is None or d_walk is None)) or (
            linear is not None and (lin_std is None or lin_walk is None))
        derived = robust_noise(model, spec) if need else {}
        self.theta_std = derived["theta_std"] if theta_std is None else as_float(
            "theta_std", theta_std, ge=0)
        self.theta_walk = derived["theta_walk"] if theta_walk is None else as_float(
            "theta_walk", theta_walk, ge=0)
        if (self.theta_std == 0) != (self.theta_walk == 0):
            raise ValueError("theta_std and theta_walk must both be 0 (frozen scales) or both "
                             "> 0")
        if self.theta_std == 0:
            estimate = "none"
        self.d_std = self.d_walk = None
        if disturbance:
            self.d_std = derived["d_std"] if d_std is None else as_float("d_std", d_std, gt=0)
            self.d_walk = derived["d_walk"] if d_walk is None else as_float("d_walk", d_walk,
                                                                            ge=0)
        self.lin_std = self.lin_walk = None
        if linear is not None:
            self.lin_std = derived["lin_std"] if lin_std is None else as_float(
                "lin_std", lin_std, gt=0)
            self.lin_walk = derived["lin_walk"] if lin_walk is None else as_float(
                "lin_walk", lin_walk, ge=0)
        self.model = model
        self.spec = spec
        self.n_envs = int(n_envs)
        self.lay = spec.observation_layout
        self.mpc = LinearisingMPC(model, self.Q, self.R_delta, spec.np_max, feedthrough)
        self.mpc.reset(self.n_envs)
        Qu, Ru = ukf_noise(model.order, sigma, self.q_ratio)
        self.ukf = JointUKF(model, Qu, Ru, estimate=estimate, Q_theta=self.theta_walk ** 2,
                            P0_theta=self.theta_std ** 2, disturbance=disturbance,
                            Q_d=(self.d_walk or 0.0) ** 2, P0_d=(self.d_std or 0.0) ** 2,
                            linear=linear, Q_lin=(self.lin_walk or 0.0) ** 2,
                            P0_lin=(self.lin_std or 0.0) ** 2)
        self.ukf.reset(np.zeros((self.n_envs, model.order)))
        self.dff = disturbance_feedforward
        self._Su0 = disturbance_gain(self.mpc) if self.dff else np.zeros(spec.np_max)
        self._d_prev = np.zeros((self.n_envs, self.ukf.n_d))
        self._y_filt = np.zeros(self.n_envs)
        labels = model.basis.labels
        self._theta_keys = [f"theta_{labels[q]}" for q in self.ukf.estimate]
        self.config = {"agent": name, "Q": self.Q, "R_delta": self.R_delta,
                       "q_ratio": self.q_ratio, "observer_noise": sigma,
                       "estimate": [labels[q] for q in self.ukf.estimate],
                       "theta_std": self.theta_std, "theta_walk": self.theta_walk,
                       "disturbance": disturbance, "d_std": self.d_std, "d_walk": self.d_walk,
                       "disturbance_feedforward": disturbance_feedforward,
                       "linear": linear, "lin_std": self.lin_std, "lin_walk": self.lin_walk,
                       "noise_from": "identification record" if derived else "given",
                       "feedthrough": feedthrough, "model": dict(model.meta)}

    def _reset_rows(self, rows: np.ndarray) -> None:
        n = self.model.order
        if rows.size == self.n_envs:
            self.mpc.reset(self.n_envs)
            self.ukf.reset(np.zeros((self.n_envs, n)))
        else:
            self.mpc.reset_plants(rows)
            self.ukf.reset_plants(rows, np.zeros((rows.size, n)))
        self._d_prev[rows] = 0.0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for a batch of observations, shape (n_envs, obs_dim) → (n_envs, 1)."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[0] != self.n_envs:
            raise ValueError(f"observation must have shape ({self.n_envs}, obs_dim), "
                             f"got {obs.shape}")
        if episode_start is not None and np.any(episode_start):
            self._reset_rows(np.flatnonzero(episode_start))
        lay = self.lay
        y_meas = np.ascontiguousarray(obs[:, lay["y_meas"].start])
        u_prev = np.ascontiguousarray(obs[:, lay["u_prev"].start])
        i = obs[:, lay["i"].start].astype(np.int64)
        preview = np.ascontiguousarray(obs[:, lay["y_ref_preview"]])
        u, self._y_filt = observe_and_control_joint(
            self.mpc, self.ukf, y_meas, u_prev, i, preview, self._d_prev, self._Su0, self.dff)
        return u[:, None], state

    @property
    def theta(self) -> np.ndarray:
        """Current scale estimates, shape (n_envs, n_θ)."""
        return self.ukf.theta

    def record(self) -> dict:
        """Per-step values to record: the filtered output and the scale estimates."""
        out = {"y_filt": self._y_filt}
        n = self.model.order
        for j, k in enumerate(self._theta_keys):
            out[k] = self.ukf._Z[:, n + j].copy()
        for j in range(self.ukf.n_lin):
            out[f"phi_{j}"] = self.ukf._Z[:, n + self.ukf.n_theta + j].copy()
        if self.ukf.n_d:
            out["d_hat"] = self.ukf._Z[:, -1].copy()
        return out


def make_mpc_ukf_robust(spec: TaskSpec, n_envs: int, model=None, *, Q: float | None = None,
                        R_delta: float | None = None, q_ratio: float | None = None,
                        estimate="all", theta_std: float | None = None,
                        theta_walk: float | None = None, disturbance: bool = False,
                        d_std: float | None = None, d_walk: float | None = None,
                        disturbance_feedforward: bool = False,
                        linear: str | None = "matched", lin_std: float | None = None,
                        lin_walk: float | None = None,
                        feedthrough: str = "thesis") -> MPCUKFRobustAgent:
    """Robust MPC + joint UKF with an identified model (default: the task's committed model).

    Noise levels default to :func:`robust_noise` of the model; ``theta_std=0,
    theta_walk=0, linear=None`` gives the fixed ``mpc-ukf``.
    """
    m = load_model_arg(model, spec)
    return MPCUKFRobustAgent(m, spec, n_envs, Q=Q, R_delta=R_delta, q_ratio=q_ratio,
                             estimate=estimate, theta_std=theta_std, theta_walk=theta_walk,
                             disturbance=disturbance, d_std=d_std, d_walk=d_walk,
                             disturbance_feedforward=disturbance_feedforward, linear=linear,
                             lin_std=lin_std, lin_walk=lin_walk, feedthrough=feedthrough)
