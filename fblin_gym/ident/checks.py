"""Checks that keep an identification from succeeding silently.

* :func:`basis_identifiability`: can the excitation identify each basis column at all?
  The fit (:func:`~fblin_gym.ident.pnlss.fit_pnlss`) matches the output spectrum at the
  excited lines only, so a column ``ζ_j`` whose signal ``ζ_j(y)`` has no power at those
  lines cannot be told from zero: under an odd multisine (odd lines only) an odd plant's
  output holds odd lines only, ``y²`` holds even lines only, and the coefficient of ``y²``
  does not enter the cost (its Jacobian column is zero at ``E = 0``).  The test is made on
  the measured data.
* :func:`bla_margin`: does the nonlinear model improve on the linear one by a stated margin
  on the validation data?
"""

from __future__ import annotations

import math

import numpy as np

from ..systems.basis import as_basis

__all__ = ["BLA_MARGIN", "EXCITED_POWER_FLOOR", "MIN_WEIGHT_REALISATIONS", "basis_identifiability",
           "bla_margin"]

BLA_MARGIN = 0.10
"""A PNLSS fit must lower the BLA's validation error by at least this fraction (10 %)."""

EXCITED_POWER_FLOOR = 1e-8
"""A column whose excited-line power is below this fraction of its total AC power is not
identifiable whatever the noise (noiseless data: the simulation's rounding and the
residual transient are of this order or below)."""

MIN_WEIGHT_REALISATIONS = 8
"""Fewest estimation realisations for which the fit uses the BLA-variance weights.

The per-line variance ``σ²_BLA`` from ``R`` realisations has ``2(R − 1)`` degrees of
freedom: with ``R = 5`` its relative standard error is 50 %, and weighting by it distorts
the fit (measured on the quick Duffing protocol at kc = 3e8, fresh noiseless data: 4.7–7.1 %
with these weights, 1.8–2.2 % with unit weights).  Below this number the fit uses unit FRF
weights (the plain output error at the excited lines)."""


def basis_identifiability(basis, y, excited, n_transient: int = 0,
                          significance: float = 1e-4) -> list[dict]:
    """Whether the data can identify each column of ``basis``.

    For column ``ζ_j`` the signal ``z = ζ_j(y)`` is formed per period of the measured
    output.  Its period-mean spectrum ``Z̄_r(q)`` at the excited lines and the variance of
    that mean over periods ``v_r(q)`` give

    ``S = Σ_{r,q} |Z̄_r(q)|²`` (periodic power at the excited lines) and
    ``V = Σ_{r,q} v_r(q)`` (its noise).

    For a column the excitation cannot reach, ``Z̄`` is noise and ``S/V`` follows an
    ``F(2RF, 2RF(P−1))`` distribution; the column is identifiable when ``S/V`` exceeds the
    ``1 − significance`` quantile **and** ``S`` exceeds :data:`EXCITED_POWER_FLOOR` times
    the total AC power of ``z̄`` (noiseless data).

    Parameters
    ----------
    basis : Basis or str
    y : ndarray, shape (R, P, N)
        Measured output (estimation data).
    excited : array_like of int
        Excited bins.
    n_transient : int
        Leading periods to ignore.
    significance : float
        False-alarm probability of calling an unreachable column identifiable.

    Returns
    -------
    list of dict
        Per column: ``term``, ``identifiable`` (bool), ``excited_fraction`` (``S`` over the
        total AC power), ``snr`` (``S/V``, inf when noiseless), ``threshold``.
    """
    from scipy.stats import f as f_dist

    bas = as_basis(basis)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 3:
        raise ValueError(f"y must have shape (R, P, N), got {y.shape}")
    y = y[:, int(n_transient):]
    R, P, N = y.shape
    q = np.asarray(excited, dtype=np.int64)
    F = q.size
    thr = float(f_dist.isf(significance, 2 * R * F, 2 * R * F * max(P - 1, 1))) if P > 1 \
        else math.inf
    out = []
    for term in bas:
        z = term.eval(y)  # (R, P, N)
        Zp = np.fft.rfft(z, axis=-1) / N
        Zm = Zp.mean(axis=1)
        S = float(np.sum(np.abs(Zm[:, q]) ** 2))
        total = float(np.sum(np.abs(Zm[:, 1:]) ** 2))
        V = float(np.sum(np.abs(Zp[:, :, q] - Zm[:, None, q]) ** 2)) / (P * (P - 1)) \
            if P > 1 else math.inf
        frac = S / total if total > 0 else 0.0
        snr = S / V if V > 0 else math.inf
        ok = bool(frac > EXCITED_POWER_FLOOR and snr > thr)
        out.append({"term": term.label, "identifiable": ok, "excited_fraction": frac,
                    "snr": snr, "threshold": thr})
    return out


def bla_margin(err_bla: float, err_nl: float, margin: float = BLA_MARGIN) -> dict:
    """Verdict of the nonlinear model against the BLA on the validation data.

    Returns
    -------
    dict
        ``margin``, ``improvement`` (``1 − err_nl/err_bla``), ``met`` (bool) and ``reason``.
    """
    imp = 1.0 - err_nl / err_bla if err_bla > 0 and math.isfinite(err_nl) else -math.inf
    met = bool(imp >= margin)
    if met:
        reason = (f"PNLSS validation error {err_nl:.3g} % is {100 * imp:.0f} % below the BLA's "
                  f"{err_bla:.3g} % (margin {100 * margin:.0f} %)")
    else:
        reason = (f"PNLSS validation error {err_nl:.3g} % does not improve on the BLA's "
                  f"{err_bla:.3g} % by the required {100 * margin:.0f} % "
                  f"(improvement {100 * imp:.1f} %)")
    return {"margin": margin, "improvement": imp if math.isfinite(imp) else None, "met": met,
            "reason": reason}
