"""Tests of the plant definitions, ZOH discretisation and RK4 simulation kernels."""

import numpy as np
import pytest
from numba import njit
from scipy import signal
from scipy.integrate import solve_ivp

from fblin_gym.signals import full_lines, multisine
from fblin_gym.systems import (
    LureSystem,
    duffing,
    linear_natural_frequency,
    rk4_hold_batch,
    rk4_hold_soa,
    rk4_hold_soa_n2,
    rk4_substeps,
    simulate,
    zoh,
    zoh_input_matrix,
)
from fblin_gym.systems.basis import Basis, Term
from fblin_gym.systems.simulate import rk4_plant

DT = 1e-3


# ---------------------------------------------------------------------- plants
def test_duffing_linear_part_matches_thesis_table_3_1():
    sys_ = duffing()
    fn, zeta = linear_natural_frequency(sys_)
    assert fn.shape == (1,) and zeta.shape == (1,)
    assert round(float(fn[0]), 2) == 3.56                  # thesis: 3.56 Hz
    assert round(100 * float(zeta[0]), 2) == 2.24          # thesis: 2.24 %
    # closed forms: ωn = sqrt(k/m), ζ = c / (2 sqrt(k m)), DC gain 1/k
    assert fn[0] == pytest.approx(np.sqrt(500.0) / (2 * np.pi), rel=1e-12)
    assert zeta[0] == pytest.approx(1.0 / (2 * np.sqrt(500.0)), rel=1e-12)
    dc = -sys_.C @ np.linalg.solve(sys_.A, sys_.B)
    assert dc == pytest.approx(2e-3, rel=1e-12)


def test_duffing_rhs_is_the_ode():
    # m ÿ + c ẏ + k y + kq y² + kc y³ = u, with m = 2 to exercise the 1/m scaling
    m, c, k, kq, kc = 2.0, 1.0, 500.0, 5e4, 1e8
    sys_ = duffing(m=m, c=c, k=k, kq=kq, kc=kc)
    assert sys_.exponents == (2, 3)
    rng = np.random.default_rng(0)
    x = rng.normal(scale=[1e-3, 1e-2], size=(20, 2))
    u = rng.normal(size=20)
    dx = sys_.rhs(x, u)
    y, v = x[:, 0], x[:, 1]
    np.testing.assert_allclose(dx[:, 0], v, rtol=1e-14)
    np.testing.assert_allclose(dx[:, 1], (u - c * v - k * y - kq * y ** 2 - kc * y ** 3) / m,
                               rtol=1e-12)
    lin = sys_.linear_part()
    assert lin.exponents == () and lin.E.shape == (2, 0)
    np.testing.assert_allclose(lin.rhs(x, u)[:, 1], (u - c * v - k * y) / m, rtol=1e-12)


def test_lure_system_validation_and_immutability():
    sys_ = duffing()
    with pytest.raises(ValueError):
        sys_.A[0, 0] = 1.0
    with pytest.raises(ValueError, match="square"):
        LureSystem(np.zeros((2, 3)), [0, 1], [1, 0])
    with pytest.raises(ValueError, match="p >= 2"):
        LureSystem(sys_.A, sys_.B, sys_.C, 0.0, np.zeros((2, 1)), (1,))
    with pytest.raises(ValueError, match="exponent of a 'pow' term"):
        LureSystem(sys_.A, sys_.B, sys_.C, 0.0, np.zeros((2, 1)), (0,))
    with pytest.raises(ValueError, match="duplicate basis term"):
        LureSystem(sys_.A, sys_.B, sys_.C, 0.0, np.zeros((2, 2)), (3, 3))
    with pytest.raises(TypeError, match="basis terms"):
        LureSystem(sys_.A, sys_.B, sys_.C, 0.0, np.zeros((2, 1)), (True,))
    with pytest.raises(ValueError, match="E must have shape"):
        LureSystem(sys_.A, sys_.B, sys_.C, 0.0, np.zeros((2, 1)), (2, 3))
    with pytest.raises(ValueError, match="finite"):
        LureSystem([[0, 1], [np.nan, 0]], [0, 1], [1, 0])
    with pytest.raises(ValueError, match="k must be"):
        duffing(k=-1.0)


