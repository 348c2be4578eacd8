"""Tests of the excitation signals (random-phase multisines, sines)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from fblin_gym.signals import MultisineLines, full_lines, multisine, odd_lines, sine


def spectrum(x):
    """DFT X(q) = (1/N) Σ x(n) e^{-j2πqn/N} over the last axis, bins 0..N//2."""
    return np.fft.rfft(x, axis=-1) / x.shape[-1]


@pytest.fixture
def lines():
    return odd_lines(4000, 100.0, np.random.default_rng(0), f_max=50.0)


# ---------------------------------------------------------------------- multisine
def test_rms_is_exact(lines):
    x = multisine(lines, 0.12, np.random.default_rng(1), n_realisations=5)
    assert x.shape == (5, 4000)
    np.testing.assert_allclose(np.sqrt(np.mean(x ** 2, axis=-1)), 0.12, rtol=1e-13)
    one = multisine(lines, 0.015, np.random.default_rng(1))
    assert one.shape == (4000,)
    assert np.sqrt(np.mean(one ** 2)) == pytest.approx(0.015, rel=1e-13)


def test_spectrum_only_at_excited_bins_with_flat_amplitude(lines):
    x = multisine(lines, 1.0, np.random.default_rng(2), n_realisations=3)
    X = np.abs(spectrum(x))
    mask = np.zeros(X.shape[-1], bool)
    mask[lines.excited] = True
    assert np.max(X[:, ~mask]) < 1e-12 * np.max(X)
    # flat amplitudes, and Parseval: rms² = 2 Σ |X(q)|² over the excited (non-DC) bins
    np.testing.assert_allclose(X[:, lines.excited], X[0, lines.excited[0]], rtol=1e-10)
    np.testing.assert_allclose(2 * np.sum(X[:, lines.excited] ** 2, axis=-1), 1.0, rtol=1e-12)


def test_given_amplitude_spectrum_is_kept(lines):
    amp = np.linspace(1.0, 3.0, lines.excited.size)
    x = multisine(lines, 0.5, np.random.default_rng(3), amplitudes=amp)
    X = np.abs(spectrum(x))[lines.excited]
    np.testing.assert_allclose(X / X[0], amp / amp[0], rtol=1e-10)


def test_tiled_periods_are_exactly_periodic(lines):
    # a P-period record is leakage-free: its DFT over P·N points lives on bins P·q only
    x = multisine(lines, 1.0, np.random.default_rng(4))
    P = 3
    X = np.abs(spectrum(np.tile(x, P)))
    on = np.zeros(X.size, bool)
    on[P * lines.excited] = True
    assert np.max(X[~on]) < 1e-12 * np.max(X)
    np.testing.assert_allclose(X[P * lines.excited], np.abs(spectrum(x))[lines.excited],
                               rtol=1e-10)


def test_phases_are_uniform_and_differ_between_realisations(lines):
    x = multisine(lines, 1.0, np.random.default_rng(5), n_realisations=4)
    ph = np.angle(spectrum(x)[:, lines.excited]) % (2 * np.pi)
    assert stats.kstest(ph.ravel() / (2 * np.pi), "uniform").pvalue > 1e-3
    assert not np.allclose(ph[0], ph[1])


def test_same_seed_same_signal_and_lines():
    a = odd_lines(2000, 100.0, np.random.default_rng(9), f_max=50.0)
    b = odd_lines(2000, 100.0, np.random.default_rng(9), f_max=50.0)
    c = odd_lines(2000, 100.0, np.random.default_rng(10), f_max=50.0)
    assert np.array_equal(a.odd_detection, b.odd_detection)
    assert not np.array_equal(a.odd_detection, c.odd_detection)
    xa = multisine(a, 1.0, np.random.default_rng(11), n_realisations=2)
    xb = multisine(b, 1.0, np.random.default_rng(11), n_realisations=2)
    assert np.array_equal(xa, xb)
    assert not np.array_equal(xa, multisine(a, 1.0, np.random.default_rng(12),
                                            n_realisations=2))


