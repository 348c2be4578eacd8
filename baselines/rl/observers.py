"""What the policy observes beyond the environment: observer features and normalisation.

* :func:`build_observer`, :func:`observer_factory` — the observer of a run (UKF state and
  tracking errors, true-state errors, measurement history), rebuilt from its name and
  configuration (never from pickles) for the spec of the environment it acts on.
* :class:`ObsNormaliser` — the frozen observation statistics of a ``VecNormalize``,
  stored as JSON beside the model (no pickle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fblin_gym.envs.wrappers import (
    MeasurementHistory,
    StackedObservers,
    TrueStateErrors,
    UKFObserver,
)

from .config import OBSERVERS, REPO_ROOT, resolve_file

__all__ = ["ObsNormaliser", "build_observer", "observer_factory"]

def _observer_ukf(spec, n_envs: int, model: str):
    """The UKF of the ``ukf`` observer: the fl-physics-ukf filter (or the task's model)."""
    from fblin_gym.control import UKF, ukf_noise

    from ..fl_agents import assumed_plant, zoh_model
    from ..mpc_ukf import load_model_arg, observer_noise

    if model == "exact-zoh":
        m = zoh_model(assumed_plant(spec), spec.dt,
                      {"source": "exact ZOH of the assumed plant", "env_id": spec.env_id})
    elif model == "task":
        m = load_model_arg(None, spec)
    else:
        m = load_model_arg(resolve_file(model, REPO_ROOT), spec)
    sigma = observer_noise(spec)
    if sigma <= 0:
        raise ValueError(f"observer 'ukf': {spec.env_id} is noiseless (the UKF needs σ > 0); "
                         "an Ideal task observes the true state already")
    if spec.tuning is None:
        raise ValueError(f"observer 'ukf': {spec.env_id} has no baseline tuning (q_ratio)")
    Q, R = ukf_noise(m.order, sigma, spec.tuning.q_ratio)
    return UKF(m, Q, R)


def build_observer(obs: dict | None, spec, n_envs: int):
    """The observer described by ``obs`` (``config.json["observer"]``) for ``n_envs`` rows.

    ``{"kind": "ukf" | "ukf-err" | "history" | "ukf+history" | "ukf-err+history", "model":
    "exact-zoh" | "task" | file, "history": samples}``.  ``ukf``:
    :class:`~fblin_gym.envs.wrappers.UKFObserver` on the filter of ``fl-physics-ukf``
    (exact ZOH of the nominal plant, σ of the task, the task's ``q_ratio``;
    ``model="task"``: the task's identified model, as ``mpc-ukf``); ``ukf-err``: the same
    with the tracking-error features (``reference=True``); ``err``: the same errors from
    the true state of an Ideal task (:class:`~fblin_gym.envs.wrappers.TrueStateErrors`,
    exact ZOH model of the plant); ``history``:
    :class:`~fblin_gym.envs.wrappers.MeasurementHistory`.
    """
    if not obs:
        return None
    if not isinstance(obs, dict):
        raise ValueError(f"observer must be an object, got {obs!r}")
    kind = obs.get("kind")
    if kind not in OBSERVERS[1:]:
        raise ValueError(f"observer kind must be one of {OBSERVERS[1:]}, got {kind!r}")
    lay = spec.observation_layout
    parts = []
    kinds = kind.split("+")
    if "ukf" in kinds or "ukf-err" in kinds:
        ukf = _observer_ukf(spec, n_envs, str(obs.get("model", "exact-zoh")))
        parts.append(UKFObserver(ukf, lay, n_envs, reference="ukf-err" in kinds))
    if "err" in kinds:  # the true state of an Ideal task, exact ZOH model of the plant
        from ..fl_agents import assumed_plant, zoh_model

        m = zoh_model(assumed_plant(spec), spec.dt)
        parts.append(TrueStateErrors(lay, n_envs, m.A, m.C, spec.dt))
    if "history" in kinds:
        parts.append(MeasurementHistory(lay, n_envs, int(obs.get("history", 10))))
    return parts[0] if len(parts) == 1 else StackedObservers(parts)


def observer_factory(obs: dict | None):
    """``factory(spec, n_envs)`` of :func:`build_observer` (None without an observer)."""
    if not obs:
        return None
    return lambda spec, n_envs: build_observer(obs, spec, n_envs)


@dataclass(frozen=True)
class ObsNormaliser:
    """Frozen ``VecNormalize`` observation statistics.

    ``obs_n = clip((obs − mean)/sqrt(var + epsilon), −clip_obs, clip_obs)`` cast to
    float32, the same operations in the same order as
    ``VecNormalize.normalize_obs``, so the result is bitwise identical.

    Attributes
    ----------
    mean, var : ndarray, shape (obs_dim,)
    clip_obs, epsilon : float
    count : float
        Samples behind the statistics (information only).
    """

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float
    count: float = 0.0

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=np.float64)
        var = np.asarray(self.var, dtype=np.float64)
        if mean.ndim != 1 or var.shape != mean.shape:
            raise ValueError(f"mean and var must be 1-D of equal shape, got {mean.shape} "
                             f"and {var.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
            raise ValueError("mean and var must be finite and var >= 0")
        if not (self.clip_obs > 0 and self.epsilon > 0):
            raise ValueError(f"clip_obs and epsilon must be > 0, got {self.clip_obs}, "
                             f"{self.epsilon}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "var", var)

    @property
    def obs_dim(self) -> int:
        """Observation length."""
        return self.mean.shape[0]

    @classmethod
    def from_vecnormalize(cls, vn) -> ObsNormaliser:
        """Snapshot of a ``VecNormalize``'s current observation statistics."""
        if not vn.norm_obs:
            raise ValueError("VecNormalize was built with norm_obs=False")
        return cls(vn.obs_rms.mean.copy(), vn.obs_rms.var.copy(), float(vn.clip_obs),
                   float(vn.epsilon), float(vn.obs_rms.count))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Normalise raw observations, shape (..., obs_dim) → float32 of the same shape."""
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs,
                       self.clip_obs).astype(np.float32)

    def to_dict(self) -> dict:
        """JSON-ready form (floats written with full precision by ``json``)."""
        return {"mean": self.mean.tolist(), "var": self.var.tolist(),
                "clip_obs": self.clip_obs, "epsilon": self.epsilon, "count": self.count}

    @classmethod
    def from_dict(cls, d: dict) -> ObsNormaliser:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(np.asarray(d["mean"], dtype=np.float64),
                       np.asarray(d["var"], dtype=np.float64), float(d["clip_obs"]),
                       float(d["epsilon"]), float(d.get("count", 0.0)))
        except KeyError as exc:
            raise ValueError(f"observation statistics need mean, var, clip_obs, epsilon: "
                             f"{exc} is missing") from None
        except (TypeError, ValueError) as exc:
            field = next((k for k in ("mean", "var", "clip_obs", "epsilon", "count")
                          if not _is_numeric(d.get(k, 0.0))), "mean/var")
            raise ValueError(f"observation statistics: field {field!r} must be numeric "
                             f"({exc})") from None


def _is_numeric(value) -> bool:
    """Whether ``value`` (a JSON scalar or nested list) converts to a float array."""
    try:
        np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return not isinstance(value, (str, bool))
