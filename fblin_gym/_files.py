"""Reading files a user hands us: regular files only, with a size cap.

Every reader in the package (model files, data files, trained-policy files, result records)
goes through :func:`read_limited`, so a path that is a device (``/dev/zero``), a FIFO, a
directory, or a link to one of them is refused before anything is read, and no file is read
beyond its cap (a link to a huge file cannot exhaust memory).  JSON read from such files goes
through :func:`parse_json`: duplicate keys, deep nesting and (optionally) NaN/Infinity are
refused with a ``ValueError`` naming the file.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

__all__ = ["MAX_JSON_BYTES", "MAX_JSON_DEPTH", "check_depth", "check_regular_file",
           "parse_json", "read_limited"]

MAX_JSON_BYTES = 64 * 1024 * 1024
"""Cap on a JSON file (model file, record, configuration): 64 MiB."""

MAX_JSON_DEPTH = 64
"""Deepest nesting of objects and arrays in JSON the package reads (its own files: < 10)."""


_PSEUDO = ("/proc/", "/sys/")  # kernel state, not user files: never read, never echoed


def check_regular_file(path, what: str = "file", max_bytes: int | None = None) -> Path:
    """Return ``path`` as a :class:`~pathlib.Path` if it is a readable regular file.

    Parameters
    ----------
    path : str or os.PathLike
    what : str
        What the file is, for messages ("model file", "data file", ...).
    max_bytes : int, optional
        Largest accepted size.

    Raises
    ------
    FileNotFoundError
        If nothing exists at ``path``.
    ValueError
        If it is not a regular file (directory, device, FIFO, socket; links are followed),
        is a file of ``/proc`` or ``/sys`` (the process environment, kernel state), or is
        larger than ``max_bytes``.
    """
    p = Path(path)
    try:
        st = os.stat(p)  # follows symlinks: the target decides
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} {p} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{what} {p} cannot be read: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file")
        raise ValueError(f"{what} {p} is {kind}; a regular file is needed")
    real = os.path.realpath(p)
    if real.startswith(_PSEUDO):
        raise ValueError(f"{what} {p} is a file of the system's {real.split('/')[1]} "
                         "pseudo-filesystem, not a data file (its content is never read)")
    if max_bytes is not None and st.st_size > max_bytes:
        raise ValueError(f"{what} {p} is {st.st_size} bytes, more than the limit of "
                         f"{max_bytes} bytes")
    return p


def read_limited(path, max_bytes: int = MAX_JSON_BYTES, what: str = "file") -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (see :func:`check_regular_file`).

    The size is checked before reading and the read itself stops after ``max_bytes + 1``
    bytes, so a file that grows meanwhile is refused too.
    """
    p = check_regular_file(path, what, max_bytes)
    with open(p, "rb") as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{what} {p} is larger than the limit of {max_bytes} bytes")
    return data


def _reject_constant(name):
    raise ValueError(f"non-finite number {name}")


def _unique_keys(pairs):
    """``object_pairs_hook`` refusing duplicate keys (JSON readers disagree on which wins)."""
    d = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate key {k!r} in a JSON object (two values for one field "
                             "are ambiguous)")
        d[k] = v
    return d


def _too_deep(node, depth: int) -> bool:
    if depth > MAX_JSON_DEPTH:
        return True
    for v in (node.values() if type(node) is dict else node):
        if (type(v) is dict or type(v) is list) and _too_deep(v, depth + 1):
            return True
    return False


def check_depth(value, where: str) -> None:
    """Refuse a parsed JSON value nested deeper than :data:`MAX_JSON_DEPTH` (``ValueError``).

    Code walking such a value recursively (conversion, validation, printing) would hit
    Python's recursion limit.
    """
    if type(value) in (dict, list) and _too_deep(value, 1):
        raise ValueError(f"{where}: nested more than {MAX_JSON_DEPTH} levels deep")


def parse_json(text: str, where: str, constants: bool = True):
    """Parse JSON ``text`` strictly; every failure is a ``ValueError`` naming ``where``.

    Duplicate keys in an object and nesting deeper than :data:`MAX_JSON_DEPTH` are refused,
    and so are ``NaN``/``Infinity`` unless ``constants``.
    """
    kw = {} if constants else {"parse_constant": _reject_constant}
    try:
        data = json.loads(text, object_pairs_hook=_unique_keys, **kw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON (truncated or corrupt): {exc}") from None
    except RecursionError:
        raise ValueError(f"{where}: not valid JSON here (nested too deeply)") from None
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    check_depth(data, where)
    return data
