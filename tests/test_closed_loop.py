"""The fused observer+MPC call equals UKF.step followed by LinearisingMPC.step."""

import numpy as np
import pytest

from fblin_gym.control import (
    DUFFING_TUNING,
    UKF,
    LinearisingMPC,
    observe_and_control,
    ukf_noise,
)
from fblin_gym.ident.thesis_models import table_b1_model


@pytest.mark.parametrize("use_ukf", [True, False])
def test_fused_equals_separate_calls(use_ukf):
    m = table_b1_model()
    n_pl, Np = 4, 10
    rng = np.random.default_rng(0)
    Q, R = ukf_noise(2, 3.8e-6, 0.05)
    objs = []
    for _ in range(2):
        mpc = LinearisingMPC(m, DUFFING_TUNING.Q, DUFFING_TUNING.R_delta, Np)
        mpc.reset(n_pl)
        ukf = UKF(m, Q, R) if use_ukf else None
        if ukf is not None:
            ukf.reset(np.zeros((n_pl, 2)))
        objs.append((mpc, ukf))
    u_prev = np.zeros(n_pl)
    for t in range(60):
        y_meas = rng.normal(0, 1e-4, n_pl)
        x_true = rng.normal(0, 1e-2, (n_pl, 2))
        i = np.full(n_pl, t % Np, dtype=np.int64)
        y_ref = rng.normal(0, 1e-4, (n_pl, Np))
        mpc, ukf = objs[0]
        if ukf is not None:
            x_hat, y_hat = ukf.step(u_prev, y_meas)
        else:
            x_hat, y_hat = x_true, x_true @ m.C + m.D * u_prev
        u_a = mpc.step(x_hat, y_hat, y_ref, i, u_prev)
        mpc2, ukf2 = objs[1]
        u_b, y_b = observe_and_control(mpc2, ukf2, y_meas, u_prev, i, y_ref,
                                       None if use_ukf else x_true)
        if use_ukf:  # the same kernels on the same state: bitwise equal
            np.testing.assert_array_equal(u_a, u_b)
            np.testing.assert_array_equal(y_hat, y_b)
        else:  # numpy's x @ C may sum in another order: equal to rounding
            np.testing.assert_allclose(y_b, y_hat, rtol=1e-14, atol=0)
            np.testing.assert_allclose(u_b, u_a, rtol=1e-9, atol=1e-12 * np.abs(u_a).max())
        u_prev = u_a


def test_fused_rejects_non_finite():
    m = table_b1_model()
    mpc = LinearisingMPC(m, 1e12, 1.0, 10)
    mpc.reset(1)
    ukf = UKF(m, *ukf_noise(2, 3.8e-6, 0.05))
    ukf.reset(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        observe_and_control(mpc, ukf, np.array([np.nan]), np.zeros(1), np.zeros(1, np.int64),
                            np.zeros((1, 10)))
