import os

import numpy as np
import pytest
import scipy.io
from scipy.signal import lfilter

from fblin_gym.ident.data import (
    MAX_DATA_BYTES,
    PeriodicData,
    check_experiment,
    check_periodic,
    excited_bins,
    load_data,
    save_npz,
    steady_state,
)
from fblin_gym.signals import full_lines, multisine, odd_lines

FS = 1000.0


def periods(R=3, N=256, seed=0, f_max=250.0):
    rng = np.random.default_rng(seed)
    return multisine(full_lines(N, FS, f_max=f_max), 1.0, rng, n_realisations=R)


def first_order(u1, P, a=0.9, sigma=0.01, seed=1):
    """Periodic input (R, N) repeated P times through b/(1 - a z^-1) from rest, plus noise."""
    R, N = u1.shape
    u = np.tile(u1[:, None, :], (1, P, 1))
    y = lfilter([1 - a], [1, -a], u.reshape(R, P * N), axis=-1).reshape(R, P, N)
    y = y + sigma * np.random.default_rng(seed).standard_normal(y.shape)
    return u, y


def experiment(R=3, P=4, N=256, seed=0, sigma=0.01):
    return first_order(periods(R, N, seed), P, sigma=sigma, seed=seed + 100)


def data_with_val(seed=0):
    u, y = experiment(seed=seed)
    uv, yv = experiment(R=1, P=2, N=128, seed=seed + 1)
    return PeriodicData(u, y, FS, u_val=uv[0], y_val=yv[0])


def assert_same(a, b, fs_rel=0.0):
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.y, b.y)
    assert a.fs == pytest.approx(b.fs, rel=fs_rel, abs=0)
    for f in ("u_val", "y_val"):
        x, z = getattr(a, f), getattr(b, f)
        assert (x is None) == (z is None)
        if x is not None:
            np.testing.assert_array_equal(x, z)


def write_csv(path, columns, header=None):
    names = list(columns)
    rows = zip(*(columns[n] for n in names), strict=True)
    with open(path, "w") as fh:
        fh.write((header or ",".join(names)) + "\n")
        for row in rows:
            fh.write(",".join(v if isinstance(v, str) else repr(float(v)) for v in row) + "\n")
    return path


# ------------------------------------------------------------------------------------------
# PeriodicData and the array checks
# ------------------------------------------------------------------------------------------

def test_periodic_data_fields_properties_readonly():
    u, y = experiment()
    d = PeriodicData(u, y, FS)
    assert (d.n_realisations, d.n_periods, d.n_points) == (3, 4, 256)
    assert d.source == "arrays" and d.u_val is None and d.y_val is None
    assert d.u.dtype == np.float64 and d.fs == FS and isinstance(d.fs, float)
    for a in (d.u, d.y):
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0, 0, 0] = 1.0
    assert u.flags.writeable  # the caller's arrays are copied, not frozen
    u[0, 0, 0] += 1.0
    assert d.u[0, 0, 0] != u[0, 0, 0]
    with pytest.raises(AttributeError):
        d.fs = 1.0
    assert "R=3, P=4, N=256" in repr(d)


def test_validation_data_shapes():
    d = data_with_val()
    assert d.u_val.shape == (2, 128) and not d.y_val.flags.writeable
    u, y = experiment()
    d3 = PeriodicData(u, y, FS, u_val=d.u_val[None], y_val=d.y_val[None])
    np.testing.assert_array_equal(d3.u_val, d.u_val)
    with pytest.raises(ValueError, match="given together"):
        PeriodicData(u, y, FS, u_val=d.u_val)
    with pytest.raises(ValueError, match=r"u_val must have shape \(P_v, N_v\)"):
        PeriodicData(u, y, FS, u_val=d.u_val[0], y_val=d.y_val[0])
    with pytest.raises(ValueError, match="equal shapes"):
        PeriodicData(u, y, FS, u_val=d.u_val, y_val=d.y_val[:, :100])


