"""Action wrappers for reinforcement learning on the fblin_gym environments.

RL libraries expect a normalised action ``a ∈ [-1, 1]``; the environments take the
plant input ``u`` in plant units (``[-u_max, u_max]``, e.g. ±20 N for the Duffing
oscillator, far wider than the ≈ 0.5 N actually needed).  Two mappings are offered:

``"absolute"`` — :func:`absolute_action`
    ``u = scale · a``: :class:`LimitAction` narrows the action space to
    ``[-scale, scale]`` and :class:`gymnasium.wrappers.RescaleAction` maps ``[-1, 1]``
    onto it.
``"residual"`` — :class:`ResidualAction`
    ``u = v + scale · a``: the agent outputs a correction to the outer-loop input ``v``
    (``a = 0`` is open loop, exactly).

Timing of the residual mode: ``v`` is read from slot
``env.unwrapped.observation_layout["v"]`` of the *current* observation, i.e. the one
returned by the last ``reset``/``step`` — the observation the agent saw when it chose
``a``.  That slot holds the outer input ``v(k)`` held over the coming sample
``[t, t+1)`` (:mod:`fblin_gym.envs.core`), so the correction is applied to the input of
the same sample, as a feedback-linearising law ``u = v + Δu(y)`` is.

Both mappings clip ``a`` to ``[-1, 1]`` first (SB3's PPO clips too; SAC and TD3 squash)
and are pure functions of ``(a, observation)``: they keep the environment deterministic.

Residual on a base law — :class:`ResidualOnBase`, :class:`ResidualLaw`
    ``u = u_base + scale · a`` with ``u_base`` the action of any *base agent*: an object with
    stable-baselines3's batched ``predict(obs, state, episode_start, deterministic)``
    (:mod:`fblin_gym.agents`; e.g. the ``fl-physics``, ``fl-physics-ukf`` or ``mpc-ukf``
    baselines), or a factory ``base(spec, n_envs)`` that builds one from the spec of the
    environment the wrapper acts on (``env.unwrapped.task_spec``).  fblin_gym never imports
    the agents: the caller passes them.  ``a = 0`` is the base law exactly (bitwise: the
    base action plus ``scale · 0.0``).  The base agent sees every raw observation once, in
    order, with ``episode_start`` set on the first sample of an episode — as in an
    evaluation rollout — so a stateful base law (an observer inside) runs exactly as it
    would alone.  :class:`ResidualLaw` is the batched law (one ``predict`` call for a batch
    of ``n_envs`` rows); :class:`ResidualOnBase` applies it to one environment, and a vector
    environment adapter (``baselines/rl/vec_env.py``) to a whole batch.

Observer-fed observations — :class:`ObserverObservation`
    The realistic tasks observe one noisy displacement: a memoryless policy cannot know the
    velocity.  :class:`ObserverObservation` appends the features of an *observer* to every
    observation (:class:`UKFObserver`, :class:`TrueStateErrors`, :class:`MeasurementHistory`,
    :class:`StackedObservers`).
    An observer is any object with

    * ``dim`` (int) and ``labels`` (list of ``dim`` names), and
    * ``observe(obs, episode_start) -> features`` on a batch ``(n_envs, obs_dim)`` →
      ``(n_envs, dim)``; rows flagged in ``episode_start`` are restarted first.  It is called
      once per observation, in order (a stateful filter advances one sample per call).

    :class:`UKFObserver` wraps a state estimator with the interface of
    :class:`fblin_gym.control.UKF` (``reset``, ``reset_plants``, ``step(u_prev, y_meas)``) and
    exposes the filtered state ``x̂(t)`` and output ``ŷ(t)``; fed with the same filter it
    reproduces the estimate of the agents that use one (``fl-physics-ukf``, ``mpc-ukf``).
    :class:`MeasurementHistory` exposes the last measurements and inputs.  Wrapper order:
    :class:`ResidualOnBase` (or the other action wrappers) directly on the environment, then
    :class:`ObserverObservation` around it, so that the base law sees the raw observation
    and the policy the extended one.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import RescaleAction

__all__ = ["ACTION_MODES", "AbsoluteLaw", "LimitAction", "MeasurementHistory",
           "ObserverObservation", "ResidualAction", "ResidualLaw", "ResidualOnBase",
           "StackedObservers", "TrueStateErrors", "UKFObserver", "absolute_action",
           "action_law", "wrap_action"]

ACTION_MODES = ("absolute", "residual")


def _check_scale(scale, u_max: float) -> float:
    scale = float(scale)
    if not (np.isfinite(scale) and 0.0 < scale <= u_max):
        raise ValueError(f"scale must be finite and in (0, {u_max}] (plant units), got {scale}")
    return scale


def _check_box(env: gym.Env) -> None:
    space = env.action_space
    if not isinstance(space, spaces.Box) or space.shape != (1,):
        raise TypeError(f"env must have a Box action space of shape (1,), got {space}")


class LimitAction(gym.ActionWrapper):
    """Narrow a ``(1,)`` Box action space to ``[-bound, bound]`` (actions clipped to it).

    Gymnasium's :class:`~gymnasium.wrappers.RescaleAction` maps onto the *environment's*
    bounds; placing this wrapper below it makes those bounds ``±bound`` instead of the
    plant's ``±u_max``.  Gymnasium has no wrapper that narrows a Box, hence this one.

    Parameters
    ----------
    env : gymnasium.Env
        An fblin_gym environment (action: plant input, shape (1,)).
    bound : float
        New action bound in plant units, ``0 < bound <= u_max``.
    """

    def __init__(self, env: gym.Env, bound: float):
        _check_box(env)
        super().__init__(env)
        self.bound = _check_scale(bound, float(env.action_space.high[0]))
        self.action_space = spaces.Box(-self.bound, self.bound, (1,), np.float64)

    def action(self, action):
        """Clip ``action`` (shape (1,)) to ``[-bound, bound]``."""
        return np.clip(np.asarray(action, dtype=np.float64).reshape(1), -self.bound,
                       self.bound)


def absolute_action(env: gym.Env, scale: float) -> RescaleAction:
    """Absolute mode: action ``a ∈ [-1, 1]`` → plant input ``u = scale · a``.

    Parameters
    ----------
    env : gymnasium.Env
        An fblin_gym environment.
    scale : float
        Plant input at ``a = 1`` (plant units), ``0 < scale <= u_max``.

    Returns
    -------
    gymnasium.wrappers.RescaleAction
        Over a :class:`LimitAction` of bound ``scale``.
    """
    return RescaleAction(LimitAction(env, scale), -1.0, 1.0)


class ResidualAction(gym.Wrapper):
    """Residual mode: action ``a ∈ [-1, 1]`` → plant input ``u = v + scale · a``.

    ``v`` is read from the current observation (the one returned by the last ``reset``
    or ``step``), slot ``env.unwrapped.observation_layout["v"]``: see the module
    docstring for the timing.  ``a = 0`` gives ``u = v`` exactly (open loop).

    Parameters
    ----------
    env : gymnasium.Env
        An fblin_gym environment (observation carrying ``v``; action shape (1,)).
    scale : float
        Largest correction (plant units), ``0 < scale <= u_max``.
    """

    def __init__(self, env: gym.Env, scale: float):
        _check_box(env)
        layout = getattr(env.unwrapped, "observation_layout", None)
        if layout is None or "v" not in layout:
            raise TypeError("env must be an fblin_gym environment with an observation_layout "
                            "holding 'v'")
        super().__init__(env)
        self.scale = _check_scale(scale, float(env.action_space.high[0]))
        self.v_index = int(layout["v"].start)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)
        self._v: float | None = None

    def reset(self, *, seed=None, options=None):
        """Reset and remember ``v`` of the first observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._v = float(obs[self.v_index])
        return obs, info

    def plant_input(self, action) -> np.ndarray:
        """Plant input ``v + scale · clip(a, -1, 1)`` for the current observation, shape (1,)."""
        if self._v is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(1), -1.0, 1.0)
        return self._v + self.scale * a

    def step(self, action):
        """Apply ``u = v + scale · a`` and remember ``v`` of the new observation."""
        obs, reward, terminated, truncated, info = self.env.step(self.plant_input(action))
        self._v = float(obs[self.v_index])
        return obs, reward, terminated, truncated, info


