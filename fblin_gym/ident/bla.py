"""Nonparametric best linear approximation (BLA) from periodic multisine data, thesis 2.2.3.1.

The data are ``R`` realisations of ``P`` periods of ``N`` samples of a random-phase
multisine ``u`` (noiseless) and the measured output ``y`` (noisy), axis convention
``(R, P, N)``.  After the first ``n_transient`` periods are dropped, with spectra
``X(q) = (1/N) Σₙ x(n) e^{−j2πqn/N}`` per period:

* ``Û_r(q)``, ``Ŷ_r(q)``: period means (2.18) of realisation ``r``;
* ``Ĝ_r(q) = Ŷ_r(q) / Û_r(q)`` (2.21) and ``Ĝ_BLA(q) = mean_r Ĝ_r(q)`` (2.20);
* total variance of ``Ĝ_BLA`` (2.26): ``σ²_BLA = Σ_r |Ĝ_r − Ĝ_BLA|² / (R (R − 1))``,
  which contains the disturbing noise and the stochastic nonlinear distortions;
* noise variance of ``Ĝ_BLA``: ``σ²_n = mean_r(σ̂²_Ŷ,r / |Û_r|²) / R`` with
  ``σ̂²_Ŷ,r = Σ_p |Y_r,p − Ŷ_r|² / (P (P − 1))`` the variance of the period mean (2.19);
* nonlinear-distortion variance ``σ²_NL = max(σ²_BLA − σ²_n, 0)``.

All variances are those of the averaged estimate ``Ĝ_BLA`` (divide by ``R`` once more
than for a single realisation), as in (2.26).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BLAEstimate", "bla"]


def _ro(a):
    a = np.asarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class BLAEstimate:
    """Nonparametric BLA at the excited lines and the data it was computed from.

    Attributes
    ----------
    bins : ndarray of int, shape (F,)
        Excited DFT bins ``q``.
    freqs : ndarray, shape (F,)
        Their frequencies ``q·fs/N`` [Hz].
    G : ndarray of complex, shape (F,)
        ``Ĝ_BLA`` (2.20).
    var_total : ndarray, shape (F,)
        Total variance ``σ²_BLA`` of ``Ĝ_BLA`` (2.26).
    var_noise : ndarray, shape (F,)
        Noise variance of ``Ĝ_BLA``.
    var_nl : ndarray, shape (F,)
        Nonlinear-distortion variance ``max(var_total − var_noise, 0)``.
    G_r : ndarray of complex, shape (R, F)
        Per-realisation FRFs (2.21).
    U, Y : ndarray of complex, shape (R, F)
        Period-mean input and output spectra at the excited lines.
    u_period : ndarray, shape (R, N)
        One period of the (periodic) input of each realisation.
    y_mean : ndarray, shape (R, N)
        Period-averaged output of each realisation (steady-state periods only).
    fs : float
        Sample rate [Hz].
    n_periods : int
        Number of periods used (after dropping transients).
    """

    bins: np.ndarray
    freqs: np.ndarray
    G: np.ndarray
    var_total: np.ndarray
    var_noise: np.ndarray
    var_nl: np.ndarray
    G_r: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    u_period: np.ndarray
    y_mean: np.ndarray
    fs: float
    n_periods: int

    @property
    def n_realisations(self) -> int:
        """Number of realisations R."""
        return self.G_r.shape[0]

    @property
    def n_points(self) -> int:
        """Samples per period N."""
        return self.u_period.shape[1]

    @property
    def sigma_total(self) -> np.ndarray:
        """Total standard deviation of ``Ĝ_BLA``, shape (F,)."""
        return np.sqrt(self.var_total)

    @property
    def sigma_noise(self) -> np.ndarray:
        """Noise standard deviation of ``Ĝ_BLA``, shape (F,)."""
        return np.sqrt(self.var_noise)


def check_excited(excited, n_points: int) -> np.ndarray:
    """Validate excited bins: unique integers in ``1 … ceil(N/2) − 1``, returned sorted.

    Parameters
    ----------
    excited : array_like of int, shape (F,)
    n_points : int
        Samples per period N.

    Returns
    -------
    ndarray of int64, shape (F,)
    """
    q = np.asarray(excited)
    if q.ndim != 1 or q.size == 0:
        raise ValueError(f"excited must be a non-empty 1-D array of bins, got shape {q.shape}")
    if not np.issubdtype(q.dtype, np.integer):
        if not (np.all(np.isfinite(q)) and np.all(q == np.round(q))):
            raise ValueError("excited must contain integer DFT bins")
    q = q.astype(np.int64)
    hi = (n_points + 1) // 2 - 1
    if q.min() < 1 or q.max() > hi:
        raise ValueError(f"excited bins must lie in 1 … {hi} for N = {n_points}, "
                         f"got range {q.min()} … {q.max()}")
    if np.unique(q).size != q.size:
        raise ValueError("excited bins must be unique")
    return np.sort(q)


def bla(u, y, excited, n_transient: int = 1, fs: float = 1.0,
        rtol_periodic: float = 1e-9) -> BLAEstimate:
    """Nonparametric BLA (2.20)–(2.21) with total (2.26), noise and distortion variances.

    Parameters
    ----------
    u : ndarray, shape (R, P, N)
        Noiseless periodic input: ``R`` realisations of ``P`` periods of ``N`` samples.
    y : ndarray, shape (R, P, N)
        Measured output.
    excited : array_like of int, shape (F,)
        Excited DFT bins (``1 … ceil(N/2) − 1``).
    n_transient : int
        Leading periods dropped as transient (``0 … P − 2``).
    fs : float
        Sample rate [Hz] (only used for ``freqs``).
    rtol_periodic : float
        The input must repeat over the kept periods to
        ``max|u_p − u_0| <= rtol_periodic · max|u|``.

    Returns
    -------
    BLAEstimate

    Raises
    ------
    ValueError
        Wrong shapes, non-finite data, ``R < 2`` (no variance), fewer than two kept periods
        (no noise variance), non-periodic input, or an unexcited "excited" line.
    """
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if u.ndim != 3:
        raise ValueError(f"u must have shape (R, P, N), got {u.shape}")
    if y.shape != u.shape:
        raise ValueError(f"y must have the shape of u {u.shape}, got {y.shape}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise ValueError("u and y must be finite")
    R, P, N = u.shape
    if R < 2:
        raise ValueError(f"need R >= 2 realisations for the BLA variance (2.26), got R = {R}")
    if int(n_transient) != n_transient or n_transient < 0:
        raise ValueError(f"n_transient must be an integer >= 0, got {n_transient}")
    n_transient = int(n_transient)
    if P - n_transient < 2:
        raise ValueError(f"need at least 2 periods after dropping n_transient = {n_transient} "
                         f"for the noise variance, got P = {P}")
    if not (np.isfinite(fs) and fs > 0):
        raise ValueError(f"fs must be finite and > 0, got {fs}")
    if not (np.isfinite(rtol_periodic) and rtol_periodic >= 0):
        raise ValueError(f"rtol_periodic must be >= 0, got {rtol_periodic}")
    q = check_excited(excited, N)
    u = u[:, n_transient:]
    y = y[:, n_transient:]
    Pk = P - n_transient
    dev = np.max(np.abs(u - u[:, :1]))
    scale = np.max(np.abs(u))
    if scale == 0:
        raise ValueError("u is identically zero")
    if dev > rtol_periodic * scale:
        raise ValueError(f"u is not periodic over the kept periods: max |u_p − u_0| = {dev:.3g}"
                         f" exceeds rtol_periodic·max|u| = {rtol_periodic * scale:.3g}")
    u_period = u.mean(axis=1)
    y_mean = y.mean(axis=1)
    Uall = np.fft.rfft(u_period, axis=-1)[:, q] / N
    Yp = np.fft.rfft(y, axis=-1)[:, :, q] / N  # (R, Pk, F)
    Ym = Yp.mean(axis=1)
    if np.min(np.abs(Uall)) <= 1e-10 * np.max(np.abs(Uall)):
        bad = q[np.argmin(np.min(np.abs(Uall), axis=0))]
        raise ValueError(f"line {bad} is listed as excited but the input has (almost) no power "
                         "there")
    var_Y = np.sum(np.abs(Yp - Ym[:, None]) ** 2, axis=1) / (Pk * (Pk - 1))  # (R, F)
    G_r = Ym / Uall
    G = G_r.mean(axis=0)
    var_total = np.sum(np.abs(G_r - G) ** 2, axis=0) / (R * (R - 1))
    var_noise = np.mean(var_Y / np.abs(Uall) ** 2, axis=0) / R
    var_nl = np.maximum(var_total - var_noise, 0.0)
    return BLAEstimate(bins=_ro(q), freqs=_ro(q * fs / N), G=_ro(G), var_total=_ro(var_total),
                       var_noise=_ro(var_noise), var_nl=_ro(var_nl), G_r=_ro(G_r), U=_ro(Uall),
                       Y=_ro(Ym), u_period=_ro(u_period), y_mean=_ro(y_mean), fs=float(fs),
                       n_periods=Pk)