def test_check_experiment_returns_float64():
    u, y = experiment()
    u2, y2, fs = check_experiment(u.astype(np.float32), y, np.int64(1000))
    assert u2.dtype == np.float64 and y2 is y and fs == 1000.0 and isinstance(fs, float)


def test_error_mismatched_shapes():
    u, y = experiment()
    with pytest.raises(ValueError, match=r"equal shape \(R, P, N\) = realisations, periods, "
                                         r"samples per period; got u \(3, 4, 256\) and y "
                                         r"\(3, 4, 255\)"):
        check_experiment(u, y[..., :255], FS)
    with pytest.raises(ValueError, match="3-D"):
        check_experiment(u[0], y[0], FS)


def test_error_nan():
    u, y = experiment()
    y[1, 2, 3] = np.nan
    y[2, 0, 0] = np.inf
    with pytest.raises(ValueError, match=r"y has 2 non-finite entries .* first at index "
                                         r"\(1, 2, 3\)"):
        PeriodicData(u, y, FS)


def test_error_single_realisation():
    u, y = experiment(R=1)
    with pytest.raises(ValueError, match="a single realisation: the BLA needs R >= 2 "
                                         "realisations to separate nonlinear distortion from "
                                         "the FRF"):
        PeriodicData(u, y, FS)


def test_error_few_periods_samples_zero_constant():
    u, y = experiment()
    with pytest.raises(ValueError, match="P >= 2"):
        check_experiment(u[:, :1], y[:, :1], FS)
    with pytest.raises(ValueError, match="N >= 8"):
        check_experiment(u[..., :4], y[..., :4], FS)
    with pytest.raises(ValueError, match="u is identically zero"):
        check_experiment(np.zeros_like(u), y, FS)
    with pytest.raises(ValueError, match="y is constant"):
        check_experiment(u, np.ones_like(y), FS)


@pytest.mark.parametrize("fs", [0.0, -1.0, np.nan, np.inf])
def test_error_bad_fs_value(fs):
    u, y = experiment()
    with pytest.raises(ValueError, match="fs must be a finite number > 0"):
        check_experiment(u, y, fs)


@pytest.mark.parametrize("fs", [True, "1000", 1000 + 0j, None])
def test_error_bad_fs_type(fs):
    u, y = experiment()
    with pytest.raises(TypeError, match="fs must be a"):
        check_experiment(u, y, fs)


def test_error_complex_data():
    u, y = experiment()
    with pytest.raises(TypeError, match="y must be real, got complex"):
        PeriodicData(u, y + 0j, FS)
    with pytest.raises(TypeError, match="u must be real, got complex"):
        check_experiment(u.astype(complex), y, FS)


def test_error_string_and_object_data():
    u, y = experiment()
    with pytest.raises(TypeError, match="u must be a real numeric array, got string data"):
        check_experiment(u.astype(str), y, FS)
    with pytest.raises(TypeError, match="y must be a real numeric array"):
        check_experiment(u, y.astype(object), FS)
    with pytest.raises(TypeError, match="u must be a real numeric array, got a str"):
        check_experiment("u.csv", y, FS)


def test_check_periodic():
    u, _ = experiment()
    check_periodic(u)
    check_periodic(u + 1e-9 * np.random.default_rng(0).standard_normal(u.shape))
    bad = u.copy()
    bad[2, 3, 10] += 0.05
    with pytest.raises(ValueError, match=r"u is not periodic: period 3 of realisation 2 "
                                         r"differs from period 0 by 5 % of the input RMS; "
                                         r"identification needs a periodic \(multisine\) input "
                                         r"repeated over P periods"):
        check_periodic(bad)
    check_periodic(bad, rtol=0.1)


def test_error_non_periodic_u():
    u, y = experiment()
    u = u + 0.01 * np.random.default_rng(3).standard_normal(u.shape)
    with pytest.raises(ValueError, match="u is not periodic: period"):
        PeriodicData(u, y, FS)


