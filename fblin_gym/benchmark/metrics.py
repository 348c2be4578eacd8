"""The metric registry: every figure a result record reports, defined once.

Each :class:`Metric` is one frozen entry: its name, where it lives in a result record (one
dotted path, e.g. ``summary.scoring.d_tot``), its unit, averaging convention, which
direction is worse, number format, a short description, and the *views* that show it with
its position there.  The leaderboard pages (:mod:`~fblin_gym.benchmark.leaderboard`), the
sweep summary (:mod:`~fblin_gym.benchmark.sweep`), the robustness worst case
(:mod:`~fblin_gym.benchmark.robustness`), the learning curves (:mod:`fblin_gym.viz.curves`)
and the command line read metrics only through this registry, so a new metric is one
:func:`register` call (or one entry in :data:`BUILTIN`) plus the code that computes it.

Views (:data:`VIEWS`)
---------------------
``leaderboard``
    A column of every environment page's table (mean ± std over training seeds).
``overview``
    A column of the overview page's top-entries table (must also be a ``leaderboard``
    column).
``required``
    A field every leaderboard record must hold (:data:`~.leaderboard.REQUIRED_FIELDS`).
``quick_check``
    Compared by the reproduction check (deterministic figures only, no timings).
``sweep``
    A column of a sweep's ``summary.csv``, named :attr:`Metric.column`.
``robustness``
    Taken as the worst case (:attr:`Metric.worse`) over the plants of the robustness
    protocol (``summary.scoring`` and ``metrics`` fields only).
``curve``
    A panel of the RL learning curves (the validation figure of the same name in a
    trained run's ``config.json``).
``plants``
    A column of the per-plant table ``fblin-gym evaluate --robustness`` prints.
``summary``
    A figure of the signal-metrics line of the summary ``fblin-gym evaluate`` prints
    (:func:`~fblin_gym.benchmark.results.format_record`).

Within a view, metrics are ordered by their position, then by registration order.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

__all__ = ["BUILTIN", "CONVENTIONS", "VIEWS", "Metric", "by_column", "get_metric", "metrics",
           "register", "unregister", "view"]

VIEWS = ("leaderboard", "overview", "required", "quick_check", "sweep", "robustness",
         "curve", "plants", "summary")
"""The places a metric can be shown (see the module docstring)."""

CONVENTIONS = ("power mean", "line-dB mean")
"""How a figure over the lines of a band is averaged: the mean power over the lines (then
in dB), or the mean of the per-line levels in dB."""

_WORSE = ("higher", "lower")
_DB_UNITS = ("dB", "dBc")


@dataclass(frozen=True, eq=False)
class Metric:
    """One figure of a result record.

    Attributes
    ----------
    name : str
        Unique identifier (``d_tot``, ``linear_tracking_error_pct``).
    path : str
        Dotted path in a result record, for the scoring band where the figure is per band
        (``summary.scoring.d_tot``).
    header : str
        Column header of tables (``D_tot [dBc]``).
    label : str
        Plain name without unit, for axes (``D_tot``, ``linear tracking error``).
    unit : str
        ``dBc``, ``dB``, ``%``, ``s``, ``µs``, ``m`` or ``""`` (a ratio or a flag).
    doc : str
        One-sentence definition.
    fmt : str
        :func:`format` spec of table cells.
    worse : str or None
        ``"higher"`` or ``"lower"``: which values are worse (the robustness worst case,
        ranking); None for a figure without one (a flag, a wall time).
    convention : str or None
        One of :data:`CONVENTIONS` for a figure averaged over lines, else None.
    nullable : bool
        May be ``null`` in a complete record (a band without detection lines, a zero
        reference).
    log_scale : bool
        Plot on a logarithmic axis.
    views : Mapping
        View name (:data:`VIEWS`) → position in that view.
    compute : callable or None
        ``compute(record) -> float or None`` for a figure derived from other figures of a
        record (the score): :meth:`value` always recomputes it and never reads a stored
        value at :attr:`path`; None for a figure read from the record.
    uncertainty : str or None
        Name of the metric holding this figure's standard uncertainty, if any.
    """

    name: str
    path: str
    header: str
    label: str
    unit: str
    doc: str
    fmt: str = ".2f"
    worse: str | None = "higher"
    convention: str | None = None
    nullable: bool = False
    log_scale: bool = False
    views: Mapping = field(default_factory=dict)
    compute: Callable | None = None
    uncertainty: str | None = None

    def __post_init__(self):
        for attr in ("name", "path", "header", "label", "doc"):
            v = getattr(self, attr)
            if not isinstance(v, str) or not v.strip():
                raise ValueError(f"Metric.{attr} must be non-empty text, got {v!r}")
        if any(not p for p in self.path.split(".")):
            raise ValueError(f"Metric.path must be a dotted path like 'summary.scoring.d_tot', "
                             f"got {self.path!r}")
        if self.worse not in (*_WORSE, None):
            raise ValueError(f"Metric.worse must be one of {list(_WORSE)} or None, got "
                             f"{self.worse!r}")
        if self.convention not in (*CONVENTIONS, None):
            raise ValueError(f"Metric.convention must be one of {list(CONVENTIONS)} or None, "
                             f"got {self.convention!r}")
        format(1.0, self.fmt)  # a bad format spec raises ValueError here
        bad = sorted(set(self.views) - set(VIEWS))
        if bad:
            raise ValueError(f"Metric.views: unknown view(s) {bad}; accepted: {list(VIEWS)}")
        if any(isinstance(p, bool) or not isinstance(p, int | float)
               for p in self.views.values()):
            raise ValueError(f"Metric.views must map view names to numeric positions, got "
                             f"{dict(self.views)!r}")
        object.__setattr__(self, "views", MappingProxyType(dict(self.views)))
        if self.compute is not None and not callable(self.compute):
            raise ValueError(f"Metric.compute must be callable or None, got {self.compute!r}")

    def value(self, record: Mapping):
        """The figure in a record: :attr:`compute` of it, else the value at :attr:`path`.

        None where the record does not hold it.
        """
        if self.compute is not None:
            return self.compute(record)
        node = record
        for part in self.path.split("."):
            if not isinstance(node, Mapping) or part not in node:
                return None
            node = node[part]
        return node

    @property
    def key(self) -> str:
        """The last part of :attr:`path` (the key inside its block)."""
        return self.path.rpartition(".")[2]

    @property
    def column(self) -> str:
        """CSV column name: :attr:`name` with ``_db`` appended for a figure in dB."""
        if self.unit in _DB_UNITS and not self.name.endswith("_db"):
            return f"{self.name}_db"
        return self.name

    @property
    def axis_label(self) -> str:
        """``label [unit]`` (the label alone for a figure without unit)."""
        return f"{self.label} [{self.unit}]" if self.unit else self.label

    @property
    def better(self) -> str | None:
        """``"lower"`` or ``"higher"``: the opposite of :attr:`worse`."""
        return None if self.worse is None else _WORSE[1 - _WORSE.index(self.worse)]

    def in_band(self, band: str) -> str:
        """The path of this figure in another band of the summary (``resonance``)."""
        prefix = "summary.scoring."
        if not self.path.startswith(prefix):
            raise ValueError(f"metric {self.name!r} ({self.path}) is not a per-band figure")
        return f"summary.{band}.{self.path[len(prefix):]}"

    def worst(self, values):
        """The worst of ``values`` (``None`` and non-finite values ignored; None if empty)."""
        import math

        if self.worse is None:
            raise ValueError(f"metric {self.name!r} has no direction of worse")
        vals = [v for v in values if v is not None and math.isfinite(v)]
        if not vals:
            return None
        return max(vals) if self.worse == "higher" else min(vals)


_SC = "summary.scoring."
_PM, _DBM = "power mean", "line-dB mean"


def _score_of(key: str) -> Callable:
    def compute(record):
        from .score import record_scores

        return record_scores(record).get(key)

    compute.__name__ = f"compute_{key}"
    return compute


BUILTIN = (
    Metric("d_tot", _SC + "d_tot", "D_tot [dBc]", "D_tot", "dBc",
           "Output power at all detection lines relative to the excited lines.",
           convention=_PM,
           views={"leaderboard": 1, "overview": 1, "required": 1, "quick_check": 1,
                  "sweep": 1, "robustness": 1, "curve": 1, "plants": 1}),
    Metric("d_tot_open_loop", _SC + "open_loop.d_tot", "open-loop D_tot [dBc]",
           "open-loop D_tot", "dBc", "D_tot of open loop on the same seeds.",
           convention=_PM, views={"sweep": 2}),
    Metric("score", _SC + "score", "score", "linearisation score", "",
           "100 (D_tot of open loop − D_tot) / (D_tot of open loop − open loop's noise floor), "
           "same seeds: 0 open loop, 100 the noise floor.",
           fmt=".1f", worse="lower", convention=_PM, compute=_score_of("score"),
           uncertainty="score_std", views={"leaderboard": 0.5, "overview": 0.5}),
    Metric("score_std", _SC + "score_std", "score uncertainty", "score uncertainty", "",
           "Standard uncertainty of the score from the noise of the evaluation.",
           fmt=".2f", worse=None, convention=_PM, nullable=True,
           compute=_score_of("score_std")),
    Metric("score_dbmean", _SC + "score_dbmean", "score, line-dB mean", "linearisation score",
           "", "The score with D_tot and the floor in the line-dB mean.",
           fmt=".1f", worse="lower", convention=_DBM, nullable=True,
           compute=_score_of("score_dbmean"), uncertainty="score_dbmean_std"),
    Metric("score_dbmean_std", _SC + "score_dbmean_std", "score uncertainty, line-dB mean",
           "score uncertainty", "",
           "Standard uncertainty of the line-dB-mean score from the noise of the evaluation.",
           fmt=".2f", worse=None, convention=_DBM, nullable=True,
           compute=_score_of("score_dbmean_std")),
    Metric("d_odd", _SC + "d_odd", "D_odd [dBc]", "D_odd", "dBc",
           "Output power at the odd detection lines relative to the excited lines.",
           convention=_PM, nullable=True,
           views={"leaderboard": 2, "required": 2, "quick_check": 2, "robustness": 2}),
    Metric("d_even", _SC + "d_even", "D_even [dBc]", "D_even", "dBc",
           "Output power at the even detection lines relative to the excited lines.",
           convention=_PM, nullable=True,
           views={"leaderboard": 3, "required": 3, "quick_check": 3, "robustness": 3}),
    Metric("dnr_tot", _SC + "dnr_tot", "dist./noise [dB]", "distortion over noise", "dB",
           "Detection-line power over the noise estimate at those lines.",
           convention=_PM,
           views={"leaderboard": 6, "required": 4, "quick_check": 4, "robustness": 4}),
    Metric("dnr_tot_dbmean", _SC + "dnr_tot_dbmean", "dist./noise, line-dB mean [dB]",
           "distortion over noise", "dB",
           "Detection-line level over the noise estimate, averaged in dB over the lines.",
           convention=_DBM),
    Metric("d_tot_dbmean", _SC + "d_tot_dbmean", "D_tot, line-dB mean [dBc]", "D_tot", "dBc",
           "D_tot with every level in dB averaged over the lines.",
           convention=_DBM, views={"robustness": 5}),
    Metric("suppression_odd", _SC + "suppression_odd", "odd suppression [dB]",
           "suppression of D_odd", "dB", "D_odd of open loop minus the agent's D_odd.",
           worse="lower", convention=_PM, views={"sweep": 3, "robustness": 7, "plants": 2}),
    Metric("suppression_even", _SC + "suppression_even", "even suppression [dB]",
           "suppression of D_even", "dB", "D_even of open loop minus the agent's D_even.",
           worse="lower", convention=_PM, views={"sweep": 4, "robustness": 8, "plants": 3}),
    Metric("suppression_tot", _SC + "suppression_tot", "suppression [dB]",
           "suppression of D_tot", "dB", "D_tot of open loop minus the agent's D_tot.",
           worse="lower", convention=_PM,
           views={"leaderboard": 4, "overview": 2, "required": 5, "quick_check": 5,
                  "sweep": 5, "robustness": 6}),
    Metric("suppression_tot_dbmean", _SC + "suppression_tot_dbmean",
           "suppression, line-dB mean [dB]", "suppression of D_tot", "dB",
           "Suppression of D_tot with every level in dB averaged over the lines.",
           worse="lower", convention=_DBM,
           views={"leaderboard": 5, "overview": 3, "required": 6, "robustness": 9}),
    Metric("suppression_odd_dbmean", _SC + "suppression_odd_dbmean",
           "odd suppression, line-dB mean [dB]", "suppression of D_odd", "dB",
           "Suppression of D_odd with every level in dB averaged over the lines.",
           worse="lower", convention=_DBM, views={"robustness": 10}),
    Metric("suppression_even_dbmean", _SC + "suppression_even_dbmean",
           "even suppression, line-dB mean [dB]", "suppression of D_even", "dB",
           "Suppression of D_even with every level in dB averaged over the lines.",
           worse="lower", convention=_DBM, views={"robustness": 11}),
    Metric("linear_dynamics_deviation_db", _SC + "linear_dynamics_deviation_db",
           "lin.-dyn. deviation [dB]", "linear-dynamics deviation", "dB",
           "Largest |20 log10 |G/G_target|| over the excited lines of the band.",
           views={"leaderboard": 8, "overview": 5, "required": 7, "quick_check": 6,
                  "robustness": 12}),
    Metric("linear_tracking_error_pct", "metrics.linear_tracking_error_pct",
           "lin. tracking error [%]", "linear tracking error", "%",
           "std(y_true - y_ref) / std(y_ref) after the transient period.",
           fmt=".4g", nullable=True, log_scale=True,
           views={"leaderboard": 7, "overview": 4, "required": 8, "quick_check": 7,
                  "sweep": 6, "robustness": 13, "curve": 2, "plants": 4, "summary": 1}),
    Metric("effort_rms_ratio", "metrics.effort_rms_ratio", "effort", "effort RMS(u)/RMS(v)",
           "", "RMS of the plant input over RMS of the outer input.",
           fmt=".3f", nullable=True,
           views={"leaderboard": 9, "overview": 6, "required": 9, "quick_check": 8,
                  "sweep": 7, "robustness": 14, "summary": 3}),
    Metric("clipped_pct", "metrics.clipped_pct", "clipped [%]", "clipped", "%",
           "Share of agent samples whose input was clipped at the action bound.",
           fmt=".3g",
           views={"leaderboard": 10, "overview": 7, "required": 10, "sweep": 8,
                  "robustness": 15, "summary": 5}),
    Metric("u_max_abs", "metrics.u_max_abs", "max |u|", "max |u|", "",
           "Largest absolute plant input after the transient period (input unit).",
           fmt=".3g", views={"quick_check": 9, "robustness": 16, "summary": 4}),
    Metric("output_rms_m", "metrics.output_rms_m", "output RMS [m]", "output RMS", "m",
           "RMS of the measured output after the transient period.",
           fmt=".3e", worse=None, views={"quick_check": 10, "summary": 2}),
    Metric("sine_tracking_error_pct", "sine.tracking_error_pct", "sine tracking error [%]",
           "sine tracking error", "%",
           "std(y_true - y_ref) / std(y_true) of the sine test after its transient.",
           fmt=".4g", nullable=True, log_scale=True, views={"quick_check": 11}),
    Metric("terminated", "metrics.terminated", "unsafe", "left the safe range", "",
           "Whether an episode left the safe range (the figures cover the samples before).",
           fmt="", worse=None, views={"required": 11, "sweep": 9}),
    Metric("agent_us_per_step", "metrics.agent_us_per_step", "µs/step",
           "agent time per plant step", "µs", "Agent wall time per plant step.",
           fmt=".3g", worse=None, views={"leaderboard": 11, "required": 12}),
    Metric("wall_seconds", "wall_seconds", "wall [s]", "evaluation wall time", "s",
           "Wall time of the whole evaluation.", fmt=".1f", worse=None, views={"sweep": 10}),
)
"""The metrics of fblin_gym's result records, in registration order."""

