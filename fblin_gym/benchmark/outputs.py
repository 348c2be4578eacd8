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
  to the destination and renames it into place at the end (a folder destination), or
  writes the artefacts first and the record last with a manifest of their SHA-256 (a
  ``.json`` destination), so an interrupted run never leaves a record beside another run's
  plots.  If the final write fails, the record is saved under :func:`fallback_dir` and the
  error says where.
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

from .._atomic import atomic_output, file_mode

__all__ = ["RunOutput", "config_hash", "default_run_dir", "fallback_dir", "prepare_output"]


def config_hash(obj, n: int = 10) -> str:
    """First ``n`` hex digits of the SHA-256 of ``obj``'s canonical JSON (sorted keys)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:n]


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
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


def _kind(path: Path) -> str | None:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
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
    kind = _kind(p)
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
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if _kind(anc) != "dir":
        raise ValueError(f"{what}: {anc} is not a directory")
    _probe_writable(anc, what)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create {parent} ({exc.strerror})") from None
    _probe_writable(parent, what)
    return p, is_file


class RunOutput:
    """The files of one run, committed as one set (see the module docstring).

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
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if is_file:
            self.stage = parent
            self.stem = self.path.stem
        else:
            self.stage = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=parent))
            os.chmod(self.stage, file_mode(directory=True))  # mkdtemp alone gives 0700
            self.stem = "record"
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
        base = self.path.parent if self.is_file else self.path
        return base / self.artefact_name(kind, suffix)

    def add_artefact(self, kind: str, path: Path) -> None:
        """Register a written artefact (its hash goes into the record's manifest)."""
        self.artefacts[kind] = path.name

    def manifest(self) -> dict:
        """``kind → {"file", "sha256"}`` of the artefacts written so far."""
        return {k: {"file": name, "sha256": file_sha256(self.stage / name)}
                for k, name in sorted(self.artefacts.items())}

    def commit(self, text: str) -> Path:
        """Write the record text and put the set in place; returns the record's path.

        On failure the record is saved under :func:`fallback_dir` and the ``OSError``'s
        message says where.
        """
        try:
            if self.is_file:
                with atomic_output(self.path, "w") as fh:
                    fh.write(text)
                return self.path
            with atomic_output(self.stage / "record.json", "w") as fh:
                fh.write(text)
            old = None
            if self.path.exists():
                if not self.force:
                    raise FileExistsError(f"{self.path} appeared meanwhile; not replaced")
                old = self.path.with_name(f".{self.path.name}.old-{uuid.uuid4().hex[:8]}")
                os.replace(self.path, old)
            os.replace(self.stage, self.path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
            return self.record_path
        except OSError as exc:
            fb = fallback_dir()
            fb.mkdir(parents=True, exist_ok=True)
            dest = fb / f"{self.path.stem or 'record'}-{uuid.uuid4().hex[:8]}.json"
            with atomic_output(dest, "w") as fh:
                fh.write(text)
            raise OSError(f"could not write {self.record_path} ({exc}); the finished result "
                          f"was saved to {dest}") from exc

    def abort(self) -> None:
        """Remove the staging folder of an unfinished run (folder destinations)."""
        if not self.is_file:
            shutil.rmtree(self.stage, ignore_errors=True)
