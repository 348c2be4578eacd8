"""Measured periodic identification data: loading, checking and steady-state detection.

An experiment holds ``R`` realisations of ``P`` periods of ``N`` samples, axis convention
``(R, P, N)``: the input ``u`` is a periodic random-phase multisine (noiseless, identical in
every period of a realisation), the output ``y`` is measured (noisy).  Spectra of one period
are ``X(q) = rfft(x) / N``.

* :class:`PeriodicData` holds a validated, read-only experiment (plus optional validation
  data) and is what :func:`load_data` returns;
* :func:`check_experiment`, :func:`check_periodic` validate arrays;
* :func:`excited_bins` finds the excited DFT lines of the input;
* :func:`steady_state` decides from the output alone how many leading periods are transient;
* :func:`load_data` reads ``.npz``, ``.mat`` and ``.csv`` files, :func:`save_npz` writes
  ``.npz``.

File formats
------------
``.npz`` (``numpy.savez``; loaded with ``allow_pickle=False``) and ``.mat`` (MATLAB v4–v7,
loaded with :func:`scipy.io.loadmat`; v7.3/HDF5 is not supported) hold the variables

* ``u``, ``y``: shape ``(R, P, N)``;
* ``fs``: the sample rate [Hz], a scalar (MATLAB: a 1×1 array);
* ``u_val``, ``y_val`` (optional, both or neither): validation data of one realisation,
  shape ``(P_v, N_v)`` or ``(1, P_v, N_v)``.

Other variables are ignored.  ``.csv`` files have a header row naming the columns (comma,
semicolon or tab separated; lines starting with ``#`` before the header are skipped):

* ``u``, ``y`` (required): one sample per row;
* ``realisation`` (or ``realization``, optional): integer labels; the rows of one
  realisation are in time order, realisations may be contiguous or interleaved and are
  ordered by label;
* ``t`` (optional): time stamps [s]; they give ``fs = 1 / median(diff(t))`` and must be
  uniform to 1e-6 relative within every realisation;
* ``role`` (optional): ``est`` or ``val``; the ``val`` rows (one realisation) are the
  validation data.

Other columns are ignored.  The period length ``N`` of a CSV record is the ``period``
argument of :func:`load_data` or, if omitted, the smallest ``N >= 8`` dividing the record
length for which the input of every realisation repeats (to 1e-6 of its RMS) with at least
two periods.  The validation record is split the same way (one period if it does not repeat).

Safety
------
:func:`load_data` never unpickles, and before reading anything it refuses paths whose
(symbolic-link-resolved) target is not a regular file (devices such as ``/dev/zero``, FIFOs,
directories, sockets) and files larger than ``max_bytes`` (default :data:`MAX_DATA_BYTES`).
The file is opened without blocking and checked again on the open descriptor, so it cannot be
swapped between the check and the read.  The uncompressed sizes declared by an ``.npz``
archive and the array sizes declared by a ``.mat`` file are held to the same cap, so a small
compressed file cannot expand into a huge array.
"""

from __future__ import annotations

import io
import math
import numbers
import os
import stat
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._atomic import atomic_output

__all__ = [
    "MAX_DATA_BYTES",
    "PeriodicData",
    "check_experiment",
    "check_periodic",
    "excited_bins",
    "load_data",
    "save_npz",
    "steady_state",
]

MAX_DATA_BYTES = 2 * 1024**3
"""Default cap [bytes] on the size of a data file read by :func:`load_data`."""

SUFFIXES = (".npz", ".mat", ".csv")

_SHAPE_HINT = "(R, P, N) = realisations, periods, samples per period"
_NOISELESS_RTOL = 1e-10  # noise variance below this times mean(y²): treated as noiseless
_CSV_PERIOD_RTOL = 1e-6  # periodicity tolerance of the CSV period detection
_T_RTOL = 1e-6  # uniformity tolerance of CSV time stamps
_MAT_NUMERIC = {"double", "single", "int8", "uint8", "int16", "uint16", "int32", "uint32",
                "int64", "uint64"}


# --------------------------------------------------------------------------------------------
# array checks
# --------------------------------------------------------------------------------------------

def _real_array(x, name: str) -> np.ndarray:
    """``x`` as a float64 array; TypeError for strings, complex, object, bool and records."""
    if isinstance(x, str | bytes):
        raise TypeError(f"{name} must be a real numeric array, got a {type(x).__name__}")
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise TypeError(f"{name} must be a real numeric array ({exc})") from exc
    kind = a.dtype.kind
    if kind in "US":
        raise TypeError(f"{name} must be a real numeric array, got string data "
                        f"(dtype {a.dtype})")
    if kind == "c":
        raise TypeError(f"{name} must be real, got complex data (dtype {a.dtype}); "
                        "pass the real-valued time signal")
    if kind not in "iuf":
        raise TypeError(f"{name} must be a real numeric array (integer or float dtype), "
                        f"got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


MAX_SAMPLE = 1e30
"""Largest magnitude of a data sample: its powers in a model basis stay finite in float64."""
FS_RANGE = (1e-6, 1e12)
"""Accepted sample rates [Hz]: a model's sample time ``1/fs`` within [1e-12, 1e6] s."""


def _check_finite(a: np.ndarray, name: str, where: str = "") -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{where}{name} has {int(bad.sum())} non-finite entries (NaN or inf), "
                         f"the first at index {first}; all samples must be finite")
    big = np.max(np.abs(a)) if a.size else 0.0
    if big > MAX_SAMPLE:
        raise ValueError(f"{where}{name} has an entry of magnitude {big:.3g} > {MAX_SAMPLE:g} "
                         "(its powers in a model basis overflow float64); express the data "
                         "in other units")