def test_basis_forms_are_equivalent_and_non_monomials_have_no_exponents():
    sys_ = duffing()
    E = np.asarray(sys_.E)
    for form in ((2, 3), "y^2, y^3", Basis.powers(2, 3), Basis([Term("pow", 2), 3])):
        other = LureSystem(sys_.A, sys_.B, sys_.C, 0.0, E, form)
        assert other.basis == sys_.basis and other.exponents == (2, 3)
    assert LureSystem(sys_.A, sys_.B, sys_.C, 0.0, E, exponents=(2, 3)).basis == sys_.basis
    odd = LureSystem(sys_.A, sys_.B, sys_.C, 0.0, E, "y|y|, tanh(y/0.001)")
    assert odd.basis.labels == ("y|y|", "tanh(y/0.001)") and not odd.basis.is_monomial
    with pytest.raises(ValueError, match="not made of monomials"):
        odd.exponents  # noqa: B018
    # ζ(y) in closed form
    y = np.linspace(-2e-3, 2e-3, 9)
    np.testing.assert_array_equal(odd.zeta(y), np.stack([y * np.abs(y), np.tanh(y / 1e-3)], -1))
    x = np.c_[y, 0.1 * y]
    dx = odd.rhs(x, 0.3)
    np.testing.assert_allclose(
        dx[:, 1], -500.0 * y - 0.1 * y + 0.3 + E[1, 0] * y * np.abs(y)
        + E[1, 1] * np.tanh(y / 1e-3), rtol=1e-12)


def test_simulate_non_monomial_basis_matches_dop853():
    """Signed powers and tanh run in the compiled kernel; DOP853 on ``rhs`` is the truth."""
    base = duffing()
    # y|y| softening of 20 % of the linear spring at 1 mm, a saturating tanh stiffener
    E = np.array([[0.0, 0.0, 0.0], [-0.2 * 500.0 / 1e-3, -50.0 * 1e-3, 1e8]])
    sys_ = LureSystem(base.A, base.B, base.C, 0.0, E, "y|y|, tanh(y/0.001), y^3")
    u = held_multisine(0.12, 4, seconds=5.0)
    y_ref = reference_solution(sys_, u, DT, hold=10)
    y = simulate(sys_, u, DT)
    assert np.max(np.abs(y - y_ref)) < 1e-8 * np.sqrt(np.mean(y_ref ** 2))
    # the nonlinear terms matter: the linear part alone differs by far more
    y_lin = simulate(sys_.linear_part(), u, DT)
    assert np.max(np.abs(y_lin - y_ref)) > 1e-3 * np.sqrt(np.mean(y_ref ** 2))


def test_user_term_equals_builtin_power_bitwise():
    """A compiled user function y·y·y is the built-in y^3, operation for operation."""
    @njit
    def cube(y):
        return y * y * y

    base = duffing()
    E = np.asarray(base.E)
    plant_pow = LureSystem(base.A, base.B, base.C, 0.0, E, (2, 3))
    plant_user = LureSystem(base.A, base.B, base.C, 0.0, E,
                            Basis([Term("pow", 2), Basis.user(cube, name="cube")]))
    assert plant_user.basis.labels == ("y^2", "user:cube") and plant_user.basis.has_user
    u = held_multisine(0.12, 5, seconds=2.0)
    assert np.array_equal(simulate(plant_user, u, DT), simulate(plant_pow, u, DT))


