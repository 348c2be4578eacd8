"""Aggregate scores over the tasks of the suite (the method of Agarwal et al. 2021).

Every agent (a leaderboard label) has, per task, the linearisation scores of its runs
(training seeds; one run for a deterministic agent).  :func:`aggregate` gives the median
over tasks of the per-task mean score and the interquartile mean (IQM) over all runs and
tasks, each with a 95 % stratified-bootstrap interval (``rliable``: the runs are resampled
within each task), seeded and with :data:`BOOTSTRAP_REPS` resamples.  An agent is
aggregated over the tasks it has only; an agent with one run per task has no run-to-run
spread, and its interval is the point itself.

:func:`performance_profiles` gives rliable's performance profile (the share of an agent's
runs scoring above τ) of the agents evaluated on every task of a set;
:func:`fblin_gym.viz.profile.plot_profiles` draws it.

Needs the ``suite`` extra (``pip install -e ".[suite]"``: ``rliable``).
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["BOOTSTRAP_REPS", "BOOTSTRAP_SEED", "CONFIDENCE", "INSTALL_HINT", "Aggregate",
           "aggregate", "performance_profiles"]

BOOTSTRAP_REPS = 500
"""Bootstrap resamples of each interval."""
BOOTSTRAP_SEED = 0
"""Seed of every agent's bootstrap (a fresh generator per agent and statistic)."""
CONFIDENCE = 0.95
"""Size of the intervals."""
INSTALL_HINT = 'pip install -e ".[suite]"  (the rliable package)'


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(f"the suite aggregates need rliable: {INSTALL_HINT}") from e
    return library, metrics


@contextlib.contextmanager
def _seeded():
    """Seed the bootstrap; numpy's global generator restored afterwards.

    rliable's stratified resampling draws from ``np.random`` (the global generator), not
    from the ``random_state`` it passes on, so the seed goes there.
    """
    state = np.random.get_state()  # noqa: NPY002
    np.random.seed(BOOTSTRAP_SEED)  # noqa: NPY002
    try:
        with warnings.catch_warnings():  # arch deprecates the RandomState rliable passes
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def _median(metrics, *runs):
    return metrics.aggregate_median(np.array([[float(np.mean(r)) for r in runs]]))


def _iqm(metrics, *runs):
    return metrics.aggregate_iqm(np.concatenate([np.ravel(r) for r in runs]))


class Aggregate(NamedTuple):
    """One aggregate statistic and its 95 % stratified-bootstrap interval."""

    point: float
    low: float
    high: float


def aggregate(runs: Mapping[str, Sequence[float]]) -> dict[str, Aggregate]:
    """Median and IQM of one agent's scores over its tasks, with bootstrap intervals.

    Parameters
    ----------
    runs : Mapping
        Task → the scores of the agent's runs on that task (at least one finite score per
        task, at least one task).

    Returns
    -------
    dict
        ``{"median": Aggregate, "iqm": Aggregate}``.
    """
    key = []
    for task, vals in sorted(runs.items()):  # the resampling order does not follow the caller
        a = tuple(float(v) for v in vals)
        if not a or not all(np.isfinite(a)):
            raise ValueError(f"runs[{task!r}] must hold at least one finite score, got {vals!r}")
        key.append(a)
    if not key:
        raise ValueError("runs must hold at least one task")
    return dict(_aggregate(tuple(key)))


@functools.lru_cache(maxsize=512)
def _aggregate(key: tuple) -> tuple:
    arrays = [np.asarray(a, dtype=np.float64) for a in key]
    library, metrics = _rliable()
    out = {}
    for name, fn in (("median", _median), ("iqm", _iqm)):
        point = float(fn(metrics, *arrays))
        if all(a.size == 1 for a in arrays):  # no run-to-run spread to resample
            out[name] = Aggregate(point, point, point)
            continue
        with _seeded():
            _, ci = library.get_interval_estimates(
                {"agent": arrays}, lambda *xs, fn=fn: np.atleast_1d(fn(metrics, *xs)),
                reps=BOOTSTRAP_REPS, confidence_interval_size=CONFIDENCE,
                random_state=np.random.RandomState(BOOTSTRAP_SEED))
        lo, hi = np.ravel(ci["agent"])
        out[name] = Aggregate(point, float(lo), float(hi))
    return tuple(out.items())


def performance_profiles(scores: Mapping[str, Mapping[str, Sequence[float]]],
                         tasks: Sequence[str], tau) -> tuple[dict, dict]:
    """The performance profiles (rliable's) of the agents evaluated on every task of ``tasks``.

    Parameters
    ----------
    scores : Mapping
        Agent → task → scores of its runs.
    tasks : sequence of str
        The tasks of the profile; an agent lacking one, or with different numbers of runs
        on them, is left out.
    tau : array_like
        Score thresholds.

    Returns
    -------
    (dict, dict)
        Agent → profile (share of runs with score > τ, per τ), and agent → its 95 %
        stratified-bootstrap band (2 × len(tau)).
    """
    library, _ = _rliable()
    data = {}
    for agent, per_task in scores.items():
        if not all(t in per_task for t in tasks):
            continue
        cols = [np.asarray(per_task[t], dtype=np.float64) for t in tasks]
        if len({c.size for c in cols}) != 1 or not all(np.all(np.isfinite(c)) for c in cols):
            continue
        data[agent] = np.stack(cols, axis=1)  # (runs, tasks)
    if not data:
        return {}, {}
    tau = np.asarray(tau, dtype=np.float64)
    prof, cis = {}, {}
    for agent, arr in data.items():  # create_performance_profile, with a seeded bootstrap
        with _seeded():
            p, c = library.get_interval_estimates(
                {agent: arr}, lambda x: library.score_distributions(x, tau),
                reps=BOOTSTRAP_REPS, confidence_interval_size=CONFIDENCE,
                random_state=np.random.RandomState(BOOTSTRAP_SEED))
        prof[agent], cis[agent] = p[agent], c[agent]
    return prof, cis
