"""One shared matplotlib style for every figure of the package.

Colours follow the thesis' distortion plots (Figure 3.3): measured output black, odd
distortions red, even distortions blue, noise grey.  Library code builds figures with
:class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global backend switch), inside
:func:`style_context` so the rc settings apply without leaking into the caller's session.
"""

from __future__ import annotations

import matplotlib as mpl
from matplotlib.figure import Figure

__all__ = ["COLORS", "FIGSIZE", "MARKERS", "RC", "SAVE_DPI", "new_figure", "style_context"]

COLORS = {
    "output": "black",
    "excited": "black",
    "odd": "red",
    "even": "blue",
    "noise": "grey",
    "input": "tab:green",
    "reference": "tab:orange",
}
"""Line colours by role."""

MARKERS = {"output": "o", "odd": "x", "even": "+", "noise": "."}
"""Markers by role for the line-spectrum (distortion) plots."""

FIGSIZE = {"single": (6.4, 4.2), "double": (12.0, 4.4), "tall": (6.4, 7.0)}
"""Figure sizes in inches: one panel, two panels side by side, two stacked."""

RC = {
    "figure.dpi": 100,
        "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "lines.markersize": 3.0,
    "legend.frameon": False,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
"""rc parameters applied by :func:`style_context` (text sizes apply to artists created
inside the context, so plotting functions draw inside it too)."""

SAVE_DPI = 150
"""Resolution used by :func:`fblin_gym.viz.distortion.save_figure` for raster formats."""


def style_context():
    """Context manager applying :data:`RC` (``matplotlib.rc_context``), restoring on exit."""
    return mpl.rc_context(RC)


def new_figure(ncols: int = 1, nrows: int = 1, size: str | tuple = "single",
               sharey: bool = False):
    """Create a pyplot-free figure and its axes under the package style.

    Parameters
    ----------
    ncols, nrows : int
        Subplot grid (>= 1).
    size : str or tuple of float
        A key of :data:`FIGSIZE` or ``(width, height)`` in inches.
    sharey : bool
        Share the y axis between panels.

    Returns
    -------
    fig : matplotlib.figure.Figure
    axes : Axes or ndarray of Axes
        A single ``Axes`` for a 1×1 grid, otherwise an array of shape (nrows, ncols)
        squeezed like ``Figure.subplots``.
    """
    if int(ncols) != ncols or int(nrows) != nrows or ncols < 1 or nrows < 1:
        raise ValueError(f"ncols and nrows must be integers >= 1, got {ncols}, {nrows}")
    if isinstance(size, str):
        if size not in FIGSIZE:
            raise ValueError(f"size must be one of {sorted(FIGSIZE)} or (w, h), got {size!r}")
        size = FIGSIZE[size]
    with style_context():
        fig = Figure(figsize=tuple(size), layout="constrained")
        axes = fig.subplots(int(nrows), int(ncols), sharey=sharey)
    return fig, axes
