"""The environments a policy trains in, and the base law its residual acts on.

* :func:`make_base_factory` — the base law of a run (a registered agent), rebuilt from its
  name and configuration for the spec of the environment it acts on.
* :func:`make_train_env` — the training environments under :class:`VecNormalize`: the
  native batched adapter :class:`baselines.rl.vec_env.LureSB3VecEnv` (default) or SB3's
  ``DummyVecEnv`` of ``gym.make`` environments, with the action law (absolute, residual on
  ``v`` or residual on a base agent) and the observer of :mod:`fblin_gym.envs.wrappers`.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from fblin_gym.envs.wrappers import ObserverObservation, action_law, wrap_action

from .config import REPO_ROOT, CommonArgs, resolve_file, train_seed
from .observers import observer_factory

__all__ = ["make_base_factory", "make_train_env"]

def make_base_factory(base: dict | None, roots: tuple[Path, ...] = ()):
    """``factory(spec, n_envs)`` of the base agent described by ``base`` (or None).

    ``base`` is ``{"agent": name, "model": file or None, "config": {...}}``: a registered
    agent (:mod:`fblin_gym.agents`), built by :func:`fblin_gym.agents.make_agent` for the
    spec of the environment it acts on.  Relative model paths are looked up in ``roots``,
    then the repository, then the current directory.
    """
    if not base:
        return None
    from fblin_gym.agents import make_agent

    if not isinstance(base, dict) or not isinstance(base.get("agent"), str):
        raise ValueError(f"base must be an object with an agent name, got {base!r}")
    cfg = base.get("config") or {}
    if not isinstance(cfg, dict):
        raise ValueError(f"base config must be an object, got {cfg!r}")
    name = base["agent"]
    if name == "sb3":
        raise ValueError("the base law cannot itself be an sb3 policy")
    model = resolve_file(base.get("model"), *roots, REPO_ROOT)

    def factory(spec, n_envs):
        return make_agent(name, spec, n_envs, model=model, **cfg)

    factory.__name__ = f"base_{name}"
    return factory


def _raw_train_env(args: CommonArgs, obs_f):
    """The training VecEnv of ``args`` before reward options and normalisation."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    kwargs = args.env_kwargs()
    base = make_base_factory(args.base_spec())
    if args.vec_env == "native":
        from .vec_env import LureSB3VecEnv

        def law(spec, n):
            return action_law(args.action_mode, args.action_scale, spec, n, base=base)

        return LureSB3VecEnv(args.env_id, args.n_envs, kwargs, law=law, observer=obs_f)

    def one():
        env = wrap_action(gym.make(args.env_id, **kwargs), args.action_mode,
                          args.action_scale, base=base)
        if obs_f is not None:
            env = ObserverObservation(env, obs_f)
        return Monitor(env)

    return DummyVecEnv([one for _ in range(args.n_envs)])


def make_train_env(args: CommonArgs):
    """Training environments under :class:`VecNormalize`.

    ``args.vec_env="native"``: :class:`baselines.rl.vec_env.LureSB3VecEnv` (one compiled
    step, one base-law call and one observer call per batch step); ``"dummy"``:
    ``DummyVecEnv([Monitor(ObserverObservation(action wrapper(gym.make(…))))] × n_envs)``.
    Both give the same trajectories.  Sub-environment ``j`` draws its episodes from seed
    ``TRAIN_SEED_OFFSET + 1000·args.seed + j`` (disjoint from the evaluation seeds).
    ``args.reward`` and the action penalties wrap the reward
    (:mod:`baselines.rl.rewards`).

    Returns
    -------
    stable_baselines3.common.vec_env.VecNormalize
    """
    from stable_baselines3.common.vec_env import VecNormalize

    venv = _raw_train_env(args, observer_factory(args.observer_spec()))
    if args.reward == "relative-to-base":
        from .rewards import RelativeToBase

        # the base law alone (a = 0) on the same episodes: no observer needed
        venv = RelativeToBase(venv, _raw_train_env(args, None))
    if args.smooth_penalty or args.gain_penalty:
        from .rewards import ActionPenalty

        venv = ActionPenalty(venv, float(args.smooth_penalty), float(args.gain_penalty))
    venv.seed(train_seed(args))
    return VecNormalize(venv, norm_obs=True, norm_reward=bool(args.norm_reward),
                        gamma=float(args.gamma))
