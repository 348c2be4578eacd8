"""Nonparametric nonlinear distortion analysis (thesis section 2.2.2).

An odd random-phase multisine excites the odd lines of a period of ``N`` samples, leaving
one odd line of every group unexcited (odd detection lines) and all even lines unexcited
(even detection lines).  A linear system answers only at the excited lines; power at the
odd (even) detection lines measures odd (even) nonlinear distortion.  Repeating every
realisation over ``P`` steady-state periods separates the distortion, which repeats with
the period, from the noise, which does not.

Conventions
-----------
* Time records have shape ``(R, P, N)``: realisations, periods, samples per period.
* Spectra are ``X(q) = (1/N) Σ_n x(n) e^{-j2πqn/N}`` (``np.fft.rfft(x) / N``), bins
  ``q = 0 … N//2``.  A sine of amplitude ``a`` on bin ``q`` has ``|X(q)| = a/2``.
* Powers are ``|X(q)|²`` in (signal unit)²; levels in dB are ``10 log10`` of a power,
  i.e. ``20 log10 |X|`` (dB re 1 signal unit).
* Logarithms of powers use the floor :data:`POWER_FLOOR` (1e-300, i.e. -3000 dB) so that an
  exactly zero power (a noiseless simulation, a constructed spectrum) gives a finite, very
  small dB value instead of ``-inf``.  Quantities over an *empty* line set are ``None``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..signals.multisine import MultisineLines

__all__ = [
    "DETECTION_FLOOR",
    "POWER_FLOOR",
    "DistortionAnalysis",
    "DistortionSummary",
    "band_mask",
    "detection_lines",
    "detection_test",
    "distortion_analysis",
    "linear_dynamics_deviation",
    "power_db",
    "summarise",
    "suppression",
]

POWER_FLOOR = 1e-300
"""Smallest power used inside ``10 log10`` (gives -3000 dB for an exactly zero power)."""

_LINE_SETS = ("excited", "odd", "even")


def power_db(p):
    """``10 log10(max(p, POWER_FLOOR))``: a power (or array of powers) in dB.

    Parameters
    ----------
    p : float or ndarray
        Non-negative power(s).

    Returns
    -------
    float or ndarray
        Same shape as ``p``; always finite for finite ``p``.
    """
    out = 10.0 * np.log10(np.maximum(np.asarray(p, dtype=np.float64), POWER_FLOOR))
    return float(out) if np.ndim(out) == 0 else out


def _check_band(band) -> tuple[float, float]:
    try:
        f_lo, f_hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise TypeError(f"band must be a pair (f_lo, f_hi) of floats, got {band!r}") from None
    if not (math.isfinite(f_lo) and math.isfinite(f_hi) and 0.0 <= f_lo < f_hi):
        raise ValueError(f"band must satisfy 0 <= f_lo < f_hi (finite), got {band!r}")
    return f_lo, f_hi


def band_mask(bins, f_res: float, band) -> np.ndarray:
    """Mask of the bins whose frequency ``q·f_res`` lies in the band ``(f_lo, f_hi]``.

    The comparison is made on bin indices with a relative tolerance of 1e-9 so that a
    band edge given in Hz that falls on a bin (up to rounding) excludes that bin at the
    lower edge and includes it at the upper edge.

    Parameters
    ----------
    bins : ndarray of int, shape (n,)
    f_res : float
        Frequency resolution [Hz] (> 0).
    band : tuple of float
        ``(f_lo, f_hi)`` in Hz, ``0 <= f_lo < f_hi``.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    f_lo, f_hi = _check_band(band)
    if not (math.isfinite(f_res) and f_res > 0):
        raise ValueError(f"f_res must be finite and > 0, got {f_res}")
    q = np.asarray(bins, dtype=np.float64)
    q_lo, q_hi = f_lo / f_res, f_hi / f_res
    tol = 1e-9 * max(1.0, q_hi)
    return (q > q_lo + tol) & (q <= q_hi + tol)


