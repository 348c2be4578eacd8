"""PNLSS model files (JSON).

Format, version 1 — one JSON object::

    {
      "format": "fblin_gym.pnlss",      # fixed tag
      "version": 1,                     # integer format version
      "order": n,                       # state dimension
      "exponents": [p_1, ..., p_s],     # ζ(y) = [y**p_1, ..., y**p_s]
      "dt": 0.001,                      # sample time [s]
      "A": [[...], ...],                # n rows of n numbers
      "B": [...],                       # n numbers
      "C": [...],                       # n numbers
      "D": 0.0,                         # number
      "E": [[...], ...],                # n rows of s numbers
      "fit": {...},                     # fit statistics (model.meta["fit"], may be {})
      "meta": {...}                     # everything else in model.meta (provenance, ...)
    }

Numbers are written with full ``repr`` precision, so a save/load round trip is exact.  NaN and
infinities are not allowed anywhere (JSON has no such values).  ``meta`` and ``fit`` must be
JSON-serialisable; numpy scalars and arrays in them are converted to numbers and lists.

:func:`save_model` writes atomically (temporary file in the destination directory, flushed
and fsync'ed, then :func:`os.replace`), so a reader never sees a partial file.
:func:`load_model` validates the tag, the version, every shape and finiteness and raises a
:class:`ValueError` naming the problem and the file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .._atomic import atomic_output
from .model import PNLSSModel

__all__ = ["FORMAT", "VERSION", "load_model", "model_from_dict", "model_to_dict", "save_model"]

FORMAT = "fblin_gym.pnlss"
VERSION = 1


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, complex):
        raise ValueError("complex numbers cannot be stored in a model file's meta")
    return obj


def model_to_dict(model: PNLSSModel) -> dict:
    """Convert to the JSON-ready dictionary of format version 1 (see the module docstring)."""
    if not isinstance(model, PNLSSModel):
        raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
    meta = dict(model.meta)
    fit = meta.pop("fit", {})
    if not isinstance(fit, dict):
        raise ValueError(f"model.meta['fit'] must be a dict, got {type(fit).__name__}")
    return {"format": FORMAT, "version": VERSION, "order": model.order,
            "exponents": list(model.exponents), "dt": model.dt, "A": model.A.tolist(),
            "B": model.B.tolist(), "C": model.C.tolist(), "D": model.D,
            "E": model.E.tolist(), "fit": _jsonable(fit), "meta": _jsonable(meta)}


def _matrix(d, key, shape, where):
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    try:
        a = np.array(d[key], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: field {key!r} is not numeric ({exc})") from None
    if a.shape != shape:
        raise ValueError(f"{where}: field {key!r} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: field {key!r} contains non-finite values")
    return a


def model_from_dict(d: dict, where: str = "model") -> PNLSSModel:
    """Validate a format-version-1 dictionary and build the model.

    Parameters
    ----------
    d : dict
        Parsed JSON.
    where : str
        Name used in error messages (e.g. the file path).

    Raises
    ------
    ValueError
        Wrong tag or version, missing field, wrong shape, non-finite value.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise ValueError(f"{where}: format tag must be {FORMAT!r}, got {d.get('format')!r}")
    if d.get("version") != VERSION or isinstance(d.get("version"), bool):
        raise ValueError(f"{where}: unsupported version {d.get('version')!r} "
                         f"(this reader supports {VERSION})")
    n = d.get("order")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"{where}: order must be an integer >= 1, got {n!r}")
    exps = d.get("exponents")
    if not isinstance(exps, list) or not all(isinstance(p, int) and not isinstance(p, bool)
                                             and p >= 1 for p in exps):
        raise ValueError(f"{where}: exponents must be a list of integers >= 1, got {exps!r}")
    dt = d.get("dt")
    if (not isinstance(dt, int | float) or isinstance(dt, bool) or not math.isfinite(dt)
            or dt <= 0):
        raise ValueError(f"{where}: dt must be a finite number > 0, got {dt!r}")
    s = len(exps)
    A = _matrix(d, "A", (n, n), where)
    B = _matrix(d, "B", (n,), where)
    C = _matrix(d, "C", (n,), where)
    D = _matrix(d, "D", (), where)
    E = _matrix(d, "E", (n, s), where) if s else np.zeros((n, 0))
    if s == 0 and np.size(d.get("E", [])) != 0:
        raise ValueError(f"{where}: field 'E' must be empty when there are no exponents")
    fit = d.get("fit", {})
    meta = d.get("meta", {})
    if not isinstance(fit, dict) or not isinstance(meta, dict):
        raise ValueError(f"{where}: 'fit' and 'meta' must be JSON objects")
    meta = dict(meta)
    if fit:
        meta["fit"] = fit
    return PNLSSModel(A=A, B=B, C=C, D=float(D), E=E, exponents=tuple(exps), dt=float(dt),
                      meta=meta)


def save_model(model: PNLSSModel, path) -> Path:
    """Write ``model`` to ``path`` (format version 1), atomically.

    Parameters
    ----------
    model : PNLSSModel
    path : str or os.PathLike
        Destination file; its directory must exist.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``model.meta`` is not JSON-serialisable or contains NaN/inf.
    """
    path = Path(path)
    try:
        text = json.dumps(model_to_dict(model), indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"model cannot be written as JSON: {exc}") from None
    with atomic_output(path, "w", make_parents=False) as fh:
        fh.write(text + "\n")
    return path


def _reject_constant(name):
    raise ValueError(f"non-finite number {name}")


def load_model(path) -> PNLSSModel:
    """Read and validate a model file written by :func:`save_model`.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    PNLSSModel

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        Truncated or invalid JSON, wrong format tag or version, wrong shapes, NaN/inf.
    """
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file: {exc}") from None
    try:
        d = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (truncated or corrupt): {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return model_from_dict(d, where=str(path))