# ---------------------------------------------------------------------- ZOH
@pytest.mark.parametrize("m", [None, 1, 3])
def test_zoh_matches_scipy_cont2discrete(m):
    rng = np.random.default_rng(1)
    n = 4
    A = rng.normal(size=(n, n)) - 2 * np.eye(n)
    B = rng.normal(size=n) if m is None else rng.normal(size=(n, m))
    B2 = B[:, None] if m is None else B
    Ad_ref, Bd_ref, *_ = signal.cont2discrete((A, B2, np.eye(n), np.zeros((n, B2.shape[1]))),
                                              0.01, method="zoh")
    Ad, Bd = zoh(A, B, 0.01)
    assert Bd.shape == B.shape
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd.reshape(n, -1), Bd_ref, rtol=1e-12, atol=1e-15)


def test_zoh_of_duffing_and_input_matrix():
    sys_ = duffing()
    Ad, Bd = zoh(sys_.A, sys_.B, DT)
    Ad_ref, Bd_ref, *_ = signal.cont2discrete((sys_.A, sys_.B[:, None], sys_.C[None], 0.0), DT,
                                              method="zoh")
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(Bd, Bd_ref[:, 0], rtol=1e-13, atol=1e-18)
    Ed = zoh_input_matrix(sys_.A, sys_.E, DT)
    Ed_ref = signal.cont2discrete((sys_.A, sys_.E, sys_.C[None], np.zeros((1, 2))), DT,
                                  method="zoh")[1]
    np.testing.assert_allclose(Ed, Ed_ref, rtol=1e-13, atol=1e-18)
    for bad in (0.0, -1e-3, np.nan, np.inf):
        with pytest.raises(ValueError, match="dt"):
            zoh(sys_.A, sys_.B, bad)


# ---------------------------------------------------------------------- simulation
def reference_solution(sys_, u, dt, hold):
    """DOP853 at rtol 1e-12, integrated piece by piece over each held input value.

    ``u`` is constant over blocks of ``hold`` samples; returns ``C x(t_k)`` at every sample
    instant (the caller adds ``D u[k-1]``; the nonlinearity sees ``C x + D u`` via ``rhs``).
    """
    x = np.zeros(sys_.order)
    y = np.empty(u.size)
    t_eval = np.arange(hold + 1) * dt
    for k0 in range(0, u.size, hold):
        uk = u[k0]
        assert np.all(u[k0:k0 + hold] == uk)
        sol = solve_ivp(lambda t, x, uk=uk: sys_.rhs(x, uk), (0.0, hold * dt), x,
                        method="DOP853", rtol=1e-12, atol=1e-22, t_eval=t_eval)
        assert sol.success
        y[k0:k0 + hold] = sol.y[:, :hold].T @ sys_.C
        x = sol.y[:, -1]
    return y


def held_multisine(rms, seed, seconds=10.0, fs_outer=100.0, fs=1000.0):
    n = round(seconds * fs_outer)
    v = multisine(full_lines(n, fs_outer), rms, np.random.default_rng(seed))
    return np.repeat(v, round(fs / fs_outer))


@pytest.mark.parametrize("rms, seed", [(0.12, 0), (0.22, 0), (0.22, 1)])
def test_simulate_matches_dop853_held_multisine(rms, seed):
    # 10 s of a full 100 Hz multisine held at 1 kHz, default substep rule
    sys_ = duffing()
    u = held_multisine(rms, seed)
    y_ref = reference_solution(sys_, u, DT, hold=10)
    y = simulate(sys_, u, DT)
    rms_y = np.sqrt(np.mean(y_ref ** 2))
    assert np.max(np.abs(y - y_ref)) < 1e-8 * rms_y


@pytest.mark.slow
def test_simulate_matches_dop853_full_rate_multisine():
    # 10 s of a full multisine up to 50 Hz at 1 kHz (a new input value every sample)
    sys_ = duffing()
    u = multisine(full_lines(10000, 1000.0, f_max=50.0), 0.22, np.random.default_rng(1))
    y_ref = reference_solution(sys_, u, DT, hold=1)
    y = simulate(sys_, u, DT)
    assert np.max(np.abs(y - y_ref)) < 1e-8 * np.sqrt(np.mean(y_ref ** 2))