def _check_fs(fs, name: str = "fs") -> float:
    if isinstance(fs, bool | np.bool_):
        raise TypeError(f"{name} must be a number (sample rate in Hz), got a bool")
    if isinstance(fs, np.ndarray) and fs.ndim == 0:
        fs = fs[()]
    if isinstance(fs, numbers.Complex) and not isinstance(fs, numbers.Real):
        raise TypeError(f"{name} must be a real number (sample rate in Hz), got complex {fs!r}")
    if not isinstance(fs, numbers.Real):
        raise TypeError(f"{name} must be a real number (sample rate in Hz), "
                        f"got {type(fs).__name__}")
    fs = float(fs)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"{name} must be a finite number > 0 (sample rate in Hz), got {fs}")
    lo, hi = FS_RANGE
    if not lo <= fs <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}] Hz (a model's sample time 1/fs "
                         f"must lie in [1e-12, 1e6] s), got {fs:g}")
    return fs


def check_experiment(u, y, fs, name: str = "data") -> tuple[np.ndarray, np.ndarray, float]:
    """Validate an identification experiment and return it as float64 arrays.

    Parameters
    ----------
    u : array_like, shape (R, P, N)
        Periodic input: ``R`` realisations of ``P`` periods of ``N`` samples.
    y : array_like, shape (R, P, N)
        Measured output.
    fs : float
        Sample rate [Hz].
    name : str
        Name of the data set, prefixed to error messages (e.g. the file name).

    Returns
    -------
    u, y : ndarray of float64, shape (R, P, N)
        Not copied if already float64.
    fs : float

    Raises
    ------
    TypeError
        ``u`` or ``y`` is not a real numeric array (strings, complex, object dtype), or ``fs``
        is not a real number (bools are refused).
    ValueError
        ``u`` and ``y`` are not 3-D of equal shape, contain NaN or inf, have ``R < 2``,
        ``P < 2`` or ``N < 8``; ``fs`` is not finite and > 0; ``u`` is identically zero or
        ``y`` is constant.
    """
    pre = f"{name}: " if name else ""
    u = _real_array(u, f"{pre}u")
    y = _real_array(y, f"{pre}y")
    if u.ndim != 3 or y.shape != u.shape:
        raise ValueError(f"{pre}u and y must be 3-D arrays of equal shape {_SHAPE_HINT}; "
                         f"got u {u.shape} and y {y.shape}")
    if u.size == 0:
        raise ValueError(f"{pre}u and y are empty (shape {u.shape}, {_SHAPE_HINT})")
    _check_finite(u, "u", pre)
    _check_finite(y, "y", pre)
    R, P, N = u.shape
    if R < 2:
        raise ValueError(f"{pre}a single realisation: the BLA needs R >= 2 realisations to "
                         f"separate nonlinear distortion from the FRF (u and y have shape "
                         f"{u.shape}, {_SHAPE_HINT})")
    if P < 2:
        raise ValueError(f"{pre}a single period (P = 1): at least P >= 2 periods are needed for "
                         f"a noise estimate from the period-to-period variation (shape "
                         f"{u.shape}, {_SHAPE_HINT})")
    if N < 8:
        raise ValueError(f"{pre}N = {N} samples per period is too few, need N >= 8 (shape "
                         f"{u.shape}, {_SHAPE_HINT})")
    fs = _check_fs(fs, f"{pre}fs")
    if not np.any(u):
        raise ValueError(f"{pre}u is identically zero; the input must excite the system "
                         "(a periodic multisine)")
    if np.ptp(y) == 0:
        raise ValueError(f"{pre}y is constant (every sample equals {y.flat[0]!r}); a measured "
                         "output must vary with the input")
    return u, y, fs


def _period_deviation(u: np.ndarray) -> np.ndarray:
    """max_n |u[r, p, n] − u[r, 0, n]| / RMS(u), shape (R, P); zeros if u is all zero."""
    rms = math.sqrt(float(np.mean(u * u)))
    dev = np.max(np.abs(u - u[:, :1]), axis=-1)
    return dev / rms if rms > 0 else np.zeros_like(dev)


def check_periodic(u, rtol: float = 1e-6) -> None:
    """Check that each realisation's input repeats over its periods.

    Parameters
    ----------
    u : array_like, shape (R, P, N)
        Input, ``R`` realisations of ``P`` periods of ``N`` samples.
    rtol : float
        Tolerance on ``max_n |u[r, p, n] − u[r, 0, n]|`` relative to the RMS of ``u`` (over
        all samples), >= 0.

    Raises
    ------
    ValueError
        ``u`` is not 3-D or not finite, or some period differs from period 0 of its
        realisation by more than the tolerance.
    """
    u = _real_array(u, "u")
    if u.ndim != 3:
        raise ValueError(f"u must have shape {_SHAPE_HINT}, got {u.shape}")
    _check_finite(u, "u")
    if isinstance(rtol, bool) or not isinstance(rtol, numbers.Real) or not (
            math.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"rtol must be a finite number >= 0, got {rtol!r}")
    if u.size == 0:
        return
    rel = _period_deviation(u)
    if rel.max() > rtol:
        r, p = (int(i) for i in np.unravel_index(np.argmax(rel), rel.shape))
        n_bad = int(np.count_nonzero(rel > rtol))
        raise ValueError(f"u is not periodic: period {p} of realisation {r} differs from period "
                         f"0 by {100 * rel[r, p]:.3g} % of the input RMS; identification needs "
                         "a periodic (multisine) input repeated over P periods (tolerance "
                         f"{100 * rtol:.3g} %; {n_bad} period(s) exceed it)")


