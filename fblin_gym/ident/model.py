"""The discrete-time polynomial nonlinear state-space model (1.3) of the thesis.

::

    x(k+1) = A x(k) + B u(k) + E ζ(y(k))
    y(k)   = C x(k) + D u(k),          ζ(y) = [ζ_1(y), …, ζ_s(y)]

with ζ a :class:`~fblin_gym.systems.basis.Basis` of built-in output functions (the
thesis' monomials ``y**p`` by default).

This frozen dataclass is the contract shared by identification (``fblin_gym.ident``),
control (``fblin_gym.control``) and the model files.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._validate import as_float
from ..systems.basis import Basis, as_basis
from ..systems.frf import state_space_frf
from ..systems.lure import _as_matrix, _real_array

__all__ = ["PNLSSModel"]


def _arr(name, value, shape):
    """A finite, read-only float64 array of exactly ``shape``.

    Only singleton axes may be added or dropped; strings, complex, bools and objects are a
    ``TypeError``.
    """
    return _as_matrix(name, value, shape)


@dataclass(frozen=True, eq=False, init=False)
class PNLSSModel:
    """Discrete-time SISO PNLSS model with a basis of output functions.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n,)
    C : ndarray, shape (n,)
    D : float
    E : ndarray, shape (n, s)
    basis : Basis, tuple of int or str
        ``ζ(y)``: built-in terms of :mod:`fblin_gym.systems.basis` (monomials ``y**p``,
        ``y|y|``, ``tanh(y/a)``); a tuple of integers gives monomials.  User functions are
        not allowed in models (model files never carry code).
    dt : float
        Sample time [s].
    meta : dict
        Free-form provenance and fit statistics (not used in computations).
    exponents : tuple of int, optional
        Keyword alias of ``basis`` for monomials.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    E: np.ndarray
    basis: Basis
    dt: float
    meta: dict

    def __init__(self, A, B, C, D, E, basis=(), dt=None, meta=None, *, exponents=None):
        if exponents is not None:
            if not (isinstance(basis, tuple | list) and len(basis) == 0):
                raise TypeError("give either basis or exponents (a keyword alias for "
                                "monomials), not both")
            basis = exponents
        A = _real_array("A", A)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        bas = as_basis(basis)
        if bas.has_user:
            raise ValueError("a PNLSS model's basis must use built-in terms only (y^p, y|y|, "
                             "tanh(y/a)): model files never carry code")
        object.__setattr__(self, "basis", bas)
        object.__setattr__(self, "A", _arr("A", A, (n, n)))
        object.__setattr__(self, "B", _arr("B", B, (n,)))
        object.__setattr__(self, "C", _arr("C", C, (n,)))
        object.__setattr__(self, "E", _arr("E", E, (n, len(bas))))
        object.__setattr__(self, "D", as_float("D", D))
        if dt is None:
            raise TypeError("dt (the sample time) is required")
        object.__setattr__(self, "dt", as_float("dt", dt, gt=0))
        object.__setattr__(self, "meta", dict(meta or {}))

    @property
    def order(self) -> int:
        """State dimension n."""
        return self.A.shape[0]

    @property
    def n_monomials(self) -> int:
        """Number s of output functions (columns of E)."""
        return len(self.basis)

    @property
    def exponents(self) -> tuple[int, ...]:
        """Exponents of a monomial basis (``ValueError`` for other bases)."""
        return self.basis.exponents

    def replace(self, **changes) -> PNLSSModel:
        """Copy with fields replaced (``exponents`` replaces the basis)."""
        if "exponents" in changes:
            if "basis" in changes:
                raise TypeError("give either basis or exponents (a keyword alias for "
                                "monomials), not both")
            changes["basis"] = changes.pop("exponents")
        return dataclasses.replace(self, **changes)

    def linear_part(self) -> PNLSSModel:
        """Return the model with E = 0 (same exponents)."""
        return self.replace(E=np.zeros_like(self.E))

    def input_reaches_output(self) -> bool:
        """Whether the input reaches the output through the linear part.

        Some Markov parameter ``C A^k B`` (``k < n``) is nonzero relative to
        ``‖C‖₁ ‖A‖∞^k ‖B‖∞`` (1e-12); the feedthrough ``D`` alone does not count (no state, no
        dynamics to control).
        """
        x, scale = self.B.copy(), float(np.max(np.abs(self.B)))  # (max-abs: no underflow)
        a_norm = max(float(np.max(np.sum(np.abs(self.A), axis=1))), 1e-300)
        c_norm = float(np.sum(np.abs(self.C)))
        for _ in range(self.order):
            if scale == 0.0 or c_norm == 0.0:
                return False
            if abs(float(self.C @ x)) > 1e-12 * c_norm * scale:
                return True
            x, scale = self.A @ x, scale * a_norm
        return False

    def is_stable(self) -> bool:
        """Whether the linear part is asymptotically stable (spectral radius of A < 1)."""
        return bool(np.max(np.abs(np.linalg.eigvals(self.A))) < 1.0)

    def zeta(self, y):
        """ζ(y), shape ``y.shape + (s,)``."""
        return self.basis.eval(y)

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
        """Frequency response of the linear part, ``C (zI - A)^-1 B + D`` at ``freqs`` [Hz].

        :func:`fblin_gym.systems.frf.state_space_frf` at ``z = e^{j2πf·dt}``; the result has
        the shape of ``freqs``.
        """
        f = np.asarray(freqs, dtype=np.float64)
        return state_space_frf(self.A, self.B, self.C, self.D, self.dt, f.ravel()).reshape(f.shape)
