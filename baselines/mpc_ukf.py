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

Tuning (thesis Tables 3.2, 4.1): Duffing Q = 1e12, R_Δ = 1, Q_UKF = 0.05 R_UKF I;
beam Q = 3e8, R_Δ = 1, Q_UKF = 10 R_UKF I; R_UKF = σ² of the environment's noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fblin_gym.control import (
    BEAM_TUNING,
    DUFFING_TUNING,
    UKF,
    LinearisingMPC,
    observe_and_control,
    ukf_noise,
)
from fblin_gym.envs import env_spec
from fblin_gym.ident import PNLSSModel
from fblin_gym.systems import zoh, zoh_input_matrix

__all__ = ["DEFAULT_MODELS", "MPCUKFAgent", "exact_zoh_model", "make_mpc_ukf", "make_oracle"]

MODELS_DIR = Path(__file__).resolve().parent / "models"
# Committed models produced by `fblin-gym identify` (provenance inside each file).
DEFAULT_MODELS = {
    "fblin_gym/Duffing-v0": MODELS_DIR / "duffing_pnlss.json",
    "fblin_gym/Beam-v0": MODELS_DIR / "beam_pnlss.json",
}
# Q_UKF / R_UKF ratios of the thesis
Q_RATIO = {"duffing": 0.05, "beam": 10.0}


def _family(env_id: str) -> str:
    return "beam" if "Beam" in env_id else "duffing"


def exact_zoh_model(env_id: str, spec=None) -> PNLSSModel:
    """The true plant of ``env_id`` in the model class (1.3): exact ZOH of (3.2).

    ``A, B`` and the nonlinearity's input matrix ``E`` are ZOH-discretised at the
    agent rate (ζ(y) held over a sample); ``C``, ``D`` unchanged; the state is the
    plant's physical state.  Only for continuous Lur'e plants (Duffing).  ``spec``
    overrides the registered :class:`~fblin_gym.envs.core.EnvSpec` (e.g. another rate).
    """
    spec = env_spec(env_id) if spec is None else spec
    p = spec.plant
    if not hasattr(p, "exponents") or not p.exponents:
        raise ValueError(f"{env_id}: the oracle needs a continuous Lur'e plant with "
                         "output monomials")
    Ad, Bd = zoh(p.A, p.B, spec.dt)
    Ed = zoh_input_matrix(p.A, p.E, spec.dt)
    return PNLSSModel(Ad, Bd, p.C, p.D, Ed, p.exponents, spec.dt,
                      meta={"source": "exact ZOH of the true plant", "env_id": env_id})


