"""Command-line plumbing of the ``python -m baselines…`` scripts.

Every script reports bad input the way ``fblin-gym`` does: one line on stderr,
``PROG: error: MESSAGE`` naming the argument (and the file) and its accepted range, exit
status 2, no traceback, before any work starts.

* :class:`ArgumentParser` — argparse with one-line errors.
* :class:`UsageError` — a bad option, configuration file or missing optional dependency,
  found before any work (a ``ValueError``, so callers of the Python API catch it as one).
* :func:`run` — a script's ``main`` as a command: its :class:`UsageError` becomes the one
  line and exit status 2.
* :func:`require` — an optional dependency checked before any work, naming the extra
  that installs it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile

__all__ = ["ArgumentParser", "UsageError", "check_address", "one_line", "require", "run"]


class UsageError(ValueError):
    """A problem with what the user asked for (one line, exit status 2)."""


def one_line(message) -> str:
    """``message`` as one line (the lines of a multi-line exception text joined by semicolons)."""
    parts = [p.strip() for p in str(message).splitlines() if p.strip()]
    return "; ".join(parts)[:2000]


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: …``) and exit status 2."""

    def error(self, message):
        """Print ``prog: error: message`` in one line and exit with status 2."""
        self.exit(2, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def require(module: str, what: str) -> None:
    """Raise :class:`UsageError` naming ``what`` and the extra if ``module`` is missing."""
    from fblin_gym._extras import require as _require

    try:
        _require(module, what)
    except ModuleNotFoundError as exc:
        raise UsageError(str(exc)) from None


def check_address(address: str | None, option: str = "--address") -> None:
    """A Ray address: ``auto``, a ``ray://`` URL or ``HOST:PORT`` (port in [1, 65535])."""
    if address is None or address == "auto" or "://" in address:
        return
    _host, sep, port = address.rpartition(":")
    if not (sep and port.isdigit() and 1 <= int(port) <= 65535):
        raise UsageError(f"{option} must be 'auto', ray://HOST:PORT or HOST:PORT (port in "
                         f"[1, 65535]), got {address!r}")


def run(main, argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run ``main(argv)`` as a command; its exit status.

    A :class:`UsageError` is printed as one line ``PROG: error: MESSAGE`` (exit status 2;
    ``FBLIN_GYM_DEBUG=1`` re-raises it with its traceback).  ``main`` returning an int is
    its status; anything else is 0.
    """
    prog = prog or f"python -m {main.__module__}"
    try:
        out = main(argv)
    except UsageError as exc:
        if os.environ.get("FBLIN_GYM_DEBUG"):
            raise
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr, flush=True)
        return 2
    return out if isinstance(out, int) and not isinstance(out, bool) else 0


def check_can_create_files(folder, what: str) -> None:
    """Create ``folder`` if needed and check that a file can be created in it.

    Raises :class:`UsageError` naming ``what`` (the option) and the folder otherwise.
    """
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".probe-", dir=folder)
    except OSError as exc:
        raise UsageError(f"{what}: cannot create files in {folder} "
                         f"({exc.strerror or type(exc).__name__})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)
