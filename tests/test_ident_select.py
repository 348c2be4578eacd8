"""Structure selection and the checks that keep identification from succeeding silently.

Data come from an independent simulator (``ident_truth``: scipy ``solve_ivp``, DOP853,
rtol 1e-10, zero-order hold), never from the project's; models are checked on fresh
noiseless realisations (other random phases).  The full selections fit a dozen candidate
structures each and are slow; the default run checks the parts on small data.
"""

import math
import warnings
from functools import cache

import numpy as np
import pytest
from ident_truth import Design, Plant, simulate, val_error

from fblin_gym.analysis.distortion import detection_test
from fblin_gym.ident import identify, steady_state
from fblin_gym.ident.checks import basis_identifiability, bla_margin
from fblin_gym.ident.select import format_selection, select_and_identify

FS, N = 500.0, 1024
FULL = np.arange(1, 103)  # every line up to ~50 Hz
ODD = np.arange(1, 103, 2)
ODD = ODD[np.arange(ODD.size) % 4 != 3]  # odd lines, one of every four left as detection line
PLANTS = {"odd": (Plant(kc=1.5e8), ODD), "yy": (Plant(ka=2.5e5), FULL),
          "tanh": (Plant(kt=1.0, at=1.5e-3), FULL), "y2y3": (Plant(kq=1.5e5, kc=1e8), FULL),
          "slow": (Plant(c=4.0, kc=1e8), FULL)}


@cache
def data(names: tuple, P: int = 6):
    """Estimation (4 realisations) and fresh (2, other phases) data per plant, one pass."""
    designs = []
    for name in names:
        plant, bins = PLANTS[name]
        designs += [Design(plant, bins, 1.0, 4, P, seed=1), Design(plant, bins, 1.0, 2, P,
                                                                    seed=101)]
    simulate(designs, N, FS)
    return {name: (designs[2 * i], designs[2 * i + 1]) for i, name in enumerate(names)}


def fresh_errors(model, fresh):
    return [val_error(model, fresh.u[r], fresh.y[r]) for r in range(fresh.R)]


# ------------------------------------------------------------------------------------------
# fast: the statistical tests on constructed spectra
# ------------------------------------------------------------------------------------------
def _periodic(y1, P, sigma, seed):
    rng = np.random.default_rng(seed)
    y = np.tile(y1[:, None, :], (1, P, 1))
    return y + sigma * rng.standard_normal(y.shape)