# ------------------------------------------------------------------------------------------
# excited lines
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_excited_bins_full_multisine(seed):
    rng = np.random.default_rng(seed)
    lines = full_lines(256, FS, f_max=300.0, f_min=20.0)
    u1 = multisine(lines, 0.7, rng, n_realisations=3)
    u = np.tile(u1[:, None], (1, 4, 1))
    q = excited_bins(u)
    assert q.dtype == np.int64
    np.testing.assert_array_equal(q, lines.excited)
    np.testing.assert_array_equal(excited_bins(u1), lines.excited)
    np.testing.assert_array_equal(excited_bins(u1[0] + 5.0), lines.excited)  # DC ignored


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_excited_bins_odd_multisine(seed):
    rng = np.random.default_rng(seed)
    lines = odd_lines(256, FS, rng, f_max=400.0)
    u1 = multisine(lines, 1.0, rng, n_realisations=3)
    q = excited_bins(np.tile(u1[:, None], (1, 3, 1)))
    np.testing.assert_array_equal(q, lines.excited)
    assert not np.intersect1d(q, lines.odd_detection).size


def test_excited_bins_errors():
    with pytest.raises(ValueError, match="no power outside DC"):
        excited_bins(np.ones((2, 3, 16)))
    with pytest.raises(ValueError, match="rel_floor"):
        excited_bins(periods(), rel_floor=0)


# ------------------------------------------------------------------------------------------
# steady state
# ------------------------------------------------------------------------------------------

def transient_rms(u1, a, P):
    """Exact per-period RMS of the transient of b/(1 - a z^-1), b = 1 - a, started at rest.

    With y_ss the periodic steady state, e = y - y_ss obeys e(n) = a e(n-1) with
    e(-1) = -y_ss(N-1), so e(n) = -a^(n+1) y_ss(N-1), and
    y_ss(N-1) = b / (1 - a^N) * sum_k a^k u(N-1-k).
    """
    N = u1.shape[1]
    y_end = (1 - a) / (1 - a**N) * np.sum(a ** np.arange(N) * u1[:, ::-1], axis=1)
    n = np.arange(P * N).reshape(P, N)
    return np.sqrt(np.mean(y_end**2)) * np.sqrt(np.mean(a ** (2 * (n + 1)), axis=1))


@pytest.mark.parametrize("sigma", [5e-3, 5e-4, 4e-5])
@pytest.mark.parametrize("seed", [0, 1])
def test_steady_state_finds_transient(sigma, seed):
    a, R, P, N = 0.995, 3, 6, 512
    u1 = periods(R, N, seed)
    e = transient_rms(u1, a, P)
    truth = int(np.flatnonzero(e < sigma)[0])  # first period with transient below the noise
    # the cases are built with a clear margin around the noise level
    assert truth >= 1 and e[truth - 1] > 1.5 * sigma and e[truth] < 0.4 * sigma
    _, y = first_order(u1, P, a=a, sigma=sigma, seed=seed + 7)
    res = steady_state(y)
    assert res["n_transient"] == truth
    assert len(res["ratios_db"]) == P - 1
    assert res["noise_var"] == pytest.approx(sigma**2, rel=0.15)
    assert 0 < res["threshold_db"] < 3.0 and res["noiseless"] is False
    assert res["correlation_factor"] == pytest.approx(1.0, abs=0.2)
    assert res["ratios_db"][truth - 1] > res["threshold_db"]
    assert max(res["ratios_db"][truth:]) <= res["threshold_db"]


def test_steady_state_already_steady():
    _, y = experiment(P=5)
    y = np.tile(y[:, -1:], (1, 5, 1)) + 0.01 * np.random.default_rng(5).standard_normal(y.shape)
    assert steady_state(y)["n_transient"] == 0


