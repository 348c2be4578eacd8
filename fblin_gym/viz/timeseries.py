"""Time-domain figures: the sine test (thesis Figures 3.4, 3.12, 4.8–4.10)."""

from __future__ import annotations

import numpy as np

from .style import new_figure

__all__ = ["plot_sine_test"]


def plot_sine_test(agent, open_loop=None, dt: float = 1e-3, seconds: float | None = None,
                   title: str | None = None, input_unit: str = "N", output_unit: str = "m"):
    """Plant input and output of the sine test, open loop beside the agent.

    Parameters
    ----------
    agent, open_loop : Rollout
        Sine-test rollouts (one sub-environment each); ``open_loop`` optional.
    dt : float
        Agent sample time [s].
    seconds : float, optional
        Show only the last ``seconds``.
    title : str, optional
    input_unit, output_unit : str
        Axis units.

    Returns
    -------
    matplotlib.figure.Figure
    """
    cols = [("open loop", open_loop), ("controlled", agent)] if open_loop is not None \
        else [("controlled", agent)]
    ncol = len(cols)
    fig, axes = new_figure(nrows=2, ncols=ncol, size="double" if ncol > 1 else "tall")
    axes = np.asarray(axes).reshape(2, ncol)
    for c, (name, ro) in enumerate(cols):
        T = ro.n_steps
        n = T if seconds is None else min(T, round(seconds / dt))
        t = np.arange(T - n, T) * dt
        ax_u, ax_y = axes[0, c], axes[1, c]
        ax_u.plot(t, ro.v[0, -n:], color="0.5", lw=1.0, label="v (outer input)")
        ax_u.plot(t, ro.u[0, -n:], color="k", lw=0.8, label="u (plant input)")
        ax_u.set_title(name)
        ax_u.set_ylabel(f"input [{input_unit}]")
        ax_y.plot(t, ro.y_ref[0, -n:], color="tab:green", lw=1.2, label="y_ref (linear target)")
        ax_y.plot(t, ro.y_true[0, -n:], color="k", lw=0.8, label="y (true output)")
        if "y_filt" in ro.extra:
            ax_y.plot(t, ro.extra["y_filt"][0, -n:], color="tab:orange", lw=0.8, ls="--",
                      label="filtered output")
        ax_y.set_xlabel("time [s]")
        ax_y.set_ylabel(f"output [{output_unit}]")
    # one legend per row, outside the data (the columns share their series)
    for ax in axes[:, -1]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    if title:
        fig.suptitle(title)
    return fig
