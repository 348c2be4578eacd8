"""Continuous-time SISO Lur'e plants, thesis eq. (1.3)/(3.2).

A Lur'e plant is an LTI system with a static output nonlinearity fed back into
its state equation::

    dx/dt = A x + B u + E ζ(y),     y = C x + D u,     ζ(y) = [y**p for p in exponents]

The state of the art in this package is a frozen description (:class:`LureSystem`)
and pure functions on arrays that use it; nothing here holds state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["LureSystem", "duffing", "linear_natural_frequency"]


def _as_matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.shape != shape:
        arr = arr.reshape(shape) if arr.size == int(np.prod(shape)) else arr
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class LureSystem:
    """Frozen description of a continuous-time SISO Lur'e plant.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix of the underlying linear part.
    B : ndarray, shape (n,)
        Input vector.
    C : ndarray, shape (n,)
        Output vector.
    D : float
        Direct feedthrough of the plant output (m per input unit).
    E : ndarray, shape (n, s)
        Coefficients of the output monomials in the state equation.
    exponents : tuple of int, length s
        Exponents of the output monomials, ``ζ(y) = [y**p for p in exponents]``.
    name : str
        Human-readable name.
    input_unit, output_unit : str
        Units of ``u`` and ``y``.

    Notes
    -----
    The *underlying linear part* is ``(A, B, C, D)``; the *target dynamics* of the
    benchmark are ``(A, B, C)`` without ``D`` (SPEC.md section 3).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float = 0.0
    E: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    exponents: tuple[int, ...] = ()
    name: str = "lure"
    input_unit: str = "N"
    output_unit: str = "m"

    def __post_init__(self):
        A = np.array(self.A, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        exps = tuple(int(p) for p in self.exponents)
        if any(p < 2 for p in exps):
            raise ValueError(f"exponents must be integers >= 2, got {exps}")
        s = len(exps)
        E = np.zeros((n, 0)) if (s == 0 and np.size(self.E) == 0) else self.E
        object.__setattr__(self, "A", _as_matrix("A", A, (n, n)))
        object.__setattr__(self, "B", _as_matrix("B", self.B, (n,)))
        object.__setattr__(self, "C", _as_matrix("C", self.C, (n,)))
        object.__setattr__(self, "E", _as_matrix("E", E, (n, s)))
        object.__setattr__(self, "exponents", exps)
        d = float(self.D)
        if not np.isfinite(d):
            raise ValueError("D must be finite")
        object.__setattr__(self, "D", d)

    @property
    def order(self) -> int:
        """State dimension n."""
        return self.A.shape[0]

    def linear_part(self) -> LureSystem:
        """Return the same plant with the nonlinearity removed (E = 0)."""
        return LureSystem(self.A, self.B, self.C, self.D, np.zeros((self.order, 0)), (),
                          self.name + "-linear", self.input_unit, self.output_unit)

    def replace(self, **changes) -> LureSystem:
        """Return a copy with some fields replaced (like :func:`dataclasses.replace`)."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    def zeta(self, y):
        """Evaluate ζ(y), shape ``y.shape + (s,)``."""
        y = np.asarray(y, dtype=np.float64)
        return np.stack([y**p for p in self.exponents], axis=-1)

    def rhs(self, x, u):
        """Continuous-time state derivative for state ``x`` (shape (..., n)) and input ``u``."""
        x = np.asarray(x, dtype=np.float64)
        y = x @ self.C + self.D * np.asarray(u)
        dx = x @ self.A.T + np.multiply.outer(np.asarray(u, dtype=np.float64), self.B)
        if self.exponents:
            dx = dx + self.zeta(y) @ self.E.T
        return dx


def duffing(m: float = 1.0, c: float = 1.0, k: float = 500.0, kq: float = 5e4,
            kc: float = 1e8, D: float = 0.0) -> LureSystem:
    """Return the Duffing oscillator of thesis Table 3.1 in the Lur'e form (3.2).

    ``m ÿ + c ẏ + k y + kq y² + kc y³ = u`` with state ``x = [y, ẏ]``, ``ζ = [y², y³]``.

    Parameters
    ----------
    m : float
        Mass [kg], default 1.
    c : float
        Linear damping [N s/m], default 1.
    k : float
        Linear stiffness [N/m], default 500.
    kq : float
        Quadratic stiffness [N/m²], default 5e4.
    kc : float
        Cubic stiffness [N/m³], default 1e8.
    D : float
        Direct feedthrough [m/N] of the output, default 0 (thesis 3.1.2 uses 2e-4).

    Returns
    -------
    LureSystem

    Examples
    --------
    >>> sys = duffing()
    >>> round(linear_natural_frequency(sys)[0], 2)
    3.56
    """
    for name, val in (("m", m), ("c", c), ("k", k)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be finite and > 0, got {val}")
    A = [[0.0, 1.0], [-k / m, -c / m]]
    B = [0.0, 1.0 / m]
    C = [1.0, 0.0]
    E = [[0.0, 0.0], [-kq / m, -kc / m]]
    return LureSystem(A, B, C, D, E, (2, 3), name="duffing")


def linear_natural_frequency(sys: LureSystem) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequencies [Hz] and damping ratios of the linear part's modes.

    Returns
    -------
    fn : ndarray, shape (n_modes,)
        Undamped natural frequencies in Hz, ascending (one per complex pair).
    zeta : ndarray, shape (n_modes,)
        Damping ratios.
    """
    ev = np.linalg.eigvals(sys.A)
    ev = ev[np.imag(ev) >= 0]
    wn = np.abs(ev)
    zeta = -np.real(ev) / np.where(wn > 0, wn, 1.0)
    order = np.argsort(wn)
    return wn[order] / (2 * np.pi), zeta[order]