def test_steady_state_never_settles():
    u1 = periods(3, 256, 0)
    _, y = first_order(u1, 4, a=0.9999, sigma=1e-6)
    with pytest.raises(ValueError, match=r"y never reaches steady state: period-to-period "
                                         r"change .* dB above the noise in period 1 .*measure "
                                         r"more periods or wait for the transient to decay"):
        steady_state(y)


def test_steady_state_noiseless():
    u1 = periods(3, 256, 0)
    _, y = first_order(u1, 4, a=0.9, sigma=0.0)
    y = np.tile(y[:, -1:], (1, 4, 1))  # exactly periodic: noise estimate exactly 0
    res = steady_state(y)
    assert res["n_transient"] == 0 and res["noise_var"] == 0.0 and res["noiseless"] is True
    assert all(np.isfinite(res["ratios_db"]))
    # a simulated transient is followed until it is below 1e-5 of the output RMS
    a, P = 0.995, 14
    _, y = first_order(u1, P, a=a, sigma=0.0)
    res = steady_state(y)
    n = res["n_transient"]
    e = transient_rms(u1, a, P)
    rms = np.sqrt(np.mean(y**2))
    assert res["noiseless"] is True and 1 <= n <= P - 3
    assert e[n - 1] > 1e-6 * rms and e[n] < 3e-5 * rms


def test_steady_state_needs_three_periods():
    _, y = experiment(P=2)
    with pytest.raises(ValueError, match="steady_state needs P >= 3 periods"):
        steady_state(y)
    _, y = experiment(P=4)
    with pytest.raises(ValueError, match="significance"):
        steady_state(y, significance=0.7)


# ------------------------------------------------------------------------------------------
# files: round trips
# ------------------------------------------------------------------------------------------

def test_npz_roundtrip(tmp_path):
    d = data_with_val()
    p = save_npz(d, tmp_path / "sub" / "exp.npz")
    assert p.is_file() and os.listdir(p.parent) == ["exp.npz"]  # no temporary file left
    d2 = load_data(p)
    assert_same(d, d2)
    assert d2.source == "exp.npz"
    assert load_data(str(p), fs=50.0).fs == 50.0  # fs argument overrides
    assert load_data(p, period=256).n_points == 256
    with pytest.raises(ValueError, match="period=128 does not match the file's N = 256"):
        load_data(p, period=128)
    with pytest.raises(ValueError, match=r"must end in \.npz"):
        save_npz(d, tmp_path / "exp.dat")
    with pytest.raises(TypeError, match="PeriodicData"):
        save_npz({"u": d.u}, tmp_path / "x.npz")


def test_npz_fs_supplied_by_argument_and_validation_3d(tmp_path):
    u, y = experiment()
    uv, yv = experiment(R=1, P=2, N=64, seed=4)
    np.savez(tmp_path / "a.npz", u=u, y=y, u_val=uv, y_val=yv, note=np.arange(3))
    d = load_data(tmp_path / "a.npz", fs=FS)
    assert d.fs == FS and d.u_val.shape == (2, 64)


def test_mat_roundtrip(tmp_path):
    d = data_with_val()
    scipy.io.savemat(tmp_path / "exp.mat", {"u": d.u, "y": d.y, "fs": d.fs, "u_val": d.u_val,
                                            "y_val": d.y_val, "other": "text"})
    assert scipy.io.loadmat(tmp_path / "exp.mat")["fs"].shape == (1, 1)
    d2 = load_data(tmp_path / "exp.mat")
    assert_same(d, d2)
    assert d2.source == "exp.mat"


