"""Tests of the nonlinear distortion analysis against known answers."""

import json

import numpy as np
import pytest
from scipy import signal

from fblin_gym.analysis import (
    POWER_FLOOR,
    DistortionAnalysis,
    band_mask,
    distortion_analysis,
    linear_dynamics_deviation,
    power_db,
    state_space_frf,
    summarise,
    suppression,
)
from fblin_gym.signals import MultisineLines, multisine, odd_lines
from fblin_gym.systems import duffing, simulate, zoh

N, FS = 2000, 100.0          # f_res = 0.05 Hz
F_MAX = 15.0                 # excited band (0, 15] Hz, well below fs/6: no aliasing of u³
BAND = (0.0, F_MAX)
# A stable 2nd-order low-pass (poles at radius 0.95): its transient dies within a period.
B_LTI, A_LTI = [0.02, 0.03], [1.0, -1.6, 0.9025]


@pytest.fixture(scope="module")
def lines():
    return odd_lines(N, FS, np.random.default_rng(1), f_max=F_MAX)


def periodic_input(lines, R=3, P=3, rms=1.0, seed=2):
    one = multisine(lines, rms, np.random.default_rng(seed), n_realisations=R)  # (R, N)
    return np.repeat(one[:, None, :], P, axis=1)                                 # (R, P, N)


def lti_response(u):
    """Run the filter over all periods of each realisation (transient in period 0)."""
    R, P, n = u.shape
    return signal.lfilter(B_LTI, A_LTI, u.reshape(R, P * n), axis=-1).reshape(R, P, n)


# ---------------------------------------------------------------------- known answers
def test_lti_detection_lines_at_numerical_zero(lines):
    u = periodic_input(lines)
    a = distortion_analysis(u, lti_response(u), lines)
    s = summarise(a, BAND)
    assert s.d_odd < -250 and s.d_even < -250 and s.d_tot < -250
    # the level is a real, finite, non-trivial output level
    assert -60 < s.output_level_db < 20


def test_lti_frf_matches_freqz(lines):
    u = periodic_input(lines)
    a = distortion_analysis(u, lti_response(u), lines)
    f = a.freqs[lines.excited]
    _, G = signal.freqz(B_LTI, A_LTI, worN=f, fs=FS)
    np.testing.assert_allclose(a.frf, G, rtol=1e-10)
    assert linear_dynamics_deviation(a, G, BAND) < 1e-9
    # a target off by a factor 2 deviates by 20 log10(2) dB
    assert linear_dynamics_deviation(a, 2.0 * G, BAND) == pytest.approx(20 * np.log10(2),
                                                                        rel=1e-9)


def test_static_cubic_gives_odd_lines_only(lines):
    u = periodic_input(lines)
    s = summarise(distortion_analysis(u, u ** 3, lines), BAND)
    assert s.d_odd > -30          # clearly nonzero odd distortion
    assert s.d_even < -250        # even lines at numerical zero
    assert s.dnr_odd > 200        # no noise: periods repeat exactly


def test_static_square_gives_even_lines_only(lines):
    u = periodic_input(lines)
    # u² alone is zero at the (odd) excited lines; the linear term gives them a level
    s = summarise(distortion_analysis(u, u + u ** 2, lines), BAND)
    assert s.d_even > -30
    assert s.d_odd < -250