def test_simulate_dop853_one_second_with_feedthrough():
    # fast variant at the full rate, also checking y[k] = C x(t_k) + D u[k-1]
    sys_ = duffing(D=2e-4)
    u = multisine(full_lines(1000, 1000.0, f_max=50.0), 0.22, np.random.default_rng(2))
    y_ref = reference_solution(sys_, u, DT, hold=1)          # C x(t_k); ζ sees C x + D u
    y_ref = y_ref + 2e-4 * np.concatenate([[0.0], u[:-1]])
    y = simulate(sys_, u, DT)
    assert np.max(np.abs(y - y_ref)) < 1e-8 * np.sqrt(np.mean(y_ref ** 2))


def exact_zoh_response(lin, u, dt, x0=None):
    Ad, Bd = zoh(lin.A, lin.B, dt)
    x = np.zeros(lin.order) if x0 is None else np.array(x0, dtype=float)
    y = np.empty(u.size)
    for k in range(u.size):
        y[k] = lin.C @ x + lin.D * (u[k - 1] if k else 0.0)
        x = Ad @ x + Bd * u[k]
    return y


def test_linear_plant_matches_exact_zoh_and_rk4_order():
    lin = duffing(kq=0.0, kc=0.0)
    u = multisine(full_lines(10000, 1000.0, f_max=50.0), 0.22, np.random.default_rng(3))
    y_ex = exact_zoh_response(lin, u, DT)
    scale = np.sqrt(np.mean(y_ex ** 2))
    err = {ns: np.max(np.abs(simulate(lin, u, DT, n_sub=ns) - y_ex)) / scale
           for ns in (4, 8)}
    assert err[8] < 1e-10
    # RK4 is 4th order: halving the substep divides the error by ≈ 2^4
    assert 12 < err[4] / err[8] < 20
    # the default rule stays within the accuracy budget of the module doc
    assert np.max(np.abs(simulate(lin, u, DT) - y_ex)) < 2e-9 * scale


def test_batch_equals_individual_runs_bitwise():
    sys_ = duffing(D=2e-4)
    rng = np.random.default_rng(4)
    U = 0.2 * rng.standard_normal((3, 500))
    X0 = 1e-4 * rng.standard_normal((3, 2))
    up = rng.standard_normal(3)
    Y, Xe = simulate(sys_, U, DT, x0=X0, u_prev=up, return_state=True)
    assert Y.shape == (3, 500) and Xe.shape == (3, 2)
    for b in range(3):
        y, xe = simulate(sys_, U[b], DT, x0=X0[b], u_prev=up[b], return_state=True)
        assert y.shape == (500,) and xe.shape == (2,)
        assert np.array_equal(y, Y[b]) and np.array_equal(xe, Xe[b])


def test_split_run_continues_bitwise():
    # simulate(first half) then simulate(second half from its end state) == one run
    sys_ = duffing(D=2e-4)
    u = 0.2 * np.random.default_rng(5).standard_normal(400)
    y_all = simulate(sys_, u, DT)
    y1, x1 = simulate(sys_, u[:150], DT, return_state=True)
    y2 = simulate(sys_, u[150:], DT, x0=x1, u_prev=u[149])
    assert np.array_equal(np.concatenate([y1, y2]), y_all)


def _n2_const(exps):
    """``rk4_hold_soa_n2`` inlined with ``exps`` as a compile-time constant (as the envs do)."""
    EXPS = tuple(exps)

    @njit
    def step(plant, X, U, lo, hi, update, finite):
        rk4_hold_soa_n2(plant, EXPS, X, U, lo, hi, update, finite)

    return step