def test_mat_errors(tmp_path):
    u, y = experiment()
    scipy.io.savemat(tmp_path / "a.mat", {"u": u, "y": y})
    with pytest.raises(ValueError, match="the file has no fs"):
        load_data(tmp_path / "a.mat")
    assert load_data(tmp_path / "a.mat", fs=FS).fs == FS
    scipy.io.savemat(tmp_path / "b.mat", {"u": u, "yy": y, "fs": FS})
    with pytest.raises(ValueError, match=r"missing variable 'y'; found variables \['fs', 'u', "
                                         r"'yy'\]"):
        load_data(tmp_path / "b.mat")
    scipy.io.savemat(tmp_path / "c.mat", {"u": u, "y": y + 1j, "fs": FS})
    with pytest.raises(TypeError, match="y must be real, got complex"):
        load_data(tmp_path / "c.mat")
    scipy.io.savemat(tmp_path / "d.mat", {"u": "abc", "y": y, "fs": FS})
    with pytest.raises(TypeError, match="u has MATLAB class 'char'"):
        load_data(tmp_path / "d.mat")
    (tmp_path / "e.mat").write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(ValueError, match=r"not a readable MATLAB \.mat file"):
        load_data(tmp_path / "e.mat")


def csv_columns(d, with_t=True, interleave=False):
    R, P, N = d.u.shape
    u = d.u.reshape(R, P * N)
    y = d.y.reshape(R, P * N)
    labels = np.repeat(np.array([7, 2, 5])[:R, None], P * N, axis=1)
    t = np.tile(np.arange(P * N) / d.fs, (R, 1)) + 3.0
    order = np.argsort(labels[:, 0])  # realisations come out sorted by label
    cols = {"realisation": labels, "u": u[order.argsort()], "y": y[order.argsort()]}
    if with_t:
        cols["t"] = t
    if interleave:  # row i of every realisation, then row i + 1, ...
        return {k: v.T.ravel() for k, v in cols.items()}
    return {k: v.ravel() for k, v in cols.items()}


def test_csv_roundtrip_with_t_and_realisation(tmp_path):
    d = data_with_val()
    d = PeriodicData(d.u, d.y, d.fs)
    write_csv(tmp_path / "a.csv", csv_columns(d))
    d2 = load_data(tmp_path / "a.csv")  # fs = 1 / median(diff(t)), period detected
    assert_same(d, d2, fs_rel=1e-12)
    assert d2.source == "a.csv"
    d3 = load_data(tmp_path / "a.csv", period=256, fs=FS)
    assert_same(d, d3)
    with pytest.raises(ValueError, match="contradicts the time stamps t"):
        load_data(tmp_path / "a.csv", fs=2 * FS)


def test_csv_interleaved_realisations_and_fs_argument(tmp_path):
    u, y = experiment()
    d = PeriodicData(u, y, FS)
    write_csv(tmp_path / "b.csv", csv_columns(d, with_t=False, interleave=True))
    assert_same(d, load_data(tmp_path / "b.csv", fs=FS))
    with pytest.raises(ValueError, match=r"sample rate is unknown: add a column t .* pass "
                                         r"fs=\.\.\."):
        load_data(tmp_path / "b.csv")


def test_csv_detected_period_and_explicit_period(tmp_path):
    u, y = experiment(P=4, N=96)
    d = PeriodicData(u, y, FS)
    write_csv(tmp_path / "c.csv", csv_columns(d))
    d2 = load_data(tmp_path / "c.csv")
    assert (d2.n_periods, d2.n_points) == (4, 96)
    # an explicit period that is a multiple of the true one is also accepted
    d3 = load_data(tmp_path / "c.csv", period=192)
    assert (d3.n_periods, d3.n_points) == (2, 192)
    with pytest.raises(ValueError, match="not a multiple of period=100"):
        load_data(tmp_path / "c.csv", period=100)


