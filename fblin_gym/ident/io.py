"""PNLSS model files (JSON).

Format, version 2 — one JSON object::

    {
      "format": "fblin_gym.pnlss",      # fixed tag
      "version": 2,                     # integer format version
      "order": n,                       # state dimension
      "basis": [{"kind": "pow", "p": 2},  # ζ(y): one entry per column of E
                {"kind": "spow", "p": 2}, #   pow: y**p; spow: y|y|^(p-1);
                {"kind": "tanh", "scale": 0.001}],  # tanh: tanh(y/scale)
      "dt": 0.001,                      # sample time [s]
      "A": [[...], ...],                # n rows of n numbers
      "B": [...],                       # n numbers
      "C": [...],                       # n numbers
      "D": 0.0,                         # number
      "E": [[...], ...],                # n rows of s numbers
      "env_overrides": {...},           # environment keywords the data were taken with
      "fit": {...},                     # fit statistics (model.meta["fit"], may be {})
      "meta": {...}                     # everything else in model.meta (provenance, ...)
    }

Version 1 files (``"exponents": [p_1, …, p_s]`` instead of ``"basis"``: monomials) are read
as well; :func:`save_model` always writes version 2.

Numbers are written with full ``repr`` precision, so a save/load round trip is exact.  NaN and
infinities are not allowed anywhere (JSON has no such values).  ``meta`` and ``fit`` must be
JSON-serialisable; numpy scalars and arrays in them are converted to numbers and lists.

:func:`save_model` writes atomically (:mod:`fblin_gym._atomic`), so a reader never sees a
partial file.  :func:`load_model` reads at most :data:`~fblin_gym._files.MAX_JSON_BYTES` of a
regular file (never a device), and validates the tag, the version, every field's type
(numbers, not strings or booleans), shape and finiteness, the uniqueness of the basis terms
and of the keys of every JSON object, and — unless ``allow_unstable=True`` — that the linear
part is stable (spectral radius of ``A`` below 1); it raises a :class:`ValueError` naming
the file, the field and the value.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .._atomic import atomic_output
from .._files import MAX_JSON_BYTES, parse_json, read_limited
from ..systems.basis import Basis
from .model import PNLSSModel

__all__ = ["FORMAT", "VERSION", "load_model", "model_from_dict", "model_to_dict", "save_model"]

FORMAT = "fblin_gym.pnlss"
VERSION = 2
_READABLE = (1, 2)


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
    """Convert to the JSON-ready dictionary of format version 2 (see the module docstring)."""
    if not isinstance(model, PNLSSModel):
        raise TypeError(f"model must be a PNLSSModel, got {type(model).__name__}")
    meta = dict(model.meta)
    fit = meta.pop("fit", {})
    overrides = meta.pop("env_overrides", {})
    if not isinstance(fit, dict):
        raise ValueError(f"model.meta['fit'] must be a dict, got {type(fit).__name__}")
    return {"format": FORMAT, "version": VERSION, "order": model.order,
            "basis": model.basis.to_list(), "dt": model.dt, "A": model.A.tolist(),
            "B": model.B.tolist(), "C": model.C.tolist(), "D": model.D,
            "E": model.E.tolist(), "env_overrides": _jsonable(overrides),
            "fit": _jsonable(fit), "meta": _jsonable(meta)}


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _numbers(value, shape, key, where, full=None):
    """Nested lists of JSON numbers of exactly ``shape`` → float64 array (strings refused).

    ``full`` is the shape of the whole field (messages name it, not a row's shape).
    """
    full = shape if full is None else full
    if len(shape) == 0:
        if not _is_number(value):
            raise ValueError(f"{where}: field {key!r} must be a number, got {value!r}")
        return np.float64(value)
    if not isinstance(value, list) or len(value) != shape[0]:
        got = f"a list of {len(value)}" if isinstance(value, list) else repr(value)[:60]
        if len(shape) < len(full):
            got += " in a row"
        raise ValueError(f"{where}: field {key!r} must have shape {full}, got {got}")
    return np.array([_numbers(v, shape[1:], key, where, full) for v in value],
                    dtype=np.float64)


_MAX_ABS = 1e150  # a product of two entries must stay finite inside the filter and MPC


def _matrix(d, key, shape, where):
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    a = np.asarray(_numbers(d[key], shape, key, where), dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))
        raise ValueError(f"{where}: field {key!r} contains non-finite values (first at "
                         f"index {tuple(int(i) for i in bad[0])})")
    if a.size and np.max(np.abs(a)) > _MAX_ABS:
        raise ValueError(f"{where}: field {key!r} has an entry of magnitude "
                         f"{np.max(np.abs(a)):.3g} > {_MAX_ABS:g} (overflows in the observer)")
    tiny = (a != 0) & (np.abs(a) < 1 / _MAX_ABS)
    if tiny.any():
        raise ValueError(f"{where}: field {key!r} has a nonzero entry of magnitude "
                         f"{np.min(np.abs(a[tiny])):.3g} < {1 / _MAX_ABS:g} (underflows in the "
                         "observer; write 0 for a zero)")
    return a


def _check_paths(B, C, E, where) -> None:
    """The model has an output, and the input reaches the state."""
    if not np.any(C):
        raise ValueError(f"{where}: field 'C' is all zero (the model has no output)")
    if not np.any(B) and not np.any(E):
        raise ValueError(f"{where}: fields 'B' and 'E' are all zero (the input never reaches "
                         "the state)")
    if not np.any(B):
        raise ValueError(f"{where}: field 'B' is all zero (the input never reaches the state; "
                         "only the output nonlinearity would drive it)")


_TANH_SCALES = (1e-12, 1e12)  # a tanh term's scale [output unit]: neither a step nor linear


def _reaches_output(A, B, C) -> bool:
    """Whether some Markov parameter ``C A^k B`` (k < n) is nonzero relative to its scale."""
    x, scale = B.copy(), np.linalg.norm(B)
    a_norm = max(np.linalg.norm(A, 2), 1e-300)
    c_norm = np.linalg.norm(C)
    for _ in range(len(B)):
        if abs(C @ x) > 1e-12 * c_norm * scale:
            return True
        x, scale = A @ x, scale * a_norm
    return False


def _basis_field(d, where) -> Basis:
    if "basis" in d and "exponents" in d:
        raise ValueError(f"{where}: give either 'basis' (version 2) or 'exponents' (version 1), "
                         "not both (they could disagree)")
    if "basis" in d:
        bas = Basis.from_list(d["basis"], where=f"{where}: field 'basis'")
        lo, hi = _TANH_SCALES
        for i, term in enumerate(bas.terms):
            if term.kind == "tanh" and not lo <= term.scale <= hi:
                raise ValueError(f"{where}: field 'basis'[{i}]: the scale of a tanh term must "
                                 f"be in [{lo:g}, {hi:g}] (output unit), got {term.scale:g}")
        return bas
    exps = d.get("exponents")
    if not isinstance(exps, list) or not all(isinstance(p, int) and not isinstance(p, bool)
                                             and p >= 1 for p in exps):
        raise ValueError(f"{where}: exponents must be a list of integers >= 1, got {exps!r}")
    return Basis.powers(*exps)


def model_from_dict(d: dict, where: str = "model", allow_unstable: bool = False) -> PNLSSModel:
    """Validate a model-file dictionary (format version 1 or 2) and build the model.

    Parameters
    ----------
    d : dict
        Parsed JSON.
    where : str
        Name used in error messages (e.g. the file path).
    allow_unstable : bool
        Accept a model whose linear part is unstable (spectral radius of ``A`` >= 1).

    Raises
    ------
    ValueError
        Wrong tag or version, missing field, wrong type (a string or boolean where a number
        belongs), wrong shape, non-finite value, duplicate basis term, unstable linear part.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise ValueError(f"{where}: format tag must be {FORMAT!r}, got {d.get('format')!r}")
    version = d.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version not in _READABLE:
        raise ValueError(f"{where}: unsupported version {version!r} "
                         f"(this reader supports {list(_READABLE)})")
    n = d.get("order")
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 64:
        raise ValueError(f"{where}: order must be an integer in [1, 64], got {n!r}")
    try:
        basis = _basis_field(d, where)
    except (TypeError, ValueError) as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    dt = d.get("dt")
    if not _is_number(dt) or not math.isfinite(dt) or not 1e-12 <= dt <= 1e6:
        raise ValueError(f"{where}: dt must be a number in [1e-12, 1e6] s (the sample time), "
                         f"got {dt!r}")
    s = len(basis)
    A = _matrix(d, "A", (n, n), where)
    B = _matrix(d, "B", (n,), where)
    C = _matrix(d, "C", (n,), where)
    D = _matrix(d, "D", (), where)
    if s:
        E = _matrix(d, "E", (n, s), where)
    else:
        e = d.get("E", [])
        if not (isinstance(e, list) and all(isinstance(r, list) and not r for r in e)):
            raise ValueError(f"{where}: field 'E' must be empty when the basis is empty")
        E = np.zeros((n, 0))
    _check_paths(B, C, E, where)
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    if rho >= 1.0 and not allow_unstable:
        raise ValueError(f"{where}: the linear part is unstable (spectral radius of 'A' = "
                         f"{rho:.6g} >= 1); pass allow_unstable=True (CLI: --allow-unstable) "
                         "to use it anyway")
    fit = d.get("fit", {})
    meta = d.get("meta", {})
    overrides = d.get("env_overrides", {})
    if not isinstance(fit, dict) or not isinstance(meta, dict) or \
            not isinstance(overrides, dict):
        raise ValueError(f"{where}: 'fit', 'meta' and 'env_overrides' must be JSON objects")
    meta = dict(meta)
    if fit:
        meta["fit"] = fit
    if overrides:
        meta["env_overrides"] = overrides
    model = PNLSSModel(A=A, B=B, C=C, D=float(D), E=E, basis=basis, dt=float(dt), meta=meta)
    if not model.input_reaches_output():
        raise ValueError(f"{where}: the input never reaches the output through the linear "
                         "part (C A^k B = 0 for every k < order)")
    return model


def save_model(model: PNLSSModel, path) -> Path:
    """Write ``model`` to ``path`` (format version 2), atomically.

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


def load_model(path, allow_unstable: bool = False,
               max_bytes: int = MAX_JSON_BYTES) -> PNLSSModel:
    """Read and validate a model file written by :func:`save_model`.

    Parameters
    ----------
    path : str or os.PathLike
    allow_unstable : bool
        Accept an unstable linear part (see :func:`model_from_dict`).
    max_bytes : int
        Largest file accepted.

    Returns
    -------
    PNLSSModel

    Raises
    ------
    FileNotFoundError
        If the file does not exist.
    ValueError
        Not a regular file or too large, truncated or invalid JSON, wrong format tag or
        version, wrong types or shapes, NaN/inf, unstable linear part.
    """
    path = Path(path)
    raw = read_limited(path, max_bytes, what="model file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 text file: {exc}") from None
    d = parse_json(text, str(path), constants=False)
    return model_from_dict(d, where=str(path), allow_unstable=allow_unstable)
