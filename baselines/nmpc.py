"""Nonlinear MPC agents, the peers of ``mpc-ukf`` and ``mpc-oracle`` (needs CasADi).

Per agent sample ``i`` of outer period ``k`` (observation layout: fblin_gym.envs.core)::

    x̂(i)  = UKF.step(u(i−1), y_meas(i))                   # nmpc (or the true state)
    u(i)  = NMPC.step(x̂(i), y_ref(i+1 … Np_max | k), i, u(i−1))

The NMPC (:class:`fblin_gym.control.nmpc.NonlinearMPC`) predicts with the nonlinear PNLSS
model itself (multiple shooting, one Gauss–Newton step per sample from the shifted previous
solution, input bounds as constraints); the linearising MPC of ``mpc-ukf`` predicts with
its linear part plus the disturbance estimate evaluated on the references.  Everything
else is shared: model, UKF, weights (the task's tuning), dynamic horizon, integral action.

``nmpc``
    The task's identified model (``--model FILE`` for another) and the UKF exactly as
    ``mpc-ukf`` builds it.
``nmpc-oracle``
    The exact ZOH model of the true plant and the true state of an Ideal environment, as
    ``mpc-oracle``.
"""

from __future__ import annotations

import numpy as np

from fblin_gym._validate import as_float
from fblin_gym.control import UKF, ukf_noise
from fblin_gym.control.nmpc import NonlinearMPC, import_casadi
from fblin_gym.envs import TaskSpec
from fblin_gym.ident import PNLSSModel

from .mpc_ukf import check_model_observer, exact_zoh_model, load_model_arg, observer_noise

__all__ = ["NMPCAgent", "make_nmpc", "make_nmpc_oracle"]


class NMPCAgent:
    """Batched NMPC agent (one warm-started problem per sub-environment), SB3 ``predict``.

    Parameters
    ----------
    model : PNLSSModel
        Prediction (and observer) model at the environment's agent rate.
    spec : TaskSpec
        The spec of the environment the agent acts on (rates, bound, noise, layout, tuning).
    n_envs : int
    Q, R_delta : float, optional
        MPC weights (default: the task's tuning).
    q_ratio : float, optional
        Q_UKF = q_ratio·σ²·I (default: the task's tuning).
    observer : {"ukf", "true-state"}
    iterations : int
        Gauss–Newton steps per sample (1: the real-time iteration).
    jit : bool
        Compile the per-sample problem with the C compiler.
    name : str
        Name stored in the configuration.
    """

    def __init__(self, model: PNLSSModel, spec: TaskSpec, n_envs: int, Q: float | None = None,
                 R_delta: float | None = None, q_ratio: float | None = None,
                 observer: str = "ukf", iterations: int = 1, jit: bool = True,
                 name: str = "nmpc"):
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"spec must be a TaskSpec, got {type(spec).__name__}")
        if not isinstance(model, PNLSSModel):
            raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
        lay = check_model_observer(model, spec, observer)
        tuning = spec.tuning
        if tuning is None and (Q is None or R_delta is None or
                               (observer == "ukf" and q_ratio is None)):
            raise ValueError(f"{spec.env_id} has no baseline tuning: pass Q, R_delta and q_ratio")
        self.Q = tuning.Q if Q is None else as_float("Q", Q, gt=0)
        self.R_delta = tuning.R_delta if R_delta is None else as_float("R_delta", R_delta, gt=0)
        self.model = model
        self.spec = spec
        self.n_envs = int(n_envs)
        self.lay = lay
        self.observer = observer
        self.nmpc = NonlinearMPC(model, self.Q, self.R_delta, spec.np_max, spec.u_max,
                                 iterations=iterations, jit=jit)
        self.nmpc.reset(self.n_envs)
        self.ukf = None
        sigma = None
        q_ratio_used = None
        if observer == "ukf":
            q_ratio_used = tuning.q_ratio if q_ratio is None else as_float("q_ratio", q_ratio,
                                                                           gt=0)
            sigma = observer_noise(spec)
            if sigma <= 0:
                raise ValueError(f"{spec.env_id} is noiseless: use observer='true-state'")
            Qu, Ru = ukf_noise(model.order, sigma, q_ratio_used)
            self.ukf = UKF(model, Qu, Ru)
            self.ukf.reset(np.zeros((self.n_envs, model.order)))
        self._y_filt = np.zeros(self.n_envs)
        self.config = {"agent": name, "Q": self.Q, "R_delta": self.R_delta,
                       "q_ratio": q_ratio_used, "observer_noise": sigma, "observer": observer,
                       "iterations": self.nmpc.problem.iterations,
                       "compiled": self.nmpc.problem.compiled, "model": dict(model.meta)}

    def _reset_rows(self, rows: np.ndarray) -> None:
        if rows.size == self.n_envs:
            self.nmpc.reset(self.n_envs)
            if self.ukf is not None:
                self.ukf.reset(np.zeros((self.n_envs, self.model.order)))
        else:
            self.nmpc.reset_plants(rows)
            if self.ukf is not None:
                self.ukf.reset_plants(rows, np.zeros((rows.size, self.model.order)))

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for a batch of observations, shape (n_envs, obs_dim) → (n_envs, 1)."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[0] != self.n_envs:
            raise ValueError(f"observation must have shape ({self.n_envs}, obs_dim), "
                             f"got {obs.shape}")
        if episode_start is not None and np.any(episode_start):
            self._reset_rows(np.flatnonzero(episode_start))
        lay = self.lay
        u_prev = np.ascontiguousarray(obs[:, lay["u_prev"].start])
        i = obs[:, lay["i"].start].astype(np.int64)
        preview = obs[:, lay["y_ref_preview"]]
        if self.ukf is not None:
            y_meas = np.ascontiguousarray(obs[:, lay["y_meas"].start])
            x_hat, self._y_filt = self.ukf.step(u_prev, y_meas)
        else:
            x_hat = obs[:, lay["x_true"]]
        u = self.nmpc.step(x_hat, preview, i, u_prev)
        return u[:, None], state

    def record(self) -> dict:
        """Per-step values to record: the UKF's filtered output ŷ (nothing without a UKF)."""
        return {"y_filt": self._y_filt.copy()} if self.ukf is not None else {}


def make_nmpc(spec: TaskSpec, n_envs: int, model=None, *, Q: float | None = None,
              R_delta: float | None = None, q_ratio: float | None = None,
              iterations: int = 1, jit: bool = True) -> NMPCAgent:
    """NMPC + UKF with an identified model (default: the task's committed model)."""
    import_casadi()
    m = load_model_arg(model, spec)
    return NMPCAgent(m, spec, n_envs, Q=Q, R_delta=R_delta, q_ratio=q_ratio,
                     observer="ukf", iterations=iterations, jit=jit, name="nmpc")


def make_nmpc_oracle(spec: TaskSpec, n_envs: int, model=None, *, Q: float | None = None,
                     R_delta: float | None = None, iterations: int = 1,
                     jit: bool = True) -> NMPCAgent:
    """NMPC oracle: exact ZOH model of the true plant and the true state (Ideal envs)."""
    if model is not None:
        raise ValueError("the oracle builds its own model; do not pass --model")
    import_casadi()
    return NMPCAgent(exact_zoh_model(spec), spec, n_envs, Q=Q, R_delta=R_delta,
                     observer="true-state", iterations=iterations, jit=jit,
                     name="nmpc-oracle")
