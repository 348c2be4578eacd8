"""One evaluation loop for every agent, through the native vector environment."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from ..envs import fused as fused_mod
from ..envs.core import INFO_KEYS, LureVectorEnv
from ..envs.layout import IT_K, IT_NCLIP
from ..envs.registration import env_spec, split_module_prefix
from ..envs.spec import TaskSpec

__all__ = ["Rollout", "make_vec", "rollout"]

RECORD_KEYS = ("u", "v", "y_meas", "y_true", "y_ref")


@dataclass
class Rollout:
    """Recorded signals of ``n_envs`` episodes of equal length T.

    Attributes
    ----------
    u, v, y_meas, y_true, y_ref : ndarray, shape (n_envs, T)
        Row ``t`` is agent sample ``t``: ``u[:, t]`` applied over ``[t, t+1)``;
        ``v[:, t]`` the outer input held then; ``y_true[:, t]`` and ``y_ref[:, t]`` the
        true and target outputs at ``t+1``; ``y_meas[:, t]`` the measurement at ``t+1``.
    reward : ndarray, shape (n_envs, T)
    y_meas_initial : ndarray, shape (n_envs,)
        The measurement at sample 0 (from the reset observation).
    agent_seconds : float or None
        Wall time spent in ``agent.predict`` (None for a fused rollout, whose agent and
        environment time cannot be told apart).
    wall_seconds : float
        Total wall time of the loop.
    extra : dict
        Agent-recorded series (e.g. filtered output), each (n_envs, T).
    terminated_at : int or None
        Agent sample at which the rollout stopped because a sub-environment terminated
        (left its safe range); ``None`` if every episode ran to its end.
    fused : bool
        Whether the agent ran compiled together with the environment.
    """

    u: np.ndarray
    v: np.ndarray
    y_meas: np.ndarray
    y_true: np.ndarray
    y_ref: np.ndarray
    reward: np.ndarray
    n_clipped: np.ndarray
    terminated: np.ndarray
    agent_seconds: float
    wall_seconds: float
    env_id: str
    seed: int
    y_meas_initial: np.ndarray | None = None
    options: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    terminated_at: int | None = None
    fused: bool = False

    @property
    def n_steps(self) -> int:
        """Number of agent samples T."""
        return self.u.shape[1]

    def y_meas_aligned(self) -> np.ndarray:
        """Measurements ``y_meas(t)`` at the sample of ``u[:, t]`` (shape (n_envs, T)).

        The recorded ``y_meas[:, t]`` is the measurement at ``t+1``; identification pairs
        ``u(t)`` with ``y(t)``, so this shifts by one and puts the reset measurement first.
        """
        y = np.empty_like(self.y_meas)
        y[:, 1:] = self.y_meas[:, :-1]
        y[:, 0] = self.y_meas_initial if self.y_meas_initial is not None else np.nan
        return y


def make_vec(env, n_envs: int, **overrides):
    """The native vector environment of a task: an id (``gym.make_vec``) or a TaskSpec.

    Parameters
    ----------
    env : str or TaskSpec
        Registered id (``"module:id"`` imports the module first) or a spec (registered or
        not).
    n_envs : int
    **overrides
        ``gym.make`` keywords (:meth:`~fblin_gym.envs.spec.TaskSpec.with_overrides`).
    """
    if isinstance(env, TaskSpec):
        return LureVectorEnv(env, num_envs=n_envs, **overrides)
    env_spec(env)  # clear error for an unknown id, imports "module:" first
    _, name = split_module_prefix(env)
    return gym.make_vec(name, num_envs=n_envs, vectorization_mode="vector_entry_point",
                        **overrides)


def rollout(agent, env, n_envs: int | None = None, seed: int = 0,
            options: dict | None = None, progress: bool = False,
            stop_on_termination: bool = True, use_fused: bool = True) -> Rollout:
    """Run one episode in each sub-environment of a vector environment with ``agent``.

    Parameters
    ----------
    agent : object
        Has ``predict(obs, state, episode_start, deterministic)`` (SB3 protocol) working
        on a batch ``(n_envs, obs_dim)`` and returning actions ``(n_envs, 1)``.  An
        optional ``record()`` method returns a dict of per-env scalars to record each step
        (e.g. the observer's filtered output).
    env : LureVectorEnv, str or TaskSpec
        A native vector environment, or a task to make one of ``n_envs`` sub-environments.
    n_envs : int, optional
        Number of sub-environments when ``env`` is a task.
    seed : int
        Sub-environment ``j`` is seeded ``seed + j``.
    options : dict, optional
        ``reset`` options (task selection).
    progress : bool
        Show a tqdm progress bar.
    stop_on_termination : bool
        Stop at the first sample at which some sub-environment terminates (left the safe
        range): the recorded signals then end there, for every row.
    use_fused : bool
        Run agents that offer a compiled closed loop (``closed_loop_state()``) in one
        compiled loop with the environment (:mod:`fblin_gym.envs.fused`); same records,
        without per-sample Python (``agent_seconds`` is then ``None``).

    Returns
    -------
    Rollout
    """
    t_start = time.perf_counter()
    own = not isinstance(env, gym.vector.VectorEnv)
    venv = make_vec(env, n_envs) if own else env
    base = venv.unwrapped
    if not isinstance(base, LureVectorEnv):
        raise TypeError(f"env must be an fblin_gym vector environment, got "
                        f"{type(base).__name__}")
    n_envs = base.num_envs
    spec = base.task_spec
    obs, _ = venv.reset(seed=seed, options=options)
    sim = base.sim
    y0 = obs[:, spec.observation_layout["y_meas"].start].copy()
    T = int(sim.IT[IT_K].max()) * spec.np_max
    if np.any(sim.IT[IT_K] * spec.np_max != T):
        raise ValueError("rollout needs tasks of equal length in every sub-environment")
    # time-major while recording (contiguous row writes), transposed at the end
    # the kernel's info block (INFO_KEYS × n_envs) is copied once per step
    block = np.empty((T, len(INFO_KEYS), n_envs))
    reward = np.empty((T, n_envs))
    extra: dict[str, np.ndarray] = {}
    terminated = np.zeros(n_envs, dtype=bool)
    episode_start = np.ones(n_envs, dtype=bool)
    state = None
    t_agent = 0.0
    steps = range(T)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(steps, desc=f"rollout {spec.name or 'env'}", unit="step", mininterval=0.5,
                   leave=False)
        steps = bar
    has_record = hasattr(agent, "record")
    perf = time.perf_counter
    stopped_at = None
    fused = _fused_loop(agent, venv, base) if use_fused else None
    if fused is not None:
        T, stopped_at, terminated = _rollout_fused(fused, base, T, block, reward, extra, bar,
                                                   stop_on_termination)
        t_agent = None  # not separable from the environment's time in a fused loop
        steps = ()
        if bar is not None:
            bar.close()
            bar = None
    try:
        for t in steps:
            t0 = perf()
            actions, state = agent.predict(obs, state=state, episode_start=episode_start,
                                           deterministic=True)
            t_agent += perf() - t0
            episode_start = np.zeros(n_envs, dtype=bool) if t == 0 else episode_start
            obs, r, term, _trunc, _info = venv.step(actions)
            reward[t] = r
            block[t] = sim.INFO
            if has_record:
                for k, val in agent.record().items():
                    if k not in extra:
                        extra[k] = np.full((T, n_envs), np.nan)
                    extra[k][t] = val
            if sim.any_done and term.any():  # the kernel flags any ended episode
                terminated |= term
                if stop_on_termination:
                    stopped_at = t
                    T = t + 1
                    break
    finally:
        if bar is not None:
            bar.close()
    n_clipped = sim.IT[IT_NCLIP].copy()
    rec = {k: np.ascontiguousarray(block[:T, INFO_KEYS.index(k)].T) for k in RECORD_KEYS}
    reward = np.ascontiguousarray(reward[:T].T)
    extra = {k: np.ascontiguousarray(a[:T].T) for k, a in extra.items()}
    if own:
        venv.close()
    return Rollout(u=rec["u"], v=rec["v"], y_meas=rec["y_meas"], y_true=rec["y_true"],
                   y_ref=rec["y_ref"], reward=reward, n_clipped=n_clipped,
                   terminated=terminated, agent_seconds=t_agent,
                   wall_seconds=perf() - t_start, env_id=spec.env_id, seed=int(seed),
                   y_meas_initial=y0, options=dict(options or {}), extra=extra,
                   terminated_at=stopped_at, fused=fused is not None)


def _fused_loop(agent, venv, base):
    """``(loop, use_ukf, agent_state)`` if this agent/env pair can run compiled, else None."""
    get = getattr(agent, "closed_loop_state", None)
    if get is None or venv is not base:  # a wrapped env must see every step
        return None
    loop = fused_mod.supports(base.sim)
    if loop is None:
        return None
    st = get()
    if st is None:
        return None
    return loop, st[0], st[1]


def _rollout_fused(fused, base, T, block, reward, extra, bar, stop_on_termination):
    """The fused branch of :func:`rollout`: returns ``(T, stopped_at, terminated)``.

    Records into ``block``, ``reward`` and (the filtered output, as the agent's ``record()``
    reports it) ``extra["y_filt"]``.
    """
    loop, use_ukf, agent_state = fused
    ycol = np.full((T, base.num_envs), np.nan)
    t, why, terminated = _run_fused(loop, use_ukf, agent_state, base, T,
                                    fused_mod.Record(block, reward, ycol), bar)
    stopped_at = None
    if why == fused_mod.STOP_DONE and terminated.any() and stop_on_termination:
        stopped_at = t - 1
        T = t
    if use_ukf:
        extra["y_filt"] = ycol
    return T, stopped_at, terminated


def _run_fused(loop, use_ukf, agent_state, base, T, rec, bar):
    """Run the compiled closed loop to the end of the episode (or the first that ends)."""
    sim = base.sim
    args = sim.kernel_args
    t, why = 0, fused_mod.STOP_REFILL
    terminated = np.zeros(base.num_envs, dtype=bool)
    while t < T:
        sim.prepare_step()
        t_new, why = loop(t, T, use_ukf, agent_state, args, rec)
        if bar is not None:
            bar.update(t_new - t)
        t = t_new
        sim.after_steps(why == fused_mod.STOP_DONE)
        if why == fused_mod.STOP_AGENT:
            raise ValueError("observer or MPC produced a non-finite value (fused loop)")
        if why == fused_mod.STOP_INPUT:
            raise ValueError("the agent produced a non-finite input (fused loop)")
        if why == fused_mod.STOP_DONE:
            terminated |= sim.TERM
            break
    return t, why, terminated
