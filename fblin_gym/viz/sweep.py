"""Plot of a sweep's main figure (D_tot) over its environment grid.

The x axis is the first ``env_grid`` keyword; every other combination (environment, agent,
configuration, the other grid keywords) is one line; several seeds are averaged (each seed
a small marker).  Open loop's D_tot on the same cells is drawn dashed in grey, so the
distance between a line and its dashed twin is the suppression.  Failed or pending cells
are left out.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from ..benchmark.metrics import by_column
from .distortion import save_figure
from .style import COLORS, new_figure, style_context

__all__ = ["plot_sweep", "save_sweep_plot"]



def _axis_label(column: str) -> str:
    """Axis label of a summary column: its registry metric's label and unit."""
    m = by_column(column)
    if m is None:
        return column
    return m.axis_label + (" (scoring band)" if m.path.startswith("summary.scoring.") else "")


# the unit of a task keyword that is not a plant parameter, from the plant's input and
# output units ("in", "out") or fixed; counts and seeds have none
_KEYWORD_UNITS = {"dt": "s", "noise_std": "out", "y_max": "out", "y_scale": "out",
                  "u_max": "in", "rms": "in", "sine_amplitude": "in", "fs_outer": "Hz",
                  "f_max": "Hz", "sine_frequency": "Hz"}


def _keyword_unit(env_id: str, key: str) -> str | None:
    """Unit of the environment keyword ``key`` of the task ``env_id`` (None: unknown)."""
    from ..envs import env_spec

    try:
        spec = env_spec(env_id)
    except (ValueError, KeyError, TypeError):
        return None
    if spec.family is not None and key in spec.family.params:
        return spec.family.units.get(key)
    unit = _KEYWORD_UNITS.get(key)
    return {"in": spec.plant.input_unit, "out": spec.plant.output_unit}.get(unit, unit)


def _x_label(xkey: str | None, tasks: list[str]) -> str:
    """``keyword [unit]`` when the tasks of the sweep agree on the keyword's unit."""
    if xkey is None:
        return "agent"
    units = {_keyword_unit(e, xkey) for e in tasks}
    return f"{xkey} [{units.pop()}]" if len(units) == 1 and None not in units else xkey


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _series_key(row, keys) -> tuple:
    cfg = f" {row['config']}" if row.get("config") else ""
    model = f" ({row['model']})" if row.get("model") else ""
    rest = tuple((k, row.get(k)) for k in keys)
    return (row["env_id"], f"{row['agent']}{model}{cfg}", rest)


def _x_axis(rows: list[dict], grid_keys: list[str]):
    """``(xkey, numeric, categories, xpos)``: the first grid keyword (agents without one)."""
    xkey = grid_keys[0] if grid_keys else None
    xs_all = [r.get(xkey) for r in rows] if xkey else []
    numeric = bool(xs_all) and all(_is_num(x) for x in xs_all)
    cats = list(dict.fromkeys(
        (r.get(xkey) if xkey else f"{r['agent']}") for r in rows))

    def xpos(r):
        if xkey is None:
            return float(cats.index(r["agent"]))
        return float(r[xkey]) if numeric else float(cats.index(r.get(xkey)))

    return xkey, numeric, cats, xpos


def _plot_series(ax, i: int, key, rs: list[dict], xpos, value: str, reference) -> None:
    """One line (seeds averaged, each seed a dot) and its dashed reference."""
    color = f"C{i % 10}"
    by_x: dict = {}
    for r in rs:
        by_x.setdefault(xpos(r), []).append(r)
    xs = sorted(by_x)
    ys = [float(np.mean([r[value] for r in by_x[x]])) for x in xs]
    rest = ", ".join(f"{k}={v:g}" if _is_num(v) else f"{k}={v}" for k, v in key[2])
    label = key[1] + (f", {rest}" if rest else "")
    ax.plot(xs, ys, marker="o", color=color, label=label)
    if any(len(v) > 1 for v in by_x.values()):
        for x in xs:
            ax.plot([x] * len(by_x[x]), [r[value] for r in by_x[x]],
                    linestyle="none", marker=".", color=color, alpha=0.5)
    if reference is None:
        return
    ref = [(x, float(np.mean([r[reference] for r in by_x[x]])))
           for x in xs if all(_is_num(r.get(reference)) for r in by_x[x])]
    if ref:
        ax.plot(*zip(*ref, strict=True), linestyle="--", color=COLORS["noise"], alpha=0.8,
                label="open loop" if i == 0 else None)


def _x_scale(ax, rows: list[dict], xkey, numeric: bool, cats: list) -> None:
    if not numeric:
        ax.set_xticks(range(len(cats)), [str(c) for c in cats])
        return
    pos = [float(r.get(xkey)) for r in rows]
    if pos and min(pos) > 0 and max(pos) / min(pos) >= 20:
        ax.set_xscale("log")


def plot_sweep(rows: list[dict], grid_keys: list[str], value: str = "d_tot_db",
               reference: str | None = "d_tot_open_loop_db", title: str | None = None):
    """Figure of ``value`` over the grid (see the module docstring).

    Parameters
    ----------
    rows : list of dict
        The rows of ``summary.csv`` (:func:`fblin_gym.benchmark.sweep.summary_rows`).
    grid_keys : list of str
        The ``env_grid`` keywords, in the sweep file's order (the first is the x axis).
    value : str
        The column to plot.
    reference : str or None
        A column drawn dashed in grey beside each line (open loop's D_tot by default).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    envs = list(dict.fromkeys(r["env_id"] for r in rows)) or ["(no cells)"]
    fig, axes = new_figure(ncols=len(envs), size=(5.6 * len(envs) + 0.8, 4.2), sharey=True)
    axes = np.atleast_1d(axes)
    xkey, numeric, cats, xpos = _x_axis(rows, grid_keys)
    others = list(grid_keys[1:])
    with style_context():
        for ax, env in zip(axes, envs, strict=True):
            ok = [r for r in rows if r["env_id"] == env and r.get("status") == "ok"
                  and _is_num(r.get(value))]
            series: dict = {}
            for r in ok:
                series.setdefault(_series_key(r, others), []).append(r)
            for i, (key, rs) in enumerate(series.items()):
                _plot_series(ax, i, key, rs, xpos, value, reference)
            _x_scale(ax, rows, xkey, numeric, cats)
            ax.set_xlabel(_x_label(xkey, [env]))
            ax.set_title(env)
            if not ok:
                ax.text(0.5, 0.5, "no finished cell", transform=ax.transAxes, ha="center")
            elif series:
                ax.legend(loc="best")
        axes[0].set_ylabel(_axis_label(value))
        if title:
            width = max(40, int(14 * (5.6 * len(envs) + 0.8)))
            fig.suptitle(textwrap.fill(title, width), fontsize=10)
    return fig


def save_sweep_plot(rows: list[dict], grid_keys: list[str], path, value: str = "d_tot_db",
                    title: str | None = None) -> Path:
    """Draw :func:`plot_sweep` and write it (PNG, atomically); returns the path."""
    return save_figure(plot_sweep(rows, grid_keys, value=value, title=title), path)
