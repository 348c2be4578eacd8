"""Atomic file output shared by model files, result records and figures.

Everything the package writes goes to a temporary file in the target directory,
is flushed and fsync'ed, gets the usual permissions (``0o666`` less the umask;
``mkstemp`` alone would leave ``0o600``) and is then renamed over the target with
:func:`os.replace`, so a reader never sees a partial file and a crash loses nothing.  A
temporary file left by a killed process (``kill -9`` cannot be cleaned up after) is removed
by the next write of the same target once it is older than :data:`STALE_SECONDS`; an
exception removes its own temporary file at once.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["STALE_SECONDS", "atomic_output", "file_mode"]

STALE_SECONDS = 600.0
"""A temporary file of ours older than this is left over from a killed process and removed
by the next write of the same target."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def file_mode(directory: bool = False) -> int:
    """The usual permissions of a new file (``0o666``) or folder (``0o777``) less the umask."""
    return (0o777 if directory else 0o666) & ~_umask()


def _remove_stale(parent: Path, name: str) -> None:
    """Delete leftover ``.<name>.*.tmp`` files of killed writers (older than STALE_SECONDS)."""
    import time

    now = time.time()
    for tmp in parent.glob(f".{name}.*.tmp"):
        with contextlib.suppress(OSError):
            if now - tmp.stat().st_mtime > STALE_SECONDS:
                tmp.unlink()


@contextlib.contextmanager
def atomic_output(path, mode: str = "w", make_parents: bool = True):
    """Context manager yielding a file object whose content replaces ``path`` on success.

    Parameters
    ----------
    path : str or os.PathLike
        Target file.
    mode : {"w", "wb"}
        Text (UTF-8) or binary.
    make_parents : bool
        Create missing parent directories; otherwise raise ``ValueError`` if absent.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if make_parents:
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError):
            raise ValueError(f"cannot write {path}: {parent} is not a directory") from None
        except OSError as exc:
            raise ValueError(f"cannot write {path}: cannot create the directory {parent} "
                             f"({exc.strerror or exc})") from None
    elif not parent.is_dir():
        raise ValueError(f"directory {parent} does not exist")
    _remove_stale(parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        kw = {"encoding": "utf-8"} if mode == "w" else {}
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
