"""Random-phase multisines (thesis eq. (2.17)) and single sines.

Line sets are DFT bin indices ``q`` of one period of ``n_points`` samples at rate
``fs``; the frequency of line ``q`` is ``q·fs/n_points``.  The same bins describe the
signal at any other sample rate with the same period (``MultisineLines.at_rate``),
which is how an outer-rate task signal held at the agent rate is analysed.

Every random draw comes from the ``rng`` passed in.  The line selection (which odd
line of each group is rejected) is drawn once per experiment with :func:`odd_lines`
and shared by all realisations; the phases are drawn per realisation with
:func:`multisine`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MultisineLines", "full_lines", "multisine", "odd_lines", "sine"]


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _ro(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.int64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class MultisineLines:
    """The line sets of a multisine experiment.

    Attributes
    ----------
    n_points : int
        Samples per period N.
    fs : float
        Sample rate [Hz] of the signal these bins refer to.
    excited : ndarray of int
        Excited bins.
    odd_detection : ndarray of int
        Odd bins left unexcited inside the excited band (one per group of ``n_f``).
    even_detection : ndarray of int
        Even bins 2, 4, … below the Nyquist bin (unexcited in an odd multisine).
    """

    n_points: int
    fs: float
    excited: np.ndarray
    odd_detection: np.ndarray
    even_detection: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "excited", _ro(self.excited))
        object.__setattr__(self, "odd_detection", _ro(self.odd_detection))
        object.__setattr__(self, "even_detection", _ro(self.even_detection))

    @property
    def f_res(self) -> float:
        """Frequency resolution fs/N [Hz]."""
        return self.fs / self.n_points

    def freq(self, q) -> np.ndarray:
        """Frequencies [Hz] of bins ``q``."""
        return np.asarray(q) * self.f_res

    def at_rate(self, fs: float) -> MultisineLines:
        """Return the same lines for the signal resampled (held) at rate ``fs``.

        ``fs / self.fs`` must be a positive integer; the period in seconds and the
        bin indices are unchanged, even detection lines extend to the new Nyquist.
        """
        ratio = fs / self.fs
        if not np.isfinite(ratio):
            raise ValueError(f"fs must be an integer multiple of {self.fs} Hz, got {fs}")
        m = round(ratio)
        if m < 1 or abs(ratio - m) > 1e-9 * ratio:
            raise ValueError(f"fs must be an integer multiple of {self.fs} Hz, got {fs}")
        N = self.n_points * m
        even = np.arange(2, (N + 1) // 2, 2)
        return MultisineLines(N, float(fs), self.excited, self.odd_detection, even)

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"n_points": self.n_points, "fs": self.fs, "excited": self.excited.tolist(),
                "odd_detection": self.odd_detection.tolist(),
                "even_detection": self.even_detection.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> MultisineLines:
        """Inverse of :meth:`to_dict`."""
        return cls(int(d["n_points"]), float(d["fs"]), d["excited"], d["odd_detection"],
                   d["even_detection"])


def _band_bins(n_points: int, fs: float, f_min: float, f_max: float | None) -> np.ndarray:
    if n_points < 4 or int(n_points) != n_points:
        raise ValueError(f"n_points must be an integer >= 4, got {n_points}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be finite and > 0, got {fs}")
    nyq_bin = (n_points + 1) // 2  # bins strictly below Nyquist: 1 .. nyq_bin-1
    q = np.arange(1, nyq_bin)
    hi = fs / 2 if f_max is None else f_max
    if not (np.isfinite(f_min) and np.isfinite(hi) and 0 <= f_min < hi):
        raise ValueError(f"need 0 <= f_min < f_max (finite), got f_min={f_min}, f_max={hi}")
    # Band (f_min, f_max] compared on bin indices with a relative tolerance, so an edge on a
    # bin (up to rounding) excludes it at f_min and includes it at f_max (the same rule as
    # fblin_gym.analysis.band_mask).
    q_lo, q_hi = f_min * n_points / fs, hi * n_points / fs
    tol = 1e-9 * max(1.0, q_hi)
    sel = q[(q > q_lo + tol) & (q <= q_hi + tol)]
    if sel.size == 0:
        raise ValueError("the band (f_min, f_max] contains no DFT line")
    return sel


def full_lines(n_points: int, fs: float, f_max: float | None = None,
               f_min: float = 0.0) -> MultisineLines:
    """Line sets of a full multisine: every bin in ``(f_min, f_max]`` is excited.

    ``f_max`` defaults to the Nyquist frequency (exclusive).
    """
    exc = _band_bins(n_points, fs, f_min, f_max)
    even = np.arange(2, (n_points + 1) // 2, 2)
    return MultisineLines(int(n_points), float(fs), exc, np.array([], np.int64),
                          np.setdiff1d(even, exc))


def odd_lines(n_points: int, fs: float, rng: np.random.Generator, f_max: float | None = None,
              f_min: float = 0.0, n_f: int = 4) -> MultisineLines:
    """Line sets of an odd random-phase multisine with random odd detection lines.

    The odd bins in ``(f_min, f_max]`` are split into consecutive groups of ``n_f``;
    in each group one bin, drawn uniformly with ``rng``, is left unexcited as an odd
    detection line (a trailing incomplete group also loses one line if it has more
    than one).  All even bins are even detection lines.

    Parameters
    ----------
    n_points : int
        Samples per period.
    fs : float
        Sample rate [Hz].
    rng : numpy.random.Generator
    f_max, f_min : float
        Band edges [Hz]; ``f_max`` defaults to Nyquist.
    n_f : int
        Group size, >= 2 (thesis: 4).
    """
    _check_rng(rng)
    if int(n_f) != n_f or n_f < 2:
        raise ValueError(f"n_f must be an integer >= 2, got {n_f}")
    band = _band_bins(n_points, fs, f_min, f_max)
    odd = band[band % 2 == 1]
    if odd.size == 0:
        raise ValueError("the band contains no odd line")
    rejected = []
    for start in range(0, odd.size, n_f):
        group = odd[start:start + n_f]
        if group.size > 1:
            rejected.append(group[rng.integers(group.size)])
    rejected = np.asarray(rejected, dtype=np.int64)
    exc = np.setdiff1d(odd, rejected)
    even = np.arange(2, (n_points + 1) // 2, 2)
    return MultisineLines(int(n_points), float(fs), exc, rejected, even)


def multisine(lines: MultisineLines, rms: float, rng: np.random.Generator,
              n_realisations: int | None = None, amplitudes=None) -> np.ndarray:
    """One period of a random-phase multisine (2.17) on ``lines.excited``.

    Phases are i.i.d. uniform on [0, 2π); amplitudes are flat unless given.  The
    signal is scaled to an RMS of exactly ``rms`` over the period (to rounding).

    Parameters
    ----------
    lines : MultisineLines
    rms : float
        RMS value over one period, > 0.
    rng : numpy.random.Generator
    n_realisations : int, optional
        If given, return that many independent realisations (different phases).
    amplitudes : ndarray, shape (n_excited,), optional
        Relative amplitude spectrum.

    Returns
    -------
    ndarray, shape (N,) or (n_realisations, N)
        One period; repeat it (``np.tile``) for several periods.
    """
    _check_rng(rng)
    if not (np.isfinite(rms) and rms > 0):
        raise ValueError(f"rms must be finite and > 0, got {rms}")
    R = 1 if n_realisations is None else int(n_realisations)
    if R < 1:
        raise ValueError(f"n_realisations must be >= 1, got {n_realisations}")
    N = lines.n_points
    q = lines.excited
    if q.ndim != 1 or q.size == 0 or q.min() < 1 or 2 * q.max() >= N:
        raise ValueError(f"lines.excited must be a non-empty set of bins in 1 .. {(N - 1) // 2} "
                         f"(DC and Nyquist excluded), got {q.tolist()[:10]}")
    amp = np.ones(q.size) if amplitudes is None else np.asarray(amplitudes, dtype=np.float64)
    if amp.shape != q.shape:
        raise ValueError(f"amplitudes must have shape {q.shape}, got {amp.shape}")
    phases = rng.uniform(0.0, 2 * np.pi, size=(R, q.size))
    X = np.zeros((R, N // 2 + 1), dtype=np.complex128)
    X[:, q] = amp * np.exp(1j * phases)
    x = np.fft.irfft(X, n=N, axis=-1)
    x *= rms / np.sqrt(np.mean(x * x, axis=-1, keepdims=True))
    return x[0] if n_realisations is None else x


def sine(amplitude: float, frequency: float, fs: float, n_samples: int,
         phase: float = 0.0) -> np.ndarray:
    """Return samples ``amplitude·sin(2π f n/fs + phase)``, n = 0 … n_samples-1."""
    if not (np.isfinite(frequency) and 0 < frequency < fs / 2):
        raise ValueError(f"frequency must be in (0, fs/2) = (0, {fs / 2}), got {frequency}")
    if not np.isfinite(amplitude):
        raise ValueError("amplitude must be finite")
    if isinstance(n_samples, bool) or int(n_samples) != n_samples or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    n = np.arange(int(n_samples))
    return amplitude * np.sin(2 * np.pi * frequency * n / fs + phase)