# ---------------------------------------------------------------------- line sets
def band_bins(N, fs, f_min, f_max):
    """Bins strictly between DC and Nyquist in (f_min, f_max]; an edge on a bin (to 1e-9
    relative) excludes it at f_min and includes it at f_max."""
    q = np.arange(1, (N + 1) // 2)
    tol = 1e-9 * max(1.0, f_max * N / fs)
    return q[(q > f_min * N / fs + tol) & (q <= f_max * N / fs + tol)]


def check_odd_line_sets(lin, f_min, f_max, n_f):
    N = lin.n_points
    band = band_bins(N, lin.fs, f_min, f_max)
    odd = band[band % 2 == 1]
    exc, det = lin.excited, lin.odd_detection
    assert np.all(exc % 2 == 1) and np.all(det % 2 == 1)
    assert np.intersect1d(exc, det).size == 0                # detection lines unexcited
    assert np.array_equal(np.union1d(exc, det), odd)         # together: all odd band lines
    # exactly one rejected per group of n_f consecutive odd lines (a lone tail line is kept)
    for start in range(0, odd.size, n_f):
        group = odd[start:start + n_f]
        assert np.isin(group, det).sum() == (1 if group.size > 1 else 0)
    assert np.array_equal(lin.even_detection, np.arange(2, (N + 1) // 2, 2))


def test_odd_lines_thesis_duffing_task(lines):
    check_odd_line_sets(lines, 0.0, 50.0, 4)
    assert lines.f_res == pytest.approx(0.025)
    # all odd lines below the 50 Hz Nyquist bin (2000): bins 1..1999, 1000 lines, 250 groups
    assert lines.excited.size + lines.odd_detection.size == 1000
    assert lines.odd_detection.size == 250


def test_band_edges_on_bins():
    # f_res = 0.025 Hz: 0.05 Hz is bin 2 (excluded as lower edge), 0.1 Hz bin 4 (included)
    lin = full_lines(4000, 100.0, f_min=0.05, f_max=0.1)
    assert lin.excited.tolist() == [3, 4]
    lin = full_lines(4000, 100.0, f_min=0.1 - 1e-14, f_max=0.3 + 1e-14)   # rounding noise
    assert lin.excited.tolist() == [5, 6, 7, 8, 9, 10, 11, 12]


def test_full_lines():
    lin = full_lines(1000, 1000.0, f_max=50.0)
    assert np.array_equal(lin.excited, np.arange(1, 51))
    assert lin.odd_detection.size == 0
    assert np.intersect1d(lin.even_detection, lin.excited).size == 0
    assert lin.even_detection[0] == 52


def test_at_rate_keeps_bins_and_frequencies(lines):
    fast = lines.at_rate(1000.0)
    assert fast.n_points == 40000 and fast.fs == 1000.0
    assert fast.f_res == pytest.approx(lines.f_res, rel=1e-15)
    assert np.array_equal(fast.excited, lines.excited)
    assert np.array_equal(fast.odd_detection, lines.odd_detection)
    np.testing.assert_array_equal(fast.freq(fast.excited), lines.freq(lines.excited))
    assert np.array_equal(fast.even_detection, np.arange(2, 20000, 2))
    # a held (ZOH) outer-rate signal has its excited content at the same bins
    x = np.repeat(multisine(lines, 1.0, np.random.default_rng(6)), 10)
    X = np.abs(spectrum(x))
    assert np.min(X[fast.excited]) > 1e-3 * np.max(X)
    assert np.max(X[fast.even_detection]) < 1e-12 * np.max(X)
    assert lines.at_rate(100.0).n_points == 4000
    with pytest.raises(ValueError, match="integer multiple"):
        lines.at_rate(150.0)
    with pytest.raises(ValueError, match="integer multiple"):
        lines.at_rate(50.0)


def test_lines_dict_roundtrip(lines):
    d = json.loads(json.dumps(lines.to_dict()))
    back = MultisineLines.from_dict(d)
    assert back.n_points == lines.n_points and back.fs == lines.fs
    for k in ("excited", "odd_detection", "even_detection"):
        assert np.array_equal(getattr(back, k), getattr(lines, k))
    with pytest.raises(ValueError):
        lines.excited[0] = 3                                   # read-only


# ---------------------------------------------------------------------- sine
def test_sine_amplitude_frequency_phase():
    fs, n, f, a = 1000.0, 2000, 2.0, 0.5          # 4 whole periods
    x = sine(a, f, fs, n, phase=0.3)
    assert x.shape == (n,)
    X = spectrum(x)
    q = int(f * n / fs)
    assert np.argmax(np.abs(X)) == q
    assert abs(X[q]) == pytest.approx(a / 2, rel=1e-12)
    assert np.angle(X[q]) == pytest.approx(0.3 - np.pi / 2, abs=1e-12)   # sin = cos(· − π/2)
    assert np.max(np.abs(np.delete(X, q))) < 1e-12
    np.testing.assert_allclose(x, a * np.sin(2 * np.pi * f * np.arange(n) / fs + 0.3),
                               rtol=0, atol=1e-15)


# ---------------------------------------------------------------------- bad input
def test_bad_inputs_raise(lines):
    rng = np.random.default_rng(0)
    with pytest.raises(TypeError, match="rng"):
        odd_lines(4000, 100.0, 42)
    with pytest.raises(TypeError, match="rng"):
        multisine(lines, 1.0, np.random.RandomState(0))
    with pytest.raises(ValueError, match="rms"):
        multisine(lines, 0.0, rng)
    with pytest.raises(ValueError, match="rms"):
        multisine(lines, np.nan, rng)
    with pytest.raises(ValueError, match="n_realisations"):
        multisine(lines, 1.0, rng, n_realisations=0)
    with pytest.raises(ValueError, match="amplitudes"):
        multisine(lines, 1.0, rng, amplitudes=np.ones(3))
    with pytest.raises(ValueError, match="n_f"):
        odd_lines(4000, 100.0, rng, n_f=1)
    with pytest.raises(ValueError, match="n_points"):
        odd_lines(3, 100.0, rng)
    with pytest.raises(ValueError, match="fs"):
        odd_lines(4000, -1.0, rng)
    with pytest.raises(ValueError, match="f_min"):
        odd_lines(4000, 100.0, rng, f_min=20.0, f_max=10.0)
    with pytest.raises(ValueError, match="no DFT line"):
        full_lines(100, 100.0, f_min=10.2, f_max=10.5)
    with pytest.raises(ValueError, match="frequency"):
        sine(1.0, 60.0, 100.0, 10)
    with pytest.raises(ValueError, match="frequency"):
        sine(1.0, 0.0, 100.0, 10)
    with pytest.raises(ValueError, match="amplitude"):
        sine(np.inf, 1.0, 100.0, 10)
    with pytest.raises(ValueError, match="n_samples"):
        sine(1.0, 1.0, 100.0, -5)
    with pytest.raises(ValueError, match="excited"):
        multisine(MultisineLines(64, 64.0, [], [], [2, 4]), 1.0, rng)
    with pytest.raises(ValueError, match="excited"):
        multisine(MultisineLines(64, 64.0, [1, 32], [], []), 1.0, rng)   # Nyquist bin


# ---------------------------------------------------------------------- properties
@settings(max_examples=60, deadline=None)
@given(N=st.integers(8, 3000), fs=st.floats(1.0, 1e4), hi=st.floats(0.05, 1.0),
       lo=st.floats(0.0, 0.9), n_f=st.integers(2, 6), rms=st.floats(1e-6, 1e3),
       seed=st.integers(0, 2 ** 32 - 1))
def test_property_rms_and_line_sets(N, fs, hi, lo, n_f, rms, seed):
    f_max = hi * fs / 2
    f_min = lo * f_max
    rng = np.random.default_rng(seed)
    try:
        lin = odd_lines(N, fs, rng, f_max=f_max, f_min=f_min, n_f=n_f)
    except ValueError as e:          # band without any (odd) DFT line: must say so
        assert "line" in str(e)
        assert np.sum(band_bins(N, fs, f_min, f_max) % 2 == 1) == 0
        return
    check_odd_line_sets(lin, f_min, f_max, n_f)
    if lin.excited.size == 0:
        return
    x = multisine(lin, rms, rng, n_realisations=2)
    np.testing.assert_allclose(np.sqrt(np.mean(x ** 2, axis=-1)), rms, rtol=1e-12)
    X = np.abs(spectrum(x))
    off = np.ones(X.shape[-1], bool)
    off[lin.excited] = False
    assert np.max(X[:, off]) <= 1e-12 * np.max(X)