@pytest.mark.parametrize("exps", [(), (3,), (2, 3), (3, 2, 5)])
def test_soa_kernels_equal_scalar_rk4_bitwise(exps):
    # (the fused kernel needs at least one monomial; envs use the generic one otherwise)
    # the three layouts of RK4 do the same floating-point operations per plant
    rng = np.random.default_rng(len(exps))
    # monomial p weighs ≈ 10 % of the linear spring at |y| = 1e-3 m
    # (row 0, the position equation, ≈ 1 % of that, since its linear term is ẋ = v)
    E = rng.normal(0, 1, (2, len(exps))) * np.array([0.05 / 1e-3**p for p in exps])
    E[0] *= 0.01
    sys_ = LureSystem(A=[[0.0, 1.0], [-500.0, -1.0]], B=[0.0, 1.0], C=[1.0, 0.0], D=3e-4,
                      E=E, exponents=exps)
    plant = rk4_plant(sys_, DT, 4)
    n_pl, T = 37, 60
    U = 0.1 * rng.standard_normal((T, n_pl))
    Xr = 1e-4 * rng.standard_normal((n_pl, 2))  # (plants, n): scalar rk4_hold per plant
    Xs, Xf, Xc = (np.ascontiguousarray(Xr.T) for _ in range(3))  # (n, plants)
    upd = rng.random(n_pl) < 0.8
    fin = np.zeros(n_pl, dtype=bool)
    const = _n2_const(exps) if exps else None
    for t in range(T):
        Xr_new = Xr.copy()
        rk4_hold_batch(plant, Xr_new, U[t])
        Xr[upd] = Xr_new[upd]
        rk4_hold_soa(plant, Xs, U[t], 0, n_pl, upd, fin)
        assert fin.all()
        if exps:
            rk4_hold_soa_n2(plant, exps, Xf, U[t], 0, n_pl, upd, fin)
            const(plant, Xc, U[t], 0, n_pl, upd, fin)
        else:
            Xf, Xc = Xs.copy(), Xs.copy()
        assert np.array_equal(Xs, Xr.T) and np.array_equal(Xf, Xs) and np.array_equal(Xc, Xs)
    assert np.abs(Xs).max() > 1e-5 and fin.all()  # a real, finite trajectory


@pytest.mark.parametrize("exps", [(), (2, 3), (-3,), (0, 3)])
def test_per_row_soa_kernel_equals_scalar_rk4_per_plant_bitwise(exps):
    """Perturbed tasks: a different plant in every column, the same operations per plant
    as rk4_hold on that plant alone (monomials, y|y|^p and tanh terms)."""
    from fblin_gym.systems.simulate import RK4Plant, rk4_hold, rk4_hold_soa_rows, rk4_work

    rng = np.random.default_rng(11 + len(exps))
    n_pl, T, n = 23, 50, 2
    PA = np.zeros((n_pl, n, n))
    PA[:, 0, 1] = 1.0
    PA[:, 1, 0] = -500.0 * rng.uniform(0.7, 1.3, n_pl)
    PA[:, 1, 1] = -rng.uniform(0.5, 2.0, n_pl)
    PB = np.tile([0.0, 1.0], (n_pl, 1))
    PC = np.tile([1.0, 0.0], (n_pl, 1))
    PD = rng.uniform(0.0, 1e-3, n_pl)
    scale = [0.05 / 1e-3 ** max(abs(p), 1) if p else 0.05 for p in exps]
    PE = rng.normal(0, 1, (n_pl, n, len(exps))) * np.array(scale)
    PE[:, 0] *= 0.01  # the position equation: ≈ 1 % of the force equation's terms
    # the kernels' basis encoding (fblin_gym.systems.basis): p > 0 y**p, p < 0 y|y|^(-p-1),
    # p == 0 tanh(y / zsc)
    exps_a = np.array(exps, dtype=np.int64)
    zsc = np.array([1e-3 if p == 0 else 0.0 for p in exps])
    U = 0.1 * rng.standard_normal((T, n_pl))
    Xr = 1e-4 * rng.standard_normal((n_pl, n))
    Xs = np.ascontiguousarray(Xr.T)
    upd = rng.random(n_pl) < 0.8
    fin = np.zeros(n_pl, dtype=bool)
    work = rk4_work(n)
    rows = RK4Plant(PA, PB, PC, PD, PE, exps_a, zsc, DT, 4)
    plants = [RK4Plant(PA[b], PB[b], PC[b], float(PD[b]), PE[b], exps_a, zsc, DT, 4)
              for b in range(n_pl)]
    for t in range(T):
        for b in np.flatnonzero(upd):
            rk4_hold(plants[b], Xr[b], U[t, b], work)
        rk4_hold_soa_rows(rows, Xs, U[t], upd, fin)
        assert fin.all()
        assert np.array_equal(Xs, Xr.T)
    assert np.abs(Xs).max() > 1e-5  # a real trajectory
    X_bad = Xs.copy()
    X_bad[:, 3] = 1e308  # A·x overflows
    before = X_bad[:, 3].copy()
    rk4_hold_soa_rows(rows, X_bad, U[0], upd | True, fin)
    assert not fin[3] and np.array_equal(X_bad[:, 3], before)  # kept, never inf/NaN


