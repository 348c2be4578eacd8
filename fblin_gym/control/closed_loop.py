"""One compiled call per agent sample: observer (UKF or true state) then linearising MPC.

:meth:`UKF.step` followed by :meth:`LinearisingMPC.step` costs about 5 µs per plant-step
through the Python glue (argument checks, copies, two dispatches) against ≈ 1.5 µs in
their kernels (measured at 10 plants); the thesis-size evaluation is 2·10⁶ plant-steps.
:func:`observe_and_control` runs both kernels in one numba call on the same state
arrays the two objects hold, so the two paths give identical results
(``tests/test_closed_loop.py``).

The kernel's agent argument is one named tuple, :class:`AgentKernel`: the observer's state
and model (:class:`~fblin_gym.control.ukf.UKFState`, :class:`~fblin_gym.control.ukf.UKFModel`)
and the law and its memory (:class:`~fblin_gym.control.mpc.MPCLaw`,
:class:`~fblin_gym.control.mpc.MPCMemory`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .mpc import LinearisingMPC, MPCLaw, MPCMemory, mpc_kernel
from .ukf import UKF, UKFModel, UKFState, ukf_step_batch

__all__ = ["AgentKernel", "closed_loop_kernel", "kernel_state", "observe_and_control"]


class AgentKernel(NamedTuple):
    """The state and constants of :func:`closed_loop_kernel` (arrays updated in place)."""

    observer: UKFState
    """Filter state; without a UKF its ``X`` holds the true state and ``y`` the output."""
    model: UKFModel
    """The filter's model (without a UKF: the true-state output ``C``, ``D``; the rest
    unused)."""
    law: MPCLaw
    memory: MPCMemory


@njit(cache=True)
def closed_loop_kernel(use_ukf, y_meas, u_prev, i_sub, y_ref, x_true, agent, u_out):
    """Observer step (UKF, or the true state) then the MPC law, for every plant.

    ``agent`` is :func:`kernel_state` (an :class:`AgentKernel`; it is read by position, so
    plain tuples of the same layout work too); ``u_out`` (n_plants,) receives ``u(i)``.
    Returns False if a value became non-finite.
    """
    observer, model, law, memory = agent
    X, _, _, y_hat = observer
    _, _, C, D, _, _, _, _, _, _, _, _ = model
    x_prev, y_prev, fresh_m = memory
    n_pl, n = X.shape
    ok = True
    if use_ukf:
        ok = ukf_step_batch(observer, model, u_prev, y_meas)
    else:
        for p in range(n_pl):
            yy = 0.0
            for j in range(n):
                X[p, j] = x_true[p, j]
                yy += C[j] * x_true[p, j]
            y_hat[p] = yy + D * u_prev[p]  # same order as x @ C + D * u
    if not ok:
        return False
    ok = mpc_kernel(law, memory, X, y_hat, u_prev, y_ref, i_sub, u_out)
    for p in range(n_pl):
        for j in range(n):
            x_prev[p, j] = X[p, j]
        y_prev[p] = y_hat[p]
        fresh_m[p] = False
    return ok


def kernel_state(mpc: LinearisingMPC, ukf: UKF | None, n_pl: int,
                 state_model=None) -> AgentKernel:
    """The agent argument of :func:`closed_loop_kernel`.

    It holds the arrays the filter and controller objects hold (updated in place by the
    kernel), so a compiled rollout loop (:mod:`fblin_gym.envs.fused`) and
    :func:`observe_and_control` run the same state.
    """
    if ukf is not None:
        observer, model = ukf.kernel_state, ukf.kernel_model
    else:
        m = state_model if state_model is not None else mpc.model
        # the filter constants are unused without a UKF
        model = UKFModel(m.A, m.B, m.C, m.D, m.E, *m.basis.codes(), 0.0, 0.0, 0.0,
                         np.zeros((m.order, m.order)), 1.0)
        observer = UKFState(np.empty((n_pl, m.order)), np.zeros((1, 1, 1)),
                            np.zeros(1, dtype=np.bool_), np.empty(n_pl))
    return AgentKernel(observer, model, mpc.gains.law, mpc.memory)


def observe_and_control(mpc: LinearisingMPC, ukf: UKF | None, y_meas, u_prev, i_sub, y_ref,
                        x_true=None, state_model=None):
    """Observer step and MPC law for a batch, in one compiled call.

    Parameters
    ----------
    mpc : LinearisingMPC
        Reset controller (its per-plant memory is updated in place).
    ukf : UKF or None
        Reset filter; ``None`` uses ``x_true`` as the state.
    y_meas, u_prev : ndarray, shape (n_plants,)
        Measurement ``y(i)`` and the input ``u(i−1)`` applied before it (contiguous float64).
    i_sub : ndarray of int64, shape (n_plants,)
        Sub-sample index ``0 … Np_max − 1`` (the caller guarantees the range).
    y_ref : ndarray, shape (n_plants, Np_max)
        ``y_ref(i+1 … i+Np | k)`` in the first ``Np_max − i`` columns.
    x_true : ndarray, shape (n_plants, n), optional
        True state when ``ukf`` is None.
    state_model : PNLSSModel, optional
        Model giving ``C, D`` of the true-state output (default: the MPC's model).

    Returns
    -------
    u : ndarray, shape (n_plants,)
    y_hat : ndarray, shape (n_plants,)
        The output estimate used (filtered output, or ``C x + D u(i−1)``).

    Raises
    ------
    ValueError
        If the filter or the control law produced a non-finite value.
    """
    n_pl = y_meas.shape[0]
    u = np.empty(n_pl)
    # plain tuples: numba's dispatcher types them in C, named tuples in Python (slower)
    if ukf is not None:
        observer, model = ukf.kernel_tuples
        xt = _NO_STATE
    else:
        observer, model, _, _ = kernel_state(mpc, ukf, n_pl, state_model)
        xt = x_true
    agent = (observer, model, tuple(mpc.gains.law), tuple(mpc.memory))
    ok = closed_loop_kernel(ukf is not None, y_meas, u_prev, i_sub, y_ref, xt, agent, u)
    if not ok:
        raise ValueError("observer or MPC produced a non-finite value; check the inputs "
                         "(restart the affected plants with reset_plants)")
    return u, observer[3].copy()


_NO_STATE = np.zeros((1, 1))
"""The (unread) ``x_true`` argument when a UKF observes."""
