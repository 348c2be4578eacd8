import numpy as np
import pytest
from scipy.signal import dlsim

from fblin_gym.ident import bla, frf, parametric_bla, refine_lm, subspace, weighted_cost
from fblin_gym.signals import full_lines, multisine


def random_stable(rng, poles, d=0.3):
    """Real 2n-th order system with the given upper-half-plane poles in a random basis."""
    blocks = []
    for p in poles:
        blocks.append(np.array([[p.real, p.imag], [-p.imag, p.real]]))
    n = 2 * len(poles)
    A = np.zeros((n, n))
    for i, b in enumerate(blocks):
        A[2 * i:2 * i + 2, 2 * i:2 * i + 2] = b
    T = rng.standard_normal((n, n)) + 2 * np.eye(n)
    A = T @ A @ np.linalg.inv(T)
    return A, rng.standard_normal(n), rng.standard_normal(n), d


POLES = np.array([0.95 * np.exp(0.2j), 0.8 * np.exp(1.3j)])


def sorted_poles(A):
    ev = np.linalg.eigvals(A)
    return ev[np.lexsort((ev.imag, ev.real))]


def frf_loop(A, B, C, D, f, fs):
    """Independent FRF reference: explicit inverse per frequency."""
    z = np.exp(2j * np.pi * f / fs)
    return np.array([C @ np.linalg.inv(zk * np.eye(len(B)) - A) @ B + D for zk in z])


