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

    def transform(self, T) -> PNLSSModel:
        """The same input-output model in the state basis ``x = T x'`` (``T`` invertible)."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (self.order, self.order):
            raise ValueError(f"T must have shape {(self.order,) * 2}, got {T.shape}")
        Ti = np.linalg.inv(T)
        return self.replace(A=Ti @ self.A @ T, B=Ti @ self.B, C=self.C @ T, E=Ti @ self.E)

    def balanced(self) -> PNLSSModel:
        """The model in the balanced realisation of its (stable) linear part.

        The controllability and observability Gramians of ``(A, B, C)`` are made equal
        and diagonal (Laub's square-root method), signs fixed so that ``C`` is positive
        where it is nonzero.  The input-output behaviour, including the nonlinearity, is
        unchanged; the state basis becomes canonical.  That matters wherever a quantity
        is specified in state units, such as the UKF process noise ``Q = q·R·I`` of the
        thesis: measured on the Duffing protocol, the same identified model needed 45×
        the input effort in the basis the fit happened to end in and 1.0× once balanced
        (thesis Table B.1 is already close to balanced).
        """
        from scipy.linalg import solve_discrete_lyapunov

        if not self.is_stable():
            raise ValueError("balanced() needs a stable linear part (spectral radius of A < 1)")
        Wc = solve_discrete_lyapunov(self.A, np.outer(self.B, self.B))
        Wo = solve_discrete_lyapunov(self.A.T, np.outer(self.C, self.C))
        Lc = np.linalg.cholesky((Wc + Wc.T) / 2)
        U, hsv, _ = np.linalg.svd(Lc.T @ Wo @ Lc)
        T = Lc @ U @ np.diag(hsv ** -0.25)
        c = self.C @ T
        T = T @ np.diag(np.where(c < 0, -1.0, 1.0))
        return self.transform(T)

    def frf(self, freqs) -> np.ndarray:
        """Frequency response of the linear part, ``C (zI - A)^-1 B + D`` at ``freqs`` [Hz]."""
        z = np.exp(2j * np.pi * np.asarray(freqs, dtype=np.float64) * self.dt)
        n = self.order
        out = np.empty(z.shape, dtype=np.complex128)
        for i, zi in np.ndenumerate(z):
            out[i] = self.C @ np.linalg.solve(zi * np.eye(n) - self.A, self.B) + self.D
        return out
