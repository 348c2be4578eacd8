"""The reference baseline: linearising MPC with integral action fed by a UKF (thesis ch. 2).

Per agent sample ``i`` of outer period ``k`` (observation layout: fblin_gym.envs.core)::

    x̂(i), ŷ(i) = UKF.step(u(i−1), y_meas(i))            # observer="ukf"
    u(i)       = MPC.step(x̂(i), ŷ(i), y_ref(i+1 … Np_max | k), i, u(i−1))

Configurations
--------------
``reference="env"`` (default)
    Track the environment's preview of the true target (the plant's linear part).
``reference="model"``
    The thesis' variant: build y_ref from the agent's own model's linear part (1.6)
    driven by the observed v(k).
``observer="ukf"`` (default) / ``"true-state"``
    State from the UKF on the measured output, or the true state of an Ideal env (the
    model's state must then be the plant's physical state, as in the oracle).
``oracle``
    :func:`make_oracle`: the exact ZOH discretisation of the true plant (3.2) as model
    and the true state (thesis 3.1, Ideal environments).

Tuning: the task's :attr:`~fblin_gym.envs.spec.TaskSpec.tuning` (thesis Tables 3.2, 4.1:
Duffing Q = 1e12, R_Δ = 1, Q_UKF = 0.05 R_UKF I; beam Q = 3e8, R_Δ = 1, Q_UKF = 10 R_UKF I);
R_UKF = σ² of the environment's noise (after any ``noise_std`` override).
"""

from __future__ import annotations

import numpy as np

from fblin_gym._validate import as_float
from fblin_gym.control import (
    UKF,
    LinearisingMPC,
    kernel_state,
    observe_and_control,
    ukf_noise,
)
from fblin_gym.envs import TaskSpec
from fblin_gym.ident import PNLSSModel
from fblin_gym.systems import LureSystem, zoh, zoh_input_matrix

__all__ = ["MPCUKFAgent", "check_model_observer", "exact_zoh_model", "load_model_arg",
           "make_mpc_ukf", "make_oracle", "observer_noise"]


def exact_zoh_model(spec: TaskSpec, plant: LureSystem | None = None) -> PNLSSModel:
    """The true plant of a task in the model class (1.3): exact ZOH of (3.2).

    ``A, B`` and the nonlinearity's input matrix ``E`` are ZOH-discretised at the agent
    rate ``spec.dt`` (ζ(y) held over a sample); ``C``, ``D`` unchanged; the state is the
    plant's physical state.  Only for plants that are their continuous Lur'e form
    (``plant.exact_lure``), with built-in basis terms.

    Parameters
    ----------
    spec : TaskSpec
        The task the agent acts on (its plant and rate, overrides applied).
    plant : LureSystem, optional
        Another continuous plant to discretise (default ``spec.plant``).
    """
    p = spec.plant if plant is None else plant
    if not p.exact_lure or not len(p.continuous_lure().basis):
        raise ValueError(f"{spec.env_id}: the exact-ZOH model needs a continuous Lur'e plant "
                         "with a nonlinearity")
    p = p.continuous_lure()
    if p.basis.has_user:
        raise ValueError(f"{spec.env_id}: the plant has a user basis term, which a model "
                         "cannot carry; pass --model")
    Ad, Bd = zoh(p.A, p.B, spec.dt)
    Ed = zoh_input_matrix(p.A, p.E, spec.dt)
    return PNLSSModel(Ad, Bd, p.C, p.D, Ed, p.basis, spec.dt,
                      meta={"source": "exact ZOH of the true plant", "env_id": spec.env_id,
                            "env_overrides": spec.overrides_json()})


def observer_noise(spec: TaskSpec) -> float:
    """Measurement-noise σ the UKF assumes: the tuning's, else the environment's."""
    t = spec.tuning
    return t.observer_noise if t is not None and t.observer_noise is not None else spec.noise_std


