"""Sphinx configuration of the fblin_gym API reference.

Build (CI does, with warnings as errors)::

    python -m sphinx -W --keep-going -b html docs/api build/api

One page per module of the package, generated here from the package tree (packages get
their docstring only; their members are documented on the pages of the modules that
define them, so nothing is documented twice).
"""

import importlib
import pkgutil
from pathlib import Path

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
exclude_patterns = ["_build"]
# words of numpy-style type fields ("shape (n, n)") are not links; ambiguous ones would warn
suppress_warnings = ["ref.python"]

_HERE = Path(__file__).parent
_OUT = _HERE / "generated"


def _pages():
    mods = ["fblin_gym"]
    for info in pkgutil.walk_packages(fblin_gym.__path__, "fblin_gym."):
        mods.append(info.name)
    _OUT.mkdir(exist_ok=True)
    for name in mods:
        mod = importlib.import_module(name)
        is_pkg = hasattr(mod, "__path__")
        title = f"``{name}``"
        body = [title, "=" * len(title), "", f".. automodule:: {name}"]
        if is_pkg:
            body += ["   :no-members:", ""]
            subs = sorted(i.name for i in pkgutil.iter_modules(mod.__path__, name + "."))
            if subs:
                body += [".. toctree::", "   :maxdepth: 1", ""]
                body += [f"   {s}" for s in subs]
        text = "\n".join(body) + "\n"
        path = _OUT / f"{name}.rst"
        if not path.exists() or path.read_text() != text:
            path.write_text(text)


_pages()
