"""Bases of output functions ζ(y) for the nonlinearity of Lur'e plants and PNLSS models.

A Lur'e plant ``dx/dt = A x + B u + E ζ(y)`` and the PNLSS model
``x(k+1) = A x + B u + E ζ(y)`` carry a static nonlinearity ``ζ(y) = [ζ_1(y), …, ζ_s(y)]``
of the output, one column of ``E`` per basis function.  :class:`Basis` names those
functions.  Built in:

==============  =========================  ==============================  ==================
token           function                   code ``(p, a)`` in the kernels  typical use
==============  =========================  ==============================  ==================
``y^p``, ``p``  ``y**p`` (``p >= 1``)      ``(p, 0)``                      the monomials of
                                                                           the thesis
``y|y|``        ``y·|y|``                  ``(−2, 0)``                     quadratic damping /
                                                                           softening springs
``y|y|^k``      ``y·|y|^k`` (``k >= 1``)   ``(−(k+1), 0)``                 odd signed powers
``tanh(y/a)``   ``tanh(y / a)``            ``(0, a)``                      saturation
``user:NAME``   a numba-compiled ``f(y)``  ``(0, 0)`` plus the function    your own spring
==============  =========================  ==============================  ==================

Monomials are the fast path everywhere (integer powers by repeated multiplication,
constant exponents in the fused environment kernel).  The other built-in terms are
evaluated by :func:`zeta1` / :func:`dzeta1` inside the same compiled kernels.  A user term
(:meth:`Basis.user`) is a plant-only feature: environments and :func:`fblin_gym.systems.
simulate` compile a kernel for it (once per process: a closure over a numba dispatcher
cannot go to numba's disk cache); models fitted from data use built-in terms only, since
a model file must never carry code.

Kernel encoding
---------------
Compiled code receives a basis as two arrays: ``exps`` (int64, s) and ``zsc`` (float64,
s), with ``exps[q] = p > 0`` for ``y**p``, ``exps[q] = −p < 0`` for ``y·|y|^(p−1)``,
``exps[q] = 0`` for ``tanh(y / zsc[q])`` (``zsc[q] > 0``) and ``exps[q] = 0, zsc[q] = 0``
for a user slot.  Every built-in term is homogeneous of degree ``p`` except ``tanh``, which
:meth:`Basis.scaled` rescales instead (used when fitting in normalised signals).

Examples
--------
>>> b = Basis.parse("y^2, y^3")
>>> b.exponents
(2, 3)
>>> Basis.parse("y|y|, tanh(y/0.001)").labels
('y|y|', 'tanh(y/0.001)')
>>> [round(float(v), 6) for v in Basis.parse("y|y|").eval(-0.5)]
[-0.25]
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["MAX_POWER", "Basis", "Term", "as_basis", "dzeta1", "ipow", "zeta1"]

MAX_POWER = 15
"""Largest exponent of a built-in power term (higher powers overflow float64 too easily)."""


@njit(cache=True, inline="always")
def ipow(y, p):
    """``y**p`` for a small non-negative integer ``p`` by repeated multiplication.

    Measured: libm ``pow`` made the RK4 kernel ~5x slower than this loop.
    """
    z = 1.0
    for _ in range(p):
        z *= y
    return z


@njit(cache=True, inline="always")
def zeta1(p, a, y):
    """One built-in basis function at ``y`` (encoding: module docstring).

    ``p > 0``: ``y**p`` (``1.0*y`` then ``p − 1`` products, as :func:`ipow`);
    ``p < 0``: ``y·|y|^(−p−1)``; ``p == 0``: ``tanh(y / a)``.
    """
    if p > 0:
        z = y
        for _ in range(p - 1):
            z *= y
        return z
    if p < 0:
        ay = abs(y)
        z = y
        for _ in range(-p - 1):
            z *= ay
        return z
    return math.tanh(y / a)


@njit(cache=True, inline="always")
def dzeta1(p, a, y):
    """Derivative ``dζ/dy`` of :func:`zeta1` at ``y``."""
    if p > 0:
        return p * ipow(y, p - 1)
    if p < 0:
        return -p * ipow(abs(y), -p - 1)
    t = math.tanh(y / a)
    return (1.0 - t * t) / a


@dataclass(frozen=True, eq=False)
class Term:
    """One basis function ``ζ_j(y)``.

    Attributes
    ----------
    kind : {"pow", "spow", "tanh", "user"}
        ``y**p``, ``y·|y|^(p−1)``, ``tanh(y / scale)`` or a user function.
    p : int
        Exponent (``pow``: ``p >= 1``; ``spow``: ``p >= 2``); 0 otherwise.
    scale : float
        ``tanh`` scale [output unit] (> 0); 0 otherwise.
    func : callable or None
        ``user``: a numba ``@njit`` function ``float -> float``.
    dfunc : callable or None
        ``user``: its derivative (optional; used by :func:`~fblin_gym.systems.rk4_substeps`
        only, a central difference otherwise).
    name : str
        ``user``: the label.
    """

    kind: str
    p: int = 0
    scale: float = 0.0
    func: Callable | None = None
    dfunc: Callable | None = None
    name: str = ""

    def __post_init__(self):
        kind = self.kind
        if kind not in ("pow", "spow", "tanh", "user"):
            raise ValueError(f"basis term kind must be 'pow', 'spow', 'tanh' or 'user', "
                             f"got {kind!r}")
        if kind in ("pow", "spow"):
            p = self.p
            if isinstance(p, bool) or not isinstance(p, int | np.integer) or \
                    not (1 if kind == "pow" else 2) <= int(p) <= MAX_POWER:
                lo = 1 if kind == "pow" else 2
                raise ValueError(f"exponent of a {kind!r} term must be an integer in "
                                 f"[{lo}, {MAX_POWER}], got {p!r}")
            object.__setattr__(self, "p", int(p))
        elif kind == "tanh":
            s = self.scale
            if isinstance(s, bool) or not isinstance(s, int | float | np.floating) or \
                    not (math.isfinite(s) and s > 0):
                raise ValueError(f"scale of a tanh term must be a finite number > 0, got {s!r}")
            object.__setattr__(self, "scale", float(s))
        else:
            if not callable(self.func) or not hasattr(self.func, "py_func"):
                raise TypeError("a user basis term needs a numba @njit function f(y) -> float, "
                                f"got {self.func!r}")
            if self.dfunc is not None and not hasattr(self.dfunc, "py_func"):
                raise TypeError(f"dfunc must be a numba @njit function, got {self.dfunc!r}")
            if not self.name:
                object.__setattr__(self, "name", getattr(self.func, "__name__", "f"))

    @property
    def label(self) -> str:
        """Human-readable form, e.g. ``y^3``, ``y|y|``, ``tanh(y/0.001)``."""
        if self.kind == "pow":
            return "y" if self.p == 1 else f"y^{self.p}"
        if self.kind == "spow":
            return "y|y|" if self.p == 2 else f"y|y|^{self.p - 1}"
        if self.kind == "tanh":
            return f"tanh(y/{self.scale:g})"
        return f"user:{self.name}"

    @property
    def code(self) -> tuple[int, float]:
        """Kernel encoding ``(exps, zsc)`` of this term (module docstring)."""
        if self.kind == "pow":
            return self.p, 0.0
        if self.kind == "spow":
            return -self.p, 0.0
        if self.kind == "tanh":
            return 0, self.scale
        return 0, 0.0

    @property
    def degree(self) -> int | None:
        """Degree of homogeneity ``ζ(c y) = c^d ζ(y)`` (None for tanh and user terms)."""
        return self.p if self.kind in ("pow", "spow") else None

    def to_dict(self) -> dict:
        """JSON form (built-in terms only)."""
        if self.kind == "user":
            raise ValueError(f"user basis term {self.name!r} cannot be stored in a file "
                             "(files never carry code)")
        if self.kind == "tanh":
            return {"kind": "tanh", "scale": self.scale}
        return {"kind": self.kind, "p": self.p}

    def eval(self, y):
        """The function at ``y`` (numpy)."""
        y = np.asarray(y, dtype=np.float64)
        if self.kind == "pow":
            return y ** self.p
        if self.kind == "spow":
            return y * np.abs(y) ** (self.p - 1)
        if self.kind == "tanh":
            return np.tanh(y / self.scale)
        f = self.func.py_func if hasattr(self.func, "py_func") else self.func
        return np.vectorize(lambda v: float(f(float(v))), otypes=[np.float64])(y)

    def deriv(self, y):
        """Its derivative at ``y`` (numpy; user terms: ``dfunc`` or a central difference)."""
        y = np.asarray(y, dtype=np.float64)
        if self.kind == "pow":
            return self.p * y ** (self.p - 1)
        if self.kind == "spow":
            return self.p * np.abs(y) ** (self.p - 1)
        if self.kind == "tanh":
            return (1.0 - np.tanh(y / self.scale) ** 2) / self.scale
        if self.dfunc is not None:
            g = self.dfunc.py_func
            return np.vectorize(lambda v: float(g(float(v))), otypes=[np.float64])(y)
        h = 1e-6 * np.maximum(np.abs(y), 1e-9)
        return (self.eval(y + h) - self.eval(y - h)) / (2 * h)


_TOKEN_POW = re.compile(r"^(?:y\s*(?:\^|\*\*)\s*)?(\d+)$")
_TOKEN_SPOW = re.compile(r"^y\s*\|y\|(?:\s*(?:\^|\*\*)\s*(\d+))?$")
_TOKEN_TANH = re.compile(r"^tanh\s*\(\s*y\s*/\s*([0-9.eE+-]+)\s*\)$|^tanh:([0-9.eE+-]+)$")


def _parse_token(tok: str) -> Term:
    t = tok.strip()
    m = _TOKEN_POW.match(t)
    if m:
        return Term("pow", int(m.group(1)))
    m = _TOKEN_SPOW.match(t)
    if m:
        k = int(m.group(1)) if m.group(1) else 1
        return Term("spow", k + 1)
    m = _TOKEN_TANH.match(t)
    if m:
        try:
            return Term("tanh", scale=float(m.group(1) or m.group(2)))
        except ValueError:
            pass
    raise ValueError(f"unknown basis term {tok!r}; accepted: 'y^p' or 'p' (p = 1 … "
                     f"{MAX_POWER}), 'y|y|', 'y|y|^k', 'tanh(y/a)' or 'tanh:a' (a > 0)")


class Basis:
    """An ordered tuple of basis functions (immutable).

    Parameters
    ----------
    terms : iterable of Term or int
        The functions; an ``int p`` is the monomial ``y**p``.

    Raises
    ------
    ValueError
        On a duplicate term (two equal columns of ``E`` are not identifiable).
    """

    __slots__ = ("_terms",)

    def __init__(self, terms: Iterable = ()):
        out = []
        if isinstance(terms, Basis):
            terms = terms.terms
        if isinstance(terms, str):
            raise TypeError("use Basis.parse(text) for a string")
        for t in terms:
            if isinstance(t, Term):
                out.append(t)
            elif isinstance(t, bool):
                raise TypeError(f"basis terms must be Term objects or integer exponents, "
                                f"got {t!r}")
            elif isinstance(t, int | np.integer):
                out.append(Term("pow", int(t)))
            else:
                raise TypeError(f"basis terms must be Term objects or integer exponents, "
                                f"got {t!r}")
        keys = [(t.kind, t.p, t.scale, id(t.func) if t.func is not None else 0) for t in out]
        dup = sorted({out[i].label for i, k in enumerate(keys) if keys.count(k) > 1})
        if dup:
            raise ValueError(f"duplicate basis term(s) {dup}: each column of E needs its "
                             "own function")
        object.__setattr__(self, "_terms", tuple(out))

    def __setattr__(self, name, value):
        raise AttributeError("Basis is immutable")

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (Basis, (self._terms,))

    # -- construction ---------------------------------------------------------------
    @classmethod
    def powers(cls, *exponents: int) -> Basis:
        """Monomials ``[y**p for p in exponents]``."""
        return cls(Term("pow", p) for p in exponents)

    @classmethod
    def parse(cls, text) -> Basis:
        """Basis from text (``"y^2, y^3"``, ``"3,5,7"``, ``"y|y|, tanh(y/1e-3)"``) or a list."""
        if isinstance(text, Basis):
            return text
        if isinstance(text, str):
            toks = [t for t in text.split(",") if t.strip()]
            return cls(_parse_token(t) for t in toks)
        items = list(text)
        return cls(_parse_token(t) if isinstance(t, str) else t for t in items)

    @classmethod
    def user(cls, func, dfunc=None, name: str = "") -> Term:
        """A user term: ``func`` a numba ``@njit`` function ``float -> float``."""
        return Term("user", func=func, dfunc=dfunc, name=name)

    @classmethod
    def from_list(cls, items, where: str = "basis") -> Basis:
        """Inverse of :meth:`to_list` (validating every entry)."""
        if not isinstance(items, list):
            raise ValueError(f"{where} must be a list of terms, got {type(items).__name__}")
        terms = []
        for i, it in enumerate(items):
            if not isinstance(it, dict) or "kind" not in it:
                raise ValueError(f"{where}[{i}] must be an object with a 'kind', got {it!r}")
            kind = it["kind"]
            extra = set(it) - {"kind", "p", "scale"}
            if extra:
                raise ValueError(f"{where}[{i}]: unknown field(s) {sorted(extra)}")
            if kind in ("pow", "spow"):
                p = it.get("p")
                if isinstance(p, bool) or not isinstance(p, int):
                    raise ValueError(f"{where}[{i}].p must be an integer, got {p!r}")
                terms.append(Term(kind, p))
            elif kind == "tanh":
                s = it.get("scale")
                if isinstance(s, bool) or not isinstance(s, int | float):
                    raise ValueError(f"{where}[{i}].scale must be a number, got {s!r}")
                terms.append(Term("tanh", scale=float(s)))
            else:
                raise ValueError(f"{where}[{i}].kind must be 'pow', 'spow' or 'tanh', got "
                                 f"{kind!r}")
        return cls(terms)

    # -- properties -------------------------------------------------------------------
    @property
    def terms(self) -> tuple[Term, ...]:
        """The basis functions."""
        return self._terms

    def __len__(self) -> int:
        return len(self._terms)

    def __iter__(self):
        return iter(self._terms)

    def __getitem__(self, i):
        return self._terms[i]

    def __eq__(self, other) -> bool:
        if not isinstance(other, Basis):
            return NotImplemented
        return [t.code for t in self] == [t.code for t in other] and \
            [t.func for t in self] == [t.func for t in other]

    def __hash__(self) -> int:
        return hash(tuple((t.code, id(t.func)) for t in self))

    def __repr__(self) -> str:
        return f"Basis({', '.join(self.labels)})" if self._terms else "Basis()"

    @property
    def labels(self) -> tuple[str, ...]:
        """Labels of the terms."""
        return tuple(t.label for t in self._terms)

    @property
    def is_monomial(self) -> bool:
        """Whether every term is an integer power ``y**p``."""
        return all(t.kind == "pow" for t in self._terms)

    @property
    def has_user(self) -> bool:
        """Whether a term is a user function (plants only)."""
        return any(t.kind == "user" for t in self._terms)

    @property
    def exponents(self) -> tuple[int, ...]:
        """Exponents of a monomial basis (``ValueError`` for other bases)."""
        if not self.is_monomial:
            raise ValueError(f"basis {list(self.labels)} is not made of monomials y^p")
        return tuple(t.p for t in self._terms)

    @property
    def user_funcs(self) -> tuple:
        """The user functions, in the order of their terms."""
        return tuple(t.func for t in self._terms if t.kind == "user")

    def codes(self) -> tuple[np.ndarray, np.ndarray]:
        """``(exps int64 (s,), zsc float64 (s,))`` for the compiled kernels."""
        exps = np.array([t.code[0] for t in self._terms], dtype=np.int64)
        zsc = np.array([t.code[1] for t in self._terms], dtype=np.float64)
        return exps, zsc

    def to_list(self) -> list[dict]:
        """JSON form (``ValueError`` for user terms)."""
        return [t.to_dict() for t in self._terms]

    # -- numerics -----------------------------------------------------------------------
    def eval(self, y) -> np.ndarray:
        """ζ(y), shape ``y.shape + (s,)``."""
        y = np.asarray(y, dtype=np.float64)
        if not self._terms:
            return np.zeros((*y.shape, 0))
        return np.stack([t.eval(y) for t in self._terms], axis=-1)

    def deriv(self, y) -> np.ndarray:
        """ζ'(y), shape ``y.shape + (s,)``."""
        y = np.asarray(y, dtype=np.float64)
        if not self._terms:
            return np.zeros((*y.shape, 0))
        return np.stack([t.deriv(y) for t in self._terms], axis=-1)

    def scaled(self, sy: float) -> tuple[Basis, np.ndarray]:
        """Basis and column factors for normalised signals ``ỹ = y / sy``.

        ``ζ_j(sy·ỹ) = c_j ζ̃_j(ỹ)``: homogeneous terms keep their function with
        ``c_j = sy^p``; ``tanh(y/a)`` becomes ``tanh(ỹ/(a/sy))`` with ``c_j = 1``.  With the
        state unchanged, the coefficient matrix in normalised signals is
        ``E_n[:, j] = E[:, j] · c_j``.

        Returns
        -------
        basis : Basis
        factors : ndarray, shape (s,)
        """
        terms, c = [], []
        for t in self._terms:
            if t.degree is not None:
                terms.append(t)
                c.append(sy ** t.degree)
            elif t.kind == "tanh":
                terms.append(Term("tanh", scale=t.scale / sy))
                c.append(1.0)
            else:
                raise ValueError("a user basis term cannot be rescaled")
        return Basis(terms), np.array(c, dtype=np.float64)


def as_basis(value) -> Basis:
    """A :class:`Basis` from a Basis, a tuple of exponents/terms or a text."""
    if isinstance(value, Basis):
        return value
    if isinstance(value, str):
        return Basis.parse(value)
    if value is None:
        return Basis()
    return Basis(value)
