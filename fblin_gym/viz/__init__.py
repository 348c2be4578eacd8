"""Plotting (matplotlib) and live logging (rerun); the only layer importing them.

Importing :mod:`fblin_gym.viz` is cheap: the plotting functions are loaded on first
attribute access (PEP 562), so neither matplotlib nor rerun is imported with the package.
"""

from __future__ import annotations

import importlib

__all__ = ["plot_distortion", "plot_distortion_comparison", "plot_sine_test", "save_figure"]

_LAZY = {
    "plot_distortion": ".distortion",
    "plot_distortion_comparison": ".distortion",
    "save_figure": ".distortion",
    "plot_sine_test": ".timeseries",
}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
