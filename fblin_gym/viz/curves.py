"""Learning curves of RL runs: validation D_tot and linear tracking error against steps.

A trained run (``fblin_gym.sb3`` format, ``baselines/rl``) stores every validation of its
training in ``config.json["evaluations"]``: the step, the validation ``D_tot`` [dBc]
(worst case over the validation plants on a perturbed task), the linear tracking error
[%] and the wall time since the start of training.  This module reads those files (JSON
only, nothing is unpickled), writes them as one CSV per environment and plots one PNG per
environment: one colour per group (algorithm, run tag and mode, e.g. ``ppo res-mpc-ukf
obs-ukf`` or ``td3-tuned res-fl-physics-ukf-kc0.8-kq0.8 obs-ukf-err``: runs of different
configurations never share a group),
one line per training seed, the training budget and wall time in the legend.  Step 0 of a
zero-initialised residual run is its base law, so the curves start at the base law's own
validation figure.

Usage::

    python -m fblin_gym.viz.curves baselines/trained/*/ --out leaderboards/curves

writes ``leaderboards/curves/<page stem>.csv`` and ``.png`` for every environment, the
stem of the environment's leaderboard page (``Duffing-v0``), which then links its curves.
"""

from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path

from ..agents import config_tags
from ..benchmark.leaderboard import page_name
from ..benchmark.metrics import view
from ..benchmark.runs import find_run_config
from .distortion import save_figure
from .style import new_figure, style_context

__all__ = [
    "CSV_FIELDS",
    "curve_rows",
    "curves_by_env",
    "curves_stem",
    "load_run",
    "main",
    "plot_curves",
    "run_group",
    "save_curves",
    "write_curves_csv",
]

def _csv_fields() -> tuple:
    return ("env_id", "group", "run", "algo", "seed", "step",
            *(m.column for m in view("curve")), "wall_seconds", "total_timesteps",
            "train_seconds")


CSV_FIELDS = _csv_fields()
"""Columns of the curve CSV (one row per validation of a run): the ``curve`` metrics of
:mod:`fblin_gym.benchmark.metrics` (registered at import) between the run's fields."""


def run_group(cfg: dict) -> str:
    """Group label of a run: algorithm, run tag and mode (``ppo res-mpc-ukf obs-ukf``).

    The base law's configuration is part of the mode (``res-fl-physics-ukf-kc0.8-kq0.8``)
    and the run's tag part of the algorithm (``td3-tuned``), as in the run folder's name, so
    seeds of one configuration share a group and different configurations never do.
    """
    algo = str(cfg.get("algo", "?"))
    tag = (cfg.get("args") or {}).get("tag")
    if tag:
        algo = f"{algo}-{tag}"
    action = cfg.get("action") or {}
    base = cfg.get("base") or {}
    obs = cfg.get("observer") or {}
    if action.get("mode") == "absolute":
        mode = "abs"
    elif base.get("agent"):
        mode = "-".join([f"res-{base['agent']}", *config_tags(base.get("config") or {})])
    else:
        mode = "res-v"
    parts = [algo, mode] + ([f"obs-{obs['kind']}"] if obs.get("kind") else [])
    return " ".join(parts)


def load_run(folder) -> dict | None:
    """The learning-curve data of a run folder (:mod:`fblin_gym.benchmark.runs`), or None.

    None if the folder holds no run configuration, or one without validations.
    """
    path = Path(folder)
    if path.is_file():
        path = path.parent
    cfg = find_run_config(path)
    if cfg is None or not cfg.get("evaluations"):
        return None
    args = cfg.get("args") or {}
    return {"env_id": cfg.get("env_id"), "run": path.name, "algo": cfg.get("algo"),
            "group": run_group(cfg), "seed": args.get("seed"),
            "total_timesteps": cfg.get("timesteps", args.get("total_timesteps")),
            "train_seconds": cfg.get("train_seconds"),
            "evaluations": list(cfg["evaluations"])}


def _num(x):
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def curve_rows(runs: list[dict]) -> list[dict]:
    """One row per validation of every run (fields :data:`CSV_FIELDS`), sorted.

    A ``curve`` metric is read from the validation's entry of the metric's key
    (``d_tot``, ``linear_tracking_error_pct``).
    """
    rows = []
    ms = view("curve")
    for r in runs:
        for e in r["evaluations"]:
            rows.append({"env_id": r["env_id"], "group": r["group"], "run": r["run"],
                         "algo": r["algo"], "seed": r["seed"], "step": int(e["step"]),
                         **{m.column: _num(e.get(m.key)) for m in ms},
                         "wall_seconds": _num(e.get("wall_seconds")),
                         "total_timesteps": r["total_timesteps"],
                         "train_seconds": _num(r["train_seconds"])})
    rows.sort(key=lambda x: (x["env_id"], x["group"], str(x["seed"]), x["run"], x["step"]))
    return rows


