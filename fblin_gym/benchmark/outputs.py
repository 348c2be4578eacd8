"""Where a run's files go: one run, one folder, written as one set.

* **Names.**  The default folder of a run is ``runs/<env>_<agent>_<hash>`` (and
  ``runs/identify/<env>_<hash>`` for identification), where ``hash`` is the first 10
  hex digits of the SHA-256 of the canonical JSON of everything that determines the result
  (environment id and overrides, agent, model file contents, configuration, protocol,
  seed).  Two runs with different settings never share a folder; the same settings always
  map to the same folder, which is how ``sweep`` recognises finished cells.
* **Validated first.**  :func:`prepare_output` checks the destination before any work:
  its parent must be a directory in which a file can be created (tested by creating one),
  the destination must not be a device or of the wrong kind, and an existing result is
  replaced only with ``force``.
* **One set.**  :class:`RunOutput` collects the files of a run in a temporary folder next
  to the destination; nothing there changes before the end.  A folder destination is then
  renamed into place; for a ``.json`` destination the previous run is moved aside, the
  artefacts renamed into place and the record (with a manifest of their SHA-256) written
  last, and the previous run is put back if that fails.  An interrupted run therefore never
  leaves a record beside another run's plots.  If the final write fails, the record is
  saved under :func:`fallback_dir` and the error says where.  Staging folders left by a
  killed process are removed by the next run to the same destination once they are older
  than :data:`~fblin_gym._atomic.STALE_SECONDS`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import stat
import tempfile
import uuid
from pathlib import Path

from .._atomic import STALE_SECONDS, atomic_output, file_mode
from .._files import check_regular_file

__all__ = ["MAX_HASHED_BYTES", "RunOutput", "config_hash", "default_run_dir", "fallback_dir",
           "file_sha256", "prepare_output"]


def config_hash(obj, n: int = 10) -> str:
    """First ``n`` hex digits of the SHA-256 of ``obj``'s canonical JSON (sorted keys)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:n]


MAX_HASHED_BYTES = 4 * 1024**3
"""Largest file :func:`file_sha256` reads (4 GiB)."""


def file_sha256(path, max_bytes: int = MAX_HASHED_BYTES, what: str = "file") -> str:
    """SHA-256 of a regular file's bytes.

    Devices (``/dev/zero``), FIFOs, directories and links to them are refused before anything
    is read (``ValueError``), as is a file larger than ``max_bytes``: hashing a user's input
    file can neither block nor run forever.
    """
    p = check_regular_file(path, what, max_bytes)
    h = hashlib.sha256()
    n = 0
    with open(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            n += len(block)
            if n > max_bytes:
                raise ValueError(f"{what} {p} is larger than the limit of {max_bytes} bytes")
            h.update(block)
    return h.hexdigest()


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in str(text)).strip("-.")


def default_run_dir(kind: str, env_id: str, agent: str | None, settings: dict,
                    root="runs") -> Path:
    """``root/<env>_<agent>_<hash>`` (``kind="evaluate"``) or ``root/identify/<env>_<hash>``."""
    env = _slug(env_id.split(":")[-1].split("/")[-1])
    h = config_hash(settings)
    if kind == "identify":
        return Path(root) / "identify" / f"{env}_{h}"
    return Path(root) / f"{env}_{_slug(agent or 'agent')}_{h}"


def fallback_dir() -> Path:
    """Where a finished result goes if its destination cannot be written."""
    return Path(tempfile.gettempdir()) / "fblin_gym-unsaved"


def _probe_writable(folder: Path, what: str) -> None:
    try:
        fd, tmp = tempfile.mkstemp(prefix=".fblin_gym-probe-", dir=folder)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create files in {folder} ({exc.strerror})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _kind(path: Path, what: str = "--out") -> str | None:
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None  # (a missing path, or one below a file: the parent check reports it)
    except OSError as exc:
        raise ValueError(f"{what} {path} cannot be used: {exc.strerror or exc}") from None
    except ValueError as exc:  # an embedded NUL byte
        raise ValueError(f"{what} {str(path)!r} cannot be used: {exc}") from None
    if stat.S_ISDIR(st.st_mode):
        return "dir"
    if stat.S_ISREG(st.st_mode):
        return "file"
    return "special"


