"""Argument checks shared by the whole package: one message format for bad input.

Every public entry point that takes a user value (``gym.make`` keywords, ``reset``
options, plant parameters, model files, CLI options) converts it with these helpers, so a
wrong type or an out-of-range value gives a ``TypeError``/``ValueError`` that names the
argument and its accepted range, never a raw numpy message or a silent NaN.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = ["as_bool", "as_float", "as_int", "describe_range"]


def describe_range(gt=None, ge=None, lt=None, le=None) -> str:
    """Human-readable range, e.g. ``"> 0"``, ``"in [1, 10]"``."""
    lo = f"({gt:g}" if gt is not None else (f"[{ge:g}" if ge is not None else None)
    hi = f"{lt:g})" if lt is not None else (f"{le:g}]" if le is not None else None)
    if lo and hi:
        return f"in {lo}, {hi}"
    if lo:
        return f"{'>' if gt is not None else '>='} {gt if gt is not None else ge:g}"
    if hi:
        return f"{'<' if lt is not None else '<='} {lt if lt is not None else le:g}"
    return "finite"


def _range_ok(x, gt, ge, lt, le) -> bool:
    return ((gt is None or x > gt) and (ge is None or x >= ge)
            and (lt is None or x < lt) and (le is None or x <= le))


def as_float(name: str, value, *, gt=None, ge=None, lt=None, le=None,
             finite: bool = True) -> float:
    """``value`` as a Python float, or a clear error naming ``name`` and the range.

    Accepts real numbers (Python or numpy, not ``bool``, not strings, not complex).

    Raises
    ------
    TypeError
        Not a real number.
    ValueError
        Not finite, or outside the range.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf":
            value = value.item()
        else:
            raise TypeError(f"{name} must be a real number ({describe_range(gt, ge, lt, le)}), "
                            f"got {value!r} ({type(value).__name__})")
    x = float(value)
    if finite and not math.isfinite(x):
        raise ValueError(f"{name} must be finite ({describe_range(gt, ge, lt, le)}), got {x!r}")
    if not _range_ok(x, gt, ge, lt, le):
        raise ValueError(f"{name} must be {describe_range(gt, ge, lt, le)}, got {x!r}")
    return x


def as_int(name: str, value, *, gt=None, ge=None, lt=None, le=None) -> int:
    """``value`` as a Python int; floats are accepted only if integral (``2.0``, not ``2.5``).

    Raises
    ------
    TypeError
        Not an integer (a bool, a string, a non-integral float).
    ValueError
        Outside the range.
    """
    if isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be an integer ({describe_range(gt, ge, lt, le)}), "
                        f"got {value!r}")
    if isinstance(value, numbers.Integral):
        x = int(value)
    elif isinstance(value, numbers.Real) and math.isfinite(float(value)) \
            and float(value).is_integer():
        x = int(value)
    else:
        raise TypeError(f"{name} must be an integer ({describe_range(gt, ge, lt, le)}), "
                        f"got {value!r} ({type(value).__name__})")
    if not _range_ok(x, gt, ge, lt, le):
        raise ValueError(f"{name} must be an integer {describe_range(gt, ge, lt, le)}, "
                         f"got {x}")
    return x


def as_bool(name: str, value) -> bool:
    """``value`` as a bool (Python or numpy bool only)."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise TypeError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
