"""The discrete-time polynomial nonlinear state-space model (1.3) of the thesis.

::

    x(k+1) = A x(k) + B u(k) + E ζ(y(k))
    y(k)   = C x(k) + D u(k),          ζ(y) = [y**p for p in exponents]

This frozen dataclass is the contract shared by identification (``fblin_gym.ident``),
control (``fblin_gym.control``) and the model files.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

__all__ = ["PNLSSModel"]


def _arr(name, value, shape):
    a = np.array(value, dtype=np.float64)
    if a.size == int(np.prod(shape)):
        a = a.reshape(shape)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PNLSSModel:
    """Discrete-time SISO PNLSS model with output monomials.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n,)
    C : ndarray, shape (n,)
    D : float
    E : ndarray, shape (n, s)
    exponents : tuple of int, length s
        ``ζ(y) = [y**p for p in exponents]``.
    dt : float
        Sample time [s].
    meta : dict
        Free-form provenance and fit statistics (not used in computations).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    E: np.ndarray
    exponents: tuple[int, ...]
    dt: float
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        A = np.array(self.A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        exps = tuple(int(p) for p in self.exponents)
        if any(p < 1 for p in exps):
            raise ValueError(f"exponents must be positive integers, got {exps}")
        object.__setattr__(self, "exponents", exps)
        object.__setattr__(self, "A", _arr("A", A, (n, n)))
        object.__setattr__(self, "B", _arr("B", self.B, (n,)))
        object.__setattr__(self, "C", _arr("C", self.C, (n,)))
        object.__setattr__(self, "E", _arr("E", self.E, (n, len(exps))))
        d = float(self.D)
        if not np.isfinite(d):
            raise ValueError("D must be finite")
        object.__setattr__(self, "D", d)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {self.dt}")
        object.__setattr__(self, "dt", float(self.dt))

    @property
    def order(self) -> int:
        """State dimension n."""
        return self.A.shape[0]

    @property
    def n_monomials(self) -> int:
        """Number s of output monomials."""
        return len(self.exponents)

    def replace(self, **changes) -> PNLSSModel:
        """Copy with fields replaced."""
        return dataclasses.replace(self, **changes)

    def linear_part(self) -> PNLSSModel:
        """Return the model with E = 0 (same exponents)."""
        return self.replace(E=np.zeros_like(self.E))

    def is_stable(self) -> bool:
        """Whether the linear part is asymptotically stable (spectral radius of A < 1)."""
        return bool(np.max(np.abs(np.linalg.eigvals(self.A))) < 1.0)

    def zeta(self, y):
        """ζ(y), shape ``y.shape + (s,)``."""
        y = np.asarray(y, dtype=np.float64)
        return np.stack([y**p for p in self.exponents], axis=-1)

    def frf(self, freqs) -> np.ndarray:
        """Frequency response of the linear part, ``C (zI - A)^-1 B + D`` at ``freqs`` [Hz]."""
        z = np.exp(2j * np.pi * np.asarray(freqs, dtype=np.float64) * self.dt)
        n = self.order
        out = np.empty(z.shape, dtype=np.complex128)
        for i, zi in np.ndenumerate(z):
            out[i] = self.C @ np.linalg.solve(zi * np.eye(n) - self.A, self.B) + self.D
        return out