def prepare_output(path, force: bool = False, what: str = "--out") -> tuple[Path, bool]:
    """Validate a destination before any work.

    Parameters
    ----------
    path : str or Path
        A ``.json`` file (the record; artefacts beside it named after its stem) or a folder
        (``record.json`` and artefacts inside).
    force : bool
        Allow replacing an existing result.
    what : str
        Name of the option, for messages.

    Returns
    -------
    path : Path
    is_file : bool
        Whether the destination is a ``.json`` file (else a folder).

    Raises
    ------
    ValueError
        The destination is a device or special file, a folder where a file is asked for (or
        the reverse), an existing result without ``force``, or its parent is not a directory
        in which files can be created.
    """
    p = Path(path)
    is_file = p.suffix.lower() == ".json"
    kind = _kind(p, what)
    if kind == "special":
        raise ValueError(f"{what} {p} is a device or special file; give a .json file or a folder")
    if is_file:
        if kind == "dir":
            raise ValueError(f"{what} {p} is an existing folder; give a .json file name or drop "
                             "the .json suffix to write a run folder")
        if kind == "file" and not force:
            raise ValueError(f"{what} {p} exists; pass --force to replace it")
        parent = p.parent if str(p.parent) else Path(".")
    else:
        if kind == "file":
            raise ValueError(f"{what} {p} is an existing file; give a folder or a .json path")
        if kind == "dir" and any(p.iterdir()) and not force:
            raise ValueError(f"{what} {p} already holds a run; pass --force to replace it")
        parent = p.parent if str(p.parent) else Path(".")
    # create missing parents now (part of validating), then test that files can be made
    anc = parent
    while _kind(anc, what) is None and anc != anc.parent:
        anc = anc.parent
    if _kind(anc, what) != "dir":
        raise ValueError(f"{what}: {anc} is not a directory")
    _probe_writable(anc, what)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create {parent} ({exc.strerror})") from None
    _probe_writable(parent, what)
    return p, is_file


def _remove_stale(parent: Path, name: str) -> None:
    """Delete staging/backup folders and files of ``name`` left by killed runs (old ones)."""
    import time

    now = time.time()
    for pattern in (f".{name}.tmp-*", f".{name}.old-*"):
        for leftover in parent.glob(pattern):
            with contextlib.suppress(OSError):
                if now - leftover.lstat().st_mtime <= STALE_SECONDS:
                    continue  # maybe another run in progress
                if leftover.is_dir() and not leftover.is_symlink():
                    shutil.rmtree(leftover, ignore_errors=True)
                else:
                    leftover.unlink()