# --------------------------------------------------------------------------- subspace / LM
def test_frf_matches_explicit_inverse():
    A, B, C, D = random_stable(np.random.default_rng(0), POLES)
    f = np.linspace(0.0, 0.5, 37)
    np.testing.assert_allclose(frf(A, B, C, D, f, 1.0), frf_loop(A, B, C, D, f, 1.0),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("r", [5, 8])
def test_subspace_recovers_4th_order_system_exactly(weighted, r):
    rng = np.random.default_rng(1)
    A, B, C, D = random_stable(rng, POLES)
    fs = 100.0
    f = np.linspace(0.1, 49.9, 200)
    G = frf(A, B, C, D, f, fs)
    var = rng.uniform(0.5, 2.0, f.size) * 1e-3 if weighted else None
    A2, B2, C2, D2 = subspace(G, f, fs, 4, r, var)
    G2 = frf(A2, B2, C2, D2, f, fs)
    assert np.max(np.abs(G2 - G)) <= 1e-8 * np.max(np.abs(G))
    np.testing.assert_allclose(sorted_poles(A2), sorted_poles(A), rtol=1e-8, atol=1e-10)
    assert D2 == pytest.approx(D, rel=1e-8)
    # FRF off the fitted grid too (the realisation is exact, not only a fit)
    f_off = np.linspace(0.05, 49.95, 57)
    np.testing.assert_allclose(frf(A2, B2, C2, D2, f_off, fs), frf(A, B, C, D, f_off, fs),
                               rtol=1e-8, atol=1e-8 * np.max(np.abs(G)))


def test_parametric_bla_band_limited_recovers_system():
    # Only the lowest 10 % of the band is measured (as for the Duffing protocol): the subspace
    # estimate degrades with r, the LM refinement restores the exact model.
    rng = np.random.default_rng(2)
    A, B, C, D = random_stable(rng, [0.99 * np.exp(0.05j), 0.97 * np.exp(0.2j)], d=0.0)
    fs = 1.0
    f = np.linspace(0.001, 0.05, 300)
    G = frf(A, B, C, D, f, fs)
    var = np.full(f.size, 1e-4 * np.mean(np.abs(G) ** 2))
    (A2, B2, C2, D2), info = parametric_bla(G, f, fs, var, 4, r_range=range(5, 9))
    assert np.max(np.abs(frf(A2, B2, C2, D2, f, fs) - G)) <= 1e-8 * np.max(np.abs(G))
    np.testing.assert_allclose(sorted_poles(A2), sorted_poles(A), rtol=1e-8)
    assert info["order"] == 4 and 5 <= info["r"] <= 8
    assert len(info["scan"]) == 4 and all(rec["stable"] for rec in info["scan"])
    assert info["cost"] == pytest.approx(weighted_cost(A2, B2, C2, D2, G, f, fs, var))


def test_refine_lm_converges_from_perturbed_start_and_never_increases_cost():
    rng = np.random.default_rng(3)
    A, B, C, D = random_stable(rng, POLES)
    f = np.linspace(0.01, 0.49, 120)
    G = frf(A, B, C, D, f, 1.0)
    A0 = A + 1e-3 * rng.standard_normal(A.shape)
    B0 = B * (1 + 1e-2 * rng.standard_normal(4))
    c0 = weighted_cost(A0, B0, C, D + 0.01, G, f, 1.0)
    A2, B2, C2, D2, cost = refine_lm(A0, B0, C, D + 0.01, G, f, 1.0)
    assert cost <= c0
    assert cost <= 1e-18 * np.mean(np.abs(G) ** 2)
    np.testing.assert_allclose(frf(A2, B2, C2, D2, f, 1.0), G, rtol=1e-8, atol=1e-9)


def test_parametric_bla_raises_when_no_stable_model():
    # exact data of an unstable system: every candidate reproduces the unstable pole
    A = np.array([[1.02, 0.1], [-0.1, 1.02]])
    B, C = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    f = np.linspace(0.01, 0.49, 50)
    G = frf(A, B, C, 0.0, f, 1.0)
    with pytest.raises(RuntimeError, match="no stable"):
        parametric_bla(G, f, 1.0, np.ones(f.size), 2, r_range=[3, 4])


def test_subspace_bad_arguments():
    f = np.linspace(0.1, 0.4, 10)
    G = np.ones(10, complex)
    with pytest.raises(ValueError, match="r must be"):
        subspace(G, f, 1.0, 2, 2)
    with pytest.raises(ValueError, match="n must be"):
        subspace(G, f, 1.0, 0, 3)
    with pytest.raises(ValueError, match="G must have shape"):
        subspace(G[:5], f, 1.0, 2, 3)
    with pytest.raises(ValueError, match="freqs must lie"):
        subspace(G, f + 1.0, 1.0, 2, 3)
    with pytest.raises(ValueError, match="var must be"):
        subspace(G, f, 1.0, 2, 3, var=np.zeros(10))
    with pytest.raises(ValueError, match="r must be <="):
        subspace(G, f, 1.0, 2, 11)


# --------------------------------------------------------------------------- BLA
def periodic_data(rng, R, P, N, rms=1.0, fmax=None):
    lines = full_lines(N, 1.0, f_max=fmax)
    u1 = multisine(lines, rms, rng, n_realisations=R)
    return lines, np.tile(u1[:, None, :], (1, P, 1))


def dsim(A, B, C, D, u):
    """Independent linear simulation (scipy.signal.dlsim), u shape (R, P, N)."""
    R, P, N = u.shape
    out = np.empty_like(u)
    for r in range(R):
        out[r] = dlsim((A, B[:, None], C[None, :], np.array([[D]]), 1.0),
                       u[r].reshape(-1))[1][:, 0].reshape(P, N)
    return out


def test_bla_of_linear_system_equals_frf():
    rng = np.random.default_rng(4)
    A, B, C, D = random_stable(rng, [0.7 * np.exp(0.4j), 0.6 * np.exp(1.9j)])
    lines, u = periodic_data(rng, R=3, P=3, N=512)
    y = dsim(A, B, C, D, u)
    est = bla(u, y, lines.excited, n_transient=1, fs=1.0)
    G = frf(A, B, C, D, est.freqs, 1.0)
    np.testing.assert_allclose(est.G, G, rtol=1e-10, atol=1e-12 * np.max(np.abs(G)))
    np.testing.assert_allclose(est.G_r, np.broadcast_to(G, est.G_r.shape), rtol=1e-10,
                               atol=1e-12 * np.max(np.abs(G)))
    assert np.max(est.var_total) <= 1e-20 * np.max(np.abs(G)) ** 2
    assert est.u_period.shape == (3, 512) and est.y_mean.shape == (3, 512)
    assert est.n_periods == 2 and est.n_realisations == 3 and est.n_points == 512


def test_bla_noise_variance_statistics():
    # White output noise σ on a linear system: E|N(q)|² = σ²/N per period (X = DFT/N), the
    # period mean divides by P, the FRF by |U|², the mean over realisations by R.
    rng = np.random.default_rng(5)
    R, P, N, sigma = 6, 5, 2048, 0.05
    A, B, C, D = random_stable(rng, [0.7 * np.exp(0.4j), 0.6 * np.exp(1.9j)])
    lines, u = periodic_data(rng, R, P, N)
    y = dsim(A, B, C, D, u) + sigma * rng.standard_normal(u.shape)
    est = bla(u, y, lines.excited, n_transient=1, fs=1.0)
    Pk = P - 1
    expected = np.mean(sigma**2 / (N * Pk * np.abs(est.U) ** 2), axis=0) / R
    # ~1000 lines × R(P−1) = 24 complex dof each → the mean ratio is known to ~0.5 %
    assert np.mean(est.var_noise / expected) == pytest.approx(1.0, abs=0.03)
    # a linear system has no distortions: total ≈ noise (R − 1 = 5 dof per line)
    assert np.mean(est.var_total / expected) == pytest.approx(1.0, abs=0.05)
    # distortion variance = total − noise has zero mean here (its clipped part does not)
    assert abs(np.mean(est.var_total - est.var_noise)) <= 0.05 * np.mean(expected)
    # and the estimate is unbiased: the error of Ĝ_BLA has the predicted variance
    G = frf(A, B, C, D, est.freqs, 1.0)
    assert np.mean(np.abs(est.G - G) ** 2 / expected) == pytest.approx(1.0, abs=0.1)
    np.testing.assert_allclose(est.sigma_noise, np.sqrt(est.var_noise))


def test_bla_distortion_variance_of_noise_free_nonlinear_system():
    # y = x + 0.3 x³ (static odd nonlinearity after a linear filter): no noise, but the
    # stochastic distortions make the BLA vary over realisations.
    rng = np.random.default_rng(6)
    A, B, C, D = random_stable(rng, [0.7 * np.exp(0.4j)])
    lines, u = periodic_data(rng, R=8, P=3, N=1024)
    x = dsim(A, B, C, D, u)
    y = x + 0.3 * x**3
    est = bla(u, y, lines.excited, n_transient=1)
    assert np.max(est.var_noise) <= 1e-20 * np.max(est.var_total)
    np.testing.assert_allclose(est.var_nl, est.var_total - est.var_noise)
    assert np.all(est.var_nl > 0)


def test_bla_bad_inputs_raise():
    rng = np.random.default_rng(7)
    lines, u = periodic_data(rng, R=3, P=3, N=64)
    y = u.copy()
    q = lines.excited
    with pytest.raises(ValueError, match=r"shape \(R, P, N\)"):
        bla(u[0], y[0], q)
    with pytest.raises(ValueError, match="y must have the shape"):
        bla(u, y[:, :2], q)
    with pytest.raises(ValueError, match="R >= 2"):
        bla(u[:1], y[:1], q)
    with pytest.raises(ValueError, match="at least 2 periods"):
        bla(u, y, q, n_transient=2)
    with pytest.raises(ValueError, match="n_transient"):
        bla(u, y, q, n_transient=-1)
    bad = u.copy()
    bad[1, 2, 5] += 1e-3
    with pytest.raises(ValueError, match="not periodic"):
        bla(bad, y, q)
    # a difference in the dropped transient period is fine
    bad = u.copy()
    bad[1, 0, 5] += 1.0
    bla(bad, y, q)
    with pytest.raises(ValueError, match="excited bins must lie"):
        bla(u, y, [0, 1, 2])
    with pytest.raises(ValueError, match="unique"):
        bla(u, y, [1, 1, 2])
    with pytest.raises(ValueError, match="integer"):
        bla(u, y, [1.5, 2.0])
    y_nan = y.copy()
    y_nan[0, 1, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        bla(u, y_nan, q)
    lines_half = full_lines(64, 1.0, f_max=0.2)
    u_half = np.tile(multisine(lines_half, 1.0, rng, 3)[:, None], (1, 3, 1))
    with pytest.raises(ValueError, match="no power"):
        bla(u_half, u_half, np.arange(1, 31))
