"""Frequency response of a discrete-time SISO state-space model (pure numerics).

One evaluation of ``G(z) = C (zI − A)⁻¹ B + D`` serves the identification (BLA fit, model
files) and the scoring (target dynamics): :func:`transfer_function` at given points ``z``,
and :func:`state_space_frf` on the unit circle ``z = e^{j2πf·dt}``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["state_space_frf", "transfer_function"]


def transfer_function(A, B, C, D: float, z) -> np.ndarray:
    """``C (zI − A)⁻¹ B + D`` of a SISO state-space model at complex points ``z``.

    One batched linear solve per point (no matrix inverse).

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B, C : ndarray, shape (n,)
    D : float
    z : ndarray of complex, shape (m,)

    Returns
    -------
    ndarray of complex, shape (m,)
    """
    A = np.asarray(A, dtype=np.float64)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    B = np.asarray(B, dtype=np.float64).reshape(n)
    C = np.asarray(C, dtype=np.float64).reshape(n)
    z = np.asarray(z, dtype=np.complex128)
    if z.ndim != 1:
        raise ValueError(f"z must be 1-D, got shape {z.shape}")
    M = z[:, None, None] * np.eye(n) - A
    x = np.linalg.solve(M, np.broadcast_to(B.astype(np.complex128), (z.size, n))[..., None])
    return x[..., 0] @ C + float(D)


def state_space_frf(A, B, C, D: float, dt: float, freqs) -> np.ndarray:
    """FRF ``C (zI − A)⁻¹ B + D`` of a discrete SISO state-space model at ``z = e^{j2πf·dt}``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n,)
    C : ndarray, shape (n,)
    D : float
    dt : float
        Sample time [s] (> 0).
    freqs : ndarray, shape (m,)
        Frequencies [Hz].

    Returns
    -------
    ndarray of complex, shape (m,)
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    f = np.atleast_1d(np.asarray(freqs, dtype=np.float64))
    return transfer_function(A, B, C, D, np.exp(2j * np.pi * f * dt))