class RunOutput:
    """The files of one run, committed as one set (see the module docstring).

    Every artefact is written into a staging folder next to the destination
    (``.<name>.tmp-*``, removed by :meth:`abort`); nothing at the destination changes before
    :meth:`commit`.  A folder destination is then renamed into place as a whole.  For a
    ``.json`` destination the previous run's record and artefacts are first moved aside, the
    new artefacts renamed into place and the record written last; if any of that fails the
    previous run is put back, so the destination holds the complete previous run or the
    complete new one.

    Parameters
    ----------
    path : Path
        Destination validated by :func:`prepare_output`.
    is_file : bool
    force : bool
    """

    def __init__(self, path: Path, is_file: bool, force: bool = False):
        self.path = Path(path)
        self.is_file = is_file
        self.force = force
        self.parent = self.path.parent if str(self.path.parent) else Path(".")
        _remove_stale(self.parent, self.path.name)
        self.stage = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.parent))
        os.chmod(self.stage, file_mode(directory=True))  # mkdtemp alone gives 0700
        self.stem = self.path.stem if is_file else "record"
        self.artefacts: dict[str, str] = {}

    @property
    def record_path(self) -> Path:
        """Final path of the record."""
        return self.path if self.is_file else self.path / "record.json"

    def artefact_name(self, kind: str, suffix: str = ".png") -> str:
        """File name of an artefact: ``<kind><suffix>`` in a run folder, else ``<stem>_<kind>``."""
        return f"{kind}{suffix}" if not self.is_file else f"{self.stem}_{kind}{suffix}"

    def artefact_path(self, kind: str, suffix: str = ".png") -> Path:
        """Where to write an artefact now (inside the staging folder)."""
        return self.stage / self.artefact_name(kind, suffix)

    def final_artefact_path(self, kind: str, suffix: str = ".png") -> Path:
        """Where the artefact ends up."""
        base = self.parent if self.is_file else self.path
        return base / self.artefact_name(kind, suffix)

    def add_artefact(self, kind: str, path: Path) -> None:
        """Register a written artefact (its hash goes into the record's manifest)."""
        self.artefacts[kind] = Path(path).name

    def manifest(self) -> dict:
        """``kind → {"file", "sha256"}`` of the artefacts written so far."""
        return {k: {"file": name, "sha256": file_sha256(self.stage / name)}
                for k, name in sorted(self.artefacts.items())}

    def commit(self, text: str) -> Path:
        """Write the record text and put the set in place; returns the record's path.

        On failure the destination keeps what it held before, the record is saved under
        :func:`fallback_dir` and the ``OSError``'s message says where.
        """
        try:
            if self.is_file:
                self._commit_file(text)
            else:
                self._commit_folder(text)
            return self.record_path
        except OSError as exc:
            fb = fallback_dir()
            fb.mkdir(parents=True, exist_ok=True)
            dest = fb / f"{self.path.stem or 'record'}-{uuid.uuid4().hex[:8]}.json"
            with atomic_output(dest, "w") as fh:
                fh.write(text)
            raise OSError(f"could not write {self.record_path} ({exc}); the finished result "
                          f"was saved to {dest}") from exc
        finally:
            self.abort()

    def _aside(self, path: Path) -> Path:
        return path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:8]}")

    def _commit_folder(self, text: str) -> None:
        with atomic_output(self.stage / "record.json", "w") as fh:
            fh.write(text)
        old = None
        if self.path.exists():
            if not self.force:
                raise FileExistsError(f"{self.path} appeared meanwhile; not replaced")
            old = self._aside(self.path)
            os.replace(self.path, old)
        try:
            os.replace(self.stage, self.path)
        except BaseException:
            if old is not None:
                os.replace(old, self.path)  # put the previous run back
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def _old_artefacts(self) -> list[Path]:
        """Files of the previous run at the ``.json`` destination.

        Those its record's manifest lists and those this run writes: plain ``<stem>_*``
        names beside the record only.
        """
        names = set(self.artefacts.values())
        if self.path.is_file():
            try:
                from .results import read_json

                old = read_json(self.path).get("artefacts") or {}
                names |= {str(a.get("file")) for a in old.values() if isinstance(a, dict)}
            except (ValueError, OSError, AttributeError):
                pass  # a foreign or damaged record: only the names we write are replaced
        return [self.parent / n for n in sorted(names)
                if Path(n).name == n and n.startswith(f"{self.stem}_")
                and (self.parent / n).is_file()]

    def _commit_file(self, text: str) -> None:
        if self.path.exists() and not self.force:
            raise FileExistsError(f"{self.path} appeared meanwhile; not replaced")
        moved: list[tuple[Path, Path]] = []  # (original, aside) of the previous run
        placed: list[Path] = []
        try:
            # the previous record first: from here on no record describes the old artefacts
            for old in ([self.path] if self.path.exists() else []) + self._old_artefacts():
                aside = self._aside(old)
                os.replace(old, aside)
                moved.append((old, aside))
            for name in sorted(self.artefacts.values()):
                os.replace(self.stage / name, self.parent / name)
                placed.append(self.parent / name)
            with atomic_output(self.path, "w") as fh:  # the record last
                fh.write(text)
        except BaseException:
            for p in placed:
                with contextlib.suppress(OSError):
                    p.unlink()
            for old, aside in reversed(moved):
                with contextlib.suppress(OSError):
                    os.replace(aside, old)
            raise
        for _, aside in moved:
            with contextlib.suppress(OSError):
                aside.unlink()

    def abort(self) -> None:
        """Remove the staging folder of an unfinished run (nothing at the destination changes)."""
        shutil.rmtree(self.stage, ignore_errors=True)