def test_soa_kernels_keep_last_finite_state():
    plant = rk4_plant(duffing(), DT, 4)
    X = np.array([[1e-4, 1e30, 2e-4], [0.0, 0.0, 0.0]])
    U = np.array([0.1, 0.1, 0.1])
    upd = np.ones(3, dtype=bool)
    for kernel in (lambda X, f: rk4_hold_soa(plant, X, U, 0, 3, upd, f),
                   lambda X, f: rk4_hold_soa_n2(plant, (2, 3), X, U, 0, 3, upd, f)):
        Xk, fin = X.copy(), np.ones(3, dtype=bool)
        kernel(Xk, fin)
        assert fin.tolist() == [True, False, True]
        assert np.array_equal(Xk[:, 1], X[:, 1])  # kept, not overwritten by inf/NaN
        assert np.all(np.isfinite(Xk)) and not np.array_equal(Xk[:, 0], X[:, 0])


def test_rk4_substeps_rule():
    sys_ = duffing()
    assert rk4_substeps(sys_, 1e-3) == 4
    # the rule ceil(ω dt / ωh_max) is monotone in dt and in the amplitude
    assert rk4_substeps(sys_, 1e-3, omega_h=1.0) == 1
    assert rk4_substeps(sys_, 1 / 4096) <= rk4_substeps(sys_, 1e-3)
    assert rk4_substeps(sys_, 1e-3, amplitude=2e-3) > rk4_substeps(sys_, 1e-3)


def test_simulate_bad_input_raises():
    sys_ = duffing()
    with pytest.raises(ValueError, match="finite"):
        simulate(sys_, np.array([0.0, np.nan]), DT)
    with pytest.raises(ValueError, match="shape"):
        simulate(sys_, np.zeros((2, 3, 4)), DT)
    with pytest.raises(ValueError, match="n_sub"):
        simulate(sys_, np.zeros(10), DT, n_sub=0)
    with pytest.raises(ValueError, match="n_sub"):
        simulate(sys_, np.zeros(10), DT, n_sub=2.5)
    for bad in (0.0, -1e-3, np.nan):
        with pytest.raises(ValueError, match="dt"):
            simulate(sys_, np.zeros(10), bad)
    with pytest.raises(ValueError, match="x0"):
        simulate(sys_, np.zeros((2, 10)), DT, x0=np.zeros(3))
    with pytest.raises(ValueError, match="x0"):
        simulate(sys_, np.zeros(10), DT, x0=[np.inf, 0.0])
    with pytest.raises(ValueError, match="u_prev"):
        simulate(sys_, np.zeros((2, 10)), DT, u_prev=np.zeros(3))
