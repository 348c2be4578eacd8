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
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import RescaleAction

__all__ = ["ACTION_MODES", "LimitAction", "ResidualAction", "absolute_action", "wrap_action"]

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


def wrap_action(env: gym.Env, mode: str, scale: float) -> gym.Env:
    """Wrap ``env`` for a normalised action ``a ∈ [-1, 1]`` in ``mode`` (see module doc).

    Parameters
    ----------
    env : gymnasium.Env
    mode : {"absolute", "residual"}
    scale : float
        Plant units per unit action.

    Returns
    -------
    gymnasium.Env
    """
    if mode == "absolute":
        return absolute_action(env, scale)
    if mode == "residual":
        return ResidualAction(env, scale)
    raise ValueError(f"mode must be one of {ACTION_MODES}, got {mode!r}")