def _odd_multisine(R=3, n=256, seed=0):
    rng = np.random.default_rng(seed)
    bins = np.arange(1, 60, 2)
    bins = bins[np.arange(bins.size) % 4 != 3]
    X = np.zeros((R, n // 2 + 1), complex)
    X[:, bins] = np.exp(2j * np.pi * rng.random((R, bins.size)))
    u = np.fft.irfft(X, n=n, axis=-1)
    return u / np.std(u), bins


def test_detection_test_tells_odd_from_even_distortion_at_its_false_alarm_rate():
    u, bins = _odd_multisine()
    odd_only = detection_test(_periodic(u + 0.1 * u**3, 6, 1e-3, 1), bins)
    assert odd_only["odd"]["present"] is True and odd_only["even"]["present"] is False
    both = detection_test(_periodic(u + 0.05 * u**2 + 0.1 * u**3, 6, 1e-3, 2), bins)
    assert both["odd"]["present"] and both["even"]["present"]
    # noise only at the detection lines: false alarms at about the stated rate (1e-4)
    alarms = sum(detection_test(_periodic(u, 4, 1e-2, s), bins)[k]["present"]
                 for s in range(20) for k in ("odd", "even"))
    assert alarms == 0
    # a full multisine has no detection lines: nothing can be said
    full = detection_test(_periodic(u, 4, 1e-3, 3), np.arange(1, 128))
    assert full["odd"]["present"] is None and full["even"]["present"] is None


def test_y2_column_is_not_identifiable_under_odd_excitation():
    u, bins = _odd_multisine()
    y = _periodic(u + 0.1 * u**3, 4, 1e-3, 4)
    c = {r["term"]: r for r in basis_identifiability("y^2, y^3, y|y|", y, bins)}
    assert not c["y^2"]["identifiable"] and c["y^3"]["identifiable"]
    assert c["y|y|"]["identifiable"]
    assert c["y^3"]["excited_fraction"] > 0.1 and c["y^2"]["excited_fraction"] < 1e-3
    # noiseless: the floor decides (y² has no power at odd lines up to rounding)
    c0 = {r["term"]: r for r in basis_identifiability("y^2, y^3", _periodic(u**3, 3, 0.0, 0),
                                                      bins)}
    assert c0["y^2"]["excited_fraction"] < 1e-20 and not c0["y^2"]["identifiable"]
    assert c0["y^3"]["identifiable"]


def test_bla_margin_verdict():
    assert bla_margin(40.0, 1.0)["met"] and not bla_margin(20.0, 19.0)["met"]
    v = bla_margin(19.5, 20.5)
    assert not v["met"] and "does not improve on the BLA" in v["reason"]
    assert v["improvement"] == pytest.approx(1 - 20.5 / 19.5)


def _transient_data(a, P, R=3, n=256, sigma=1e-3, t0=1.0, seed=0):
    """Periodic signal + noise + a transient decaying by ``a`` per period (amplitude)."""
    rng = np.random.default_rng(seed)
    s = rng.standard_normal((R, n))
    y = np.tile(s[:, None], (1, P, 1)) + sigma * rng.standard_normal((R, P, n))
    shape = rng.standard_normal((R, n))
    for p in range(P):
        y[:, p] += t0 * a**p * shape
    return y


@pytest.mark.parametrize("seed", range(6))
def test_steady_state_verdict_stable_over_realisations(seed):
    """A transient that falls from far above to just above the noise in period P−3 and
    decays fast: every draw is usable (extrapolated when period P−3 fails the test)."""
    res = steady_state(_transient_data(a=0.03, P=4, t0=0.75, seed=seed))
    assert res["n_transient"] in (1, 2) and res["false_alarm_rate"] == 1e-4
    if res["n_transient"] == 2:
        assert res["verified_by"] == "extrapolation" and res["decay_per_period"] < 1e-2


def test_steady_state_says_how_many_more_periods():
    with pytest.raises(ValueError, match=r"about (\d+) more period\(s\) would settle it"):
        steady_state(_transient_data(a=0.3, P=5, t0=0.5))


# ------------------------------------------------------------------------------------------
# fast: independent data, the degeneracy and one selection
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def odd_data():
    return data(("odd",), P=4)["odd"]


def test_y2_degeneracy_warns_drops_or_refuses_never_an_accepted_bla(odd_data):
    est, fresh = odd_data
    with pytest.warns(UserWarning, match=r"\['y\^2'\] cannot be identified"):
        model, _rep = identify(est.u, est.y, FS, "y^2, y^3", 2)
    assert model.basis.labels == ("y^3",)
    assert model.meta["data"]["choices"]["dropped_terms"] == ["y^2"]
    assert "cannot be identified" in model.meta["fit"]["warnings"][0]
    assert np.any(model.E != 0) and model.meta["fit"]["bla_margin"]["met"]
    assert max(fresh_errors(model, fresh)) <= 1.0
    with pytest.raises(ValueError, match="no column of the basis"):
        identify(est.u, est.y, FS, "y^2", 2)


def test_a_fit_that_does_not_beat_the_bla_is_reported(odd_data):
    est, _ = odd_data
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        model, rep = identify(est.u, est.y, FS, "y|y|^3", 2, max_nfev=1)
    v = model.meta["fit"]["bla_margin"]
    assert v["met"] is False and rep["bla_margin"] == v
    assert any("does not improve on the BLA" in str(x.message) for x in w)


def test_selection_of_the_order_with_a_given_basis(odd_data):
    est, fresh = odd_data
    model, _rep = select_and_identify(est.u, est.y, FS, basis="y^3", orders=(1, 2, 3))
    sel = model.meta["selection"]
    assert model.order == 2 and sel["order"]["order"] == 2
    assert [s["order"] for s in sel["order"]["scan"]] == [1, 2, 3]
    sv = sel["order"]["singular_values"]  # weighted by σ_BLA: beyond the order about 1
    assert sv[1] > 5 * sv[2] and sv[2] < 3.0
    assert sel["odd_terms"] and not sel["even_terms"]
    assert len(sel["candidates"]) == 1 and model.meta["fit"]["accepted"]
    assert max(fresh_errors(model, fresh)) <= 1.0
    text = format_selection(sel)
    assert "even: absent" in text and "odd: present" in text and "* y^3" in text


# ------------------------------------------------------------------------------------------
# slow: full selections, no structure given
# ------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(("name", "limit"), [("odd", 1.0), ("yy", 1.5), ("tanh", 2.0),
                                             ("slow", 2.0)])
def test_no_flags_selection_on_fresh_data(name, limit):
    est, fresh = data(tuple(PLANTS))[name]
    model, _rep = select_and_identify(est.u, est.y, FS)
    sel = model.meta["selection"]
    assert model.meta["fit"]["accepted"], format_selection(sel)
    errs = fresh_errors(model, fresh)
    assert max(errs) <= limit, (errs, format_selection(sel))
    if name == "odd":
        assert all(t.kind != "pow" or t.p % 2 for t in model.basis)  # no even term
    rows = sel["candidates"]
    assert all({"basis", "order", "err_bla_pct", "err_nl_pct", "time_s"} <= set(r)
               for r in rows)


@pytest.mark.slow
def test_full_band_y2_y3_plant_chooses_both():
    est, fresh = data(tuple(PLANTS))["y2y3"]
    model, _ = select_and_identify(est.u, est.y, FS)
    labels = model.basis.labels
    assert "y^2" in labels and "y^3" in labels, format_selection(model.meta["selection"])
    assert max(fresh_errors(model, fresh)) <= 1.0


