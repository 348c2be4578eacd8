"""The figures of the static leaderboard site (``fblin-gym leaderboard --html DIR``).

Every figure is drawn from a result record alone, so the site is built from the committed
records without re-running anything:

* ``<record stem>.spectra.png``: the distortion spectra before (open loop) and after (the
  agent) on the same seeds, from the record's per-line levels
  (:func:`~fblin_gym.viz.distortion.plot_record_spectra`);
* ``<record stem>.sine.png``: the sine test's figures, open loop beside the agent
  (:func:`plot_record_sine`; a record keeps the sine test's figures, not its time series);
* ``<record stem>.plants.png``: a robustness record's D_tot per perturbed plant, open loop
  beside the agent (:func:`plot_record_plants`).

The page generation itself (no matplotlib) is :mod:`fblin_gym.benchmark.site`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .distortion import plot_record_spectra, save_figure
from .style import COLORS, new_figure, style_context

__all__ = ["FIGURE_KINDS", "SITE_DPI", "plot_record_plants", "plot_record_sine",
           "save_record_figures"]

SITE_DPI = 100
"""Resolution of the site's figures (smaller files than the 150 dpi of the reports)."""

FIGURE_KINDS = ("spectra", "sine", "plants")
"""The figures drawn per record, in page order (a record has those its data allow)."""

_OPEN, _AGENT = "0.55", COLORS["output"]


def _output_unit(record: Mapping) -> str:
    from ..envs.registration import env_spec

    try:
        return env_spec(record["env_id"]).plant.output_unit
    except (ValueError, TypeError, KeyError, ModuleNotFoundError):
        return "m"


def _bars(ax, labels, values, colours, xlabel: str, log: bool) -> None:
    y = np.arange(len(labels))
    vals = [np.nan if v is None else float(v) for v in values]
    ax.barh(y, vals, color=colours, height=0.6)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    finite = [v for v in vals if np.isfinite(v) and v > 0]
    if log and finite:
        ax.set_xscale("log")
        ax.set_xlim(min(finite) / 3.0, max(finite) * 3.0)
    for yi, v in zip(y, vals, strict=True):
        ax.annotate("n/a" if not np.isfinite(v) else f"{v:.3g}", (v if np.isfinite(v) else 0,
                    yi), xytext=(3, 0), textcoords="offset points", va="center",
                    fontsize="small")


def plot_record_sine(record: Mapping, title: str | None = None):
    """The sine test of a record: tracking error and peak input, open loop beside the agent.

    Parameters
    ----------
    record : dict
        A result record with a ``sine`` block (``tracking_error_pct``, ``u_max_abs``, and
        ``open_loop`` with the same figures when open loop ran).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure or None
        None if the record has no sine test.
    """
    sine = record.get("sine")
    if not isinstance(sine, Mapping):
        return None
    ol = sine.get("open_loop") if isinstance(sine.get("open_loop"), Mapping) else {}
    unit = sine.get("amplitude_unit", "")
    with style_context():
        fig, (ax_e, ax_u) = new_figure(ncols=2, size=(10.0, 2.6))
        labels, err, colours = [], [], []
        for name, block, key, colour in (
                ("open loop", ol, "tracking_error_pct", _OPEN),
                ("agent", sine, "tracking_error_pct", _AGENT),
                ("agent, filtered output", sine, "filtered_tracking_error_pct", "tab:orange")):
            if key in block:
                labels.append(name)
                err.append(block[key])
                colours.append(colour)
        _bars(ax_e, labels, err, colours, "linear tracking error [%]", log=True)
        labels_u = [n for n, b in (("open loop", ol), ("agent", sine)) if "u_max_abs" in b]
        vals_u = [b["u_max_abs"] for b in (ol, sine) if "u_max_abs" in b]
        _bars(ax_u, labels_u, vals_u, [_OPEN, _AGENT][-len(vals_u):] if vals_u else [],
              f"peak |u| [{unit}]", log=False)
        head = (f"sine test: {sine.get('amplitude', '?'):g} {unit} at "
                f"{sine.get('frequency', '?'):g} Hz, {sine.get('seconds', '?'):g} s"
                if all(isinstance(sine.get(k), int | float)
                       for k in ("amplitude", "frequency", "seconds")) else "sine test")
        fig.suptitle(head if title is None else f"{title} — {head}")
    return fig


def plot_record_plants(record: Mapping, title: str | None = None):
    """D_tot [dBc] per perturbed plant of a robustness record, open loop beside the agent.

    Returns None for a record without plants.
    """
    plants = record.get("plants")
    if not isinstance(plants, list) or not plants:
        return None
    names = [str(p.get("name", i)) for i, p in enumerate(plants)]
    agent = [(p.get("scoring") or {}).get("d_tot") for p in plants]
    ol = [p.get("open_loop_d_tot") for p in plants]
    with style_context():
        fig, ax = new_figure(size=(10.0, 3.0))
        x = np.arange(len(names))
        for off, vals, colour, label in ((-0.2, ol, _OPEN, "open loop"),
                                         (0.2, agent, _AGENT, "agent")):
            ax.bar(x + off, [np.nan if v is None else v for v in vals], width=0.4,
                   color=colour, label=label)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize="small")
        ax.set_ylabel("D_tot [dBc]")
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2)
        head = "D_tot per perturbed plant (scoring band)"
        ax.set_title(head if title is None else f"{title} — {head}", pad=22)
    return fig


def save_record_figures(records: Mapping[str, Mapping], folder,
                        dpi: float = SITE_DPI) -> dict[str, dict[str, Path]]:
    """Draw every figure of every record into ``folder`` (each PNG written atomically).

    Parameters
    ----------
    records : dict
        Record file name → result record.
    folder : str or Path
    dpi : float

    Returns
    -------
    dict
        Record file name → figure kind (:data:`FIGURE_KINDS`) → the PNG written.
    """
    folder = Path(folder)
    out: dict[str, dict[str, Path]] = {}
    for fname, rec in records.items():
        stem = Path(fname).stem
        label = f"{rec.get('env_id')} — {(rec.get('agent') or {}).get('label') or stem}"
        figs = {"spectra": plot_record_spectra(rec, unit=_output_unit(rec), title=label),
                "sine": plot_record_sine(rec),
                "plants": plot_record_plants(rec, title=label)}
        out[fname] = {}
        for kind in FIGURE_KINDS:
            fig = figs[kind]
            if fig is None:
                continue
            out[fname][kind] = save_figure(fig, folder / f"{stem}.{kind}.png", dpi=dpi)
    return out
