"""Classical feedback-linearisation agents (thesis 1.1–1.2) with SB3's batched ``predict``.

The laws are the pure functions of :mod:`fblin_gym.control.feedback_linearisation`; these
agents only read the observation (layout: :mod:`fblin_gym.envs.core`), run an observer if
configured, and evaluate the law once per agent sample ``t`` (the input is then held over
``[t, t+1)`` by the environment).  None of them has integral action: that is the point of
the comparison with ``mpc-ukf``.

=====================  ==================================================================
agent                  law at agent sample ``t``
=====================  ==================================================================
``fl-physics``         ``u = v + kq·y² + kc·y³`` with the first-principles parameters
                       (Duffing, Table 3.1: kq = 5e4 N/m², kc = 1e8 N/m³; beam: kq = 0,
                       kc = 2e9 V/m³), ``y`` the measured output (``observer="measured"``,
                       default), the UKF's filtered output (``"ukf"``) or the true output
                       (``"true-state"``, Ideal envs)
``fl-physics-ukf``     ``fl-physics`` with ``observer="ukf"``
``fl-io``              textbook input–output linearisation, ρ = 2 (thesis (1.4)):
                       ``u = (w − L_f²h(x̂)) / L_gL_fh``, outer law ``w = C A² x̂ + C A B v``
                       (the target's poles); ``x̂`` the true state on Ideal envs, the UKF
                       state otherwise
``fl-inverse``         data-driven one-step inverse of the identified model (1.3):
                       ``u = (y_ref(t+1) − C A x̂ − C E ζ(ŷ)) / C B``, ``x̂`` from the UKF
                       on that model (the true state with the exact ZOH model on Ideal envs)
=====================  ==================================================================

For the Duffing (matched nonlinearity, ``D = 0``) the textbook law with the target's
outer law is algebraically law 1 (:mod:`fblin_gym.control.feedback_linearisation`):
``fl-io`` with the true state reproduces ``fl-physics`` on an Ideal env to rounding, and
with the UKF reproduces ``fl-physics-ukf``; they are separate entries because they
generalise differently (an error in the believed ``m, c, k`` would enter only the
textbook law; only ``kq``, ``kc`` errors are configurable here).
``fl-inverse`` is deadbeat at the samples; with a sampling zero on or outside the unit
circle it chatters at the Nyquist frequency up to the action bound, which the sampled
metrics barely see — read its ``effort_rms_ratio`` and ``n_clipped`` beside its errors.

Configurations (``fblin-gym evaluate --agent NAME --config KEY=VALUE …``)
-------------------------------------------------------------------------
``kq_scale``, ``kc_scale`` (fl-physics, fl-physics-ukf, fl-io; default 1)
    The agent's belief of the plant's quadratic and cubic stiffness, relative to the true
    ones.  The belief is used everywhere the agent uses physics: in the law *and* in the
    UKF's model (exact ZOH of the believed plant).  The leaderboard's robustness entries
    (``leaderboards/entries.json``) scale both parameters by 1.2 and by 0.8 for
    ``fl-physics`` and ``fl-physics-ukf``.
``observer``
    ``"measured"`` (fl-physics only), ``"ukf"`` or ``"true-state"`` (Ideal envs).
``q_ratio``
    UKF process-noise ratio, ``Q_UKF = q_ratio·σ²·I`` (thesis: 0.05 Duffing, 10 beam).
``feedthrough`` (fl-inverse)
    ``"exclude"`` (default: target the D-free ``C x(t+1)``) or ``"sampled"``
    (:func:`fblin_gym.control.inverse_gain`).
``model`` (factory argument / ``--model``)
    Observer model of ``fl-physics-ukf`` and the model of ``fl-inverse``: a
    :class:`~fblin_gym.ident.PNLSSModel`, a model file, or ``"exact-zoh"`` (the exact ZOH
    discretisation of the believed continuous plant at the agent rate;
    :func:`baselines.mpc_ukf.exact_zoh_model` for an unscaled Duffing).  Defaults:
    ``fl-physics-ukf`` → ``"exact-zoh"``; ``fl-inverse`` → the task's committed identified
    model (``TaskSpec.default_model``) on noisy envs, ``"exact-zoh"`` with the true state
    on Ideal envs.  ``fl-io`` needs the plant's physical state and always uses
    ``"exact-zoh"``.

Beam (``fblin_gym/Beam-v0``, ``BeamIdeal-v0``): the physics law cancels the artificial
spring ``kc·y³`` of the 4096 Hz digital loop with the agent's 512 Hz measurement, held over
8 sensor samples — an approximate cancellation by construction.  Its ``"exact-zoh"``
observer model is the ZOH at 512 Hz of the continuous Lur'e approximation
(:meth:`~fblin_gym.systems.BeamPlant.continuous_lure`), likewise approximate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fblin_gym.control import (
    INVERSE_FEEDTHROUGH,
    UKF,
    io_law,
    matched_cancellation,
    matched_gains,
    one_step_inverse,
    physics_cancellation,
    ukf_noise,
)
from fblin_gym.envs import TaskSpec
from fblin_gym.ident import PNLSSModel
from fblin_gym.systems import LureSystem, zoh, zoh_input_matrix

from .mpc_ukf import load_model_arg, observer_noise

__all__ = [
    "OBSERVERS",
    "FLAgent",
    "IOLinearisationAgent",
    "OneStepInverseAgent",
    "PhysicsAgent",
    "assumed_plant",
    "make_fl_inverse",
    "make_fl_io",
    "make_fl_physics",
    "make_fl_physics_ukf",
    "physics_gains",
    "zoh_model",
]

OBSERVERS = ("measured", "ukf", "true-state")

# Outputs beyond this multiple of the action bound are capped before the environment clips
# them to u_max (the clipping is still counted there); it only keeps a diverging law finite.
_U_CAP = 1e3


def _continuous_lure(plant) -> LureSystem:
    """The continuous Lur'e description of an environment's plant (exact or approximate)."""
    return plant.continuous_lure()


def physics_gains(spec: TaskSpec):
    """First-principles input-referred gains ``g`` (``E = −B gᵀ``) and the basis of the plant.

    Read from the plant definition through :func:`fblin_gym.control.matched_gains`
    (Duffing: ``g = [kq, kc]`` on ``[y², y³]``; beam: ``g = [kc]`` on ``[y³]``).

    Returns
    -------
    basis : Basis
    g : ndarray, shape (s,)
    """
    p = _continuous_lure(spec.plant)
    if not len(p.basis):
        return p.basis, np.zeros(0)
    try:
        g = matched_gains(p.B, p.E)
    except ValueError as e:
        raise ValueError(f"{spec.env_id}: {e}") from None
    return p.basis, g


def _check_scale(name: str, value) -> float:
    from fblin_gym._validate import as_float

    return as_float(name, value, ge=0)


def _scales(basis, kq_scale: float, kc_scale: float) -> np.ndarray:
    return np.array([{2: kq_scale, 3: kc_scale}.get(t.p, 1.0) if t.kind == "pow" else 1.0
                     for t in basis])


def assumed_plant(spec: TaskSpec, kq_scale: float = 1.0, kc_scale: float = 1.0) -> LureSystem:
    """The continuous plant the agent believes in: the true one with ``kq``, ``kc`` scaled.

    Parameters
    ----------
    spec : TaskSpec
    kq_scale, kc_scale : float
        Factors (>= 0) on the y² and y³ columns of ``E``.

    Returns
    -------
    LureSystem
    """
    kq_scale = _check_scale("kq_scale", kq_scale)
    kc_scale = _check_scale("kc_scale", kc_scale)
    p = _continuous_lure(spec.plant)
    return p.replace(E=np.array(p.E) * _scales(p.basis, kq_scale, kc_scale)[None, :])


def zoh_model(plant: LureSystem, dt: float, meta: dict | None = None) -> PNLSSModel:
    """Exact ZOH discretisation of a continuous Lur'e plant in the model class (1.3).

    ``A, B`` and ``E`` are ZOH-discretised (ζ(y) held over a sample); the state stays the
    plant's physical state.

    Parameters
    ----------
    plant : LureSystem
    dt : float
        Sample time [s].
    meta : dict, optional

    Returns
    -------
    PNLSSModel
    """
    if plant.basis.has_user:
        raise ValueError("the plant has a user basis term, which a model cannot carry; pass "
                         "an identified model (--model)")
    Ad, Bd = zoh(plant.A, plant.B, dt)
    Ed = zoh_input_matrix(plant.A, plant.E, dt)
    return PNLSSModel(Ad, Bd, plant.C, plant.D, Ed, plant.basis, dt,
                      meta=dict(meta or {"source": "exact ZOH of the assumed plant"}))


def _resolve_model(spec: TaskSpec, model, plant: LureSystem) -> PNLSSModel:
    if isinstance(model, str) and model == "exact-zoh":
        m = zoh_model(plant, spec.dt, {"source": "exact ZOH of the assumed plant",
                                       "env_id": spec.env_id})
    elif isinstance(model, PNLSSModel):
        m = model
    elif isinstance(model, str | Path):
        m = load_model_arg(model, spec)
    else:
        raise TypeError(f"model must be a PNLSSModel, a model file or 'exact-zoh', got "
                        f"{type(model).__name__}")
    spec.check_model(m)  # rate, the plant its meta names, gains
    return m


class FLAgent:
    """Base of the feedback-linearisation agents: observation parsing and observers.

    Parameters
    ----------
    spec : TaskSpec
        The spec of the environment the agent acts on.
    n_envs : int
        Batch size of ``predict``.
    observer : {"measured", "ukf", "true-state"}
        Where the law's output/state comes from.
    model : PNLSSModel or None
        Observer model (required for ``"ukf"``).
    q_ratio : float, optional
        ``Q_UKF = q_ratio·σ²·I`` (default: the task's tuning).
    allowed_observers : tuple of str
        Observers this law accepts.
    name : str
        Agent name for the result record.
    """

    def __init__(self, spec: TaskSpec, n_envs: int, observer: str, model: PNLSSModel | None,
                 q_ratio: float | None, allowed_observers: tuple[str, ...], name: str):
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"spec must be a TaskSpec, got {type(spec).__name__}")
        if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
        if observer not in allowed_observers:
            raise ValueError(f"{name}: observer must be one of {allowed_observers}, got "
                             f"{observer!r}")
        lay = spec.observation_layout
        if observer == "true-state" and "x_true" not in lay:
            raise ValueError(f"{name}: observer='true-state' needs an Ideal environment; "
                             f"{spec.env_id} does not observe the state")
        self.env_id = spec.env_id
        self.spec = spec
        self.n_envs = int(n_envs)
        self.lay = lay
        self.observer = observer
        self.name = name
        self.model = model
        self.ukf = None
        self.q_ratio = None
        if observer == "ukf":
            if not isinstance(model, PNLSSModel):
                raise TypeError(f"{name}: observer='ukf' needs a PNLSSModel observer model")
            sigma = observer_noise(spec)
            if sigma <= 0:
                raise ValueError(f"{name}: {spec.env_id} is noiseless (the UKF needs σ > 0); "
                                 "use observer='true-state'")
            if q_ratio is not None:
                self.q_ratio = _check_scale("q_ratio", q_ratio)
            elif spec.tuning is not None:
                self.q_ratio = spec.tuning.q_ratio
            else:
                raise ValueError(f"{name}: {spec.env_id} has no baseline tuning; pass q_ratio")
            Qu, Ru = ukf_noise(model.order, sigma, self.q_ratio)
            self.ukf = UKF(model, Qu, Ru)
            self.ukf.reset(np.zeros((self.n_envs, model.order)))
        elif q_ratio is not None:
            raise ValueError(f"{name}: q_ratio applies only to observer='ukf'")
        self._u_cap = _U_CAP * spec.u_max
        self._y_filt = np.zeros(self.n_envs)
        self.config = {"agent": name, "observer": observer, "q_ratio": self.q_ratio,
                       "model": dict(model.meta) if model is not None else None}
    def _observe(self, obs: np.ndarray, u_prev: np.ndarray):
        """State estimate (or None) and output for the law, from the configured observer."""
        lay = self.lay
        y_meas = np.ascontiguousarray(obs[:, lay["y_meas"].start])
        if self.observer == "ukf":
            x_hat, y_hat = self.ukf.step(u_prev, y_meas)
            self._y_filt = y_hat
            return x_hat, y_hat
        if self.observer == "true-state":
            x = np.ascontiguousarray(obs[:, lay["x_true"]])
            p = self.spec.plant
            return x, x @ np.asarray(p.C) + float(p.D) * u_prev
        return None, y_meas

    def _law(self, x, y, v, preview):  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Plant inputs for a batch of observations.

        Parameters
        ----------
        observation : ndarray, shape (n_envs, obs_dim)
        state : None
            Passed through (SB3 protocol).
        episode_start : ndarray of bool, shape (n_envs,), optional
            Rows whose observer is reset before this step.
        deterministic : bool
            Ignored (the laws are deterministic).

        Returns
        -------
        actions : ndarray, shape (n_envs, 1)
        state : None
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim != 2 or obs.shape != (self.n_envs, self.spec.obs_dim):
            raise ValueError(f"observation must have shape ({self.n_envs}, "
                             f"{self.spec.obs_dim}), got {obs.shape}")
        if episode_start is not None and self.ukf is not None and np.any(episode_start):
            rows = np.flatnonzero(episode_start)
            self.ukf.reset_plants(rows, np.zeros((rows.size, self.model.order)))
        lay = self.lay
        u_prev = np.ascontiguousarray(obs[:, lay["u_prev"].start])
        v = obs[:, lay["v"].start]
        x, y = self._observe(obs, u_prev)
        u = self._law(x, y, v, obs[:, lay["y_ref_preview"]])
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{self.name}: the law produced a non-finite input "
                             f"(rows {np.flatnonzero(~np.isfinite(u)).tolist()})")
        return np.clip(u, -self._u_cap, self._u_cap)[:, None], state

    def record(self) -> dict:
        """Per-step values to record: the filtered output ŷ (UKF observers only)."""
        return {"y_filt": self._y_filt} if self.ukf is not None else {}


class PhysicsAgent(FLAgent):
    """Law 1: ``u = v + Σ_j g_j ζ_j(y)`` with the believed gains (Duffing ``kq y² + kc y³``).

    Parameters
    ----------
    spec : TaskSpec
    n_envs : int
    observer : {"measured", "ukf", "true-state"}
    kq_scale, kc_scale : float
        Believed / true gains of the y² and y³ terms (1: the first-principles values).
    model : PNLSSModel, str or None
        UKF model (``observer="ukf"`` only; default ``"exact-zoh"`` of the believed plant).
    q_ratio : float, optional
    """

    def __init__(self, spec: TaskSpec, n_envs: int, observer: str = "measured",
                 kq_scale: float = 1.0, kc_scale: float = 1.0, model=None,
                 q_ratio: float | None = None, name: str = "fl-physics"):
        plant = assumed_plant(spec, kq_scale, kc_scale)
        if observer == "ukf":
            model = _resolve_model(spec, "exact-zoh" if model is None else model, plant)
        elif model is not None:
            raise ValueError(f"{name}: a model is used only with observer='ukf'")
        super().__init__(spec, n_envs, observer, model, q_ratio, OBSERVERS, name)
        basis, g = physics_gains(spec)
        self.basis = basis
        self.gains = g * _scales(basis, float(kq_scale), float(kc_scale))
        # the thesis plants (y², y³ or y³ alone) keep the closed form kq y² + kc y³
        self._kq_kc = None
        if basis.is_monomial and set(basis.exponents) <= {2, 3}:
            d = dict(zip(basis.exponents, self.gains, strict=True))
            self._kq_kc = (float(d.get(2, 0.0)), float(d.get(3, 0.0)))
        cfg = {"gains": dict(zip(basis.labels, self.gains.tolist(), strict=True)),
               "kq_scale": float(kq_scale), "kc_scale": float(kc_scale)}
        if self._kq_kc is not None:
            cfg.update(kq=self._kq_kc[0], kc=self._kq_kc[1])
        self.config.update(cfg)

    def _law(self, x, y, v, preview):
        if self._kq_kc is not None:
            return physics_cancellation(v, y, *self._kq_kc)
        return matched_cancellation(v, y, self.gains, self.basis)


class IOLinearisationAgent(FLAgent):
    """Law 2: textbook ρ = 2 input–output linearisation with the target's outer law.

    ``u = io_linearisation(x̂, w)``, ``w = target_outer_law(x̂, v)`` on the believed
    continuous plant (:func:`assumed_plant`) and the target (the plant's linear part).

    Parameters
    ----------
    spec : TaskSpec
    n_envs : int
    observer : {"true-state", "ukf"}, optional
        Default: the true state on Ideal envs, the UKF (exact ZOH model of the believed
        plant, physical coordinates) otherwise.
    kq_scale, kc_scale : float
    q_ratio : float, optional
    """

    def __init__(self, spec: TaskSpec, n_envs: int, observer: str | None = None,
                 kq_scale: float = 1.0, kc_scale: float = 1.0, q_ratio: float | None = None,
                 name: str = "fl-io"):
        if observer is None:
            observer = "true-state" if spec.ideal else "ukf"
        plant = assumed_plant(spec, kq_scale, kc_scale)
        if plant.D != 0.0:
            raise ValueError(f"{name}: {spec.env_id} has direct feedthrough D = {plant.D}; the "
                             "Lie-derivative law assumes y = h(x) (no D)")
        model = _resolve_model(spec, "exact-zoh", plant) if observer == "ukf" else None
        super().__init__(spec, n_envs, observer, model, q_ratio, ("ukf", "true-state"),
                         name)
        self.plant = plant
        target = _continuous_lure(spec.plant)
        self.law = io_law(plant.A, plant.B, plant.C, plant.E, plant.basis, target.A,
                          target.B)
        self.config.update(kq_scale=float(kq_scale), kc_scale=float(kc_scale),
                           relative_degree=2)

    def _law(self, x, y, v, preview):
        return self.law(x, v)


class OneStepInverseAgent(FLAgent):
    """Law 3: the data-driven one-step inverse of a PNLSS model (relative degree 1).

    ``u(t) = (y_ref(t+1) − C A x̂ − C E ζ(ŷ)) / (C B)`` with ``y_ref(t+1)`` the first
    slot of the environment's reference preview.

    Parameters
    ----------
    model : PNLSSModel
        Model at the agent rate.
    spec : TaskSpec
    n_envs : int
    observer : {"ukf", "true-state"}
        ``"true-state"`` needs the model in the plant's state coordinates (the exact ZOH
        model).
    feedthrough : {"exclude", "sampled"}
    q_ratio : float, optional
    """

    def __init__(self, model: PNLSSModel, spec: TaskSpec, n_envs: int, observer: str = "ukf",
                 feedthrough: str = "exclude", q_ratio: float | None = None,
                 name: str = "fl-inverse"):
        if feedthrough not in INVERSE_FEEDTHROUGH:
            raise ValueError(f"{name}: feedthrough must be one of {INVERSE_FEEDTHROUGH}, "
                             f"got {feedthrough!r}")
        if observer == "true-state" and model.order != spec.plant.order:
            raise ValueError(f"{name}: observer='true-state' needs the model in the plant's "
                             f"state coordinates (order {spec.plant.order}), got order "
                             f"{model.order}; use model='exact-zoh'")
        super().__init__(spec, n_envs, observer, model, q_ratio, ("ukf", "true-state"),
                         name)
        self.feedthrough = feedthrough
        one_step_inverse(model, np.zeros((1, model.order)), np.zeros(1), np.zeros(1),
                         feedthrough)  # validates the relative degree once
        self.config.update(feedthrough=feedthrough)

    def _law(self, x, y, v, preview):
        return one_step_inverse(self.model, x, y, preview[:, 0], self.feedthrough)


def make_fl_physics(spec: TaskSpec, n_envs: int, model=None, *, observer: str = "measured",
                    kq_scale: float = 1.0, kc_scale: float = 1.0,
                    q_ratio: float | None = None) -> PhysicsAgent:
    """``fl-physics``: physics-based cancellation (default: on the measured output)."""
    return PhysicsAgent(spec, n_envs, observer=observer, kq_scale=kq_scale, kc_scale=kc_scale,
                        model=model, q_ratio=q_ratio)


def make_fl_physics_ukf(spec: TaskSpec, n_envs: int, model=None, *, kq_scale: float = 1.0,
                        kc_scale: float = 1.0, q_ratio: float | None = None) -> PhysicsAgent:
    """``fl-physics-ukf``: physics-based cancellation on the UKF's filtered output."""
    return PhysicsAgent(spec, n_envs, observer="ukf", model=model, name="fl-physics-ukf",
                        kq_scale=kq_scale, kc_scale=kc_scale, q_ratio=q_ratio)


def make_fl_io(spec: TaskSpec, n_envs: int, model=None, *, observer: str | None = None,
               kq_scale: float = 1.0, kc_scale: float = 1.0,
               q_ratio: float | None = None) -> IOLinearisationAgent:
    """``fl-io``: textbook ρ = 2 input–output linearisation (true state or UKF)."""
    if model is not None:
        raise ValueError("fl-io needs the plant's physical state and builds its own observer "
                         "model (exact ZOH of the believed plant); do not pass --model")
    return IOLinearisationAgent(spec, n_envs, observer=observer, kq_scale=kq_scale,
                                kc_scale=kc_scale, q_ratio=q_ratio)


def make_fl_inverse(spec: TaskSpec, n_envs: int, model=None, *, observer: str | None = None,
                    feedthrough: str = "exclude",
                    q_ratio: float | None = None) -> OneStepInverseAgent:
    """``fl-inverse``: one-step inverse of the identified model (default: the task's model).

    On noiseless (Ideal) envs without ``model`` it uses the exact ZOH model with the true
    state — the thesis' question whether a perfect model linearises exactly (1.2).
    """
    plant = assumed_plant(spec)
    if model is None:
        model = "exact-zoh" if spec.noise_std <= 0 else None
    if observer is None:
        observer = "true-state" if spec.noise_std <= 0 else "ukf"
    if observer == "true-state" and model != "exact-zoh":
        raise ValueError("fl-inverse: observer='true-state' needs the model in the plant's "
                         "state coordinates: use model='exact-zoh' (or the UKF)")
    m = (_resolve_model(spec, model, plant) if model is not None
         else _resolve_model(spec, load_model_arg(None, spec), plant))
    return OneStepInverseAgent(m, spec, n_envs, observer=observer, feedthrough=feedthrough,
                               q_ratio=q_ratio)
