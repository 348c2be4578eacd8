"""stable-baselines3 ``VecEnv`` over fblin_gym's native vector environment.

SB3 trains over a :class:`~stable_baselines3.common.vec_env.VecEnv`.  Its ``DummyVecEnv``
steps ``n_envs`` single environments one after another, each a separate compiled call plus
wrapper and ``Monitor`` overhead in Python; :class:`LureSB3VecEnv` steps all of them in
**one compiled call** of :class:`fblin_gym.envs.core.LureVectorEnv`'s batch (its
:class:`~fblin_gym.envs.core.BatchSim`), applies the action law and the observer batched
(one base-law ``predict`` and one observer call per batch step), and keeps the episode
statistics of SB3's ``Monitor`` in arrays.

Autoreset semantics
-------------------
``LureVectorEnv`` uses gymnasium's ``NEXT_STEP`` autoreset (the step *after* an episode
ended resets that sub-environment and ignores its action).  SB3 expects the opposite: the
step that ends an episode returns the *first observation of the next episode* for that
sub-environment, with the last observation of the ended one in
``infos[i]["terminal_observation"]`` (and ``infos[i]["TimeLimit.truncated"]``).  This
adapter therefore resets the ended rows itself, right after the compiled step, with
``BatchSim.reset_rows`` — the routine ``LureVectorEnv`` uses — drawing from each row's own
generator, so sub-environment ``j`` follows exactly the trajectory of a single environment
seeded ``seed + j`` under ``DummyVecEnv`` (observations, rewards, dones, terminal
observations and episode statistics; tested in ``tests/test_rl_wrappers.py``).

* Auto-resets use the environment's default task (``options=None``), as ``DummyVecEnv``'s
  ``env.reset()`` does; options given with :meth:`set_options` apply to the next
  :meth:`reset` only (SB3's rule).  Perturbed tasks draw a new plant per row at every
  reset (domain randomisation, one plant per sub-environment).
* Rewards are returned as float32 (``DummyVecEnv``'s buffer type); ``infos[i]["episode"]``
  holds ``r`` (return, rounded to 6 decimals), ``l`` (length) and ``t`` (seconds since the
  adapter was built), as ``Monitor`` writes them.
* Terminal observations of an observer-fed environment carry the observer's features at
  the last sample of the ended episode (computed on a copy of the observer, so the copy
  advances and the live observer restarts the row for the new episode).
* ``seed(s)`` seeds row ``j`` with ``s + j`` at the next :meth:`reset`; ``get_attr``,
  ``set_attr`` and ``env_method`` act on the one native vector environment (the value is
  repeated for every requested index); ``env_is_wrapped`` is False (there are no
  per-row wrappers).
* Works under :class:`~stable_baselines3.common.vec_env.VecNormalize`.

The per-row ``info`` of the single environments (``y_true``, ``y_ref`` …) is not built
(SB3 does not read it; building dicts per row and step would cost more than the step).

Rendering and video
-------------------
``render_mode="rgb_array"`` gives the adapter SB3's render API, drawn by the environments'
own renderer (:class:`fblin_gym.envs.render.Renderer`, the frames of
``gym.make(..., render_mode="rgb_array")``): :meth:`get_images` returns the frames of the
first ``render_envs`` sub-environments (default ``min(n_envs, 16)``), and SB3's
``render()`` tiles them into one image, so SB3's
:class:`~stable_baselines3.common.vec_env.VecVideoRecorder` records the adapter as it is.
``metadata["render_fps"]`` is the environments' 50; a video holds one frame per step, so
it plays in slow motion (20× at 1 kHz), as Gymnasium's ``RecordVideo`` does.  A row that
ends an episode starts its strips afresh at the step that resets it.
``render_mode="human"`` shows the tiled frames in the environments' pygame window on each
``render()`` call.  Without a render mode (the default) nothing is recorded or drawn, and
the step is what it was.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from fblin_gym.benchmark.rollout import make_vec
from fblin_gym.envs import env_spec
from fblin_gym.envs.core import INFO_KEYS, LureVectorEnv
from fblin_gym.envs.render import RENDER_FPS, check_render_mode
from fblin_gym.envs.tasks import check_task_options

_I_Y, _I_REF, _I_U = (INFO_KEYS.index(k) for k in ("y_true", "y_ref", "u"))

__all__ = ["LureSB3VecEnv"]


class LureSB3VecEnv(VecEnv):
    """SB3 vector environment of ``n_envs`` fblin_gym sub-environments, stepped batched.

    Parameters
    ----------
    env : str, TaskSpec or LureVectorEnv
        A task id or spec (a native vector environment of ``n_envs`` rows is made with
        ``env_kwargs``), or a native vector environment (``n_envs`` and ``env_kwargs``
        are then ignored).
    n_envs : int
    env_kwargs : dict, optional
        ``gym.make`` overrides of the task (e.g. ``n_points`` of the training episodes).
    law : object, optional
        Batched action law ``law(obs_raw, a, episode_start) -> u (n_envs, 1)`` with an
        ``action_space`` (:class:`fblin_gym.envs.wrappers.ResidualLaw`,
        :class:`~fblin_gym.envs.wrappers.AbsoluteLaw`), or a factory ``law(spec,
        n_envs)``; default: the action is the plant input.
    observer : object, optional
        Batched observer (``dim``, ``observe(obs_raw, episode_start)``;
        :mod:`fblin_gym.envs.wrappers`) whose features are appended to the observations,
        or a factory ``observer(spec, n_envs)``.
    render_mode : {None, "rgb_array", "human"}
        See *Rendering and video* in the module docstring.
    render_envs : int, optional
        How many sub-environments (the first ones) are recorded and drawn (default
        ``min(n_envs, 16)``; ``1 <= render_envs <= n_envs``).
    """

    def __init__(self, env, n_envs: int = 1, env_kwargs: dict | None = None, law=None,
                 observer=None, render_mode: str | None = None,
                 render_envs: int | None = None):
        render_mode = check_render_mode(render_mode)
        if isinstance(env, LureVectorEnv):
            venv = env
        else:  # the overrides are applied to the spec, once
            venv = make_vec(env_spec(env).with_overrides(**dict(env_kwargs or {})), n_envs)
        base = venv.unwrapped
        if not isinstance(base, LureVectorEnv):
            raise TypeError(f"env must be an fblin_gym task or LureVectorEnv, got "
                            f"{type(base).__name__}")
        self.venv = base
        self.sim = base.sim
        spec = base.task_spec
        self.spec = spec
        n = base.num_envs
        if law is not None and not hasattr(law, "action_space"):
            law = law(spec, n)
        if observer is not None and not hasattr(observer, "observe"):
            observer = observer(spec, n)
        self.law = law
        self.observer = observer
        self._n_raw = spec.obs_dim
        extra = int(observer.dim) if observer is not None else 0
        obs_space = spaces.Box(-np.inf, np.inf, (spec.obs_dim + extra,), np.float64)
        act_space = law.action_space if law is not None else base.single_action_space
        self._render_mode = render_mode  # SB3's VecEnv reads it back through get_attr
        self._renderer = None
        if render_mode is not None:
            from fblin_gym.envs.render import Renderer

            if render_envs is None:
                render_envs = min(n, 16)
            elif isinstance(render_envs, bool) or not isinstance(render_envs, int | np.integer) \
                    or not 1 <= render_envs <= n:
                raise ValueError(f"render_envs must be an integer in [1, n_envs = {n}], got "
                                 f"{render_envs!r}")
            self._renderer = Renderer(spec, int(render_envs))
            self._C = np.asarray(spec.plant.C, dtype=np.float64).reshape(-1)
        self._window = None
        super().__init__(n, obs_space, act_space)
        self.metadata["render_fps"] = RENDER_FPS
        self._default_options = check_task_options(spec.task, None, spec.u_max)
        self._actions: np.ndarray | None = None
        self._obs_raw = np.zeros((n, spec.obs_dim))
        self._start = np.ones(n, dtype=bool)
        self._ep_ret = np.zeros(n)
        self._ep_len = np.zeros(n, dtype=np.int64)
        self._t0 = time.time()
        self._needs_reset = True

    # -- observations ---------------------------------------------------------------------
    def _features(self, obs_raw: np.ndarray, start: np.ndarray) -> np.ndarray:
        if self.observer is None:
            return obs_raw
        f = np.asarray(self.observer.observe(obs_raw, start), dtype=np.float64)
        return np.concatenate([obs_raw, f], axis=1)

    # -- VecEnv API -----------------------------------------------------------------------
    def reset(self):
        """Reset every row (seeds of :meth:`seed` and options of :meth:`set_options` once)."""
        seeds = list(self._seeds)
        opts = [dict(o) for o in self._options]
        if any(opts):
            if any(o != opts[0] for o in opts):
                raise NotImplementedError("LureSB3VecEnv resets every row with the same "
                                          "options; got different options per row")
            options = opts[0]
        else:
            options = None
        obs, info = self.venv.reset(seed=None if all(s is None for s in seeds) else seeds,
                                    options=options)
        self._reset_seeds()
        self._reset_options()
        pinfo = info.get("plant_params")
        self.reset_infos = [{"y_meas": float(info["y_meas"][j]),
                             **({"plant_params": {k: float(v[j]) for k, v in pinfo.items()}}
                                if pinfo else {})} for j in range(self.num_envs)]
        self._obs_raw[:] = obs
        self._start[:] = True
        self._ep_ret[:] = 0.0
        self._ep_len[:] = 0
        self._needs_reset = False
        if self._renderer is not None:
            m = self._renderer.m
            self._renderer.reset_rows(np.arange(m), self._C @ self.sim.XS[:, :m])
        return self._features(self._obs_raw.copy(), self._start)

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions of the next :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self):
        """One compiled step of every row; ended rows are reset (SB3 semantics)."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        n = self.num_envs
        a = self._actions
        if self.law is not None:
            u = self.law(self._obs_raw, a, self._start)
        else:
            u = np.asarray(a, dtype=np.float64)
        self._start[:] = False
        sim = self.sim
        sim.step(np.ascontiguousarray(np.asarray(u, dtype=np.float64).reshape(n)))
        rew = sim.REW.copy()
        if self._renderer is not None:
            self._renderer.record(sim.INFO[_I_Y], sim.INFO[_I_REF], sim.INFO[_I_U])
        self._ep_ret += rew
        self._ep_len += 1
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        if sim.any_done:
            term, trunc = sim.TERM.copy(), sim.TRUNC.copy()
            dones = term | trunc
            rows = np.flatnonzero(dones)
            last = sim.OBS.copy()
            if self.observer is not None:  # features at the last sample, on a copy
                f = copy.deepcopy(self.observer).observe(last, np.zeros(n, dtype=bool))
                last = np.concatenate([last, np.asarray(f, dtype=np.float64)], axis=1)
            elapsed = round(time.time() - self._t0, 6)
            for r in rows:
                infos[r]["TimeLimit.truncated"] = bool(trunc[r] and not term[r])
                infos[r]["terminal_observation"] = last[r]
                infos[r]["episode"] = {"r": round(float(self._ep_ret[r]), 6),
                                       "l": int(self._ep_len[r]), "t": elapsed}
            sim.reset_rows(rows, self._default_options)
            if self._renderer is not None:  # the new episodes' strips start afresh
                shown = rows[rows < self._renderer.m]
                self._renderer.reset_rows(shown, self._C @ sim.XS[:, shown])
            self._ep_ret[rows] = 0.0
            self._ep_len[rows] = 0
            self._start[rows] = True
            if self.spec.perturbation is not None:
                for r in rows:
                    self.reset_infos[r] = {"plant_params": dict(sim.plant_params[r])}
        else:
            dones = np.zeros(n, dtype=bool)
        np.copyto(self._obs_raw, sim.OBS)
        obs = self._features(self._obs_raw.copy(), self._start)
        return obs, rew.astype(np.float32), dones, infos

    def close(self) -> None:
        """Close the native vector environment (and a ``human`` window)."""
        if self._window is not None:
            self._window.close()
            self._window = None
        self.venv.close()

    # -- attributes and methods -------------------------------------------------------------
    def _count(self, indices: VecEnvIndices) -> int:
        if indices is None:
            return self.num_envs
        if isinstance(indices, int | np.integer):
            return 1
        return len(list(indices))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``attr_name`` of the native vector environment, once per requested index."""
        if attr_name == "render_mode":
            return [self._render_mode] * self._count(indices)
        value = getattr(self.venv, attr_name)
        return [value] * self._count(indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` on the native vector environment (all rows share it)."""
        if indices is not None and self._count(indices) != self.num_envs:
            raise NotImplementedError("LureSB3VecEnv sets attributes of all rows at once")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        """Call ``method_name`` of the native vector environment once; the result per index."""
        out = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [out] * self._count(indices)

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        """False: the rows are not gymnasium environments with wrappers."""
        return [False] * self._count(indices)

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Frames of the rendered sub-environments (the first ``render_envs``).

        Each is an (H, W, 3) uint8 array, the frame of the single environment at the same
        state; without a render mode, None per sub-environment.
        """
        if self._renderer is None:
            return [None] * self.num_envs
        return [self._renderer.frame(j) for j in range(self._renderer.m)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """SB3's ``render``: the tiled frames (``rgb_array``), or shown in a window (``human``).

        ``human`` uses the environments' pygame window (``pip install "fblin_gym[viz]"``)
        instead of SB3's OpenCV one.
        """
        if self.render_mode == "human" and mode in (None, "human"):
            from fblin_gym.envs.render import HumanWindow, tile

            if self._window is None:
                self._window = HumanWindow(self.spec.env_id or "fblin_gym")
            self._window.show(tile(self.get_images()))
            return None
        return super().render(mode)