class MPCUKFAgent:
    """Batched MPC+UKF agent with SB3's ``predict`` interface.

    Parameters
    ----------
    model : PNLSSModel
        Prediction (and observer) model at the environment's agent rate.
    env_id : str
    n_envs : int
    Q, R_delta : float, optional
        MPC weights (default: the thesis tuning of the env family).
    q_ratio : float, optional
        Q_UKF = q_ratio·σ²·I (default: the thesis ratio).
    reference : {"env", "model"}
    observer : {"ukf", "true-state"}
    feedthrough : {"thesis", "sampled"}
        Output convention of the MPC predictions (fblin_gym.control.mpc).
    name : str
        Name stored in the configuration.
    spec : EnvSpec, optional
        The environment's spec when ``gym.make`` overrides changed it (rate, noise).
    """

    def __init__(self, model: PNLSSModel, env_id: str, n_envs: int, Q: float | None = None,
                 R_delta: float | None = None, q_ratio: float | None = None,
                 reference: str = "env", observer: str = "ukf", feedthrough: str = "thesis",
                 name: str = "mpc-ukf", spec=None):
        spec = env_spec(env_id) if spec is None else spec
        if abs(model.dt - spec.dt) > 1e-12 * spec.dt:
            raise ValueError(f"model sample time {model.dt} s does not match the agent rate "
                             f"of {env_id} ({spec.dt} s)")
        if reference not in ("env", "model"):
            raise ValueError(f"reference must be 'env' or 'model', got {reference!r}")
        if observer not in ("ukf", "true-state"):
            raise ValueError(f"observer must be 'ukf' or 'true-state', got {observer!r}")
        lay = spec.observation_layout
        if observer == "true-state" and "x_true" not in lay:
            raise ValueError(f"observer='true-state' needs an Ideal environment; {env_id} "
                             "does not observe the state")
        fam = _family(env_id)
        tuning = BEAM_TUNING if fam == "beam" else DUFFING_TUNING
        self.Q = tuning.Q if Q is None else float(Q)
        self.R_delta = tuning.R_delta if R_delta is None else float(R_delta)
        self.q_ratio = Q_RATIO[fam] if q_ratio is None else float(q_ratio)
        self.model = model
        self.n_envs = int(n_envs)
        self.np_max = spec.np_max
        self.lay = lay
        self.reference = reference
        self.observer = observer
        self.mpc = LinearisingMPC(model, self.Q, self.R_delta, spec.np_max, feedthrough)
        self.mpc.reset(self.n_envs)
        self.ukf = None
        if observer == "ukf":
            if spec.noise_std <= 0:
                raise ValueError(f"{env_id} is noiseless: use observer='true-state'")
            Qu, Ru = ukf_noise(model.order, spec.noise_std, self.q_ratio)
            self.ukf = UKF(model, Qu, Ru)
            self.ukf.reset(np.zeros((self.n_envs, model.order)))
        self._xref = np.zeros((self.n_envs, model.order))
        self._yref = np.zeros((self.n_envs, spec.np_max))
        self._y_filt = np.zeros(self.n_envs)
        self.config = {"agent": name, "Q": self.Q, "R_delta": self.R_delta,
                       "q_ratio": self.q_ratio if observer == "ukf" else None,
                       "reference": reference, "observer": observer,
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
        """Per-step values to record: the filtered output ŷ at the current sample."""
        return {"y_filt": self._y_filt}


def _load(model) -> PNLSSModel:
    if isinstance(model, PNLSSModel):
        return model
    from fblin_gym.ident.io import load_model

    return load_model(model)


def make_mpc_ukf(env_id: str, n_envs: int, model=None, **config) -> MPCUKFAgent:
    """MPC+UKF with an identified model (default: the committed model of ``env_id``)."""
    if model is None:
        base = env_id.replace("Ideal", "")
        if base not in DEFAULT_MODELS or not DEFAULT_MODELS[base].exists():
            raise ValueError(f"no committed model for {env_id}; pass --model FILE "
                             "(fblin-gym identify ENV_ID --out FILE)")
        model = DEFAULT_MODELS[base]
    m = _load(model)
    if config.get("cubic_only"):
        # thesis 3.3.1: the first column of E (the quadratic term) zeroed
        config = dict(config)
        config.pop("cubic_only")
        E = np.array(m.E)
        sq = [j for j, p in enumerate(m.exponents) if p == 2]
        E[:, sq] = 0.0
        m = m.replace(E=E, meta={**m.meta, "variant": "cubic-only"})
    return MPCUKFAgent(m, env_id, n_envs, **config)


def make_oracle(env_id: str, n_envs: int, model=None, ignore_D: bool = False,
                spec=None, **config) -> MPCUKFAgent:
    """Oracle: exact ZOH model of the true plant and the true state (Ideal envs).

    ``ignore_D=True`` drops the plant's direct feedthrough from the model (thesis 3.1.2,
    "D disregarded in the calculation of the MPC input").
    """
    if model is not None:
        raise ValueError("the oracle builds its own model; do not pass --model")
    config.setdefault("observer", "true-state")
    m = exact_zoh_model(env_id, spec)
    if ignore_D:
        m = m.replace(D=0.0, meta={**m.meta, "variant": "D ignored"})
    return MPCUKFAgent(m, env_id, n_envs, name="mpc-oracle", spec=spec, **config)