def excited_bins(u, rel_floor: float = 1e-8) -> np.ndarray:
    """Excited DFT lines of a periodic input.

    The power ``mean_r |U_r(q)|²`` of period 0 (``U_r = rfft(u[r, 0]) / N``) is compared with
    ``rel_floor`` times its maximum over the candidate lines ``1 … ceil(N/2) − 1``.  DC
    (bin 0) and, for even ``N``, the Nyquist bin ``N/2`` are never listed: the BLA is not
    defined there (see :func:`fblin_gym.ident.bla`).

    Parameters
    ----------
    u : array_like, shape (R, P, N), (R, N) or (N,)
        Input experiment, or one period per realisation, or one period.
    rel_floor : float
        Relative power floor, in (0, 1).  The default 1e-8 (−80 dB) separates a multisine's
        lines from rounding noise (~1e-30) with a wide margin on both sides.

    Returns
    -------
    ndarray of int64
        Sorted excited bins.

    Raises
    ------
    ValueError
        Bad shape, non-finite samples, bad ``rel_floor``, or no power outside DC.
    """
    u = _real_array(u, "u")
    if isinstance(rel_floor, bool) or not isinstance(rel_floor, numbers.Real) or not (
            0 < rel_floor < 1):
        raise ValueError(f"rel_floor must be a number in (0, 1), got {rel_floor!r}")
    if u.ndim == 3:
        period = u[:, 0]
    elif u.ndim == 2:
        period = u
    elif u.ndim == 1:
        period = u[None]
    else:
        raise ValueError(f"u must have shape {_SHAPE_HINT}, (R, N) or (N,), got {u.shape}")
    _check_finite(period, "u")
    N = period.shape[-1]
    if N < 3 or period.shape[0] == 0:
        raise ValueError(f"u must have at least 3 samples per period and one realisation, got "
                         f"shape {u.shape}")
    power = np.mean(np.abs(np.fft.rfft(period, axis=-1) / N) ** 2, axis=0)
    cand = np.arange(1, (N + 1) // 2)
    p = power[cand]
    pmax = float(p.max())
    if pmax == 0:
        raise ValueError("u has no power outside DC (and Nyquist): no excited line; "
                         "excited_bins needs a multisine input")
    return cand[p > rel_floor * pmax].astype(np.int64)


# --------------------------------------------------------------------------------------------
# steady state
# --------------------------------------------------------------------------------------------

def steady_state(y, significance: float = 1e-4) -> dict:
    """Number of leading transient periods of a periodic experiment, from the output alone.

    Method.  Once steady, consecutive periods differ only by noise, so the noise variance
    per sample is estimated from the last two periods,
    ``σ² = mean((y[:, P−1] − y[:, P−2])²) / 2`` (pooled over realisations and samples,
    ``M = R·N`` values).  Period ``p`` is compared with the last period through the ratio

    ``ρ_p = mean((y[:, p] − y[:, P−1])²) / (2σ²)``  (reported as ``10·log10 ρ_p`` dB),

    which is 1 up to estimation error when period ``p`` is steady and exceeds 1 by
    ``mean(transient_p²) / (2σ²)`` otherwise.  For steady Gaussian noise, numerator and
    denominator are mean squares of ``M`` samples that share the last period (correlation
    1/2 between the differences), so ``log ρ_p`` has standard deviation ``sqrt(3c/M)``, where
    ``c = Σ_k ρ_e(k)²`` (sum over all lags of the squared noise autocorrelation) is 1 for
    white noise and is estimated from the averaged periodogram of the reference difference,
    ``c = N Σ_q Ī(q)² / ((1 + 1/R) (Σ_q Ī(q))²)``, bias-corrected and clipped to >= 1.  The
    threshold is the one-sided normal quantile ``k = Φ⁻¹(1 − significance)`` (default
    1e-4: k = 3.72):

    ``ρ_p <= exp(k · sqrt(3c / M))``, capped at 2 (3 dB).

    The cap: if the reference difference itself is dominated by a geometrically decaying
    transient (factor ``a < 1`` per period), ``ρ_{P−3} = (1 + 1/a)² >= 4`` (6 dB), which must
    not pass however coloured the "noise" appears; the price is more false detections for
    strongly coloured noise with few samples.  ``n_transient`` is the smallest ``p`` for
    which periods ``p … P−3`` all pass (for a decaying transient, the first period that
    passes).

    Noiseless data (``σ² <= 1e-10·mean(y²)``, e.g. simulations, where ``σ²`` may be exactly
    0) use ``σ² = 1e-10·mean(y²)`` instead: a transient below 1e-5 of the RMS of ``y`` is
    then steady.

    False alarms.  Each tested period is called transient with probability ``significance``
    when it is in fact steady (the stated false-alarm rate; over the ``P − 2`` tested
    periods at most ``(P − 2)·significance``).

    Decay.  When period ``P − 3`` fails, the transient's energy decay per period is bounded
    from the last two tested periods (``_transient_decay``: an upper confidence bound at the
    same ``k``).  If the bound proves period ``P − 2`` steady, ``n_transient = P − 2`` is
    returned (``verified_by = "extrapolation"``, two steady periods left).  This makes the
    verdict depend on the transient's decay, which is a property of the plant and the
    period length, rather than on where one random-phase realisation's transient happens to
    fall against the threshold.  Otherwise the error says how many more periods would
    settle the question.

    Limitations.  The last two periods are the reference and are assumed steady; this is
    verified through the earlier periods (the test, or the decay bound), so ``P >= 3``, and
    without a decay bound ``n_transient <= P − 3``; otherwise an error is raised rather than
    a steady state claimed that cannot be verified.  A transient
    whose change over the last periods is below the noise (very slow decay, large noise) is
    not detectable from the data.

    Parameters
    ----------
    y : array_like, shape (R, P, N)
        Measured output, ``P >= 3``.
    significance : float
        False-alarm probability per tested period, in (0, 0.5).

    Returns
    -------
    dict
        ``n_transient`` (int), ``ratios_db`` (list of ``P − 1`` floats, periods
        ``0 … P−2``; the entry of period ``P−2`` is 0 dB by construction unless noiseless,
        values are clipped at −300 dB), ``noise_var`` (the estimated ``σ²``, float),
        ``threshold_db`` (float), ``noiseless`` (bool), ``correlation_factor`` (``c``),
        ``false_alarm_rate`` (``significance``), ``decay_per_period`` (upper bound of the
        transient's energy ratio between consecutive periods, None when period ``P − 3``
        passes), ``verified_by`` ("test" or "extrapolation"), ``extra_periods`` (0).

    Raises
    ------
    ValueError
        Bad ``y`` or ``significance``, ``P < 3``, or no verified steady state.
    """
    from scipy.stats import norm

    y = _real_array(y, "y")
    if y.ndim != 3 or y.size == 0:
        raise ValueError(f"y must be a non-empty array of shape {_SHAPE_HINT}, got {y.shape}")
    _check_finite(y, "y")
    if isinstance(significance, bool) or not isinstance(significance, numbers.Real) or not (
            0 < significance < 0.5):
        raise ValueError(f"significance must be a number in (0, 0.5), got {significance!r}")
    R, P, N = y.shape
    if P < 3:
        raise ValueError(f"steady_state needs P >= 3 periods, got P = {P} (shape {y.shape}): the "
                         "last two periods are the noise reference and could themselves be "
                         "transient, so at least one earlier period is needed to verify steady "
                         "state")
    L = P - 1
    M = R * N
    d = y[:, L] - y[:, L - 1]
    sigma2 = float(np.mean(d * d)) / 2
    floor = _NOISELESS_RTOL * float(np.mean(y * y))
    noiseless = sigma2 <= floor
    if noiseless:
        s2 = floor
        c = 1.0
    else:
        s2 = sigma2
        Ibar = np.mean(np.abs(np.fft.fft(d, axis=-1)) ** 2, axis=0)
        c = max(1.0, N * float(np.sum(Ibar * Ibar)) / ((1 + 1 / R) * float(np.sum(Ibar)) ** 2))
    k = float(norm.isf(significance))
    log_thr = min(k * math.sqrt(3 * c / M), math.log(2.0))
    thr = math.exp(log_thr)
    ratios = np.mean((y[:, :L] - y[:, L:]) ** 2, axis=(0, 2)) / (2 * s2) if s2 > 0 else (
        np.zeros(L))  # s2 == 0 only for y == 0, which passes trivially
    ratios_db = 10 * np.log10(np.maximum(ratios, 1e-30))
    thr_db = 10 * math.log10(thr)
    passed = ratios[:L - 1] <= thr  # testable periods 0 … P−3
    se = math.sqrt(3 * c / M)
    decay, extra = _transient_decay(ratios[:L - 1], thr, k, se)
    out = {"ratios_db": [float(v) for v in ratios_db], "noise_var": sigma2,
           "threshold_db": thr_db, "noiseless": bool(noiseless), "correlation_factor": float(c),
           "false_alarm_rate": float(significance), "decay_per_period": decay,
           "verified_by": "test", "extra_periods": 0}
    if not passed[-1]:
        p = L - 2
        if extra == 0:  # the decay proves period P−2 steady: only two steady periods left
            return {"n_transient": L - 1, **out, "verified_by": "extrapolation"}
        more = (f"about {extra} more period(s) would settle it (transient decaying by "
                f"{10 * math.log10(decay):.1f} dB per period, upper bound)" if extra > 0 else
                "the decay per period cannot be estimated from these periods")
        raise ValueError(f"y never reaches steady state: period-to-period change "
                         f"{ratios_db[p]:.1f} dB above the noise in period {p} (compared with "
                         f"the last period {L}; threshold {thr_db:.2f} dB; at least 3 steady "
                         f"periods are needed to verify steady state, P = {P}); {more}; "
                         "measure more periods or wait for the transient to decay")
    failed = np.flatnonzero(~passed)
    n_transient = int(failed[-1] + 1) if failed.size else 0
    return {"n_transient": n_transient, **out}


def _transient_decay(ratios, thr, k, se):
    """Upper bound of the transient's energy decay per period, and the periods still needed.

    ``x_p = ρ_p − 1`` is the transient energy of period ``p`` in units of ``2σ²`` (standard
    error about ``se·sqrt(1 + 2 x_p)``).  From the last two testable periods the decay per
    period is bounded above at the test's confidence ``k``,
    ``g = (x_b + k SE_b) / (x_a − k SE_a)``; the transient of period ``P − 2`` is then at
    most ``x_b g``.  Returns ``(g, extra)``: ``extra`` is 0 when ``x_b g`` is below the
    threshold (period ``P − 2`` proven steady), the number of further periods after which
    the bound falls below it, or −1 when no decay can be shown (``g >= 1``).
    """
    thr_x = thr - 1.0
    x = np.asarray(ratios, dtype=np.float64) - 1.0
    if x[-1] <= thr_x:
        return None, 0
    if x.size < 2:  # one tested period: no decay can be shown
        return None, -1
    xa, xb = float(x[-2]), float(x[-1])
    den = xa - k * se * math.sqrt(1 + 2 * max(xa, 0.0))
    if den <= 0:
        return None, -1
    g = (xb + k * se * math.sqrt(1 + 2 * xb)) / den
    if not g < 1:
        return float(g), -1
    m = max(0, math.ceil(math.log(thr_x / xb) / math.log(g)) - 1)
    return float(g), int(m)


# --------------------------------------------------------------------------------------------
# the data class
# --------------------------------------------------------------------------------------------

def _ro_copy(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _validation(u_val, y_val, pre: str):
    if u_val is None and y_val is None:
        return None, None
    if u_val is None or y_val is None:
        raise ValueError(f"{pre}u_val and y_val must be given together (validation data), got "
                         f"only {'u_val' if y_val is None else 'y_val'}")
    out = []
    for name, a in (("u_val", u_val), ("y_val", y_val)):
        a = _real_array(a, f"{pre}{name}")
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 2 or a.size == 0:
            raise ValueError(f"{pre}{name} must have shape (P_v, N_v) or (1, P_v, N_v) (one "
                             f"realisation of P_v periods of N_v samples), got {a.shape}")
        _check_finite(a, name, pre)
        out.append(a)
    if out[0].shape != out[1].shape:
        raise ValueError(f"{pre}u_val and y_val must have equal shapes (P_v, N_v), got "
                         f"{out[0].shape} and {out[1].shape}")
    return out[0], out[1]


@dataclass(frozen=True, eq=False)
class PeriodicData:
    """A validated periodic identification experiment (read-only arrays).

    Construction checks ``u``, ``y``, ``fs`` with :func:`check_experiment` and the
    periodicity of ``u`` with :func:`check_periodic` (``rtol=1e-6``); the arrays are copied
    and made read-only.

    Attributes
    ----------
    u : ndarray, shape (R, P, N)
        Periodic input, float64.
    y : ndarray, shape (R, P, N)
        Measured output, float64.
    fs : float
        Sample rate [Hz].
    u_val, y_val : ndarray, shape (P_v, N_v), or None
        Validation data (one realisation); ``(1, P_v, N_v)`` is accepted and squeezed.
    source : str
        File name the data came from, or ``"arrays"``.
    """

    u: np.ndarray
    y: np.ndarray
    fs: float
    u_val: np.ndarray | None = None
    y_val: np.ndarray | None = None
    source: str = "arrays"

    def __post_init__(self):
        if not isinstance(self.source, str):
            raise TypeError(f"source must be a str, got {type(self.source).__name__}")
        name = "data" if self.source == "arrays" else self.source
        u, y, fs = check_experiment(self.u, self.y, self.fs, name=name)
        try:
            check_periodic(u)
        except ValueError as exc:
            raise ValueError(f"{name}: {exc}") from None
        u_val, y_val = _validation(self.u_val, self.y_val, f"{name}: ")
        object.__setattr__(self, "u", _ro_copy(u))
        object.__setattr__(self, "y", _ro_copy(y))
        object.__setattr__(self, "fs", fs)
        object.__setattr__(self, "u_val", None if u_val is None else _ro_copy(u_val))
        object.__setattr__(self, "y_val", None if y_val is None else _ro_copy(y_val))

    @property
    def n_realisations(self) -> int:
        """Number of realisations R."""
        return self.u.shape[0]

    @property
    def n_periods(self) -> int:
        """Number of periods P per realisation."""
        return self.u.shape[1]

    @property
    def n_points(self) -> int:
        """Samples per period N."""
        return self.u.shape[2]

    def __repr__(self) -> str:
        val = None if self.u_val is None else self.u_val.shape
        return (f"PeriodicData(R={self.n_realisations}, P={self.n_periods}, N={self.n_points}, "
                f"fs={self.fs!r}, validation={val}, source={self.source!r})")


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------

def _file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


def _check_max_bytes(max_bytes) -> int:
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, numbers.Integral):
        raise TypeError(f"max_bytes must be an integer number of bytes, got {max_bytes!r}")
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
    return int(max_bytes)


def _check_regular(path: Path, st: os.stat_result, max_bytes: int) -> None:
    if not stat.S_ISREG(st.st_mode):
        via = ""
        if path.is_symlink():
            via = f" (a symbolic link to {os.path.realpath(path)})"
        raise ValueError(f"data file {path}{via} is {_file_kind(st.st_mode)}, not a regular "
                         "file; load_data reads regular files only")
    if st.st_size > max_bytes:
        raise ValueError(f"data file {path} has {st.st_size} bytes, more than max_bytes = "
                         f"{max_bytes}; pass a larger max_bytes to load it")


def _open_checked(path: Path, max_bytes: int):
    """Open ``path`` for binary reading after checking it is a regular file <= max_bytes."""
    try:
        st = os.stat(path)  # follows symbolic links: the target is checked
    except FileNotFoundError:
        dangling = " (a dangling symbolic link)" if path.is_symlink() else ""
        raise FileNotFoundError(f"data file {path} does not exist{dangling}") from None
    except OSError as exc:
        raise ValueError(f"cannot access data file {path}: {exc.strerror or exc}") from None
    _check_regular(path, st, max_bytes)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise FileNotFoundError(f"data file {path} does not exist") from None
    except OSError as exc:
        raise ValueError(f"cannot open data file {path}: {exc.strerror or exc}") from None
    try:
        fst = os.fstat(fd)
        _check_regular(path, fst, max_bytes)
        if (fst.st_dev, fst.st_ino) != (st.st_dev, st.st_ino):
            raise ValueError(f"data file {path} was replaced while being opened")
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def _scalar_fs(value, where: str) -> float:
    a = np.asarray(value)
    if a.dtype.kind in "US" or a.dtype.kind == "O":
        raise TypeError(f"{where}: fs must be a real number (sample rate in Hz), got "
                        f"{a.dtype} data")
    if a.size != 1:
        raise ValueError(f"{where}: fs must be a scalar (sample rate in Hz), got shape {a.shape}")
    return _check_fs(a.reshape(())[()], f"{where}: fs")


def _npy_header_bytes(zf: zipfile.ZipFile, member: str, key: str, path: Path) -> int:
    """Bytes the ``.npy`` header of ``member`` declares (dtype × shape), read without the data.

    Raises ``TypeError`` for object (pickled) arrays and ``ValueError`` for a damaged header or
    one declaring more data than the member holds.
    """
    fmt = np.lib.format
    try:
        with zf.open(member) as f:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: cannot read key {key!r} (not a valid .npy array: "
                         f"{exc})") from None
    if dtype.hasobject:
        raise TypeError(f"{path}: {key} holds Python objects (dtype {dtype}), which cannot be "
                        "loaded without unpickling (allow_pickle=False); store numeric arrays")
    n = math.prod(shape) * dtype.itemsize
    size = zf.getinfo(member).file_size
    if n > size:
        raise ValueError(f"{path}: cannot read key {key!r}: its .npy header declares shape "
                         f"{shape} ({n} bytes) but the member holds only {size} bytes "
                         "(truncated or forged)")
    return n


def _load_npz(fh, path: Path, max_bytes: int) -> dict:
    try:
        npz = np.load(fh, allow_pickle=False)
    except Exception as exc:  # not a zip / npy, pickled data, truncated file ...
        raise ValueError(f"{path} is not a readable .npz archive ({exc})") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ValueError(f"{path} is a single .npy array, not an .npz archive with the keys u, "
                         "y, fs")
    with npz:
        keys = sorted(npz.files)
        for key in ("u", "y"):
            if key not in keys:
                raise ValueError(f"{path}: missing key {key!r}; found keys {keys}; an .npz data "
                                 "file needs u and y of shape (R, P, N), fs, and optionally "
                                 "u_val, y_val")
        wanted = [k for k in ("u", "y", "fs", "u_val", "y_val") if k in keys]
        names = set(npz.zip.namelist())
        members = {k: f"{k}.npy" if f"{k}.npy" in names else k for k in wanted}
        declared = sum(npz.zip.getinfo(members[k]).file_size for k in wanted)
        if declared > max_bytes:
            raise ValueError(f"{path}: the arrays {wanted} expand to {declared} bytes, more than "
                             f"max_bytes = {max_bytes}; pass a larger max_bytes to load them")
        # the .npy headers declare dtype and shape: check them before numpy allocates the array
        declared = sum(_npy_header_bytes(npz.zip, members[k], k, path) for k in wanted
                       if members[k].endswith(".npy"))
        if declared > max_bytes:
            raise ValueError(f"{path}: the .npy headers of {wanted} declare {declared} bytes, "
                             f"more than max_bytes = {max_bytes}; pass a larger max_bytes to "
                             "load them")
        out = {}
        for k in wanted:
            try:
                out[k] = npz[k]
            except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
                raise ValueError(f"{path}: cannot read key {k!r} ({exc})") from None
    return out


def _load_mat(fh, path: Path, max_bytes: int) -> dict:
    import scipy.io

    try:
        info = scipy.io.whosmat(fh)
    except NotImplementedError:
        raise ValueError(f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with "
                         "save(..., '-v7') or convert to .npz") from None
    except Exception as exc:
        raise ValueError(f"{path} is not a readable MATLAB .mat file ({exc})") from None
    found = {name: (shape, cls) for name, shape, cls in info}
    for key in ("u", "y"):
        if key not in found:
            raise ValueError(f"{path}: missing variable {key!r}; found variables "
                             f"{sorted(found)}; a .mat data file needs u and y of size "
                             "R×P×N, fs, and optionally u_val, y_val")
    wanted = [k for k in ("u", "y", "fs", "u_val", "y_val") if k in found]
    declared = 0
    for k in wanted:
        shape, cls = found[k]
        if cls not in _MAT_NUMERIC:
            raise TypeError(f"{path}: {k} has MATLAB class {cls!r}; it must be a real numeric "
                            "array (double)")
        declared += 8 * math.prod(shape)
    if declared > max_bytes:
        raise ValueError(f"{path}: the arrays {wanted} take {declared} bytes, more than "
                         f"max_bytes = {max_bytes}; pass a larger max_bytes to load them")
    fh.seek(0)
    try:
        mat = scipy.io.loadmat(fh, squeeze_me=False, variable_names=wanted)
    except Exception as exc:
        raise ValueError(f"{path} is not a readable MATLAB .mat file ({exc})") from None
    return {k: mat[k] for k in wanted if k in mat}


def _detect_period(u: np.ndarray, rtol: float, min_periods: int) -> int | None:
    """Smallest N >= 8 dividing the record length with >= min_periods periods that repeats."""
    L = u.shape[-1]
    for N in range(8, L // min_periods + 1):
        if L % N == 0 and _period_deviation(u.reshape(u.shape[0], L // N, N)).max() <= rtol:
            return N
    return None


def _csv_header(text) -> tuple[list[str], str, int]:
    n_lines = 0
    while line := text.readline():
        n_lines += 1
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        delim = next((d for d in (",", ";", "\t") if d in s), ",")
        names = [c.strip().strip('"').strip("'").strip().lower() for c in s.split(delim)]
        return names, delim, n_lines
    return [], ",", n_lines


def _uniform_fs(t: np.ndarray, where: str) -> float:
    """Sample rate from time stamps ``t`` of shape (R, L), uniform to _T_RTOL relative."""
    if t.shape[-1] < 2:
        raise ValueError(f"{where}: at least two time stamps per realisation are needed to "
                         "derive fs from t")
    dt = np.diff(t, axis=-1)
    step = float(np.median(dt))
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"{where}: t must increase within every realisation, got median "
                         f"step {step}")
    dev = np.abs(dt - step)
    if dev.max() > _T_RTOL * step:
        r, i = (int(j) for j in np.unravel_index(np.argmax(dev), dev.shape))
        raise ValueError(f"{where}: t is not uniformly sampled: step {dt[r, i]!r} s after "
                         f"sample {i} of realisation {r} differs from the median step {step!r} s "
                         f"by more than {_T_RTOL:g} relative; identification needs uniform "
                         "sampling")
    return 1.0 / step


# The CSV columns: header name → whether it is required (the others are optional).  Header
# names are case-insensitive; _CSV_ALIASES maps alternative spellings; column 'role' holds
# _CSV_ROLES' words, read as their codes (anything else as -1).
_CSV_COLUMNS = {"u": True, "y": True, "t": False, "realisation": False, "role": False}
_CSV_ALIASES = {"realization": "realisation"}
_CSV_ROLES = {"est": 0.0, "val": 1.0}
_CSV_LABELS = ("t", "realisation")  # columns that must be finite wherever they are given
_CSV_SIGNALS = ("u", "y", "t")  # columns of a record


def _csv_columns(names: list[str], path: Path) -> dict[str, int]:
    """Column index of every known column in the header, in header order."""
    cols: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in _CSV_COLUMNS:
            if n in cols:
                raise ValueError(f"{path}: column {n!r} appears twice in the header {names}")
            cols[n] = i
    for key in (k for k, required in _CSV_COLUMNS.items() if required):
        if key not in cols:
            raise ValueError(f"{path}: missing column {key!r}; found columns {names}; a CSV data "
                             f"file needs a header row with columns u and y, optionally t, "
                             "realisation, role")
    return cols


def _csv_values(text, delim: str, cols: dict[str, int], path: Path) -> dict[str, np.ndarray]:
    """The known columns of the data rows as float arrays."""
    converters = {}
    if "role" in cols:
        converters[cols["role"]] = lambda s: _CSV_ROLES.get(s.strip().strip('"').lower(), -1.0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data"
            data = np.loadtxt(text, delimiter=delim, usecols=list(cols.values()),
                              converters=converters, ndmin=2, comments="#", quotechar='"',
                              dtype=np.float64)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not a UTF-8 text file ({exc})") from None
    except ValueError as exc:
        raise ValueError(f"{path}: cannot parse the CSV data ({exc}); every row needs a number "
                         "in each of the columns u, y, t, realisation") from None
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no data rows after the header")
    return {n: data[:, j] for j, n in enumerate(cols)}


def _csv_validation_rows(c: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """Rows of role 'val' (bool mask), after checking the role and label columns."""
    rows = next(iter(c.values())).shape[0]
    is_val = np.zeros(rows, dtype=bool)
    if "role" in c:
        bad = np.flatnonzero(c["role"] < 0)
        if bad.size:
            raise ValueError(f"{path}: column 'role' must be 'est' or 'val', data row "
                             f"{int(bad[0]) + 1} has another value")
        is_val = c["role"] == _CSV_ROLES["val"]
    for key in _CSV_LABELS:
        if key in c:
            _check_finite(c[key], f"column {key!r}", f"{path}: ")
    if "realisation" in c and np.any(c["realisation"] != np.round(c["realisation"])):
        i = int(np.flatnonzero(c["realisation"] != np.round(c["realisation"]))[0])
        raise ValueError(f"{path}: column 'realisation' must hold integer labels, data row "
                         f"{i + 1} has {c['realisation'][i]!r}")
    if is_val.all():
        raise ValueError(f"{path}: no estimation rows (role 'est'); only validation rows")
    return is_val


def _csv_records(c: dict[str, np.ndarray], is_val: np.ndarray, path: Path):
    """The estimation and validation records of the CSV columns.

    Estimation: (R, L), realisations ordered by label, rows in file order; validation:
    (1, L), or None without validation rows.
    """
    est = ~is_val
    labels = c["realisation"][est] if "realisation" in c else np.zeros(int(est.sum()))
    uniq = np.unique(labels)
    groups = [np.flatnonzero(est)[labels == lab] for lab in uniq]
    lengths = [g.size for g in groups]
    if len(set(lengths)) != 1:
        desc = ", ".join(f"{int(lab)}: {n}" for lab, n in zip(uniq, lengths, strict=True))
        raise ValueError(f"{path}: the realisations must have records of equal length, got "
                         f"{desc} samples")
    rec = {k: np.stack([c[k][g] for g in groups]) for k in _CSV_SIGNALS if k in c}
    if not is_val.any():
        return rec, None
    vi = np.flatnonzero(is_val)
    if "realisation" in c and np.unique(c["realisation"][vi]).size > 1:
        raise ValueError(f"{path}: validation rows (role 'val') must be one realisation, "
                         f"got labels {np.unique(c['realisation'][vi]).tolist()}")
    return rec, {k: c[k][vi][None] for k in _CSV_SIGNALS if k in c}


def _csv_fs(rec: dict, rec_val: dict | None, fs, path: Path) -> float:
    """The sample rate: from the time stamps if any (checked against ``fs``), else ``fs``."""
    if "t" in rec:
        fs_t = _uniform_fs(rec["t"], f"{path}")
        if rec_val is not None and rec_val["t"].shape[-1] >= 2:
            fs_v = _uniform_fs(rec_val["t"], f"{path} (validation rows)")
            if abs(fs_v - fs_t) > _T_RTOL * fs_t:
                raise ValueError(f"{path}: the validation rows are sampled at {fs_v!r} Hz, the "
                                 f"estimation rows at {fs_t!r} Hz; they must agree")
        if fs is not None and abs(fs - fs_t) > _T_RTOL * fs_t:
            raise ValueError(f"{path}: fs = {fs!r} Hz contradicts the time stamps t, which give "
                             f"{fs_t!r} Hz; pass fs=None to use t")
        fs = fs_t if fs is None else fs
    if fs is None:
        raise ValueError(f"{path}: the sample rate is unknown: add a column t (time stamps) or "
                         "pass fs=... (Hz)")
    return fs


def _csv_period(u_rec: np.ndarray, period, path: Path) -> int:
    """The period: ``period`` (checked), or detected in ``u``."""
    L = u_rec.shape[-1]
    if period is not None:
        if L % period:
            raise ValueError(f"{path}: the record length {L} is not a multiple of "
                             f"period={period}")
        return period
    N = _detect_period(u_rec, _CSV_PERIOD_RTOL, 2)
    if N is None:
        raise ValueError(f"{path}: no period found in u: no N >= 8 dividing the record length "
                         f"{L} (with at least 2 periods) for which u repeats to "
                         f"{_CSV_PERIOD_RTOL:g} of its RMS; pass period=N")
    return N


def _load_csv(fh, path: Path, fs, period) -> dict:
    text = io.TextIOWrapper(fh, encoding="utf-8-sig", newline="")
    try:
        names, delim, _ = _csv_header(text)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not a UTF-8 text file ({exc})") from None
    names = [_CSV_ALIASES.get(n, n) for n in names]
    c = _csv_values(text, delim, _csv_columns(names, path), path)
    is_val = _csv_validation_rows(c, path)
    rec, rec_val = _csv_records(c, is_val, path)
    fs = _csv_fs(rec, rec_val, fs, path)
    u_rec, y_rec = rec["u"], rec["y"]
    _check_finite(u_rec, "u", f"{path}: ")
    N = _csv_period(u_rec, period, path)
    R, L = u_rec.shape
    out = {"u": u_rec.reshape(R, L // N, N), "y": y_rec.reshape(R, L // N, N), "fs": fs}
    if rec_val is not None:
        uv, yv = rec_val["u"], rec_val["y"]
        _check_finite(uv, "u_val", f"{path}: ")
        Lv = uv.shape[-1]
        Nv = _detect_period(uv, _CSV_PERIOD_RTOL, 2) or Lv
        out["u_val"] = uv.reshape(Lv // Nv, Nv)
        out["y_val"] = yv.reshape(Lv // Nv, Nv)
    return out


def load_data(path, *, fs=None, period=None, max_bytes: int = MAX_DATA_BYTES) -> PeriodicData:
    """Load a periodic identification experiment from an ``.npz``, ``.mat`` or ``.csv`` file.

    The formats are described in the module docstring.  Nothing is unpickled; paths whose
    resolved target is not a regular file, and files larger than ``max_bytes``, are refused
    before reading.

    Parameters
    ----------
    path : str or os.PathLike
        Data file; the suffix (case-insensitive) selects the format.
    fs : float, optional
        Sample rate [Hz].  For ``.npz``/``.mat`` it overrides (or supplies) the file's ``fs``;
        for ``.csv`` it is needed unless there is a column ``t``, and must agree with ``t``.
    period : int, optional
        Samples per period N.  ``.csv``: splits the record (detected from ``u`` if omitted);
        ``.npz``/``.mat``: must equal the file's N if given.
    max_bytes : int
        Largest accepted file size [bytes] (also the cap on declared array sizes).

    Returns
    -------
    PeriodicData
        With ``source`` the file name.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    TypeError
        Wrong argument types; non-numeric, complex or object data in the file.
    ValueError
        Not a regular file, too large, unsupported suffix, unreadable file, missing key or
        column, unknown sample rate or period, or data failing :func:`check_experiment` /
        :func:`check_periodic`.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    max_bytes = _check_max_bytes(max_bytes)
    if fs is not None:
        fs = _check_fs(fs, "fs")
    if period is not None:
        if isinstance(period, bool) or not isinstance(period, numbers.Integral):
            raise TypeError(f"period must be an integer number of samples, got {period!r}")
        if period < 8:
            raise ValueError(f"period must be >= 8 samples, got {period}")
        period = int(period)
    suffix = path.suffix.lower()
    with _open_checked(path, max_bytes) as fh:
        if suffix not in SUFFIXES:
            raise ValueError(f"data file {path} has the unsupported suffix {path.suffix!r}; "
                             f"supported: {', '.join(SUFFIXES)}")
        if suffix == ".csv":
            d = _load_csv(fh, path, fs, period)
        else:
            d = _load_npz(fh, path, max_bytes) if suffix == ".npz" else _load_mat(fh, path,
                                                                                 max_bytes)
            if fs is None:
                if "fs" not in d:
                    raise ValueError(f"{path}: the sample rate is unknown: the file has no fs; "
                                     "store fs (Hz) or pass fs=...")
                fs = _scalar_fs(d["fs"], str(path))
            d["fs"] = fs
            u = np.asarray(d["u"])
            if period is not None and u.ndim == 3 and u.shape[2] != period:
                raise ValueError(f"{path}: period={period} does not match the file's N = "
                                 f"{u.shape[2]} (u has shape {u.shape}, {_SHAPE_HINT})")
    return PeriodicData(u=d["u"], y=d["y"], fs=d["fs"], u_val=d.get("u_val"),
                        y_val=d.get("y_val"), source=path.name)


def save_npz(data: PeriodicData, path) -> Path:
    """Write ``data`` to an ``.npz`` file readable by :func:`load_data`, atomically.

    Parameters
    ----------
    data : PeriodicData
    path : str or os.PathLike
        Target file; must end in ``.npz``.  Missing parent directories are created.

    Returns
    -------
    pathlib.Path
        The path written.
    """
    if not isinstance(data, PeriodicData):
        raise TypeError(f"data must be a PeriodicData, got {type(data).__name__}")
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ValueError(f"path must end in .npz, got {path.name!r}")
    arrays = {"u": data.u, "y": data.y, "fs": np.float64(data.fs)}
    if data.u_val is not None:
        arrays["u_val"] = data.u_val
        arrays["y_val"] = data.y_val
    with atomic_output(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path