@dataclass(frozen=True, eq=False)
class DistortionAnalysis:
    """Result of :func:`distortion_analysis`: per-bin levels, noise and the FRF.

    Attributes
    ----------
    freqs : ndarray, shape (N//2 + 1,)
        Frequency [Hz] of every bin ``q = 0 … N//2``.
    level_y : ndarray, shape (N//2 + 1,)
        Output level ``mean_r |Ŷ_r(q)|²`` (power, output unit²).
    noise_y : ndarray, shape (N//2 + 1,)
        Output noise ``mean_r σ̂²_r(q)``: variance of the period mean (2.19), averaged
        over realisations.
    level_u : ndarray, shape (N//2 + 1,)
        Input level ``mean_r |Û_r(q)|²``.
    noise_u : ndarray, shape (N//2 + 1,)
        Input noise, as ``noise_y`` (0 for a noiseless periodic input).
    lines : MultisineLines
        Line sets at the analysis rate (``lines.n_points == N``, ``lines.fs == fs``).
    frf : ndarray of complex, shape (n_excited,)
        Closed-loop FRF ``Ĝ(q) = mean_r Ŷ_r(q)/Û_r(q)`` at ``lines.excited``.
    n_realisations : int
        R.
    n_periods : int
        Periods used per realisation (after dropping the transient ones).
    fs : float
        Sample rate [Hz].
    """

    freqs: np.ndarray
    level_y: np.ndarray
    noise_y: np.ndarray
    level_u: np.ndarray
    noise_u: np.ndarray
    lines: MultisineLines
    frf: np.ndarray
    n_realisations: int
    n_periods: int
    fs: float

    def __post_init__(self):
        for name in ("freqs", "level_y", "noise_y", "level_u", "noise_u", "frf"):
            a = np.array(getattr(self, name))
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def n_points(self) -> int:
        """Samples per period N."""
        return self.lines.n_points

    @property
    def f_res(self) -> float:
        """Frequency resolution fs/N [Hz]."""
        return self.fs / self.lines.n_points

    def line_bins(self, kind: str) -> np.ndarray:
        """Bins of a line set: ``kind`` is ``"excited"``, ``"odd"`` or ``"even"``."""
        if kind == "excited":
            return self.lines.excited
        if kind == "odd":
            return self.lines.odd_detection
        if kind == "even":
            return self.lines.even_detection
        raise ValueError(f"kind must be one of {_LINE_SETS}, got {kind!r}")

    def line_data(self, kind: str, band=None):
        """Frequencies, output levels and output noise of one line set.

        Parameters
        ----------
        kind : {"excited", "odd", "even"}
        band : tuple of float, optional
            Keep only lines in ``(f_lo, f_hi]`` [Hz].

        Returns
        -------
        bins : ndarray of int, shape (m,)
        freqs : ndarray, shape (m,)
            [Hz].
        level : ndarray, shape (m,)
            Output power ``level_y`` at those lines.
        noise : ndarray, shape (m,)
            Output noise power ``noise_y`` at those lines.
        """
        q = self.line_bins(kind)
        if band is not None:
            q = q[band_mask(q, self.f_res, band)]
        return q, self.freqs[q], self.level_y[q], self.noise_y[q]

    def to_dict(self) -> dict:
        """JSON-ready per-line description (plain lists, floats in dB, no NaN/inf).

        Returns
        -------
        dict
            ``fs``, ``n_points``, ``f_res``, ``n_realisations``, ``n_periods``; for each of
            ``"excited"``, ``"odd"``, ``"even"`` a dict with ``bins``, ``freq`` [Hz],
            ``level_db`` (output, dB re 1 unit) and ``noise_db``; ``"excited"`` also holds
            ``input_level_db`` and the FRF as ``frf_real``, ``frf_imag``.
        """
        out = {"fs": float(self.fs), "n_points": int(self.n_points), "f_res": self.f_res,
               "n_realisations": int(self.n_realisations), "n_periods": int(self.n_periods)}
        for kind in _LINE_SETS:
            q, f, lev, noi = self.line_data(kind)
            d = {"bins": q.tolist(), "freq": f.tolist(),
                 "level_db": np.atleast_1d(power_db(lev)).tolist(),
                 "noise_db": np.atleast_1d(power_db(noi)).tolist()}
            if kind == "excited":
                d["input_level_db"] = np.atleast_1d(power_db(self.level_u[q])).tolist()
                d["frf_real"] = self.frf.real.tolist()
                d["frf_imag"] = self.frf.imag.tolist()
            out[kind] = d
        return out