_REGISTRY: dict[str, Metric] = {}


def register(metric: Metric) -> Metric:
    """Add ``metric`` to the registry (after every registered one); returns it.

    Raises
    ------
    ValueError
        If a metric of that name, or with that path or CSV column, is already registered.
    """
    if not isinstance(metric, Metric):
        raise TypeError(f"register() takes a Metric, got {type(metric).__name__}")
    for other in _REGISTRY.values():
        for attr in ("name", "path", "column"):
            if getattr(other, attr) == getattr(metric, attr):
                raise ValueError(f"a metric with {attr} {getattr(metric, attr)!r} is already "
                                 f"registered ({other.name})")
    _REGISTRY[metric.name] = metric
    return metric


def unregister(name: str) -> Metric:
    """Remove a registered metric (by name); returns it."""
    try:
        return _REGISTRY.pop(name)
    except KeyError:
        raise KeyError(f"no metric named {name!r}; registered: {list(_REGISTRY)}") from None


def get_metric(name: str) -> Metric:
    """The registered metric ``name`` (``KeyError`` listing the registered names)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"no metric named {name!r}; registered: {list(_REGISTRY)}") from None


def by_column(column: str) -> Metric | None:
    """The registered metric whose :attr:`Metric.column` is ``column``, or None."""
    return next((m for m in _REGISTRY.values() if m.column == column), None)


def metrics() -> tuple[Metric, ...]:
    """Every registered metric, in registration order."""
    return tuple(_REGISTRY.values())


def view(name: str) -> tuple[Metric, ...]:
    """The metrics shown in view ``name`` (:data:`VIEWS`), in their order there."""
    if name not in VIEWS:
        raise ValueError(f"view must be one of {list(VIEWS)}, got {name!r}")
    order = {m.name: i for i, m in enumerate(_REGISTRY.values())}
    shown = [m for m in _REGISTRY.values() if name in m.views]
    return tuple(sorted(shown, key=lambda m: (m.views[name], order[m.name])))


for _m in BUILTIN:
    register(_m)
del _m
