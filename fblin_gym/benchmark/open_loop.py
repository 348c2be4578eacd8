"""Built-in reference agents that need no model: open loop and signal replay.

Every agent in fblin_gym follows stable-baselines3's ``PolicyPredictor`` protocol::

    actions, state = agent.predict(obs, state=None, episode_start=None, deterministic=True)

with ``obs`` of shape (n_envs, obs_dim) and ``actions`` of shape (n_envs, 1), so one
evaluation loop (:func:`fblin_gym.benchmark.rollout.rollout`) serves MPC+UKF,
feedback-linearisation laws and RL policies alike.  Agents that keep an internal state
(observers) reset the rows flagged in ``episode_start``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["OpenLoopAgent", "ReplayAgent", "make_open_loop"]


class OpenLoopAgent:
    """u = v: the plant input is the outer-loop input (no control).

    Parameters
    ----------
    layout : dict
        The environment's ``observation_layout``.
    """

    name = "open-loop"

    def __init__(self, layout: dict):
        self._v = layout["v"]
        self.config = {"agent": self.name}

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Return ``v`` from the observation as the action."""
        obs = np.asarray(observation)
        return obs[..., self._v].copy(), state


class ReplayAgent:
    """Plays a fixed input sequence, ignoring observations (identification experiments).

    Parameters
    ----------
    u : ndarray, shape (n_envs, T)
        Plant input per environment and agent sample.
    """

    name = "replay"

    def __init__(self, u):
        u = np.asarray(u, dtype=np.float64)
        if u.ndim != 2 or not np.all(np.isfinite(u)):
            raise ValueError(f"u must be a finite array of shape (n_envs, T), got {u.shape}")
        self.u = u
        self.t = 0
        self.config = {"agent": self.name}

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """Return the next column of ``u``."""
        if episode_start is not None and np.all(episode_start):
            self.t = 0
        if self.t >= self.u.shape[1]:
            raise IndexError(f"replay sequence of {self.u.shape[1]} samples exhausted")
        a = self.u[:, self.t : self.t + 1].copy()
        self.t += 1
        return a, state


def make_open_loop(spec, n_envs: int, model=None) -> OpenLoopAgent:
    """Factory of the ``open-loop`` agent (takes no model and no configuration)."""
    if model is not None:
        raise ValueError("open-loop takes no model")
    return OpenLoopAgent(spec.observation_layout)
