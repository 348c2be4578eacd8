"""Sphinx configuration of the fblin_gym API reference.

Build (CI does, with warnings as errors)::

    python -m sphinx -W --keep-going -b html docs/api build/api

One page per public module of the package and of the reference agents (``baselines/``,
installed as ``fblin_gym_baselines``), generated here from the package trees.  Modules
whose name has a part starting with ``_`` are private and get no page; a package's public
names defined in one of them are documented on the package's page.  Other packages get
their docstring only: their members are documented on the pages of the modules that
define them, so nothing is documented twice.  The front page's tour is README's.
"""

import importlib
import inspect
import pkgutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # baselines/ of the checkout

import fblin_gym

project = "fblin_gym"
author = "fblin_gym developers"
release = fblin_gym.__version__
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode"]
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes" sections as fields: no second copy of dataclass fields
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True,
                           "exclude-members": "__init__"}
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpy-style docstrings state the types
html_theme = "alabaster"
exclude_patterns = ["_build", "generated/*.inc"]
# words of numpy-style type fields ("shape (n, n)") are not links; ambiguous ones would warn
suppress_warnings = ["ref.python"]

_HERE = Path(__file__).parent
_ROOT = _HERE.parents[1]
_OUT = _HERE / "generated"
PACKAGES = ("fblin_gym", "baselines")
"""The documented packages: the library and its reference agents."""


def is_private(name: str) -> bool:
    """Whether a dotted module name has a private part (``fblin_gym.envs._kernels``)."""
    return any(part.startswith("_") for part in name.split("."))


def public_modules(package: str) -> list[str]:
    """``package`` and its public modules and subpackages, in walk order."""
    pkg = importlib.import_module(package)
    return [package, *(i.name for i in pkgutil.walk_packages(pkg.__path__, package + ".")
                       if not is_private(i.name))]


def _private_members(mod) -> list[str]:
    """Directives for the public names of a package that a private module defines."""
    out = []
    for name in getattr(mod, "__all__", ()):
        obj = getattr(mod, name, None)
        where = getattr(obj, "__module__", None) or ""
        if not (where.startswith(mod.__name__ + ".") and is_private(where)):
            continue
        kind = "autoclass" if inspect.isclass(obj) else "autofunction"
        out += [f".. {kind}:: {mod.__name__}.{name}", ""]
    return out


def _page(name: str) -> str:
    mod = importlib.import_module(name)
    title = f"``{name}``"
    body = [title, "=" * len(title), "", f".. automodule:: {name}"]
    if hasattr(mod, "__path__"):
        body += ["   :no-members:", ""]
        body += _private_members(mod)
        subs = sorted(i.name for i in pkgutil.iter_modules(mod.__path__, name + ".")
                      if not is_private(i.name))
        if subs:
            body += [".. toctree::", "   :maxdepth: 1", ""]
            body += [f"   {s}" for s in subs]
    return "\n".join(body) + "\n"


def _tour() -> str:
    """README's "A short API tour" code block, as the front page shows it."""
    text = (_ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## A short API tour\n", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    return ".. code-block:: python\n\n" + "".join(
        f"   {line}" if line.strip() else "\n" for line in code.splitlines(True))


def _write(path: Path, text: str) -> None:
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _pages(app=None):
    """Write the generated pages (when the build starts: importing this file writes none)."""
    _OUT.mkdir(exist_ok=True)
    for package in PACKAGES:
        for name in public_modules(package):
            _write(_OUT / f"{name}.rst", _page(name))
    _write(_OUT / "tour.rst.inc", _tour())
    for stale in set(_OUT.glob("*.rst")) - {_OUT / f"{n}.rst" for p in PACKAGES
                                             for n in public_modules(p)}:
        stale.unlink()  # a page of a module that is gone or private


def setup(app):
    """Sphinx hook: generate the pages before the sources are read."""
    app.connect("builder-inited", _pages)
