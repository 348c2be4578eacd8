"""Plots of nonlinear distortion analyses (thesis Figures 2.3, 3.3, 3.13).

Levels are ``10 log10`` of the powers of :class:`~fblin_gym.analysis.DistortionAnalysis`
(``20 log10 |Y(q)|``: dB re 1 output unit, i.e. dB re 1 m for a displacement): the output at
the excited lines (black), the output at the odd (red) and even (blue) detection lines, and
the noise estimate at every line (grey).  The scoring band's upper edge is marked (the
lines beyond it are shown for context and do not enter the score), and the legend sits above
the axes, clear of the data.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .._atomic import atomic_output
from ..analysis.distortion import DistortionAnalysis, power_db
from .style import COLORS, MARKERS, SAVE_DPI, new_figure, style_context

__all__ = ["plot_distortion", "plot_distortion_comparison", "plot_record_spectra",
           "save_figure"]

# Plotted range below the highest output line: exact zeros (floored at -3000 dB) and
# round-off (~-300 dBc) would otherwise squash the interesting part of the plot.
_DB_RANGE = 350.0


def _default_band(analysis: DistortionAnalysis) -> tuple[float, float]:
    return 0.0, float(analysis.freqs[analysis.lines.excited].max())


def _draw(ax, analysis: DistortionAnalysis, band, title, legend: bool, unit: str = "m",
          score_band=None):
    q_e, f_e, lev_e, noi_e = analysis.line_data("excited", band)
    _, f_o, lev_o, noi_o = analysis.line_data("odd", band)
    _, f_v, lev_v, noi_v = analysis.line_data("even", band)
    if q_e.size == 0:
        raise ValueError(f"band {band} contains no excited line")
    f_n = np.concatenate([f_e, f_o, f_v])
    noi = np.concatenate([noi_e, noi_o, noi_v])
    order = np.argsort(f_n)
    ms = MARKERS
    ax.plot(f_n[order], power_db(noi[order]), ms["noise"], color=COLORS["noise"],
            label="noise", zorder=1)
    ax.plot(f_v, np.atleast_1d(power_db(lev_v)), ms["even"], color=COLORS["even"],
            label="even detection", zorder=2)
    ax.plot(f_o, np.atleast_1d(power_db(lev_o)), ms["odd"], color=COLORS["odd"],
            label="odd detection", zorder=3)
    ax.plot(f_e, np.atleast_1d(power_db(lev_e)), ms["output"], color=COLORS["output"],
            label="output (excited)", zorder=4)
    all_db = np.atleast_1d(power_db(np.concatenate([lev_e, lev_o, lev_v, noi])))
    top = float(np.max(all_db))
    bottom = max(float(np.min(all_db)), top - _DB_RANGE)
    ax.set_ylim(bottom - 0.05 * (top - bottom) - 1.0, top + 0.05 * (top - bottom) + 1.0)
    ax.set_xlim(band[0], band[1])
    if score_band is not None and score_band[1] < band[1]:
        ax.axvspan(score_band[1], band[1], color="0.92", zorder=0, lw=0)
        ax.axvline(score_band[1], color="0.4", lw=0.8, ls="--", zorder=0,
                   label=f"scoring band edge ({score_band[1]:g} Hz)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(f"level [dB re 1 {unit}]")
    if title is not None:
        ax.set_title(title, pad=30 if legend else None)
    if legend:
        handles, labels = _legend_items(ax)
        ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3,
                  markerscale=2.0, fontsize="small", borderaxespad=0.2)


def _legend_items(ax):
    handles, labels = ax.get_legend_handles_labels()
    keys = ["output (excited)", "odd detection", "even detection", "noise"]
    keys += [k for k in labels if k.startswith("scoring band edge")]
    order = [labels.index(k) for k in keys]
    return [handles[i] for i in order], [labels[i] for i in order]


def plot_distortion(analysis: DistortionAnalysis, band=None, title: str | None = None,
                    ax=None, unit: str = "m", score_band=None) -> Figure:
    """Plot one distortion analysis: level [dB] versus frequency [Hz].

    Parameters
    ----------
    analysis : DistortionAnalysis
    band : tuple of float, optional
        ``(f_lo, f_hi)`` [Hz]; default ``(0, highest excited line]``.
    title : str, optional
    ax : matplotlib.axes.Axes, optional
        Draw into this axes; otherwise a new figure is made.
    unit : str
        Output unit (the dB reference).
    score_band : tuple of float, optional
        The scoring band; its upper edge is marked and the rest shaded.

    Returns
    -------
    matplotlib.figure.Figure
        The figure holding the axes.

    Notes
    -----
    The y axis spans at most 350 dB below the highest plotted level; lower points
    (round-off, exact zeros floored at -3000 dB) fall outside the view.
    """
    if not isinstance(analysis, DistortionAnalysis):
        raise TypeError(f"analysis must be a DistortionAnalysis, got {type(analysis).__name__}")
    band = _default_band(analysis) if band is None else tuple(float(b) for b in band)
    with style_context():
        if ax is None:
            fig, ax = new_figure()
        else:
            fig = ax.figure
        _draw(ax, analysis, band, title, legend=True, unit=unit, score_band=score_band)
    return fig


def plot_distortion_comparison(before: DistortionAnalysis, after: DistortionAnalysis, band,
                               path=None, titles=("before linearisation",
                                                  "after linearisation"),
                               suptitle: str | None = None, unit: str = "m",
                               score_band=None) -> Figure:
    """Two panels, before and after (thesis Figures 3.3a/b, 3.7 vs 3.13), shared y axis.

    Parameters
    ----------
    before, after : DistortionAnalysis
    band : tuple of float or None
        ``(f_lo, f_hi)`` [Hz]; ``None`` uses the excited band of ``before``.
    path : str or os.PathLike, optional
        If given, the figure is also written there with :func:`save_figure`.
    titles : tuple of str
        Panel titles.
    suptitle : str, optional
        Figure title.
    unit : str
        Output unit (the dB reference).
    score_band : tuple of float, optional
        The scoring band; its upper edge is marked and the rest shaded.

    Returns
    -------
    matplotlib.figure.Figure
    """
    for name, a in (("before", before), ("after", after)):
        if not isinstance(a, DistortionAnalysis):
            raise TypeError(f"{name} must be a DistortionAnalysis, got {type(a).__name__}")
    if len(titles) != 2:
        raise ValueError(f"titles must hold two strings, got {titles!r}")
    band = _default_band(before) if band is None else tuple(float(b) for b in band)
    return _comparison(before, after, band, path, titles, suptitle, unit, score_band)


def _comparison(before, after, band, path, titles, suptitle, unit, score_band) -> Figure:
    with style_context():
        fig, axes = new_figure(ncols=2, size="double", sharey=True)
        _draw(axes[0], before, band, titles[0], legend=False, unit=unit,
              score_band=score_band)
        lim0 = axes[0].get_ylim()
        _draw(axes[1], after, band, titles[1], legend=False, unit=unit,
              score_band=score_band)
        lim1 = axes[1].get_ylim()
        axes[0].set_ylim(min(lim0[0], lim1[0]), max(lim0[1], lim1[1]))
        axes[1].set_ylabel("")
        # one legend for both panels, below them: clear of the data
        handles, labels = _legend_items(axes[0])
        fig.legend(handles, labels, loc="outside lower center", ncol=len(labels),
                   markerscale=2.0, fontsize="small")
        if suptitle is not None:
            fig.suptitle(suptitle)
    if path is not None:
        save_figure(fig, path)
    return fig


class _StoredLines:
    """The per-line spectra of a result record, read like a :class:`DistortionAnalysis`.

    ``record["spectra"][who]``: levels in dB back to powers, lines in ``(f_lo, f_hi]``.
    """

    def __init__(self, spectra: Mapping, who: str):
        if not isinstance(spectra, Mapping):
            raise ValueError(f"{who} spectra must be a mapping of line sets, got "
                             f"{type(spectra).__name__}")
        self._sets = {}
        for kind in ("excited", "odd", "even"):
            block = spectra.get(kind)
            if not isinstance(block, Mapping):
                raise ValueError(f"{who} spectra lack the {kind!r} line set")
            cols = [np.asarray(block.get(k, []), dtype=float)
                    for k in ("freq", "level_db", "noise_db")]
            if len({c.shape for c in cols}) != 1 or cols[0].ndim != 1:
                raise ValueError(f"{who} spectra: {kind} freq, level_db and noise_db must be "
                                 "lists of one length")
            self._sets[kind] = cols

    def f_max(self) -> float | None:
        """The highest stored line frequency [Hz] (None: no line)."""
        f = np.concatenate([c[0] for c in self._sets.values()])
        return float(f.max()) if f.size else None

    def line_data(self, kind: str, band):
        f, level_db, noise_db = self._sets[kind]
        keep = (f > band[0]) & (f <= band[1])
        return (np.flatnonzero(keep), f[keep], 10.0 ** (level_db[keep] / 10.0),
                10.0 ** (noise_db[keep] / 10.0))


def plot_record_spectra(record: Mapping, path=None, unit: str = "m",
                        title: str | None = None) -> Figure | None:
    """The before/after distortion spectra stored in a result record.

    Drawn as :func:`plot_distortion_comparison` draws them from the analyses.

    Parameters
    ----------
    record : dict
        A result record (``fblin_gym.result``) whose ``spectra`` hold ``open_loop`` and
        ``agent`` per-line levels [dB] (written by ``evaluate`` up to 1.5× the highest band
        edge); its ``protocol.band`` is the scoring band marked on the plot.
    path : str or os.PathLike, optional
        If given, the figure is also written there with :func:`save_figure`.
    unit : str
        Output unit (the dB reference).
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure or None
        None if the record stores no spectra of both (a robustness record, a run too short
        for a distortion analysis).
    """
    spectra = record.get("spectra") or {}
    if not isinstance(spectra, Mapping) or spectra.get("open_loop") is None \
            or spectra.get("agent") is None:
        return None
    before = _StoredLines(spectra["open_loop"], "open_loop")
    after = _StoredLines(spectra["agent"], "agent")
    score_band = tuple(float(b) for b in record["protocol"]["band"])
    f_hi = before.f_max() or score_band[1]
    return _comparison(before, after, (0.0, f_hi), path,
                       ("before: open loop", "after: agent"), title, unit, score_band)



def save_figure(fig: Figure, path, dpi: float = SAVE_DPI) -> Path:
    """Write a figure atomically: to a temporary file in the target directory, then rename.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : str or os.PathLike
        Target file; the format follows the suffix (``.png``, ``.pdf``, ``.svg``, …).
        Missing parent directories are created.
    dpi : float
        Resolution for raster formats.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    if not isinstance(fig, Figure):
        raise TypeError(f"fig must be a matplotlib Figure, got {type(fig).__name__}")
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    supported = fig.canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ValueError(f"path suffix must be one of {sorted(supported)}, got {path.name!r}")
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format=fmt, dpi=dpi)
    return path