def wrap_action(env: gym.Env, mode: str, scale: float, base=None) -> gym.Env:
    """Wrap ``env`` for a normalised action ``a ∈ [-1, 1]`` in ``mode`` (see module doc).

    Parameters
    ----------
    env : gymnasium.Env
    mode : {"absolute", "residual"}
    scale : float
        Plant units per unit action.
    base : agent or callable, optional
        Residual mode only: the base law (:class:`ResidualOnBase`); default ``u_base = v``
        (:class:`ResidualAction`).

    Returns
    -------
    gymnasium.Env
    """
    if mode == "absolute":
        if base is not None:
            raise ValueError("a base law applies only to mode='residual'")
        return absolute_action(env, scale)
    if mode == "residual":
        return ResidualAction(env, scale) if base is None else ResidualOnBase(env, base, scale)
    raise ValueError(f"mode must be one of {ACTION_MODES}, got {mode!r}")


# -- batched laws (one call per batch step) ----------------------------------------------


def _task_spec(env: gym.Env):
    spec = getattr(env.unwrapped, "task_spec", None)
    if spec is None:
        raise TypeError("env must be an fblin_gym environment (env.unwrapped.task_spec)")
    return spec


def _check_n(n_envs) -> int:
    if isinstance(n_envs, bool) or not isinstance(n_envs, int | np.integer) or n_envs < 1:
        raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
    return int(n_envs)


