"""Closed-loop rollouts compiled end to end: environment and compiled agent in one loop.

An agent whose whole law is a compiled kernel (the MPC + UKF baseline,
:meth:`baselines.mpc_ukf.MPCUKFAgent.closed_loop_state`) can run its observer and law and
the environment's batch step for many samples in one numba call, instead of one
``predict`` and one ``step`` per sample through Python.  Measured on the thesis-size
Duffing protocol (10 plants, 200 000 samples): the Python loop spends about 13 µs per sample
in glue (array views, argument checks, two dispatches), the kernels themselves about 3 µs.

The loops call the *generic* environment kernels (``step_lure``, ``step_beam``), which give
bitwise the results of the fused second-order kernel (``envs/_kernels.py``), and exactly
the agent kernel ``predict`` calls (:func:`fblin_gym.control.closed_loop_kernel`) on the
agent's own state arrays, so a fused rollout and a ``predict`` rollout record the same
numbers.  A loop returns early whenever Python has work to do: the noise buffer of some row
needs a refill (every 4096 samples), or an episode ended.

The loops differ only in the environment kernel they call: the nominal Lur'e and beam
kernels, their per-row variants of a perturbed task (a plant drawn per row), the beam
with delayed commands (``BeamDelay-v0``), and the Duffing plants on a Bouc–Wen spring,
behind a dead zone and behind a backlash (``DuffingHysteretic-v0``, ``DuffingDeadzone-v0``,
``DuffingBacklash-v0``).  Numba
compiles a call to a global function statically; passing the kernel as an argument, or
closing over it, would recompile the loop in every process (a closure over a dispatcher is
not cached on disk).  What they share, the agent's step and the recording of a sample, is
in inline helpers (``_agent_step``, ``_record``); each loop only names its kernel.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..control.closed_loop import closed_loop_kernel
from . import _kernels as K
from .beam import step_beam, step_beam_rows
from .frontier_plants import step_backlash, step_beam_delay, step_bouc_wen, step_dead_zone
from .layout import OBS_I, OBS_PREVIEW, OBS_U_PREV, OBS_Y_MEAS

__all__ = ["STOP_AGENT", "STOP_DONE", "STOP_END", "STOP_INPUT", "STOP_REFILL", "Record",
           "run_backlash", "run_beam", "run_beam_delay", "run_beam_rows", "run_bouc_wen",
           "run_dead_zone", "run_lure", "run_lure_rows", "supports"]

STOP_END, STOP_REFILL, STOP_DONE, STOP_INPUT, STOP_AGENT = 0, 1, 2, -1, -2
"""Why a loop returned: end reached, noise refill needed, an episode ended, a non-finite
input, the agent's kernel failed."""

step_lure = K.step_lure
step_lure_rows = K.step_lure_rows


_GO = 3
"""Internal: the sample ran, go on (never returned by a loop)."""


class Record(NamedTuple):
    """What a loop records per sample ``t`` (time-major, ``B`` sub-environments)."""

    BLOCK: np.ndarray
    """(T, N_INFO, B): the environment's info block."""
    REWARD: np.ndarray
    """(T, B): rewards."""
    YFILT: np.ndarray
    """(T, B): the agent's output estimate."""


@njit(cache=True, inline="always")
def _work(env):
    """Scratch arrays of the agent's inputs, one row per sub-environment."""
    B = env.io.OBS.shape[0]
    np_max = env.consts.np_max
    x_true = np.empty((B, env.state.XS.shape[0])) if env.consts.ideal else np.zeros((1, 1))
    return (np.empty(B), np.empty(B), np.empty(B, dtype=np.int64), np.empty((B, np_max)),
            x_true)


