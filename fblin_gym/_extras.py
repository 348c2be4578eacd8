"""Optional dependencies: which extra of the package installs a missing module.

The extras are read from the installed package's metadata (``Requires-Dist: … ; extra ==
"rl"``), so the hint names what ``pip install "fblin-gym[EXTRA]"`` really installs.
"""

from __future__ import annotations

import re
from importlib import metadata
from importlib.util import find_spec

__all__ = ["extra_for", "install_hint", "require"]

_DIST = "fblin-gym"


def _extras() -> dict[str, str]:
    """Import-name candidates of every optional requirement → its extra."""
    try:
        reqs = metadata.requires(_DIST) or []
    except metadata.PackageNotFoundError:
        return {}
    out: dict[str, str] = {}
    for req in reqs:
        m = re.match(r"\s*([A-Za-z0-9_.\-]+).*;.*extra\s*==\s*['\"]([^'\"]+)['\"]", req)
        if not m:
            continue
        name, extra = m.group(1).lower(), m.group(2)
        for cand in (name.replace("-", "_").replace(".", "_"), name.split("-")[0]):
            out.setdefault(cand, extra)
    return out


def extra_for(module: str) -> str | None:
    """The extra that installs the top-level module ``module`` (None if none does)."""
    return _extras().get(str(module).split(".")[0].lower())


def install_hint(module: str) -> str:
    """``pip install "fblin-gym[EXTRA]"`` for ``module`` (or a plain ``pip install``)."""
    extra = extra_for(module)
    top = str(module).split(".")[0]
    return f'pip install "fblin-gym[{extra}]"' if extra else f"pip install {top}"


def require(module: str, what: str) -> None:
    """Raise ``ModuleNotFoundError`` naming ``what`` and the extra if ``module`` is missing.

    Checked before any work starts, so a missing optional dependency never costs a run.
    """
    try:
        found = find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise ModuleNotFoundError(f"{what} needs the {module!r} module, which is not "
                                  f"installed: {install_hint(module)}", name=module)