def _check_obs(obs, n: int) -> np.ndarray:
    """A batch of raw observations as a float array of shape ``(n, obs_dim)``."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[0] != n:
        raise ValueError(f"observation must have shape ({n}, obs_dim), got {obs.shape}")
    return obs


def _flags(episode_start, n: int) -> np.ndarray:
    if episode_start is None:
        return np.zeros(n, dtype=bool)
    flags = np.asarray(episode_start, dtype=bool).reshape(-1)
    if flags.shape != (n,):
        raise ValueError(f"episode_start must have shape ({n},), got {np.shape(episode_start)}")
    return flags


class AbsoluteLaw:
    """Batched absolute mode: ``u = clip(scale · a, ±scale)`` for ``n_envs`` rows.

    The same operations as :func:`absolute_action` (gymnasium's ``RescaleAction`` onto
    ``[-scale, scale]``, then :class:`LimitAction`), so a batch gives bitwise the inputs
    the single-environment wrappers give.

    Parameters
    ----------
    scale : float
        Plant input at ``a = 1``.
    n_envs : int
    u_max : float
        The action bound of the environment (``scale <= u_max``).
    """

    mode = "absolute"

    def __init__(self, scale: float, n_envs: int, u_max: float):
        from gymnasium.wrappers.utils import rescale_box

        self.scale = _check_scale(scale, float(u_max))
        self.n_envs = _check_n(n_envs)
        box = spaces.Box(-self.scale, self.scale, (1,), np.float64)
        _space, _fwd, self._back = rescale_box(box, -1.0, 1.0)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

    def __call__(self, obs, action, episode_start=None) -> np.ndarray:
        """Plant inputs, shape (n_envs, 1), for normalised actions (n_envs, 1)."""
        a = np.asarray(action).reshape(self.n_envs, 1)
        return np.clip(np.asarray(self._back(a), dtype=np.float64), -self.scale, self.scale)


class ResidualLaw:
    """Batched residual law ``u = u_base(obs) + scale · clip(a, −1, 1)`` for ``n_envs`` rows.

    Parameters
    ----------
    base : agent or None
        The base law: an object with SB3's batched ``predict(obs, state, episode_start,
        deterministic)`` returning plant inputs ``(n_envs, 1)`` (built for ``n_envs``
        rows); ``None``: ``u_base = v`` read from the observation (open loop, as
        :class:`ResidualAction`).
    scale : float
        Largest correction (plant units).
    n_envs : int
    layout : dict
        The environment's ``observation_layout``.
    u_max : float
        The environment's action bound.

    Notes
    -----
    Call it exactly once per observation, with the raw observation the agent acts on and
    ``episode_start`` set on the first sample of an episode: a stateful base law advances
    one sample per call.
    """

    mode = "residual"

    def __init__(self, base, scale: float, n_envs: int, layout: dict, u_max: float):
        if base is not None and not callable(getattr(base, "predict", None)):
            raise TypeError(f"base must have a predict(obs, state, episode_start, "
                            f"deterministic) method, got {type(base).__name__}")
        if "v" not in layout:
            raise TypeError("layout must be an fblin_gym observation_layout holding 'v'")
        self.base = base
        self.scale = _check_scale(scale, float(u_max))
        self.n_envs = _check_n(n_envs)
        self.v_index = int(layout["v"].start)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

    def base_input(self, obs, episode_start=None) -> np.ndarray:
        """``u_base`` for raw observations (n_envs, obs_dim), shape (n_envs, 1)."""
        obs = np.asarray(obs, dtype=np.float64)
        n = self.n_envs
        if obs.ndim != 2 or obs.shape[0] != n:
            raise ValueError(f"observation must have shape ({n}, obs_dim), got {obs.shape}")
        if self.base is None:
            return obs[:, self.v_index : self.v_index + 1].copy()
        u, _ = self.base.predict(obs, None, _flags(episode_start, n), True)
        u = np.asarray(u, dtype=np.float64)
        if u.size != n:
            raise ValueError(f"the base law returned {u.shape}, expected ({n}, 1)")
        return u.reshape(n, 1)

    def __call__(self, obs, action, episode_start=None) -> np.ndarray:
        """Plant inputs ``u_base + scale · clip(a, −1, 1)``, shape (n_envs, 1)."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_envs, 1), -1.0, 1.0)
        return self.base_input(obs, episode_start) + self.scale * a