def test_csv_role_validation_rows_and_header_variants(tmp_path):
    d = data_with_val()
    cols = csv_columns(PeriodicData(d.u, d.y, d.fs), with_t=False)
    n_val = d.u_val.size
    cols = {"realisation": np.r_[cols["realisation"], np.full(n_val, 9)],
            "u": np.r_[cols["u"], d.u_val.ravel()], "y": np.r_[cols["y"], d.y_val.ravel()],
            "role": ["est"] * cols["u"].size + ["val"] * n_val}
    write_csv(tmp_path / "d.csv", cols, header="Realization, U ,y, Role")
    d2 = load_data(tmp_path / "d.csv", fs=FS)
    assert_same(d, d2)
    # semicolon separated, comment line before the header, extra column ignored
    R, P, N = d.u.shape
    with open(tmp_path / "e.csv", "w") as fh:
        fh.write("# exported by a test\nrealisation;u;y;temperature\n")
        for r in range(R):
            for i in range(P * N):
                fh.write(f"{r};{float(d.u[r].ravel()[i])!r};{float(d.y[r].ravel()[i])!r};21.5\n")
    assert_same(PeriodicData(d.u, d.y, d.fs), load_data(tmp_path / "e.csv", fs=FS))


def test_csv_errors(tmp_path):
    u, y = experiment(P=3, N=64)
    d = PeriodicData(u, y, FS)
    cols = csv_columns(d)
    write_csv(tmp_path / "a.csv", {"u": cols["u"], "yy": cols["y"]})
    with pytest.raises(ValueError, match=r"missing column 'y'; found columns \['u', 'yy'\]"):
        load_data(tmp_path / "a.csv", fs=FS)
    bad_t = dict(cols, t=cols["t"] * (1 + 1e-3 * (np.arange(cols["t"].size) % 2)))
    write_csv(tmp_path / "b.csv", bad_t)
    with pytest.raises(ValueError, match="t is not uniformly sampled"):
        load_data(tmp_path / "b.csv")
    noise = np.random.default_rng(0).standard_normal(cols["u"].size)
    write_csv(tmp_path / "c.csv", dict(cols, u=noise))
    with pytest.raises(ValueError, match=r"no period found in u.*pass period=N"):
        load_data(tmp_path / "c.csv")
    keep = cols["realisation"] != 5
    keep[np.flatnonzero(cols["realisation"] == 2)[-1]] = False
    write_csv(tmp_path / "d.csv", {k: v[keep] for k, v in cols.items()})
    with pytest.raises(ValueError, match="records of equal length, got 2: 191, 7: 192"):
        load_data(tmp_path / "d.csv")
    write_csv(tmp_path / "e.csv", dict(cols, role=["test"] * cols["u"].size))
    with pytest.raises(ValueError, match="'role' must be 'est' or 'val'"):
        load_data(tmp_path / "e.csv")
    write_csv(tmp_path / "f.csv", dict(cols, u=["abc"] * cols["u"].size))
    with pytest.raises(ValueError, match="cannot parse the CSV data"):
        load_data(tmp_path / "f.csv")
    (tmp_path / "g.csv").write_text("u,y\n")
    with pytest.raises(ValueError, match="no data rows"):
        load_data(tmp_path / "g.csv", fs=FS)
    write_csv(tmp_path / "h.csv", dict(cols, realisation=cols["realisation"] + 0.5))
    with pytest.raises(ValueError, match="integer labels"):
        load_data(tmp_path / "h.csv")


# ------------------------------------------------------------------------------------------
# files: errors and safety
# ------------------------------------------------------------------------------------------

def test_error_missing_key(tmp_path):
    u, y = experiment()
    np.savez(tmp_path / "a.npz", u=u, Y=y, fs=FS)
    with pytest.raises(ValueError, match=r"missing key 'y'; found keys \['Y', 'fs', 'u'\]"):
        load_data(tmp_path / "a.npz")