@pytest.mark.slow
def test_quick_identification_of_a_stiffer_duffing():
    """``identify Duffing-v0 --env kc=3e8 --quick``: ≤ 3 % on fresh noiseless data."""
    from fblin_gym import env_spec
    from fblin_gym.benchmark.identification import identify_task

    spec = env_spec("fblin_gym/Duffing-v0").with_overrides(kc=3e8)
    model, rep, _ = identify_task(spec, quick=True, seed=0)
    assert rep["choices"]["weighting"] == "unit"
    plant = Plant(m=1.0, c=1.0, k=500.0, kq=5e4, kc=3e8)
    full = np.arange(1, 501)  # every line up to 50 Hz at 10 000 points, 1 kHz
    fresh = Design(plant, full, 0.12, 1, 2, seed=11)
    simulate([fresh], 10000, 1000.0)
    err = val_error(model, fresh.u[0], fresh.y[0])
    assert err <= 3.0 and math.isfinite(err)


@pytest.mark.slow
def test_slowly_settling_duffing_kc_2e8():
    """The Duffing plant with kc = 2e8 (time constant 2 s, 10 s periods at 1 kHz): the
    transient periods, the simulation lead and the structure all from the data."""
    plant = Plant(m=1.0, c=1.0, k=500.0, kq=5e4, kc=2e8)
    full = np.arange(1, 501)
    est = Design(plant, full, 0.12, 4, 5, seed=3)
    fresh = Design(plant, full, 0.12, 1, 2, seed=13)
    simulate([est, fresh], 10000, 1000.0)
    model, rep = select_and_identify(est.u, est.y, 1000.0)
    assert rep["choices"]["lead"]["lead_periods"] >= 2
    err = val_error(model, fresh.u[0], fresh.y[0])
    assert err <= 2.0, (err, format_selection(model.meta["selection"]))


def _data_file(tmp_path, est):
    from fblin_gym.ident import PeriodicData, save_npz

    return save_npz(PeriodicData(est.u, est.y, FS), tmp_path / "measured.npz")


def test_cli_identify_data_chooses_the_order(tmp_path, capsys, odd_data):
    """``identify --data FILE --basis y^3``: the order is chosen, the table printed and
    recorded."""
    from fblin_gym.cli import main
    from fblin_gym.ident import load_model

    est, fresh = odd_data
    out = tmp_path / "m.json"
    assert main(["identify", "--data", str(_data_file(tmp_path, est)), "--basis", "y^3",
                 "--out", str(out), "--no-progress", "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "structure chosen from the data" in text and "* y^3" in text
    m = load_model(out)
    assert m.order == 2 and m.meta["selection"]["order"]["order"] == 2
    assert m.meta["report"]["selection"].startswith("lowest validation error")
    assert m.meta["fit"]["accepted"] and max(fresh_errors(m, fresh)) <= 1.0


@pytest.mark.slow
def test_cli_identify_data_without_structure_flags(tmp_path, capsys, odd_data):
    from fblin_gym.cli import main
    from fblin_gym.ident import load_model

    est, fresh = odd_data
    out = tmp_path / "m.json"
    assert main(["identify", "--data", str(_data_file(tmp_path, est)), "--out", str(out),
                 "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "candidate y^3" in text and "choice:" in text
    m = load_model(out)
    rows = m.meta["selection"]["candidates"]
    assert len(rows) >= 5 and all(r["basis"] != ["y^2"] for r in rows)  # odd data: no y²
    assert max(fresh_errors(m, fresh)) <= 1.0


def _user_plant_spec():
    from numba import njit

    from fblin_gym import env_spec, register_env
    from fblin_gym.systems import LureSystem
    from fblin_gym.systems.basis import Basis

    @njit
    def spring(y):
        return y * abs(y)

    p = LureSystem([[0, 1], [-500, -10]], [0, 1], [1, 0], 0.0, [[0], [-5e5]],
                   Basis([Basis.user(spring, name="ysq")]))
    register_env("test/IdentUserZeta-v0", p, overwrite=True)
    return env_spec("test/IdentUserZeta-v0")


def test_user_plant_protocol_leaves_the_basis_to_the_data():
    from fblin_gym.benchmark.identification import task_protocol

    spec = _user_plant_spec()
    assert task_protocol(spec, quick=True).basis is None
    assert task_protocol(spec, quick=True, basis="y^3").basis.labels == ("y^3",)
    with pytest.raises(ValueError, match="user basis term"):
        spec.ident_protocol(quick=True)


@pytest.mark.slow
def test_identify_env_with_a_user_plant_chooses_the_basis():
    from fblin_gym.benchmark.identification import identify_task

    model, rep, _ = identify_task(_user_plant_spec(), quick=True, seed=0)
    sel = model.meta["selection"]
    assert len(sel["candidates"]) >= 5 and model.meta["report"]["selection"]
    assert model.meta["fit"]["accepted"] and "y|y|" in model.basis.labels
    assert rep["err_nl_pct"] < 0.5 * rep["err_bla_pct"]
