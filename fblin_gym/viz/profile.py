"""Performance profiles of the suite page (rliable's plot), one panel per track.

:func:`save_suite_profile` draws the profiles :func:`fblin_gym.benchmark.leaderboard.suite_profiles`
computes from the leaderboard records, and writes ``suite_profile.png`` beside the pages
(``fblin-gym leaderboard`` calls it).  Needs the ``suite`` extra (``rliable``).
"""

from __future__ import annotations

from pathlib import Path

from .style import new_figure, style_context

__all__ = ["PROFILE_FILE", "plot_profiles", "save_suite_profile"]

PROFILE_FILE = "suite_profile.png"
"""File name of the performance-profile figure beside the suite page."""


def plot_profiles(panels: list[dict]):
    """One panel per track: rliable's performance profiles with their bootstrap bands.

    Parameters
    ----------
    panels : list of dict
        Each ``{"title", "tau", "profiles", "cis"}``, as
        :func:`fblin_gym.benchmark.leaderboard.suite_profiles` returns them.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from rliable import plot_utils

    if not panels:
        raise ValueError("no profile to plot (no agent is evaluated on every task of a track)")
    with style_context():
        fig, axes = new_figure(len(panels), 1, size=(6.0 * len(panels), 4.4), sharey=True)
        axes = list(axes) if len(panels) > 1 else [axes]
        for ax, p in zip(axes, panels, strict=True):
            plot_utils.plot_performance_profiles(
                p["profiles"], p["tau"], performance_profile_cis=p["cis"], ax=ax,
                xlabel="linearisation score τ", ylabel="share of runs with score > τ",
                labelsize="medium", ticklabelsize="small")
            ax.set_title(p["title"])
            ax.axvline(100.0, color="grey", lw=0.8, ls="--")
            ax.legend(loc="lower left", fontsize=7)
    return fig


def save_suite_profile(records, out_dir) -> Path | None:
    """Write :data:`PROFILE_FILE` into ``out_dir`` from leaderboard records; returns its path.

    None (and nothing written) when no agent is evaluated on every task of a track.
    """
    from ..benchmark.leaderboard import group_rows, suite_profiles
    from .distortion import save_figure

    panels = suite_profiles(group_rows(records))
    if not panels:
        return None
    return save_figure(plot_profiles(panels), Path(out_dir) / PROFILE_FILE)
