"""Exact zero-order-hold discretisation of linear state-space models."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["zoh", "zoh_input_matrix"]


def zoh(A, B, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation ``(Ad, Bd)`` of ``dx/dt = A x + B u`` at step ``dt``.

    Uses the block matrix exponential ``expm([[A, B], [0, 0]] dt)`` (Van Loan), the
    same construction as :func:`scipy.signal.cont2discrete` with ``method="zoh"``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n,) or (n, m)
        Input matrix; a 1-D ``B`` gives a 1-D ``Bd``.
    dt : float
        Sample time, > 0.

    Returns
    -------
    Ad : ndarray, shape (n, n)
    Bd : ndarray, same shape as ``B``
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    vec = B.ndim == 1
    B2 = B[:, None] if vec else B
    n, m = B2.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B2
    Phi = expm(M * dt)
    Ad = Phi[:n, :n].copy()
    Bd = Phi[:n, n:].copy()
    return Ad, (Bd[:, 0] if vec else Bd)


def zoh_input_matrix(A, E, dt: float) -> np.ndarray:
    """ZOH discretisation of an extra input matrix ``E`` (shape (n, s)) with the same ``A``."""
    return zoh(A, np.asarray(E, dtype=np.float64).reshape(np.shape(A)[0], -1), dt)[1]