def check_model_observer(model: PNLSSModel, spec: TaskSpec, observer: str) -> dict:
    """Check that a model-based agent's model and observer fit the task; its layout.

    The model's sample time is the agent rate; ``observer`` is ``"ukf"`` or
    ``"true-state"``, the latter only on an Ideal environment with the model in the plant's
    state coordinates.  Returns the task's observation layout.
    """
    spec.check_model(model)  # rate, the plant its meta names, gains
    if observer not in ("ukf", "true-state"):
        raise ValueError(f"observer must be 'ukf' or 'true-state', got {observer!r}")
    lay = spec.observation_layout
    if observer == "true-state" and "x_true" not in lay:
        raise ValueError(f"observer='true-state' needs an Ideal environment; {spec.env_id} "
                         "does not observe the state")
    if observer == "true-state" and model.order != spec.plant.order:
        raise ValueError(f"observer='true-state' needs the model in the plant's state "
                         f"coordinates (order {spec.plant.order}), got order {model.order}")
    return lay


class MPCUKFAgent:
    """Batched MPC+UKF agent with SB3's ``predict`` interface.

    Parameters
    ----------
    model : PNLSSModel
        Prediction (and observer) model at the environment's agent rate.
    spec : TaskSpec
        The spec of the environment the agent acts on (rates, noise, layout, tuning).
    n_envs : int
    Q, R_delta : float, optional
        MPC weights (default: the task's tuning).
    q_ratio : float, optional
        Q_UKF = q_ratio·σ²·I (default: the task's tuning).
    reference : {"env", "model"}
    observer : {"ukf", "true-state"}
    feedthrough : {"thesis", "sampled"}
        Output convention of the MPC predictions (fblin_gym.control.mpc).
    name : str
        Name stored in the configuration.
    """

    def __init__(self, model: PNLSSModel, spec: TaskSpec, n_envs: int, Q: float | None = None,
                 R_delta: float | None = None, q_ratio: float | None = None,
                 reference: str = "env", observer: str = "ukf", feedthrough: str = "thesis",
                 name: str = "mpc-ukf"):
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"spec must be a TaskSpec, got {type(spec).__name__}")
        if reference not in ("env", "model"):
            raise ValueError(f"reference must be 'env' or 'model', got {reference!r}")
        lay = check_model_observer(model, spec, observer)
        tuning = spec.tuning
        if tuning is None and (Q is None or R_delta is None or q_ratio is None):
            raise ValueError(f"{spec.env_id} has no baseline tuning: pass Q, R_delta and q_ratio")
        self.Q = tuning.Q if Q is None else as_float("Q", Q, gt=0)
        self.R_delta = tuning.R_delta if R_delta is None else as_float("R_delta", R_delta, gt=0)
        self.q_ratio = tuning.q_ratio if q_ratio is None else as_float("q_ratio", q_ratio, gt=0)
        self.model = model
        self.spec = spec
        self.n_envs = int(n_envs)
        self.np_max = spec.np_max
        self.lay = lay
        self.reference = reference
        self.observer = observer
        self.mpc = LinearisingMPC(model, self.Q, self.R_delta, spec.np_max, feedthrough)
        self.mpc.reset(self.n_envs)
        self.ukf = None
        sigma = None
        if observer == "ukf":
            sigma = observer_noise(spec)
            if sigma <= 0:
                raise ValueError(f"{spec.env_id} is noiseless: use observer='true-state'")
            Qu, Ru = ukf_noise(model.order, sigma, self.q_ratio)
            self.ukf = UKF(model, Qu, Ru)
            self.ukf.reset(np.zeros((self.n_envs, model.order)))
        self._xref = np.zeros((self.n_envs, model.order))
        self._yref = np.zeros((self.n_envs, spec.np_max))
        self._y_filt = np.zeros(self.n_envs)
        self.config = {"agent": name, "Q": self.Q, "R_delta": self.R_delta,
                       "q_ratio": self.q_ratio if observer == "ukf" else None,
                       "observer_noise": sigma, "reference": reference, "observer": observer,
                       "feedthrough": feedthrough, "model": dict(model.meta)}
    def _reset_rows(self, rows: np.ndarray) -> None:
        if rows.size == self.n_envs:
            self.mpc.reset(self.n_envs)
            if self.ukf is not None:
                self.ukf.reset(np.zeros((self.n_envs, self.model.order)))
        else:
            self.mpc.reset_plants(rows)
            if self.ukf is not None:
                self.ukf.reset_plants(rows, np.zeros((rows.size, self.model.order)))
        self._xref[rows] = 0.0

    def _model_preview(self, v: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Own-model reference (1.6): refresh at i == 0 from the observed v(k)."""
        m = self.model
        new = np.flatnonzero(i == 0)
        for j in range(self.np_max):
            self._xref[new] = self._xref[new] @ m.A.T + np.outer(v[new], m.B)
            self._yref[new, j] = self._xref[new] @ m.C
        out = np.empty_like(self._yref)
        for r in range(self.n_envs):
            k = int(i[r])
            out[r, : self.np_max - k] = self._yref[r, k:]
            out[r, self.np_max - k:] = self._yref[r, -1]
        return out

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
        if self.reference == "env":
            preview = np.ascontiguousarray(obs[:, lay["y_ref_preview"]])
        else:
            preview = self._model_preview(obs[:, lay["v"].start], i)
        x_true = None if self.ukf is not None else np.ascontiguousarray(obs[:, lay["x_true"]])
        # observer + MPC in one compiled call (fblin_gym.control.closed_loop)
        u, self._y_filt = observe_and_control(self.mpc, self.ukf, y_meas, u_prev, i, preview,
                                              x_true)
        return u[:, None], state

    def record(self) -> dict:
        """Per-step values to record: the UKF's filtered output ŷ (nothing without a UKF)."""
        return {"y_filt": self._y_filt} if self.ukf is not None else {}

    def closed_loop_state(self):
        """The compiled observer + law, for a rollout loop fused with the environment.

        Returns ``(use_ukf, state)`` with ``state`` the arguments of
        :func:`fblin_gym.control.closed_loop_kernel` (:func:`fblin_gym.control.kernel_state`),
        or ``None`` when the agent needs Python per step (``reference="model"``).  The fused
        loop (:mod:`fblin_gym.envs.fused`) runs exactly the kernel :meth:`predict` runs, on
        the same state, so both paths give identical records.
        """
        if self.reference != "env":
            return None
        return self.ukf is not None, kernel_state(self.mpc, self.ukf, self.n_envs)


def load_model_arg(model, spec: TaskSpec) -> PNLSSModel:
    """A model argument as a PNLSSModel: an object, a file, or None (the task's default)."""
    if isinstance(model, PNLSSModel):
        return model
    if model is None:
        path = spec.default_model_path()
        if path is None or not path.is_file():
            raise ValueError(f"{spec.env_id} has no default model; pass --model FILE "
                             "(fblin-gym identify ENV_ID)")
        model = path
    from fblin_gym.ident.io import load_model

    return load_model(model)


def make_mpc_ukf(spec: TaskSpec, n_envs: int, model=None, *, Q: float | None = None,
                 R_delta: float | None = None, q_ratio: float | None = None,
                 reference: str = "env", observer: str = "ukf", feedthrough: str = "thesis",
                 cubic_only: bool = False) -> MPCUKFAgent:
    """MPC+UKF with an identified model (default: the task's committed model).

    ``cubic_only=True`` zeroes the y² column of ``E`` (thesis 3.3.1).
    """
    m = load_model_arg(model, spec)
    if not isinstance(cubic_only, bool):
        raise TypeError(f"cubic_only must be true or false, got {cubic_only!r}")
    if cubic_only:
        E = np.array(m.E)
        sq = [j for j, t in enumerate(m.basis) if t.kind == "pow" and t.p == 2]
        E[:, sq] = 0.0
        m = m.replace(E=E, meta={**m.meta, "variant": "cubic-only"})
    return MPCUKFAgent(m, spec, n_envs, Q=Q, R_delta=R_delta, q_ratio=q_ratio,
                       reference=reference, observer=observer, feedthrough=feedthrough)


def make_oracle(spec: TaskSpec, n_envs: int, model=None, *, ignore_D: bool = False,
                Q: float | None = None, R_delta: float | None = None,
                reference: str = "env", feedthrough: str = "thesis") -> MPCUKFAgent:
    """Oracle: exact ZOH model of the true plant and the true state (Ideal envs).

    Built from the spec of the environment it acts on, so a ``dt``/``np_max`` or plant
    override changes the oracle's model too.  ``ignore_D=True`` drops the plant's direct
    feedthrough from the model (thesis 3.1.2, "D disregarded in the calculation of the MPC
    input").
    """
    if model is not None:
        raise ValueError("the oracle builds its own model; do not pass --model")
    m = exact_zoh_model(spec)
    if ignore_D:
        m = m.replace(D=0.0, meta={**m.meta, "variant": "D ignored"})
    return MPCUKFAgent(m, spec, n_envs, Q=Q, R_delta=R_delta, reference=reference,
                       observer="true-state", feedthrough=feedthrough, name="mpc-oracle")