def write_curves_csv(rows: list[dict], path) -> Path:
    """Write curve rows as CSV (atomically)."""
    from .._atomic import atomic_output

    path = Path(path)
    with atomic_output(path, "w") as fh:
        fields = _csv_fields()
        w = csv.DictWriter(fh, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        for row in rows:
            w.writerow({k: ("" if row.get(k) is None else
                            (f"{row[k]:.6g}" if isinstance(row[k], float) else row[k]))
                        for k in fields})
    return path


def _steps(n) -> str:
    n = float(n)
    return f"{n / 1e6:g}M" if n >= 1e6 else f"{n / 1e3:g}k"


def plot_curves(rows: list[dict], title: str | None = None):
    """One panel per ``curve`` metric (validation D_tot, linear tracking error) against steps.

    Parameters
    ----------
    rows : list of dict
        :func:`curve_rows` of one environment.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    by_group: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        by_group[r["group"]][r["run"]].append(r)
    ms = view("curve")
    with style_context():
        fig, axes = new_figure(len(ms), 1, size="double")
        axes = list(axes) if len(ms) > 1 else [axes]
        colors = [f"C{i}" for i in range(10)]
        for gi, (group, runs) in enumerate(sorted(by_group.items())):
            col = colors[gi % len(colors)]
            budgets = sorted({r[0]["total_timesteps"] for r in runs.values()
                              if r[0]["total_timesteps"]})
            walls = [r[0]["train_seconds"] for r in runs.values() if r[0]["train_seconds"]]
            label = (f"{group} ({len(runs)} seed{'s' if len(runs) > 1 else ''}, "
                     f"{'/'.join(_steps(b) for b in budgets)} steps, "
                     f"{sum(walls) / len(walls) / 60:.0f} min/seed)" if walls else group)
            for k, (_run, pts) in enumerate(sorted(runs.items())):
                pts = sorted(pts, key=lambda p: p["step"])
                x = [p["step"] for p in pts]
                kw = {"color": col, "lw": 1.0, "alpha": 0.85, "marker": "o", "ms": 2.5}
                for i, (ax, m) in enumerate(zip(axes, ms, strict=True)):
                    y = [math.nan if p.get(m.column) is None else p[m.column] for p in pts]
                    ax.plot(x, y, label=label if k == 0 and i == 0 else None, **kw)
        for i, (ax, m) in enumerate(zip(axes, ms, strict=True)):
            ax.set_xlabel("environment steps")
            # the first panel is the ranking figure
            better = f" ({m.better} is better)" if i == 0 and m.better else ""
            ax.set_ylabel(f"validation {m.axis_label}{better}")
            if m.log_scale:
                ax.set_yscale("log")
        if by_group:
            axes[0].legend(loc="best", fontsize=7)
        if title:
            fig.suptitle(title)
    return fig


def curves_by_env(run_folders) -> dict[str, list[dict]]:
    """The curve rows of the runs in ``run_folders``, per environment id (sorted)."""
    runs = [r for r in (load_run(f) for f in run_folders) if r is not None]
    by_env: dict[str, list[dict]] = defaultdict(list)
    for r in curve_rows(runs):
        by_env[r["env_id"]].append(r)
    return dict(sorted(by_env.items()))


def curves_stem(env_id: str) -> str:
    """File stem of an environment's curves: its leaderboard page's (``Duffing-v0``)."""
    return page_name(env_id)[: -len(".md")]


def save_curves(run_folders, out_dir) -> list[Path]:
    """CSV and PNG of every environment's runs under ``out_dir``; returns the paths."""
    out = []
    out_dir = Path(out_dir)
    for env_id, env_rows in curves_by_env(run_folders).items():
        stem = curves_stem(env_id)
        out.append(write_curves_csv(env_rows, out_dir / f"{stem}.csv"))
        fig = plot_curves(env_rows, title=f"{env_id}: learning curves (validation during "
                                          "training; step 0 = the untrained policy)")
        out.append(save_figure(fig, out_dir / f"{stem}.png"))
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m fblin_gym.viz.curves RUN_DIR… --out DIR``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="run folders (holding config.json)")
    ap.add_argument("--out", default="leaderboards/curves", help="output folder")
    a = ap.parse_args(argv)
    for p in save_curves(a.runs, a.out):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