def action_law(mode: str, scale: float, spec, n_envs: int, base=None):
    """The batched law of ``mode`` for ``n_envs`` rows of a task (``spec``: its TaskSpec).

    ``base`` (residual mode): an agent built for ``n_envs`` rows, a factory
    ``base(spec, n_envs)``, or ``None`` (``u_base = v``).
    """
    if mode == "absolute":
        if base is not None:
            raise ValueError("a base law applies only to mode='residual'")
        return AbsoluteLaw(scale, n_envs, spec.u_max)
    if mode == "residual":
        if base is not None and not hasattr(base, "predict"):
            if not callable(base):
                raise TypeError(f"base must be an agent or a factory(spec, n_envs), got "
                                f"{type(base).__name__}")
            base = base(spec, n_envs)
        return ResidualLaw(base, scale, n_envs, spec.observation_layout, spec.u_max)
    raise ValueError(f"mode must be one of {ACTION_MODES}, got {mode!r}")


class ResidualOnBase(gym.Wrapper):
    """Residual on a base law: action ``a ∈ [-1, 1]`` → ``u = u_base + scale · a``.

    Parameters
    ----------
    env : gymnasium.Env
        An fblin_gym environment, not wrapped in an observation wrapper (the base law
        needs the raw observation).
    base : agent or callable
        An agent with SB3's batched ``predict`` built for one environment, or a factory
        ``base(spec, 1)`` called with ``env.unwrapped.task_spec``.
    scale : float
        Largest correction (plant units), ``0 < scale <= u_max``.

    Notes
    -----
    ``u_base`` is computed when the action is applied, from the observation the agent saw
    (the one returned by the last ``reset``/``step``), with ``episode_start`` set on the
    first step after a reset.  ``a = 0`` gives ``u = u_base`` exactly.
    """

    def __init__(self, env: gym.Env, base, scale: float):
        _check_box(env)
        spec = _task_spec(env)
        if env.observation_space.shape != (spec.obs_dim,):
            raise TypeError("ResidualOnBase must wrap the environment below any observation "
                            f"wrapper (observation shape {env.observation_space.shape}, the "
                            f"task's is ({spec.obs_dim},))")
        super().__init__(env)
        self.law = action_law("residual", scale, spec, 1, base=base)
        if self.law.base is None:
            raise TypeError("base must be an agent or a factory (use ResidualAction for "
                            "u_base = v)")
        self.scale = self.law.scale
        self.action_space = self.law.action_space
        self._obs: np.ndarray | None = None
        self._start = np.ones(1, dtype=bool)

    @property
    def base(self):
        """The base agent."""
        return self.law.base

    def reset(self, *, seed=None, options=None):
        """Reset; the next step restarts the base law (``episode_start``)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs, dtype=np.float64)
        self._start[:] = True
        return obs, info

    def step(self, action):
        """Apply ``u = u_base + scale · a`` (the base law advances one sample)."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        u = self.law(self._obs[None, :], action, self._start).reshape(1)
        self._start[:] = False
        obs, reward, terminated, truncated, info = self.env.step(u)
        self._obs = np.asarray(obs, dtype=np.float64)
        return obs, reward, terminated, truncated, info


