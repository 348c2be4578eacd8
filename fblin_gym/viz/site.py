"""The figures of the static leaderboard site (``fblin-gym leaderboard --html DIR``).

Every figure is drawn from a result record (and the sine-test trace made for it), so the
site is built from the committed files without re-running anything:

* ``<record stem>.spectra.png``: the distortion spectra before (open loop) and after (the
  agent) on the same seeds, from the record's per-line levels
  (:func:`~fblin_gym.viz.distortion.plot_record_spectra`);
* ``<record stem>.sine.png``: the sine test as a time plot, y against y_ref and the input
  u over its last period, the agent beside open loop (:func:`plot_sine_trace`), from the
  record's sine-test trace (:mod:`fblin_gym.benchmark.traces`; a record keeps the sine
  test's figures, not its time series);
* ``<record stem>.sine_bars.png``: for a record without a trace, the sine test's figures
  as bars, open loop beside the agent (:func:`plot_record_sine`);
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
           "plot_sine_trace", "save_record_figures"]

SITE_DPI = 100
"""Resolution of the site's figures (smaller files than the 150 dpi of the reports)."""

FIGURE_KINDS = ("spectra", "sine", "sine_bars", "plants")
"""The figures drawn per record, in page order (a record has those its data allow; ``sine``
and ``sine_bars`` exclude each other)."""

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


def plot_sine_trace(trace: Mapping, title: str | None = None):
    """The sine test's last period as a time plot: y and y_ref above, u below.

    Parameters
    ----------
    trace : dict
        A sine-test trace (:func:`fblin_gym.benchmark.traces.sine_trace`).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
        Top: the agent's output y and the linear target y_ref (and open loop's output);
        bottom: the plant input u of the agent (and of open loop).  Times from the start of
        the sine test; y is the output at the end of each input sample.
    """
    agent, ol = trace["agent"], trace.get("open_loop")
    step = trace["dt"] * trace["stride"]
    t = trace["t0"] + step * np.arange(len(agent["u"]))
    t_y = t + trace["dt"]  # y(t+1) is the result of u(t)
    figs = trace.get("figures") or {}
    with style_context():
        fig, (ax_y, ax_u) = new_figure(nrows=2, size=(10.0, 4.2))
        ax_u.sharex(ax_y)
        if ol is not None:
            ax_y.plot(t_y, ol["y"], color=_OPEN, lw=1.0, ls="--", label="y, open loop")
        ax_y.plot(t_y, agent["y_ref"], color="tab:green", lw=1.6, label="y_ref (linear target)")
        ax_y.plot(t_y, agent["y"], color=_AGENT, lw=0.9, label="y, agent")
        ax_y.set_ylabel(f"output [{trace['output_unit']}]")
        ax_y.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
        if ol is not None:
            ax_u.step(t, ol["u"], where="post", color=_OPEN, lw=1.0, ls="--",
                      label="u, open loop")
        ax_u.step(t, agent["u"], where="post", color=_AGENT, lw=0.9, label="u, agent")
        ax_u.set_ylabel(f"input [{trace['input_unit']}]")
        ax_u.set_xlabel("time since the sine test began [s]")
        ax_u.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
        err = figs.get("tracking_error_pct")
        ol_err = (figs.get("open_loop") or {}).get("tracking_error_pct")
        head = (f"sine test, last period: {trace['amplitude']:g} {trace['input_unit']} at "
                f"{trace['frequency']:g} Hz" + (f"; tracking error {err:.3g} %" if isinstance(
                    err, int | float) else "") + (f" (open loop {ol_err:.3g} %)" if isinstance(
                        ol_err, int | float) else ""))
        fig.suptitle(head if title is None else f"{title} — {head}")
    return fig


def plot_record_sine(record: Mapping, title: str | None = None):
    """The sine test of a record: tracking error and peak input, open loop beside the agent.

    The fallback of the site for a record without a sine-test trace (its title says so).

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
        head += " — the record's figures (no time trace of this record)"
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


def save_record_figures(records: Mapping[str, Mapping], folder, dpi: float = SITE_DPI,
                        traces: Mapping[str, Mapping] | None = None,
                        ) -> dict[str, dict[str, Path]]:
    """Draw every figure of every record into ``folder`` (each PNG written atomically).

    Parameters
    ----------
    records : dict
        Record file name → result record.
    folder : str or Path
    dpi : float
    traces : dict, optional
        Record file name → its sine-test trace: drawn as the ``sine`` time plot; a record
        with a sine test and no trace gets the ``sine_bars`` figure instead.

    Returns
    -------
    dict
        Record file name → figure kind (:data:`FIGURE_KINDS`) → the PNG written.
    """
    folder = Path(folder)
    traces = traces or {}
    out: dict[str, dict[str, Path]] = {}
    for fname, rec in records.items():
        stem = Path(fname).stem
        label = f"{rec.get('env_id')} — {(rec.get('agent') or {}).get('label') or stem}"
        trace = traces.get(fname)
        figs = {"spectra": plot_record_spectra(rec, unit=_output_unit(rec), title=label),
                "sine": plot_sine_trace(trace) if trace is not None else None,
                "sine_bars": plot_record_sine(rec) if trace is None else None,
                "plants": plot_record_plants(rec, title=label)}
        out[fname] = {}
        for kind in FIGURE_KINDS:
            fig = figs[kind]
            if fig is None:
                continue
            out[fname][kind] = save_figure(fig, folder / f"{stem}.{kind}.png", dpi=dpi)
    return out