@njit(cache=True, inline="always")
def _agent_step(t, use_ukf, agent_state, work, env, YFILT):
    """The agent's observer and law on the current observations, writing ``env.io.U``.

    Returns False if the agent's kernel failed.
    """
    OBS, U = env.io.OBS, env.io.U
    np_max, ideal = env.consts.np_max, env.consts.ideal
    n_state = env.state.XS.shape[0]
    y_meas, u_prev, i_sub, preview, x_true = work
    for b in range(OBS.shape[0]):
        y_meas[b] = OBS[b, OBS_Y_MEAS]
        u_prev[b] = OBS[b, OBS_U_PREV]
        i_sub[b] = int(OBS[b, OBS_I])
        for j in range(np_max):
            preview[b, j] = OBS[b, OBS_PREVIEW + j]
        if ideal:
            for j in range(n_state):
                x_true[b, j] = OBS[b, OBS_PREVIEW + np_max + j]
    if not closed_loop_kernel(use_ukf, y_meas, u_prev, i_sub, preview, x_true, agent_state, U):
        return False
    y_hat = agent_state.observer.y
    for b in range(OBS.shape[0]):
        YFILT[t, b] = y_hat[b]
    return True


@njit(cache=True, inline="always")
def _record(t, code, io, rec):
    """Record sample ``t`` after the environment kernel returned ``code``.

    Returns ``(next sample, STOP_* or _GO)``.
    """
    INFO, REW, BLOCK, REWARD = io.INFO, io.REW, rec.BLOCK, rec.REWARD
    if code < 0:
        return t, STOP_INPUT
    for r in range(INFO.shape[0]):
        for b in range(INFO.shape[1]):
            BLOCK[t, r, b] = INFO[r, b]
    for b in range(REW.shape[0]):
        REWARD[t, b] = REW[b]
    if code & K.CODE_DONE:
        return t + 1, STOP_DONE
    if code & K.CODE_REFILL:
        return t + 1, STOP_REFILL
    return t + 1, _GO


@njit(cache=True)
def run_lure(t0, t_end, use_ukf, agent_state, env, rec):
    """Samples ``t0 … t_end − 1`` of a Lur'e environment under the compiled agent.

    ``agent_state`` is :func:`fblin_gym.control.kernel_state` (an
    :class:`~fblin_gym.control.closed_loop.AgentKernel`); ``env`` the generic
    kernel's argument bundles (:attr:`BatchSim.kernel_args
    <fblin_gym.envs.core.BatchSim.kernel_args>`, an :class:`~fblin_gym.envs._kernels.EnvArgs`);
    ``rec`` (:class:`Record`) receives at row ``t`` what the Python rollout records.

    Returns
    -------
    (t, why)
        The next sample to run and the reason the loop stopped (``STOP_*``).
    """
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_lure(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_beam(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for beam environments (the same loop around ``step_beam``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_beam(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_beam_delay(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a delayed beam (the loop around ``step_beam_delay``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_beam_delay(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_bouc_wen(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a Bouc–Wen plant (the loop around ``step_bouc_wen``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_bouc_wen(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_dead_zone(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a plant behind a dead zone (the loop around ``step_dead_zone``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_dead_zone(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_backlash(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a plant behind a backlash (the loop around ``step_backlash``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_backlash(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_lure_rows(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a perturbed Lur'e task (the loop around ``step_lure_rows``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_lure_rows(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


@njit(cache=True)
def run_beam_rows(t0, t_end, use_ukf, agent_state, env, rec):
    """:func:`run_lure` for a perturbed beam task (the loop around ``step_beam_rows``)."""
    work = _work(env)
    for t in range(t0, t_end):
        if not _agent_step(t, use_ukf, agent_state, work, env, rec.YFILT):
            return t, STOP_AGENT
        code = step_beam_rows(env.plant, env.consts, env.state, env.io)
        nxt, why = _record(t, code, env.io, rec)
        if why != _GO:
            return nxt, why
    return t_end, STOP_END


def supports(sim) -> object | None:
    """The loop for a :class:`~fblin_gym.envs.core.BatchSim`, or None (Python path)."""
    kernel = sim.generic_kernel if sim.rows is None else sim.row_kernel
    return _LOOPS.get(kernel)


_LOOPS = {K.step_lure: run_lure, step_beam: run_beam, K.step_lure_rows: run_lure_rows,
          step_beam_rows: run_beam_rows, step_beam_delay: run_beam_delay,
          step_bouc_wen: run_bouc_wen, step_dead_zone: run_dead_zone,
          step_backlash: run_backlash}
"""The compiled loop of each environment kernel (a user plant's kernel runs in Python)."""
