"""State-basis changes of PNLSS models leave the input-output behaviour unchanged."""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from fblin_gym.ident.pnlss import simulate
from fblin_gym.ident.thesis_models import table_b1_model, table_b2_model


@pytest.mark.parametrize("make", [table_b1_model, table_b2_model])
def test_balanced_is_io_equivalent_and_balanced(make):
    m = make()
    mb = m.balanced()
    u = np.random.default_rng(0).normal(0, 0.05 if m.order == 2 else 0.005, (2, 3000))
    y, yb = simulate(m, u), simulate(mb, u)
    np.testing.assert_allclose(yb, y, rtol=0, atol=1e-10 * np.std(y))
    Wc = solve_discrete_lyapunov(mb.A, np.outer(mb.B, mb.B))
    Wo = solve_discrete_lyapunov(mb.A.T, np.outer(mb.C, mb.C))
    scale = np.max(np.abs(Wc))
    np.testing.assert_allclose(Wc, Wo, atol=1e-8 * scale)
    np.testing.assert_allclose(Wc - np.diag(np.diag(Wc)), 0, atol=1e-8 * scale)
    assert np.all(np.diff(np.diag(Wc)) <= 1e-12 * scale)  # Hankel values descending


def test_transform_rejects_bad_shape_and_unstable_balance():
    m = table_b1_model()
    with pytest.raises(ValueError, match="T must have shape"):
        m.transform(np.eye(3))
    with pytest.raises(ValueError, match="stable"):
        m.replace(A=np.diag([1.1, 0.5])).balanced()