def test_error_missing_fs(tmp_path):
    u, y = experiment()
    np.savez(tmp_path / "a.npz", u=u, y=y)
    with pytest.raises(ValueError, match="sample rate is unknown: the file has no fs"):
        load_data(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", u=u, y=y, fs="1 kHz")
    with pytest.raises(TypeError, match="fs must be a real number"):
        load_data(tmp_path / "b.npz")


def test_error_complex_and_string_data_in_file(tmp_path):
    u, y = experiment()
    np.savez(tmp_path / "a.npz", u=u, y=y + 1j, fs=FS)
    with pytest.raises(TypeError, match=r"a\.npz: y must be real, got complex"):
        load_data(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", u=u.astype(str), y=y, fs=FS)
    with pytest.raises(TypeError, match=r"b\.npz: u must be a real numeric array, got string"):
        load_data(tmp_path / "b.npz")


def test_file_data_errors_name_the_file(tmp_path):
    u, y = experiment(R=1)
    np.savez(tmp_path / "one.npz", u=u, y=y, fs=FS)
    with pytest.raises(ValueError, match=r"one\.npz: a single realisation"):
        load_data(tmp_path / "one.npz")


def test_never_unpickles(tmp_path):
    u, y = experiment()
    obj = np.empty(2, dtype=object)
    obj[:] = [y, "x"]
    np.savez(tmp_path / "obj.npz", u=u, y=obj, fs=FS)
    with pytest.raises(TypeError, match="cannot be loaded without unpickling"):
        load_data(tmp_path / "obj.npz")
    import pickle

    (tmp_path / "p.npz").write_bytes(pickle.dumps({"u": u, "y": y, "fs": FS}))
    with pytest.raises(ValueError, match=r"not a readable \.npz archive"):
        load_data(tmp_path / "p.npz")
    np.save(tmp_path / "single.npy", u)
    os.replace(tmp_path / "single.npy", tmp_path / "single.npz")
    with pytest.raises(ValueError, match=r"single \.npy array, not an \.npz archive"):
        load_data(tmp_path / "single.npz")


def test_error_unsupported_suffix(tmp_path):
    (tmp_path / "a.txt").write_text("u,y\n")
    with pytest.raises(ValueError, match=r"unsupported suffix '\.txt'; supported: \.npz, "
                                         r"\.mat, \.csv"):
        load_data(tmp_path / "a.txt")


def test_error_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.npz does not exist"):
        load_data(tmp_path / "nope.npz")
    os.symlink(tmp_path / "gone.npz", tmp_path / "dangling.npz")
    with pytest.raises(FileNotFoundError, match="dangling symbolic link"):
        load_data(tmp_path / "dangling.npz")


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_error_dev_zero():
    with pytest.raises(ValueError, match="/dev/zero is a character device, not a regular file"):
        load_data("/dev/zero")


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_error_symlink_to_dev_zero(tmp_path):
    os.symlink("/dev/zero", tmp_path / "zero.npz")
    with pytest.raises(ValueError, match=r"zero.npz \(a symbolic link to /dev/zero\) is a "
                                         r"character device, not a regular file"):
        load_data(tmp_path / "zero.npz")


def test_error_directory(tmp_path):
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(ValueError, match=r"dir\.npz is a directory, not a regular file"):
        load_data(tmp_path / "dir.npz")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_error_fifo_does_not_block(tmp_path):
    os.mkfifo(tmp_path / "pipe.csv")
    with pytest.raises(ValueError, match=r"pipe.csv is a FIFO \(named pipe\), not a regular"):
        load_data(tmp_path / "pipe.csv")


def test_error_file_over_max_bytes(tmp_path):
    d = data_with_val()
    p = save_npz(d, tmp_path / "big.npz")
    with pytest.raises(ValueError, match=r"big.npz has \d+ bytes, more than max_bytes = 10"):
        load_data(p, max_bytes=10)
    assert MAX_DATA_BYTES == 2 * 1024**3
    with pytest.raises(TypeError, match="max_bytes must be an integer"):
        load_data(p, max_bytes=1.5)


def test_error_compressed_npz_expanding_over_max_bytes(tmp_path):
    u, y = experiment()
    np.savez_compressed(tmp_path / "z.npz", u=u, y=y, fs=FS)
    size = (tmp_path / "z.npz").stat().st_size
    with pytest.raises(ValueError, match="expand to"):
        load_data(tmp_path / "z.npz", max_bytes=size + 1)
    assert load_data(tmp_path / "z.npz").n_points == 256