# -- observers ------------------------------------------------------------------------------


class UKFObserver:
    """Observer protocol on a state estimator: features ``[x̂(t), ŷ(t)]`` (and errors).

    Parameters
    ----------
    ukf : object
        A batched filter with the interface of :class:`fblin_gym.control.UKF`
        (``model`` with ``order``, ``A``, ``C``, ``dt``; ``reset(x0)``,
        ``reset_plants(rows, x0)``, ``step(u_prev, y_meas) -> (x̂, ŷ)``), for ``n_envs``
        rows.  It is reset here and owned by the observer.
    layout : dict
        The environment's ``observation_layout`` (``y_meas``, ``u_prev``,
        ``y_ref_preview``).
    n_envs : int
    output : bool
        Also expose the filtered output ŷ.
    reference : bool
        Also expose the tracking errors against the target: ``y_ref(t) − ŷ(t)`` and
        ``(y_ref(t+1) − y_ref(t))/dt − C (A − I) x̂(t)/dt`` (target slope minus the
        model's free-response slope, both over ``[t, t+1]``).  ``y_ref(t)`` is the first
        preview slot of the previous observation (0 at the start of an episode: the
        target starts at rest).  These are what a damping/stiffness feedback on the error
        needs, scaled by their own statistics instead of hidden in differences of large
        features.

    Notes
    -----
    Per observation: restart the rows flagged in ``episode_start`` from the zero prior,
    then one filter step with ``(u(t−1), y_meas(t))`` — exactly what the UKF agents do
    (``baselines/fl_agents.py``, ``baselines/mpc_ukf.py``), so the features equal their
    filtered state when the filters are configured alike.
    """

    def __init__(self, ukf, layout: dict, n_envs: int, output: bool = True,
                 reference: bool = False):
        for name in ("reset", "reset_plants", "step"):
            if not callable(getattr(ukf, name, None)):
                raise TypeError(f"ukf must have a {name}() method (fblin_gym.control.UKF)")
        self.ukf = ukf
        self.n_envs = _check_n(n_envs)
        self.order = int(ukf.model.order)
        self.output = bool(output)
        self.reference = bool(reference)
        self._y = int(layout["y_meas"].start)
        self._u = int(layout["u_prev"].start)
        self.dim = self.order + int(self.output) + 2 * int(self.reference)
        self.labels = ([f"x_hat_{j}" for j in range(self.order)]
                       + (["y_hat"] if output else [])
                       + (["y_ref-y_hat", "dy_ref-dy_hat"] if reference else []))
        if self.reference:
            m = ukf.model
            self._err = _TrackingErrors(layout, self.n_envs, m.A, m.C, m.dt)
        self.ukf.reset(np.zeros((self.n_envs, self.order)))

    def observe(self, obs, episode_start=None) -> np.ndarray:
        """Advance the filter with a batch of raw observations; features (n_envs, dim)."""
        obs = _check_obs(obs, self.n_envs)
        flags = _flags(episode_start, self.n_envs)
        if flags.any():
            rows = np.flatnonzero(flags)
            self.ukf.reset_plants(rows, np.zeros((rows.size, self.order)))
        x, y = self.ukf.step(np.ascontiguousarray(obs[:, self._u]),
                             np.ascontiguousarray(obs[:, self._y]))
        parts = [x] + ([y[:, None]] if self.output else [])
        if self.reference:
            parts.append(self._err(obs, x, y, flags))
        return np.concatenate(parts, axis=1) if len(parts) > 1 else x