def _check_record(name: str, x) -> np.ndarray:
    if np.iscomplexobj(x):
        raise TypeError(f"{name} must be real, got complex dtype {np.asarray(x).dtype}")
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real array of shape (R, P, N)") from None
    if a.ndim != 3:
        raise ValueError(f"{name} must have shape (R, P, N) (realisations, periods, samples), "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return a


def _period_stats(x: np.ndarray):
    """Period mean spectrum (2.18) and variance of that mean (2.19), per realisation.

    ``x`` has shape (R, P, N); returns ``X̂`` complex (R, N//2+1) and ``σ̂²`` (R, N//2+1).
    """
    _, P, N = x.shape
    X = np.fft.rfft(x, axis=-1) / N
    Xm = X.mean(axis=1)
    d = X - Xm[:, None, :]
    var = np.sum(d.real ** 2 + d.imag ** 2, axis=1) / (P * (P - 1))
    return Xm, var


def distortion_analysis(u, y, lines: MultisineLines, n_transient: int = 1) -> DistortionAnalysis:
    """Nonparametric nonlinear distortion analysis of periodic input/output records.

    Parameters
    ----------
    u : ndarray, shape (R, P, N)
        Input records (realisations, periods, samples per period), e.g. the outer input
        ``v`` held at the analysis rate.
    y : ndarray, shape (R, P, N)
        Output records, same shape.
    lines : MultisineLines
        Line sets at the analysis rate: ``lines.n_points`` must equal ``N`` (use
        ``lines.at_rate(fs)`` for data sampled faster than the multisine definition).
    n_transient : int
        Leading periods dropped from each realisation as transient (default 1).  At
        least 2 periods must remain for the noise estimate.

    Returns
    -------
    DistortionAnalysis

    Raises
    ------
    TypeError
        If ``lines`` is not a :class:`MultisineLines` or the records are not real arrays.
    ValueError
        On shape mismatch, non-finite data, fewer than 2 periods left, or an excited line
        where some realisation's input spectrum is zero (the FRF is undefined there).

    Examples
    --------
    >>> import numpy as np
    >>> from fblin_gym.signals import odd_lines, multisine
    >>> lines = odd_lines(256, 256.0, np.random.default_rng(0), f_max=60.0)
    >>> u1 = multisine(lines, 1.0, np.random.default_rng(1), n_realisations=2)
    >>> u = np.repeat(u1[:, None, :], 3, axis=1)           # (R=2, P=3, N=256)
    >>> a = distortion_analysis(u, u**3, lines)
    >>> s = summarise(a, (0.0, 60.0))
    >>> s.d_odd > -60.0 > s.d_even
    True
    """
    if not isinstance(lines, MultisineLines):
        raise TypeError(f"lines must be a MultisineLines, got {type(lines).__name__}")
    u = _check_record("u", u)
    y = _check_record("y", y)
    if u.shape != y.shape:
        raise ValueError(f"u and y must have the same shape, got {u.shape} and {y.shape}")
    R, P, N = y.shape
    if N != lines.n_points:
        raise ValueError(f"samples per period N={N} must equal lines.n_points="
                         f"{lines.n_points}; use lines.at_rate(fs) for faster-sampled data")
    if isinstance(n_transient, bool) or int(n_transient) != n_transient or n_transient < 0:
        raise ValueError(f"n_transient must be an integer >= 0, got {n_transient!r}")
    n_transient = int(n_transient)
    if P - n_transient < 2:
        raise ValueError(f"need at least 2 periods after dropping n_transient={n_transient} "
                         f"for the noise estimate, got P={P}")
    if R < 1:
        raise ValueError("need at least one realisation (R >= 1)")
    nb = N // 2 + 1
    for kind, q in (("excited", lines.excited), ("odd_detection", lines.odd_detection),
                    ("even_detection", lines.even_detection)):
        if q.size and (q.min() < 0 or q.max() >= nb):
            raise ValueError(f"lines.{kind} has bins outside 0..{nb - 1}")
    if lines.excited.size == 0:
        raise ValueError("lines.excited is empty: nothing to analyse")

    u = u[:, n_transient:]
    y = y[:, n_transient:]
    Um, var_u = _period_stats(u)
    Ym, var_y = _period_stats(y)

    q = lines.excited
    Uq = Um[:, q]
    scale = np.max(np.abs(Uq))
    if not np.all(np.abs(Uq) > 1e-12 * scale):
        bad = q[np.any(np.abs(Uq) <= 1e-12 * scale, axis=0)]
        raise ValueError(f"the input spectrum is (numerically) zero at excited bins "
                         f"{bad[:10].tolist()}: the FRF is undefined there")
    frf = np.mean(Ym[:, q] / Uq, axis=0)

    level_y = np.mean(Ym.real ** 2 + Ym.imag ** 2, axis=0)
    level_u = np.mean(Um.real ** 2 + Um.imag ** 2, axis=0)
    noise_y = var_y.mean(axis=0)
    noise_u = var_u.mean(axis=0)
    for name, a in (("level_y", level_y), ("level_u", level_u), ("frf", frf)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} overflowed: the records are too large to square")
    freqs = np.arange(nb) * (lines.fs / N)
    return DistortionAnalysis(freqs, level_y, noise_y, level_u, noise_u, lines, frf,
                              int(R), int(P - n_transient), float(lines.fs))


@dataclass(frozen=True)
class DistortionSummary:
    """Band summary of a :class:`DistortionAnalysis` (see :func:`summarise`).

    Powers are mean ``|X(q)|²`` over the lines of a set inside the band (output unit²);
    ``d_*`` are distortion levels in dBc (relative to ``p_exc``); ``dnr_*`` are
    distortion-to-noise ratios in dB.  A field is ``None`` when its line set has no line
    in the band.

    Attributes
    ----------
    band : tuple of float
        ``(f_lo, f_hi)`` [Hz], lines in ``(f_lo, f_hi]``.
    n_excited, n_odd, n_even : int
        Number of lines of each set in the band.
    p_exc : float
        Mean output power at the excited lines.
    p_odd, p_even : float or None
        Mean output power at the odd / even detection lines.
    p_det : float
        Mean output power over all detection lines (odd ∪ even).
    p_noise : float
        Mean output noise power at the detection lines (odd ∪ even).
    p_noise_odd, p_noise_even : float or None
        Mean output noise power at the odd / even detection lines.
    p_noise_exc : float
        Mean output noise power at the excited lines.
    d_odd, d_even : float or None
        ``10 log10(p_odd / p_exc)``, ``10 log10(p_even / p_exc)`` [dBc].
    d_tot : float
        ``10 log10(p_det / p_exc)`` [dBc].
    dnr_tot, dnr_odd, dnr_even : float or None
        ``10 log10(p_det / p_noise)`` etc. [dB]; ≈ 0 dB when the detection lines hold noise
        only.
    output_level_db : float
        ``10 log10(p_exc)`` [dB re 1 output unit].
    noise_level_db : float
        ``10 log10(p_noise)`` [dB re 1 output unit].
    d_odd_dbmean, d_even_dbmean, d_tot_dbmean : float or None
        The second convention, the *mean of per-line dB levels*: the mean over the
        detection lines of ``10 log10 level(q)`` minus the mean over the excited lines of
        ``10 log10 level(q)`` [dB].  How one reads a spectrum plot such as the thesis'
        figures; unlike the power mean ``d_*`` it is not dominated by the few strongest
        (resonant) lines.
    dnr_tot_dbmean, dnr_odd_dbmean, dnr_even_dbmean : float or None
        Mean over the detection lines of ``10 log10(level(q) / noise(q))`` [dB].
    """

    band: tuple[float, float]
    n_excited: int
    n_odd: int
    n_even: int
    p_exc: float
    p_odd: float | None
    p_even: float | None
    p_det: float
    p_noise: float
    p_noise_odd: float | None
    p_noise_even: float | None
    p_noise_exc: float
    d_odd: float | None
    d_even: float | None
    d_tot: float
    dnr_tot: float
    dnr_odd: float | None
    dnr_even: float | None
    output_level_db: float
    noise_level_db: float
    d_odd_dbmean: float | None = None
    d_even_dbmean: float | None = None
    d_tot_dbmean: float | None = None
    dnr_tot_dbmean: float | None = None
    dnr_odd_dbmean: float | None = None
    dnr_even_dbmean: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (plain floats/ints, ``None`` for empty line sets, no NaN/inf)."""
        d = dataclasses.asdict(self)
        d["band"] = [float(b) for b in self.band]
        return d


def _mean_or_none(a: np.ndarray) -> float | None:
    return float(np.mean(a)) if a.size else None


def _ratio_db(num: float | None, den: float | None) -> float | None:
    if num is None or den is None:
        return None
    return power_db(num) - power_db(den)


def _db_mean(level: np.ndarray) -> float | None:
    return float(np.mean(power_db(level))) if level.size else None


def _db_diff(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _dnr_dbmean(level: np.ndarray, noise: np.ndarray) -> float | None:
    if not level.size:
        return None
    return float(np.mean(np.atleast_1d(power_db(level)) - np.atleast_1d(power_db(noise))))


def summarise(analysis: DistortionAnalysis, band) -> DistortionSummary:
    """Summarise a distortion analysis over a band ``(f_lo, f_hi]`` [Hz].

    Parameters
    ----------
    analysis : DistortionAnalysis
    band : tuple of float
        ``(f_lo, f_hi)`` with ``0 <= f_lo < f_hi``.

    Returns
    -------
    DistortionSummary

    Raises
    ------
    ValueError
        If the band holds no excited line or no detection line at all.

    Notes
    -----
    ``D_odd = 10 log10(P_odd/P_exc)`` with the powers the *mean* over the lines of each
    set; logarithms use :data:`POWER_FLOOR`.
    """
    if not isinstance(analysis, DistortionAnalysis):
        raise TypeError(f"analysis must be a DistortionAnalysis, got {type(analysis).__name__}")
    band = _check_band(band)
    _, _, lev_e, noi_e = analysis.line_data("excited", band)
    _, _, lev_o, noi_o = analysis.line_data("odd", band)
    _, _, lev_v, noi_v = analysis.line_data("even", band)
    if lev_e.size == 0:
        raise ValueError(f"band {band} contains no excited line")
    if lev_o.size + lev_v.size == 0:
        raise ValueError(f"band {band} contains no detection line")
    p_exc = float(np.mean(lev_e))
    p_odd, p_even = _mean_or_none(lev_o), _mean_or_none(lev_v)
    p_det = float(np.mean(np.concatenate([lev_o, lev_v])))
    pn_odd, pn_even = _mean_or_none(noi_o), _mean_or_none(noi_v)
    p_noise = float(np.mean(np.concatenate([noi_o, noi_v])))
    lev_d, noi_d = np.concatenate([lev_o, lev_v]), np.concatenate([noi_o, noi_v])
    exc_db = _db_mean(lev_e)
    return DistortionSummary(
        band=band, n_excited=int(lev_e.size), n_odd=int(lev_o.size), n_even=int(lev_v.size),
        p_exc=p_exc, p_odd=p_odd, p_even=p_even, p_det=p_det,
        p_noise=p_noise, p_noise_odd=pn_odd, p_noise_even=pn_even,
        p_noise_exc=float(np.mean(noi_e)),
        d_odd=_ratio_db(p_odd, p_exc), d_even=_ratio_db(p_even, p_exc),
        d_tot=_ratio_db(p_det, p_exc),
        dnr_tot=_ratio_db(p_det, p_noise), dnr_odd=_ratio_db(p_odd, pn_odd),
        dnr_even=_ratio_db(p_even, pn_even),
        output_level_db=power_db(p_exc), noise_level_db=power_db(p_noise),
        d_odd_dbmean=_db_diff(_db_mean(lev_o), exc_db),
        d_even_dbmean=_db_diff(_db_mean(lev_v), exc_db),
        d_tot_dbmean=_db_diff(_db_mean(lev_d), exc_db),
        dnr_tot_dbmean=_dnr_dbmean(lev_d, noi_d), dnr_odd_dbmean=_dnr_dbmean(lev_o, noi_o),
        dnr_even_dbmean=_dnr_dbmean(lev_v, noi_v))


def suppression(before: DistortionSummary, after: DistortionSummary) -> dict:
    """Distortion suppression ``D(before) − D(after)`` in dB (positive = less distortion).

    Parameters
    ----------
    before, after : DistortionSummary
        Summaries over the same band (e.g. open loop and agent, same seeds).

    Returns
    -------
    dict
        ``{"odd", "even", "tot"}`` in the power-mean convention and ``{"odd_dbmean",
        "even_dbmean", "tot_dbmean"}`` in the mean-of-dB convention (:class:`DistortionSummary`);
        ``None`` where a detection set is empty in the band.
    """
    for name, s in (("before", before), ("after", after)):
        if not isinstance(s, DistortionSummary):
            raise TypeError(f"{name} must be a DistortionSummary, got {type(s).__name__}")
    if not np.allclose(before.band, after.band, rtol=1e-12, atol=0.0):
        raise ValueError(f"before and after must cover the same band, got {before.band} "
                         f"and {after.band}")

    def diff(a, b):
        return None if a is None or b is None else float(a - b)

    return {"odd": diff(before.d_odd, after.d_odd), "even": diff(before.d_even, after.d_even),
            "tot": diff(before.d_tot, after.d_tot),
            "odd_dbmean": diff(before.d_odd_dbmean, after.d_odd_dbmean),
            "even_dbmean": diff(before.d_even_dbmean, after.d_even_dbmean),
            "tot_dbmean": diff(before.d_tot_dbmean, after.d_tot_dbmean)}


def linear_dynamics_deviation(analysis: DistortionAnalysis, G_target, band) -> float:
    """Largest deviation ``max |20 log10 |Ĝ/G_target||`` [dB] over the excited lines in a band.

    Parameters
    ----------
    analysis : DistortionAnalysis
    G_target : ndarray of complex, shape (n_excited,)
        Target FRF at ``analysis.lines.excited`` (all excited lines, not only the band's),
        e.g. from :func:`fblin_gym.systems.frf.state_space_frf` at
        ``analysis.freqs[analysis.lines.excited]``.
    band : tuple of float
        ``(f_lo, f_hi)`` [Hz].

    Returns
    -------
    float
        Non-negative deviation in dB.
    """
    if not isinstance(analysis, DistortionAnalysis):
        raise TypeError(f"analysis must be a DistortionAnalysis, got {type(analysis).__name__}")
    G = np.asarray(G_target, dtype=np.complex128)
    if G.shape != analysis.frf.shape:
        raise ValueError(f"G_target must have shape {analysis.frf.shape} (one value per "
                         f"excited line), got {G.shape}")
    if not np.all(np.isfinite(G)) or np.any(G == 0):
        raise ValueError("G_target must be finite and nonzero")
    m = band_mask(analysis.lines.excited, analysis.f_res, band)
    if not np.any(m):
        raise ValueError(f"band {tuple(band)} contains no excited line")
    ratio = np.abs(analysis.frf[m]) / np.abs(G[m])
    return float(np.max(np.abs(20.0 * np.log10(np.maximum(ratio, math.sqrt(POWER_FLOOR))))))


DETECTION_FLOOR = 1e-9
"""Noiseless data: detection-line power below this fraction of the mean excited-line power
counts as absent (simulation rounding and a residual transient stay far below it)."""


def detection_lines(excited, n_points: int) -> dict[str, np.ndarray]:
    """Odd and even detection lines inside the excited band of a periodic experiment.

    Parameters
    ----------
    excited : array_like of int
        Excited bins (``1 … N/2 − 1``).
    n_points : int
        Samples per period N.

    Returns
    -------
    dict
        ``odd`` and ``even``: the unexcited odd and even bins from 1 up to the highest
        excited bin (above the band, distortion products of every parity overlap).
    """
    q = np.unique(np.asarray(excited, dtype=np.int64))
    if q.size == 0 or q.min() < 1 or q.max() > n_points // 2:
        raise ValueError(f"excited must be non-empty bins in 1 … {n_points // 2}")
    band = np.setdiff1d(np.arange(1, int(q.max()) + 1), q)
    return {"odd": band[band % 2 == 1], "even": band[band % 2 == 0]}


def detection_test(y, excited, n_transient: int = 0, significance: float = 1e-4) -> dict:
    """Test for odd and even nonlinear distortion above the noise at the detection lines.

    With ``Ȳ_r(q)`` the period-mean output spectrum of realisation ``r`` and ``v_r(q)`` the
    variance of that mean over the ``P`` kept periods, the statistic over the ``L`` odd (or
    even) detection lines is ``T = Σ_{r,q} |Ȳ_r(q)|² / Σ_{r,q} v_r(q)``.  Without distortion
    (noise only, Gaussian) ``T`` follows ``F(2RL, 2RL(P−1))``; distortion is declared when
    ``T`` exceeds its ``1 − significance`` quantile (the false-alarm rate) and, for
    noiseless data, when the mean detection-line power exceeds :data:`DETECTION_FLOOR` times
    the mean excited-line power.

    Parameters
    ----------
    y : ndarray, shape (R, P, N)
        Output records.
    excited : array_like of int
        Excited bins.
    n_transient : int
        Leading periods dropped (at least 2 must remain).
    significance : float
        False-alarm probability per line set, in (0, 0.5).

    Returns
    -------
    dict
        ``odd`` and ``even``: ``n_lines``, ``level_db`` and ``noise_db`` (mean power per
        detection line of the period mean and of its noise), ``excited_db`` (mean power per
        excited line), ``statistic`` (``T``), ``threshold``, ``present`` (True / False; None
        when there are no such detection lines); and ``false_alarm_rate``.
    """
    from scipy.stats import f as f_dist

    y = _check_record("y", y)
    if isinstance(n_transient, bool) or int(n_transient) != n_transient or n_transient < 0:
        raise ValueError(f"n_transient must be an integer >= 0, got {n_transient!r}")
    if not 0 < significance < 0.5:
        raise ValueError(f"significance must be in (0, 0.5), got {significance!r}")
    y = y[:, int(n_transient):]
    R, P, N = y.shape
    if P < 2:
        raise ValueError(f"need at least 2 periods after dropping n_transient, got {P}")
    sets = detection_lines(excited, N)
    Ym, var = _period_stats(y)
    power = Ym.real ** 2 + Ym.imag ** 2
    q = np.unique(np.asarray(excited, dtype=np.int64))
    exc = float(np.mean(power[:, q]))
    out: dict = {"false_alarm_rate": float(significance)}
    for name, d in sets.items():
        L = int(d.size)
        if L == 0:
            out[name] = {"n_lines": 0, "level_db": None, "noise_db": None,
                         "excited_db": power_db(exc), "statistic": None, "threshold": None,
                         "present": None}
            continue
        S = float(np.sum(power[:, d]))
        V = float(np.sum(var[:, d]))
        thr = float(f_dist.isf(significance, 2 * R * L, 2 * R * L * (P - 1)))
        T = S / V if V > 0 else math.inf
        present = bool(T > thr and S / (R * L) > DETECTION_FLOOR * exc)
        out[name] = {"n_lines": L, "level_db": power_db(S / (R * L)),
                     "noise_db": power_db(V / (R * L)), "excited_db": power_db(exc),
                     "statistic": T if math.isfinite(T) else None, "threshold": thr,
                     "present": present}
    return out
