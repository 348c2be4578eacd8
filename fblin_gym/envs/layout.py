"""Column layouts of the environments' state arrays and of their observation vector.

The one place that numbers them: the compiled kernels (:mod:`fblin_gym.envs._kernels`,
:mod:`fblin_gym.envs.beam`, :mod:`fblin_gym.envs.fused`), the Python shells
(:mod:`fblin_gym.envs.core`), the task spec (:attr:`TaskSpec.observation_layout
<fblin_gym.envs.spec.TaskSpec.observation_layout>`) and the rollout all index with these
names.  numba reads module-level integers as compile-time constants, so a kernel indexing
``IT[IT_T, b]`` compiles to the same code as ``IT[0, b]``.

Counters ``IT`` (int64, shape (N_IT, n): one row per counter, one column per sub-environment)
---------------------------------------------------------------------------------------------
``IT_T``: agent-sample index t; ``IT_K``: number of outer samples K of the episode;
``IT_NOISE``: next row of the pre-drawn noise buffer; ``IT_NCLIP``: clipped inputs so far;
``IT_I``, ``IT_K_OUTER``: sub-sample index i and outer index k, ``t = k·np_max + i``.
A counter of every sub-environment is one contiguous row (``IT[IT_NCLIP]``): the vector
env copies it into each step's info without a strided gather.

Sensor values ``ST`` (float64, one row per sub-environment)
-----------------------------------------------------------
``ST_U_PREV``: input applied over the previous sample; ``ST_Y_MEAS``: measured output;
``ST_Y_FB``: the last sensor sample fed back by a digital plant nonlinearity (unused by
continuous plants).

Observation vector
------------------
``OBS_Y_MEAS``, ``OBS_U_PREV``, ``OBS_V``, ``OBS_I``: one slot each; ``np_max`` slots of
the reference preview from ``OBS_PREVIEW``; then, in ideal tasks, the true plant state
(:func:`obs_x_true`).
"""

from __future__ import annotations

__all__ = ["IT_I", "IT_K", "IT_K_OUTER", "IT_NCLIP", "IT_NOISE", "IT_T", "N_IT", "N_ST",
           "OBS_I", "OBS_PREVIEW", "OBS_U_PREV", "OBS_V", "OBS_Y_MEAS", "ST_U_PREV",
           "ST_Y_FB", "ST_Y_MEAS", "obs_dim", "obs_x_true", "observation_layout"]

IT_T, IT_K, IT_NOISE, IT_NCLIP, IT_I, IT_K_OUTER = 0, 1, 2, 3, 4, 5
N_IT = 6
ST_U_PREV, ST_Y_MEAS, ST_Y_FB = 0, 1, 2
N_ST = 3
OBS_Y_MEAS, OBS_U_PREV, OBS_V, OBS_I, OBS_PREVIEW = 0, 1, 2, 3, 4


def obs_x_true(np_max: int) -> int:
    """First slot of the true state in an ideal task's observation."""
    return OBS_PREVIEW + np_max


def obs_dim(np_max: int, order: int, ideal: bool) -> int:
    """Length of the observation vector."""
    return obs_x_true(np_max) + (order if ideal else 0)


def observation_layout(np_max: int, order: int, ideal: bool) -> dict[str, slice]:
    """Slot names → slices of the observation vector."""
    lay = {"y_meas": slice(OBS_Y_MEAS, OBS_Y_MEAS + 1),
           "u_prev": slice(OBS_U_PREV, OBS_U_PREV + 1), "v": slice(OBS_V, OBS_V + 1),
           "i": slice(OBS_I, OBS_I + 1),
           "y_ref_preview": slice(OBS_PREVIEW, OBS_PREVIEW + np_max)}
    if ideal:
        lay["x_true"] = slice(obs_x_true(np_max), obs_dim(np_max, order, ideal))
    return lay