class _TrackingErrors:
    """``[y_ref(t) − y(t), (y_ref(t+1) − y_ref(t))/dt − C (A − I) x(t)/dt]`` per row.

    ``y_ref(t)`` is the first preview slot of the previous observation (0 at the start of
    an episode: the target starts at rest); ``C (A − I) x / dt`` is the slope of the
    model's free response over ``[t, t+1]``.
    """

    def __init__(self, layout: dict, n_envs: int, A, C, dt: float):
        A = np.asarray(A, dtype=np.float64)
        C = np.asarray(C, dtype=np.float64).reshape(-1)
        self._p0 = int(layout["y_ref_preview"].start)
        self._dt = float(dt)
        self._slope = C @ (A - np.eye(A.shape[0]))
        self._yr = np.zeros(n_envs)

    def __call__(self, obs, x, y, flags) -> np.ndarray:
        if flags.any():
            self._yr[flags] = 0.0
        yr, yr_next = self._yr, obs[:, self._p0]
        e = yr - y
        de = (yr_next - yr - x @ self._slope) / self._dt
        self._yr = yr_next.copy()
        return np.stack([e, de], axis=1)


class TrueStateErrors:
    """Observer protocol for tasks that observe the true state (``Ideal``): tracking errors.

    Features ``[y_ref(t) − C x(t), (y_ref(t+1) − y_ref(t))/dt − C (A − I) x(t)/dt]`` with
    ``x(t)`` the observed true state (slot ``x_true``) and ``A`` a discrete model of the
    plant in the same coordinates (e.g. its exact ZOH discretisation) — the
    ``reference`` features of :class:`UKFObserver` without a filter.

    Parameters
    ----------
    layout : dict
        The environment's ``observation_layout`` (with ``x_true``).
    n_envs : int
    A : ndarray, shape (n, n)
    C : ndarray, shape (n,)
    dt : float
        Agent sample time [s].
    """

    def __init__(self, layout: dict, n_envs: int, A, C, dt: float):
        if "x_true" not in layout:
            raise TypeError("TrueStateErrors needs a task that observes the true state "
                            "(x_true)")
        self.n_envs = _check_n(n_envs)
        self._x = layout["x_true"]
        self._C = np.asarray(C, dtype=np.float64).reshape(-1)
        self._err = _TrackingErrors(layout, self.n_envs, A, C, dt)
        self.dim = 2
        self.labels = ["y_ref-y", "dy_ref-dy"]

    def observe(self, obs, episode_start=None) -> np.ndarray:
        """Errors at this observation (the previous preview remembered); (n_envs, 2)."""
        obs = _check_obs(obs, self.n_envs)
        x = obs[:, self._x]
        return self._err(obs, x, x @ self._C, _flags(episode_start, self.n_envs))


