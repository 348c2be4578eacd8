"""Continuous-time SISO Lur'e plants, thesis eq. (1.3)/(3.2).

A Lur'e plant is an LTI system with a static output nonlinearity fed back into
its state equation::

    dx/dt = A x + B u + E ζ(y),     y = C x + D u,     ζ(y) = [ζ_1(y), …, ζ_s(y)]

with the output functions ζ_j a :class:`~fblin_gym.systems.basis.Basis` (monomials
``y**p`` by default; ``y|y|``, ``tanh(y/a)`` and user functions too).

The state of the art in this package is a frozen description (:class:`LureSystem`)
and pure functions on arrays that use it; nothing here holds state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .._validate import as_float
from .basis import Basis, as_basis

__all__ = ["LureSystem", "duffing", "linear_natural_frequency"]


def _real_array(name: str, value) -> np.ndarray:
    """``value`` as a float64 array; ``TypeError`` for strings, complex, bools, objects."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise TypeError(f"{name} must be a real numeric array ({exc})") from None
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be a real numeric array, got dtype {arr.dtype}"
                        + (" (complex values are not cast to real)" if arr.dtype.kind == "c"
                           else ""))
    return np.array(arr, dtype=np.float64)


def _as_matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = _real_array(name, value)
    # only singleton axes may be added or dropped ((n, 1) for (n,)): never a reshuffle
    if arr.shape != shape and [d for d in arr.shape if d != 1] == [d for d in shape if d != 1]:
        arr = arr.reshape(shape)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False, init=False)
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
        Coefficients of the output functions in the state equation.
    basis : Basis, tuple of int or str
        The output functions ``ζ(y)`` (:mod:`fblin_gym.systems.basis`): a
        :class:`~fblin_gym.systems.basis.Basis`, a tuple of integer exponents (monomials
        ``y**p``) or a text such as ``"y^2, y^3"`` or ``"y|y|"``.
    name : str
        Human-readable name.
    input_unit, output_unit : str
        Units of ``u`` and ``y``.
    exponents : tuple of int, optional
        Keyword alias of ``basis`` for monomials (``exponents=(2, 3)``).

    Notes
    -----
    The *underlying linear part* is ``(A, B, C, D)``; the *target dynamics* of the
    benchmark are ``(A, B, C)`` without ``D``.  Implements
    :class:`~fblin_gym.systems.plant.Plant`: environments integrate it with RK4
    (``integrated``) and it is its own continuous Lur'e form (``exact_lure``).
    """

    integrated: ClassVar[bool] = True
    exact_lure: ClassVar[bool] = True

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    E: np.ndarray
    basis: Basis
    name: str
    input_unit: str
    output_unit: str

    def __init__(self, A, B, C, D: float = 0.0, E=None, basis=(), name: str = "lure",
                 input_unit: str = "N", output_unit: str = "m", *, exponents=None):
        if exponents is not None:
            basis = exponents
        A = _real_array("A", A)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        bas = as_basis(basis)
        if any(t.kind == "pow" and t.p < 2 for t in bas):
            raise ValueError(f"plant basis terms y^p need p >= 2 (the linear term belongs to "
                             f"A), got {list(bas.labels)}")
        s = len(bas)
        if E is None or (s == 0 and np.size(E) == 0):
            E = np.zeros((n, s))
        object.__setattr__(self, "A", _as_matrix("A", A, (n, n)))
        object.__setattr__(self, "B", _as_matrix("B", B, (n,)))
        object.__setattr__(self, "C", _as_matrix("C", C, (n,)))
        object.__setattr__(self, "E", _as_matrix("E", E, (n, s)))
        object.__setattr__(self, "basis", bas)
        object.__setattr__(self, "D", as_float("D", D))
        object.__setattr__(self, "name", str(name))
        object.__setattr__(self, "input_unit", str(input_unit))
        object.__setattr__(self, "output_unit", str(output_unit))

    @property
    def order(self) -> int:
        """State dimension n."""
        return self.A.shape[0]

    @property
    def exponents(self) -> tuple[int, ...]:
        """Exponents of a monomial basis (``ValueError`` for other bases)."""
        return self.basis.exponents

    def substeps(self, dt: float, max_substeps: int | None = None) -> int:
        """RK4 substeps per sample of ``dt`` (:func:`~fblin_gym.systems.rk4_substeps`)."""
        from .simulate import rk4_substeps

        return rk4_substeps(self, dt, max_substeps=max_substeps)

    def continuous_lure(self) -> LureSystem:
        """The plant itself (it is in the continuous Lur'e form)."""
        return self

    def describe(self) -> dict:
        """JSON-ready description: type, name, order, ``A, B, C, D, E`` and the basis."""
        return {"type": type(self).__name__, "name": self.name, "order": int(self.order),
                "A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(), "D": self.D,
                "E": self.E.tolist(), "basis": list(self.basis.labels)}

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
        return self.basis.eval(y)

    def rhs(self, x, u):
        """Continuous-time state derivative for state ``x`` (shape (..., n)) and input ``u``."""
        x = np.asarray(x, dtype=np.float64)
        y = x @ self.C + self.D * np.asarray(u)
        dx = x @ self.A.T + np.multiply.outer(np.asarray(u, dtype=np.float64), self.B)
        if len(self.basis):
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
    >>> fn, zeta = linear_natural_frequency(sys)
    >>> round(float(fn[0]), 2), round(float(zeta[0]), 4)
    (3.56, 0.0224)
    """
    m = as_float("m", m, gt=0)
    c = as_float("c", c, gt=0)
    k = as_float("k", k, gt=0)
    kq = as_float("kq", kq)
    kc = as_float("kc", kc)
    D = as_float("D", D)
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
