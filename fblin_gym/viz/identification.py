"""Identification figures: BLA fit (thesis Figure 3.8/4.5) and validation (3.9/4.6)."""

from __future__ import annotations

import numpy as np

from .style import COLORS, new_figure

__all__ = ["plot_bla", "plot_validation"]


def _db(x):
    return 20 * np.log10(np.maximum(np.abs(x), 1e-300))


def _units(report: dict) -> tuple[str | None, str | None]:
    """``(frf, output)`` units of a report: known for a task's plant, not for user data."""
    out, inp = report.get("output_unit"), report.get("input_unit")
    frf = report.get("frf_unit") or (f"{out}/{inp}" if out and inp else None)
    return frf, out


def plot_bla(report: dict, title: str | None = None):
    """Nonparametric vs parametric BLA with the total and noise standard deviations.

    Parameters
    ----------
    report : dict
        The report of :func:`fblin_gym.ident.identify` (``freqs``, ``G_bla``,
        ``G_param``, ``sigma_total``, ``sigma_noise``), and optionally the plant's
        ``input_unit`` and ``output_unit`` (the magnitude is in dB re 1 output/input unit;
        without them, as for measured data, in plain dB).
    title : str, optional
        Drawn above the legend (the figure's title).

    Returns
    -------
    matplotlib.figure.Figure
    """
    f = np.asarray(report["freqs"])
    fig, ax = new_figure()
    ax.plot(f, _db(report["G_bla"]), ".", ms=2.5, color=COLORS["output"],
            label="nonparametric BLA")
    ax.plot(f, _db(report["G_param"]), "-", lw=1.2, color="tab:green", label="parametric BLA")
    ax.plot(f, _db(np.asarray(report["G_bla"]) - np.asarray(report["G_param"])), ".", ms=2,
            color="tab:orange", label="residual")
    ax.plot(f, _db(report["sigma_total"]), "-", lw=0.8, color=COLORS["odd"],
            label="total std (noise + distortions)")
    ax.plot(f, _db(report["sigma_noise"]), "-", lw=0.8, color=COLORS["noise"],
            label="noise std")
    ax.set_xscale("log")
    ax.set_xlabel("frequency [Hz]")
    frf_unit, _ = _units(report)
    ax.set_ylabel(f"magnitude [dB re 1 {frf_unit}]" if frf_unit else "magnitude [dB]")
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize="small",
              borderaxespad=0.2)
    if title:  # above the legend, which sits above the axes
        fig.suptitle(title)
    return fig


def plot_validation(report: dict, fs: float, title: str | None = None):
    """One validation period in time and frequency: data, linear and nonlinear errors."""
    v = report["validation"]
    y, y_lin, y_nl = (np.asarray(v[k]) for k in ("y", "y_lin", "y_nl"))
    t = np.asarray(v["t"])
    fig, (ax_t, ax_f) = new_figure(ncols=2, size="double")
    ax_t.plot(t, y, color=COLORS["output"], lw=0.6, label="validation output")
    ax_t.plot(t, y - y_lin, color="tab:green", lw=0.6,
              label=f"BLA error ({report['err_bla_pct']:.2f} %)")
    ax_t.plot(t, y - y_nl, color=COLORS["odd"], lw=0.6,
              label=f"PNLSS error ({report['err_nl_pct']:.2f} %)")
    _, unit = _units(report)
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylabel(f"output [{unit}]" if unit else "output")
    ax_t.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize="small",
                borderaxespad=0.2)
    N = y.size
    f = np.fft.rfftfreq(N, 1 / fs)
    for sig, col, lab in ((y, COLORS["output"], "output"), (y - y_lin, "tab:green", "BLA error"),
                          (y - y_nl, COLORS["odd"], "PNLSS error")):
        ax_f.plot(f[1:], _db(np.fft.rfft(sig)[1:] / N), ".", ms=1.5, color=col, label=lab)
    ax_f.set_xlim(0, min(fs / 2, 1.5 * float(np.max(report["freqs"]))))
    ax_f.set_xlabel("frequency [Hz]")
    ax_f.set_ylabel(f"level [dB re 1 {unit}]" if unit else "level [dB]")
    ax_f.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, fontsize="small",
                borderaxespad=0.2)
    if title:
        fig.suptitle(title)
    return fig