class MeasurementHistory:
    """Observer protocol: the ``length`` previous measurements and inputs.

    Features at sample ``t``: ``y_meas(t−1 … t−length)`` and, with ``inputs``,
    ``u(t−2 … t−length−1)`` (the observation already holds ``y_meas(t)`` and
    ``u(t−1)``); zeros before the start of the episode (the plant starts at rest).

    Parameters
    ----------
    layout : dict
        The environment's ``observation_layout``.
    n_envs : int
    length : int
        Samples of history (>= 1).
    inputs : bool
        Also expose the input history.
    """

    def __init__(self, layout: dict, n_envs: int, length: int, inputs: bool = True):
        if isinstance(length, bool) or not isinstance(length, int | np.integer) or length < 1:
            raise ValueError(f"length must be an int >= 1, got {length!r}")
        self.n_envs = _check_n(n_envs)
        self.length = int(length)
        self.inputs = bool(inputs)
        self._y = int(layout["y_meas"].start)
        self._u = int(layout["u_prev"].start)
        self._hy = np.zeros((self.n_envs, self.length))
        self._hu = np.zeros((self.n_envs, self.length))
        self.dim = self.length * (2 if self.inputs else 1)
        self.labels = [f"y_meas[t-{j + 1}]" for j in range(self.length)] + (
            [f"u[t-{j + 2}]" for j in range(self.length)] if self.inputs else [])

    def observe(self, obs, episode_start=None) -> np.ndarray:
        """Features before this observation, then push it into the history."""
        obs = _check_obs(obs, self.n_envs)
        flags = _flags(episode_start, self.n_envs)
        if flags.any():
            self._hy[flags] = 0.0
            self._hu[flags] = 0.0
        out = np.concatenate([self._hy, self._hu], axis=1) if self.inputs else self._hy.copy()
        self._hy[:, 1:] = self._hy[:, :-1].copy()
        self._hy[:, 0] = obs[:, self._y]
        self._hu[:, 1:] = self._hu[:, :-1].copy()
        self._hu[:, 0] = obs[:, self._u]
        return out


class StackedObservers:
    """Several observers side by side: features concatenated in order."""

    def __init__(self, observers):
        self.observers = list(observers)
        if not self.observers:
            raise ValueError("StackedObservers needs at least one observer")
        self.dim = sum(int(o.dim) for o in self.observers)
        self.labels = [lab for o in self.observers for lab in o.labels]

    def observe(self, obs, episode_start=None) -> np.ndarray:
        """Every observer's features, concatenated (n_envs, dim)."""
        return np.concatenate([o.observe(obs, episode_start) for o in self.observers], axis=1)


class ObserverObservation(gym.Wrapper):
    """Observation ``→ [observation, observer features]`` for one environment.

    Parameters
    ----------
    env : gymnasium.Env
        An fblin_gym environment (possibly under an action wrapper).
    observer : observer or callable
        An object of the observer protocol (module docstring) built for one
        environment, or a factory ``observer(spec, 1)`` called with
        ``env.unwrapped.task_spec``.

    Notes
    -----
    The observer sees every observation once: the reset observation with
    ``episode_start`` set, then each step's (the last one of an episode included).
    """

    def __init__(self, env: gym.Env, observer):
        spec = _task_spec(env)
        if not hasattr(observer, "observe"):
            if not callable(observer):
                raise TypeError(f"observer must have observe() or be a factory(spec, n_envs), "
                                f"got {type(observer).__name__}")
            observer = observer(spec, 1)
        super().__init__(env)
        self.observer = observer
        n0 = env.observation_space.shape[0]
        self.observation_space = spaces.Box(-np.inf, np.inf, (n0 + int(observer.dim),),
                                            np.float64)

    def _extend(self, obs, start: bool) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        f = self.observer.observe(obs[None, :], np.array([start]))
        return np.concatenate([obs, np.asarray(f, dtype=np.float64).reshape(-1)])

    def reset(self, *, seed=None, options=None):
        """Reset; the observer restarts with the first observation."""
        obs, info = self.env.reset(seed=seed, options=options)
        return self._extend(obs, True), info

    def step(self, action):
        """Step; the observer advances with the new observation."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._extend(obs, False), reward, terminated, truncated, info