def test_white_noise_estimate_matches_sigma2_over_NP(lines):
    # X(q) = (1/N) Σ e(n) e^{-j2πqn/N} has E|X(q)|² = σ²/N at every bin; the variance of the
    # mean of P' periods is σ²/(N P').  Relative std of the bin-and-realisation average is
    # 1/sqrt(R (P'-1) n_bins) ≈ 0.9 % here; the tolerance is 4 %.
    R, P, sigma = 4, 5, 3e-3
    rng = np.random.default_rng(7)
    u = periodic_input(lines, R=R, P=P)
    y = sigma * rng.standard_normal((R, P, N))
    a = distortion_analysis(u, y, lines, n_transient=1)
    assert a.n_periods == P - 1 and a.n_realisations == R
    expected = sigma ** 2 / (N * (P - 1))
    inner = slice(1, N // 2)                     # DC and Nyquist bins have half the dof
    assert np.mean(a.noise_y[inner]) == pytest.approx(expected, rel=0.04)
    # pure noise: level at unexcited lines equals the noise, distortion-to-noise ≈ 0 dB
    assert np.mean(a.level_y[inner]) == pytest.approx(expected, rel=0.04)
    s = summarise(a, BAND)
    assert abs(s.dnr_tot) < 0.5
    # the periodic, noiseless input has zero noise estimate
    assert np.max(a.noise_u) < 1e-30


def test_period_stats_match_direct_dft_definition():
    # (2.18)/(2.19) written out with an explicit DFT sum, on a tiny record
    n, R, P = 16, 2, 4
    rng = np.random.default_rng(3)
    lin = MultisineLines(n, 16.0, [1, 3, 7], [5], [2, 4, 6])
    u = rng.standard_normal((R, 1, n)).repeat(P, axis=1)
    y = rng.standard_normal((R, P, n))
    a = distortion_analysis(u, y, lin, n_transient=0)
    k = np.arange(n)
    W = np.exp(-2j * np.pi * np.outer(np.arange(n // 2 + 1), k) / n) / n   # (n//2+1, n)
    Y = y @ W.T                                                            # (R, P, n//2+1)
    Ym = Y.sum(axis=1) / P
    var = (np.abs(Y - Ym[:, None]) ** 2).sum(axis=1) / (P * (P - 1))
    np.testing.assert_allclose(a.level_y, np.mean(np.abs(Ym) ** 2, axis=0), rtol=1e-12)
    np.testing.assert_allclose(a.noise_y, var.mean(axis=0), rtol=1e-12)
    U = (u @ W.T)[:, 0]
    np.testing.assert_allclose(a.frf, np.mean(Ym[:, [1, 3, 7]] / U[:, [1, 3, 7]], axis=0),
                               rtol=1e-12)


def constructed_case():
    """A 64-point, 1 Hz-resolution record whose line powers and noise are set by hand.

    Excited lines: |Y| = 1 (power 1).  Odd detection 5, 13: |Y| = 0.1 (power 1e-2).
    Even: lines 2 and 4 |Y| = 0.01 (power 1e-4), the other even lines 0.  Noise: a
    component ±w(n) alternating over the P = 2 periods, w = a Σ_q cos(2πqn/N) over all
    q = 1..31, gives σ̂²(q) = (1/(P(P-1))) Σ_p |±a/2|² = a²/4 at every line.
    """
    n = 64
    lin = MultisineLines(n, 64.0, [1, 3, 7, 9, 11, 15, 17, 19], [5, 13],
                         np.arange(2, 32, 2))
    t = np.arange(n)

    def cosines(qs, amp):
        return sum(amp * np.cos(2 * np.pi * q * t / n) for q in qs)

    base = cosines(lin.excited, 2.0) + cosines([5, 13], 0.2) + cosines([2, 4], 0.02)
    a = 2e-3
    w = cosines(range(1, 32), a)
    y = np.stack([base + w, base - w])[None]              # (R=1, P=2, n)
    u = np.stack([cosines(lin.excited, 2.0)] * 2)[None]
    return lin, u, y, a ** 2 / 4


def test_summary_against_hand_computed_values():
    lin, u, y, noise = constructed_case()
    a = distortion_analysis(u, y, lin, n_transient=0)
    s = summarise(a, (0.0, 16.0))        # lines 1..16: excited 1,3,7,9,11,15; odd 5,13;
    assert (s.n_excited, s.n_odd, s.n_even) == (6, 2, 8)     # even 2..16
    assert s.p_exc == pytest.approx(1.0, rel=1e-12)
    assert s.p_odd == pytest.approx(1e-2, rel=1e-12)
    assert s.p_even == pytest.approx(2e-4 / 8, rel=1e-10)
    assert s.p_det == pytest.approx((2e-2 + 2e-4) / 10, rel=1e-12)
    assert s.p_noise == pytest.approx(noise, rel=1e-10)
    assert s.d_odd == pytest.approx(-20.0, abs=1e-9)
    assert s.d_even == pytest.approx(10 * np.log10(2.5e-5), abs=1e-9)     # -46.02 dBc
    assert s.d_tot == pytest.approx(10 * np.log10(2.02e-3), abs=1e-9)     # -26.95 dBc
    assert s.dnr_odd == pytest.approx(10 * np.log10(1e-2 / 1e-6), abs=1e-8)    # 40 dB
    assert s.dnr_even == pytest.approx(10 * np.log10(2.5e-5 / 1e-6), abs=1e-8)
    assert s.dnr_tot == pytest.approx(10 * np.log10(2.02e-3 / 1e-6), abs=1e-8)
    assert s.output_level_db == pytest.approx(0.0, abs=1e-9)
    assert s.noise_level_db == pytest.approx(-60.0, abs=1e-8)
    # mean-of-dB convention: both odd detection lines are at 1e-2, the excited ones at 1
    assert s.d_odd_dbmean == pytest.approx(-20.0, abs=1e-9)
    assert s.dnr_odd_dbmean == pytest.approx(40.0, abs=1e-8)
    # narrower band (0, 4]: excited 1, 3; no odd detection line; even 2, 4
    s2 = summarise(a, (0.0, 4.0))
    assert s2.n_odd == 0 and s2.p_odd is None and s2.d_odd is None and s2.dnr_odd is None
    assert s2.d_even == pytest.approx(-40.0, abs=1e-9)
    assert s2.d_odd_dbmean is None and s2.dnr_odd_dbmean is None
    assert s2.d_even_dbmean == pytest.approx(-40.0, abs=1e-9)      # lines 2 and 4 at 1e-4
    assert s2.dnr_even_dbmean == pytest.approx(20.0, abs=1e-8)
    json.dumps(s2.to_dict(), allow_nan=False)


def test_json_dicts_are_finite_and_serialisable(lines):
    u = periodic_input(lines)
    a = distortion_analysis(u, u ** 2, lines)       # odd lines exactly ~0
    d = a.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert len(d["excited"]["freq"]) == lines.excited.size
    assert len(d["odd"]["level_db"]) == lines.odd_detection.size
    assert d["excited"]["freq"][0] == pytest.approx(lines.freq(lines.excited[0]))
    assert "NaN" not in text and "Infinity" not in text
    js = summarise(a, BAND).to_dict()
    json.dumps(js, allow_nan=False)
    assert js["band"] == [0.0, F_MAX]


def test_exact_zero_power_uses_floor():
    assert power_db(0.0) == pytest.approx(10 * np.log10(POWER_FLOOR))
    assert np.all(np.isfinite(power_db(np.array([0.0, 1.0]))))
    lin, u, _, _ = constructed_case()
    s = summarise(distortion_analysis(u, u, lin, n_transient=0), (0.0, 16.0))
    assert np.isfinite(s.d_odd) and np.isfinite(s.dnr_tot)


def test_suppression_sign(lines):
    u = periodic_input(lines)
    before = summarise(distortion_analysis(u, u + 0.1 * u ** 3 + 0.1 * u ** 2, lines), BAND)
    after = summarise(distortion_analysis(u, u + 1e-3 * u ** 3 + 1e-2 * u ** 2, lines), BAND)
    sup = suppression(before, after)
    assert sup["odd"] == pytest.approx(before.d_odd - after.d_odd)
    # the distortion amplitudes shrink by 100 (odd) and 10 (even): ≈ 40 dB and ≈ 20 dB
    assert 35 < sup["odd"] < 45 and 15 < sup["even"] < 25 and sup["tot"] > 0
    back = suppression(after, before)
    assert back["odd"] == pytest.approx(-sup["odd"])
    # the mean-of-dB convention: same difference of the summaries' own fields
    for k in ("odd", "even", "tot"):
        assert sup[f"{k}_dbmean"] == pytest.approx(getattr(before, f"d_{k}_dbmean")
                                                   - getattr(after, f"d_{k}_dbmean"))
        assert back[f"{k}_dbmean"] == pytest.approx(-sup[f"{k}_dbmean"])
    assert 35 < sup["odd_dbmean"] < 45 and 15 < sup["even_dbmean"] < 25
    assert suppression(before, before) == {"odd": 0.0, "even": 0.0, "tot": 0.0,
                                           "odd_dbmean": 0.0, "even_dbmean": 0.0,
                                           "tot_dbmean": 0.0}
    with pytest.raises(ValueError, match="same band"):
        suppression(before, summarise(distortion_analysis(u, u ** 3, lines), (0.0, 10.0)))


def test_band_mask_edges():
    q = np.arange(1, 10)
    # f_res = 0.025: bin 2 is at 0.05 Hz (excluded, lower edge), bin 4 at 0.1 Hz (included)
    assert q[band_mask(q, 0.025, (0.05, 0.1))].tolist() == [3, 4]
    assert q[band_mask(q, 0.1, (0.0, 0.3))].tolist() == [1, 2, 3]
    with pytest.raises(ValueError, match="f_lo < f_hi"):
        band_mask(q, 0.1, (0.3, 0.3))
    with pytest.raises(TypeError, match="band"):
        band_mask(q, 0.1, 5.0)


def test_held_outer_rate_signal_with_at_rate(lines):
    # the 100 Hz multisine held ×10 at 1 kHz through an LTI filter: same frequencies, clean
    # detection lines (holding keeps even bins empty when N is even)
    m = 10
    fast = lines.at_rate(FS * m)
    u = periodic_input(lines, R=2, P=3).repeat(m, axis=-1)
    R, P, n = u.shape
    y = signal.lfilter([0.002], [1.0, -0.998], u.reshape(R, P * n), axis=-1).reshape(R, P, n)
    a = distortion_analysis(u, y, fast)
    np.testing.assert_allclose(a.freqs[fast.excited], lines.freq(lines.excited), rtol=1e-12)
    s = summarise(a, BAND)
    assert s.d_odd < -250 and s.d_even < -250
    with pytest.raises(ValueError, match="at_rate"):
        distortion_analysis(u, y, lines)


def test_duffing_open_loop_is_distorted_and_its_linear_part_is_not():
    # thesis protocol scaled down: odd multisine at 100 Hz (T = 10 s) held at 1 kHz, 0.12 N
    rng = np.random.default_rng(0)
    slow = odd_lines(1000, 100.0, rng, f_max=50.0)
    fast = slow.at_rate(1000.0)
    n = fast.n_points
    u = np.tile(np.repeat(multisine(slow, 0.12, rng), 10), 3)
    plant = duffing()
    lin = plant.linear_part()
    # periodic steady state of the exact-ZOH linear part: x0 = (I - Ad^N)^{-1} x_N(0 → u)
    Ad, Bd = zoh(lin.A, lin.B, 1e-3)
    x = np.zeros(2)
    for k in range(n):
        x = Ad @ x + Bd * u[k]
    x0 = np.linalg.solve(np.eye(2) - np.linalg.matrix_power(Ad, n), x)
    out = {}
    for name, sys_ in (("nonlinear", plant), ("linear", lin)):
        y = simulate(sys_, u, 1e-3, x0=x0, n_sub=4)
        out[name] = distortion_analysis(u.reshape(1, 3, n), y.reshape(1, 3, n), fast)
    nl, li = summarise(out["nonlinear"], (0.0, 14.0)), summarise(out["linear"], (0.0, 14.0))
    assert nl.d_odd > -40 and nl.d_even > -80          # Figure 3.3a: clearly distorted
    assert li.d_odd < -200 and li.d_even < -200        # RK4 residual only
    # the linear part's FRF equals its ZOH discretisation (y[k] = C x(t_k))
    G = state_space_frf(Ad, Bd, lin.C, 0.0, 1e-3, out["linear"].freqs[fast.excited])
    assert linear_dynamics_deviation(out["linear"], G, (0.0, 14.0)) < 1e-6
    assert linear_dynamics_deviation(out["nonlinear"], G, (0.0, 14.0)) > 1.0


def test_state_space_frf_matches_scipy():
    A = np.array([[0.9, 0.2], [-0.3, 0.7]])
    B = np.array([1.0, 0.5])
    C = np.array([0.3, -1.0])
    D = 0.1
    f = np.linspace(0.1, 40.0, 17)
    _, H = signal.dfreqresp(signal.dlti(A, B[:, None], C[None, :], [[D]], dt=0.01),
                            w=2 * np.pi * f * 0.01)
    np.testing.assert_allclose(state_space_frf(A, B, C, D, 0.01, f), H.ravel(), rtol=1e-12)


# ---------------------------------------------------------------------- bad input
def test_bad_input_raises(lines):
    u = periodic_input(lines)
    y = u ** 3
    with pytest.raises(ValueError, match="shape"):
        distortion_analysis(u[0], y[0], lines)
    with pytest.raises(ValueError, match="same shape"):
        distortion_analysis(u, y[:, :2], lines)
    with pytest.raises(ValueError, match="n_points"):
        distortion_analysis(u[..., :-2], y[..., :-2], lines)
    with pytest.raises(ValueError, match="at least 2 periods"):
        distortion_analysis(u[:, :2], y[:, :2], lines, n_transient=1)
    with pytest.raises(ValueError, match="n_transient"):
        distortion_analysis(u, y, lines, n_transient=-1)
    bad = y.copy()
    bad[0, 1, 5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        distortion_analysis(u, bad, lines)
    with pytest.raises(TypeError, match="real"):
        distortion_analysis(u.astype(complex), y, lines)
    with pytest.raises(TypeError, match="MultisineLines"):
        distortion_analysis(u, y, lines.to_dict())
    with pytest.raises(ValueError, match="zero at excited"):
        distortion_analysis(np.zeros_like(u), y, lines)
    a = distortion_analysis(u, y, lines)
    with pytest.raises(ValueError, match="f_lo < f_hi"):
        summarise(a, (10.0, 5.0))
    with pytest.raises(ValueError, match="no excited line"):
        summarise(a, (40.0, 45.0))
    with pytest.raises(ValueError, match="G_target must have shape"):
        linear_dynamics_deviation(a, np.ones(3), BAND)
    with pytest.raises(TypeError, match="DistortionAnalysis"):
        summarise(a.to_dict(), BAND)
    with pytest.raises(ValueError, match="kind"):
        a.line_data("excitedd")
    assert isinstance(a, DistortionAnalysis)
    with pytest.raises(ValueError):
        a.level_y[0] = 1.0           # frozen, read-only arrays


# ---------------------------------------------------------------------- plots
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_distortion_writes_valid_png(tmp_path, lines):
    from matplotlib.figure import Figure

    from fblin_gym.viz import plot_distortion, plot_distortion_comparison, save_figure

    u = periodic_input(lines)
    before = distortion_analysis(u, u + 0.1 * u ** 3 + 0.05 * u ** 2, lines)
    after = distortion_analysis(u, lti_response(u), lines)
    fig = plot_distortion(before, BAND, title="open loop")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert len(ax.lines) == 4 and ax.get_xlim() == BAND
    p = save_figure(fig, tmp_path / "sub" / "single.png")
    data = p.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    out = tmp_path / "cmp.png"
    fig2 = plot_distortion_comparison(before, after, BAND, path=out)
    assert len(fig2.axes) == 2
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    # drawing into a given axes returns that axes' figure
    assert plot_distortion(after, ax=fig2.axes[1]) is fig2
    # atomic write leaves no temporary files behind
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cmp.png", "sub"]
    with pytest.raises(ValueError, match="suffix"):
        save_figure(fig, tmp_path / "x.notaformat")
