"""Nonlinear MPC (fblin_gym.control.nmpc) and its agents nmpc / nmpc-oracle (baselines.nmpc)."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from fblin_gym import env_spec
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.control import LinearisingMPC
from fblin_gym.ident import PNLSSModel

ROOT = Path(__file__).resolve().parents[1]
IDEAL = env_spec("fblin_gym/DuffingIdeal-v0")


def _casadi():
    pytest.importorskip("casadi")
    from fblin_gym.control import nmpc

    return nmpc


def _oracle_model():
    from baselines.mpc_ukf import exact_zoh_model

    return exact_zoh_model(IDEAL)


def _single_shooting(model, x0, x_last, u_prev, yref, Np, Q, R_delta):
    """Residuals of the NMPC problem by plain simulation (an independent formulation)."""
    def f(x, u):
        return model.A @ x + model.B * u + model.E @ model.zeta(model.C @ x + model.D * u)

    d = x0 - f(x_last, u_prev)

    def res(U):
        x, r = x0, []
        for j in range(Np):
            x = f(x, U[j]) + d
            r.append(np.sqrt(Q) * (model.C @ x + model.D * U[j] - yref[j]))
        r.extend(np.sqrt(R_delta) * np.diff(np.concatenate([[u_prev], U])))
        return np.array(r)

    return res


def test_linear_model_one_step_is_the_linearising_mpc():
    """On a linear model one Gauss-Newton step is exact: the NMPC input equals the analytic
    law of the linearising MPC (velocity form) at every sub-sample, episode start included."""
    nm = _casadi()
    m = _oracle_model()
    lin = PNLSSModel(m.A, m.B, m.C, 0.0, np.zeros((2, 0)), (), m.dt)
    Np_max, Q, Rd = 10, 1e12, 1.0
    ref = LinearisingMPC(lin, Q, Rd, Np_max, feedthrough="sampled")
    ctl = nm.NonlinearMPC(lin, Q, Rd, Np_max, u_max=1e3)
    ref.reset(3)
    ctl.reset(3)
    rng = np.random.default_rng(1)
    u_prev = rng.normal(0, 0.1, 3)
    for k in range(25):
        x = rng.normal(0, 1e-4, (3, 2))
        prev = rng.normal(0, 1e-4, (3, Np_max))
        i = np.array([k % Np_max, (k + 3) % Np_max, (k + 7) % Np_max])
        y = x @ lin.C
        u_ref = ref.step(x, y, prev, i, u_prev)
        u = ctl.step(x, prev, i, u_prev)
        np.testing.assert_allclose(u, u_ref, rtol=1e-7, atol=1e-9 * np.abs(u_ref).max())
        u_prev = u_ref


@pytest.mark.parametrize("target", [1.05e-3, 1e-1])  # bounds inactive / active
def test_converged_iterations_solve_the_nonlinear_problem(target):
    """Several Gauss-Newton steps reach the optimum of the same problem solved by scipy's
    bounded least squares in single shooting; with a large target the bound is active."""
    nm = _casadi()
    m = _oracle_model()
    Q, Rd, u_max = 1e12, 1.0, 20.0
    ctl = nm.NonlinearMPC(m, Q, Rd, 10, u_max, iterations=8)
    x0 = np.array([1e-3, 1e-3])  # the sine test's amplitude: u differs from the linear
    x_last = np.array([0.999e-3, 0.9e-3])  # model's optimum by 1.2e-4 (relative)
    u_prev = 0.05
    yref = np.linspace(1.001e-3, target, 10)
    i = 3
    Np = 10 - i
    ctl.reset(1)
    ctl.step(x_last[None], yref[None], i, np.array([u_prev]))  # sets x̂(i−1)
    u = ctl.step(x0[None], yref[None], i, np.array([u_prev]))[0]
    res = _single_shooting(m, x0, x_last, u_prev, yref, Np, Q, Rd)
    sol = least_squares(res, np.full(Np, u_prev), bounds=(-u_max, u_max), xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    assert u == pytest.approx(sol.x[0], rel=1e-6, abs=1e-9)
    assert (abs(u) == pytest.approx(u_max)) == (target > 1e-2)


def test_gauss_newton_contracts():
    """From a cold start (hold u(i-1), stay at x̂), one step is within 1e-5 of the optimum
    and a second one gains three more orders (Gauss-Newton on a small-residual problem)."""
    nm = _casadi()
    m = _oracle_model()
    x = np.array([[1e-3, 1e-3]])
    yref = np.linspace(1.001e-3, 1.1e-3, 10)[None]
    u = {}
    for it in (1, 2, 10):
        c = nm.NonlinearMPC(m, 1e12, 1.0, 10, 20.0, iterations=it)
        c.reset(1)
        u[it] = c.step(x, yref, 0, np.zeros(1))[0]
        assert c.trajectories.shape == (1, 10 * 3)
    e1, e2 = abs(u[1] - u[10]), abs(u[2] - u[10])
    assert 0 < e1 < 1e-5 * abs(u[10]) and e2 < 1e-3 * e1


def test_no_compiler_falls_back_to_the_virtual_machine(monkeypatch):
    nm = _casadi()
    m = _oracle_model()
    jit = nm.NonlinearMPC(m, 1e12, 1.0, 10, 20.0)
    monkeypatch.setattr(nm, "_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler found"):
        vm = nm.NonlinearMPC(m, 1e12, 1.0, 10, 20.0)
    assert jit.problem.compiled and not vm.problem.compiled
    x = np.array([[1e-4, 2e-3]])
    yref = np.linspace(1e-4, 2e-4, 10)[None]
    for c in (jit, vm):
        c.reset(1)
    for k in range(5):
        np.testing.assert_allclose(vm.step(x, yref, k, np.zeros(1)),
                                   jit.step(x, yref, k, np.zeros(1)), rtol=1e-12)


def test_compilation_writes_nothing_to_the_working_directory(monkeypatch, tmp_path):
    nm = _casadi()
    monkeypatch.setattr(nm, "_PROBLEMS", {})
    monkeypatch.chdir(tmp_path)
    c = nm.NonlinearMPC(_oracle_model(), 1e12, 1.0, 10, 20.0)
    c.reset(1)
    c.step(np.zeros((1, 2)), np.full((1, 10), 1e-5), 0, np.zeros(1))
    assert c.problem.compiled and list(tmp_path.iterdir()) == []


def test_bad_arguments():
    nm = _casadi()
    m = _oracle_model()
    with pytest.raises(ValueError, match="Q must be"):
        nm.NonlinearMPC(m, -1.0, 1.0, 10, 20.0)
    with pytest.raises(ValueError, match="Np_max must be"):
        nm.NonlinearMPC(m, 1.0, 1.0, 0, 20.0)
    with pytest.raises(ValueError, match="iterations must be"):
        nm.NonlinearMPC(m, 1.0, 1.0, 10, 20.0, iterations=0)
    with pytest.raises(TypeError, match="PNLSSModel"):
        nm.nmpc_problem("model", 1.0, 1.0, 10, 20.0)
    c = nm.NonlinearMPC(m, 1e12, 1.0, 10, 20.0)
    with pytest.raises(RuntimeError, match="reset"):
        c.step(np.zeros((1, 2)), np.zeros((1, 10)), 0, np.zeros(1))
    c.reset(1)
    with pytest.raises(ValueError, match=r"i must be integers in \[0, Np_max - 1\]"):
        c.step(np.zeros((1, 2)), np.zeros((1, 10)), 10, np.zeros(1))
    with pytest.raises(ValueError, match="x_hat must have shape"):
        c.step(np.zeros((1, 3)), np.zeros((1, 10)), 0, np.zeros(1))
    with pytest.raises(ValueError, match="not finite"):
        c.step(np.full((1, 2), np.nan), np.zeros((1, 10)), 0, np.zeros(1))


# -- agents -------------------------------------------------------------------------------


def _short(name="short", n_points=300, sine_seconds=4.0):
    from fblin_gym.benchmark.protocol import Protocol

    return Protocol(name=name, n_realisations=2, n_periods=3, band=(0.0, 14.0),
                    n_transient=1, seed=0, n_points=n_points, sine_seconds=sine_seconds,
                    sine_transient_seconds=2.0)


def test_oracle_sine_and_agreement_with_mpc_oracle():
    """nmpc-oracle: the 0.5 N / 2 Hz sine to <= 1e-3 % (thesis: 2.16e-4 %), and on a short
    multisine the same odd/even distortion levels as the linearising oracle (both cancel the
    exact model's nonlinearity, so their detection lines agree)."""
    _casadi()
    from baselines.mpc_ukf import make_oracle
    from baselines.nmpc import make_nmpc_oracle

    ev = evaluate(make_nmpc_oracle, IDEAL, _short(), open_loop=False)
    assert ev.record["sine"]["tracking_error_pct"] <= 1e-3
    ref = evaluate(make_oracle, IDEAL, _short(), open_loop=False, sine=False)
    a, b = ev.record["summary"]["scoring"], ref.record["summary"]["scoring"]
    for k in ("d_odd_dbmean", "d_even_dbmean", "d_tot"):
        assert a[k] == pytest.approx(b[k], abs=0.1)


@pytest.mark.slow
def test_oracle_thesis_protocol_suppression():
    """The thesis protocol: odd distortion suppressed >= 90 dB (line-dB mean)."""
    _casadi()
    from baselines.nmpc import make_nmpc_oracle

    ev = evaluate(make_nmpc_oracle, IDEAL, "thesis")
    sc = ev.record["summary"]["scoring"]
    assert sc["suppression_odd_dbmean"] >= 90.0
    assert ev.record["sine"]["tracking_error_pct"] <= 1e-3


def test_linear_plant_nmpc_equals_mpc_ukf():
    """On a linear plant (kc = kq = 0) the NMPC and the linearising MPC, on the same
    identified model and UKF, give the same D_tot within 0.5 dB."""
    _casadi()
    from baselines.mpc_ukf import make_mpc_ukf
    from baselines.nmpc import make_nmpc

    kw = {"kc": 0.0, "kq": 0.0}
    p = _short(n_points=400)
    d = [evaluate(f, "fblin_gym/Duffing-v0", p, open_loop=False, sine=False,
                  env_kwargs=kw).record["summary"]["scoring"]["d_tot"]
         for f in (make_nmpc, make_mpc_ukf)]
    assert d[0] == pytest.approx(d[1], abs=0.5)


def test_agent_predict_reset_and_determinism():
    _casadi()
    from baselines.nmpc import make_nmpc

    spec = env_spec("fblin_gym/Duffing-v0")
    a, b = make_nmpc(spec, 2), make_nmpc(spec, 2)
    assert a.config["agent"] == "nmpc" and a.config["q_ratio"] == spec.tuning.q_ratio
    rng = np.random.default_rng(0)
    lay = spec.observation_layout
    obs = np.zeros((2, spec.obs_dim))
    out = []
    for k in range(12):
        obs[:, lay["y_meas"]] = rng.normal(0, 1e-5, (2, 1))
        obs[:, lay["i"]] = k % spec.np_max
        obs[:, lay["y_ref_preview"]] = 1e-5
        start = np.array([k == 0, k in (0, 5)])
        ua, _ = a.predict(obs, episode_start=start)
        ub, _ = b.predict(obs, episode_start=start)
        assert ua.shape == (2, 1)
        np.testing.assert_array_equal(ua, ub)
        obs[:, lay["u_prev"]] = ua
        out.append(ua)
    assert a.record()["y_filt"].shape == (2,)
    with pytest.raises(ValueError, match="observation must have shape"):
        a.predict(np.zeros((3, spec.obs_dim)))
    with pytest.raises(ValueError, match="Ideal environment"):
        from baselines.nmpc import make_nmpc_oracle

        make_nmpc_oracle(spec, 1)
    with pytest.raises(ValueError, match="do not pass --model"):
        make_nmpc_oracle(IDEAL, 1, model="x.json")


# -- registry, extra, missing CasADi ---------------------------------------------------------


def test_pyproject_extra_and_entry_points():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    proj = cfg["project"]
    assert any(r.startswith("casadi") for r in proj["optional-dependencies"]["nmpc"])
    eps = proj["entry-points"]["fblin_gym.agents"]
    from baselines import registry

    for name, attr in (("nmpc", "NMPC"), ("nmpc-oracle", "NMPC_ORACLE")):
        assert eps[name] == f"fblin_gym_baselines.registry:{attr}"  # baselines/
        entry = getattr(registry, attr)
        assert entry.name == name and entry in registry.ALL
        assert entry.factory.startswith("baselines.nmpc:")


def test_without_casadi_list_works_and_evaluate_names_the_extra(monkeypatch, capsys,
                                                                 tmp_path):
    from baselines.registry import NMPC, NMPC_ORACLE
    from fblin_gym import agents
    from fblin_gym.cli import main

    agents.agent_names()  # load the entry points into the real registry first
    monkeypatch.setattr(agents, "_REGISTRY", dict(agents._REGISTRY))  # isolated
    for e in (NMPC, NMPC_ORACLE):
        agents.register_agent(e.name, e.factory, e.description, overwrite=True)
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi fails
    from fblin_gym.control import nmpc

    monkeypatch.setattr(nmpc, "_PROBLEMS", {})
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "nmpc " in out and "nmpc-oracle" in out
    assert main(["evaluate", "fblin_gym/Duffing-v0", "--agent", "nmpc", "--quick",
                 "--no-plots", "--no-progress", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'pip install "fblin-gym[nmpc]"' in err[0]
