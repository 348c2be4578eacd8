"""Training-reward options: the reward relative to the base law, action penalties.

The environment's reward is ``−((y_true − y_ref)/y_scale)²``: the noise-free tracking error
of the closed loop.  Two options change what the policy is trained on (never what it sees
at run time, and never the evaluation):

* :class:`RelativeToBase` (``--reward relative-to-base``) — the reward minus the reward the
  *base law alone* gets on the same episode (the same reference phases and measurement
  noise), from a shadow copy of the training environments driven with ``a = 0``.  It is
  ``0`` for the base law and positive where the residual tracks better, so the return
  measures the gain over the base law, as the leaderboard compares an entry with its base
  law.  It doubles the cost of stepping the environments.
* :class:`ActionPenalty` (``--smooth-penalty``, ``--gain-penalty``) — subtracts
  ``λ_s (a_t − a_{t−1})² + λ_g a_t²`` (``a`` the policy's normalised action in
  [−1, 1]; ``a_{−1} = 0`` at the start of each episode): a residual that chatters feeds
  measurement noise into the plant, and a low gain keeps it near its base law.

Both are ``VecEnvWrapper`` s under ``VecNormalize`` (:func:`baselines.rl.train_env.make_train_env`).
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from .config import REWARDS

__all__ = ["REWARDS", "ActionPenalty", "RelativeToBase"]


class RelativeToBase(VecEnvWrapper):
    """The reward minus the base law's reward on a shadow copy of the same episodes.

    A sub-environment whose episode ends in one copy and not in the other (an unsafe
    termination) is out of step from then on; it falls back to the plain reward, and
    :attr:`desynced` counts such rows.

    Parameters
    ----------
    venv : VecEnv
        The training environments (residual action law on the base law).
    shadow : VecEnv
        The same environments, built with the same arguments, stepped with ``a = 0`` (the
        base law): seeded and reset together with ``venv``, so their episodes draw the same
        phases and noise.
    """

    def __init__(self, venv: VecEnv, shadow: VecEnv):
        if shadow.num_envs != venv.num_envs:
            raise ValueError(f"shadow must have {venv.num_envs} sub-environments, got "
                             f"{shadow.num_envs}")
        super().__init__(venv)
        self.shadow = shadow
        self._zero = np.zeros((venv.num_envs, *venv.action_space.shape),
                              dtype=venv.action_space.dtype)
        self._synced = np.ones(venv.num_envs, dtype=bool)

    @property
    def desynced(self) -> int:
        """Rows that fell back to the plain reward (their episodes went out of step)."""
        return int((~self._synced).sum())

    def seed(self, seed=None):
        """Seed both copies alike (their episodes draw the same phases and noise)."""
        self.shadow.seed(seed)
        return self.venv.seed(seed)

    def reset(self):
        """Reset both copies; every row is in step again."""
        self.shadow.reset()
        self._synced[:] = True
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        """Step the policy's copy with ``actions`` and the shadow with ``a = 0``."""
        self.shadow.step_async(self._zero)
        self.venv.step_async(actions)

    def step_wait(self):
        """The policy's step, its reward minus the base law's where the rows are in step."""
        obs, rew, done, infos = self.venv.step_wait()
        _, rew_b, done_b, _ = self.shadow.step_wait()
        self._synced &= np.asarray(done) == np.asarray(done_b)
        rew = np.where(self._synced, rew - rew_b, rew).astype(rew.dtype)
        return obs, rew, done, infos

    def close(self) -> None:
        """Close both copies."""
        self.shadow.close()
        self.venv.close()


class ActionPenalty(VecEnvWrapper):
    """Subtract ``smooth·(a_t − a_{t−1})² + gain·a_t²`` from each reward.

    Parameters
    ----------
    venv : VecEnv
    smooth, gain : float
        Penalty weights (>= 0), per unit normalised action squared.
    """

    def __init__(self, venv: VecEnv, smooth: float = 0.0, gain: float = 0.0):
        if not (smooth >= 0 and gain >= 0):
            raise ValueError(f"smooth and gain must be >= 0, got {smooth}, {gain}")
        super().__init__(venv)
        self.smooth, self.gain = float(smooth), float(gain)
        self._prev = np.zeros((venv.num_envs, int(np.prod(venv.action_space.shape))))
        self._a = self._prev.copy()

    def reset(self):
        """Reset; the previous action is 0 again."""
        self._prev[:] = 0.0
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the (clipped) actions and step."""
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(self._prev.shape), -1, 1)
        self._a = a
        self.venv.step_async(actions)

    def step_wait(self):
        """The step with the penalty subtracted; the previous action restarts at 0 on done."""
        obs, rew, done, infos = self.venv.step_wait()
        pen = (self.smooth * ((self._a - self._prev) ** 2).sum(axis=1)
               + self.gain * (self._a ** 2).sum(axis=1))
        self._prev = np.where(np.asarray(done)[:, None], 0.0, self._a)
        return obs, (rew - pen).astype(rew.dtype), done, infos
