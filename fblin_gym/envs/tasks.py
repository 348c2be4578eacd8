"""Task signals ``v`` for an episode: odd random-phase multisine, sine, or user array.

Pure wiring of :mod:`fblin_gym.signals`; every random draw uses the generator passed in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .._validate import as_float, as_int
from ..signals import MultisineLines, multisine, odd_lines, sine

__all__ = ["MAX_TASK_GAIN", "MAX_TASK_SAMPLES", "TASK_OPTION_KEYS", "TaskDefaults",
           "check_band", "check_task_options", "make_task", "task_kind"]


@dataclass(frozen=True)
class TaskDefaults:
    """Default task of an environment (outer-loop rate quantities).

    Attributes
    ----------
    fs_outer : float
        Outer-loop rate [Hz] at which ``v`` is defined and held.
    n_points : int
        Outer samples per multisine period.
    rms : float
        Multisine RMS in input units.
    f_max : float or None
        Highest excited frequency [Hz] (None → outer Nyquist).
    n_f : int
        Odd-line group size (one rejected per group).
    n_periods : int
        Periods per episode.
    lines_seed : int
        Seed of the line selection, shared by all realisations so that they excite
        the same lines (the phases come from the environment's own generator).
    sine_amplitude, sine_frequency : float
        The sine test: amplitude [input unit] and frequency [Hz].
    """

    fs_outer: float
    n_points: int
    rms: float
    f_max: float | None = None
    n_f: int = 4
    n_periods: int = 1
    lines_seed: int = 0
    sine_amplitude: float = 0.5
    sine_frequency: float = 2.0

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "fs_outer", as_float("fs_outer", self.fs_outer, gt=0))
        set_(self, "n_points", as_int("n_points", self.n_points, ge=4, le=MAX_TASK_SAMPLES))
        set_(self, "rms", as_float("rms", self.rms, gt=0))
        if self.f_max is not None:
            set_(self, "f_max", as_float("f_max", self.f_max, gt=0))
        set_(self, "n_f", as_int("n_f", self.n_f, ge=2))
        set_(self, "n_periods", as_int("n_periods", self.n_periods, ge=1))
        if self.n_points * self.n_periods > MAX_TASK_SAMPLES:
            raise ValueError(f"n_points × n_periods must be <= {MAX_TASK_SAMPLES} outer samples, "
                             f"got {self.n_points} × {self.n_periods}")
        check_band(self.n_points, self.fs_outer, 0.0, self.f_max, "")
        set_(self, "lines_seed", as_int("lines_seed", self.lines_seed, ge=0))
        set_(self, "sine_amplitude", as_float("sine_amplitude", self.sine_amplitude, gt=0))
        set_(self, "sine_frequency", as_float("sine_frequency", self.sine_frequency, gt=0,
                                              lt=self.fs_outer / 2))

    def replace(self, **changes) -> TaskDefaults:
        """Copy with fields replaced (validated)."""
        import dataclasses

        return dataclasses.replace(self, **changes)


MAX_TASK_SAMPLES = 100_000_000
"""Longest task accepted, in outer samples (≈ 11 days at 100 Hz; bounds the memory use)."""

MAX_TASK_GAIN = 1e3
"""A task value (or multisine RMS, sine amplitude) may be at most this times the action
bound: a larger outer input cannot be followed by any agent, and its target would overflow."""

TASK_OPTION_KEYS = ("task", "rms", "n_periods", "n_points", "f_max", "f_min", "n_f",
                    "lines_seed", "amplitude", "frequency", "n_samples", "x0", "plant_params")
"""Every ``reset`` option (``x0`` and ``plant_params`` apply to every task; ``plant_params``
only to perturbed tasks, checked by the environment)."""

_OPTIONS_BY_TASK = {
    "multisine": {"rms", "n_periods", "n_points", "f_max", "f_min", "n_f", "lines_seed"},
    "sine": {"amplitude", "frequency", "n_samples"},
    "array": set(),
}


def check_band(n_points: int, fs: float, f_min: float, f_max: float | None,
               where: str = "options") -> None:
    """Raise ``ValueError`` unless the band ``(f_min, f_max]`` holds an odd multisine line.

    The same rule as :func:`fblin_gym.signals.odd_lines` (bins ``1 … ceil(N/2) − 1``, band
    edges compared on bin indices with a relative tolerance of 1e-9), computed without
    building the line sets, so a task that could not be generated is refused before any
    state changes.  ``where`` prefixes the option names in the message (``"options"`` for
    ``reset`` options, ``""`` for the environment's defaults).
    """
    name = (lambda k: f"{where}[{k!r}]") if where else (lambda k: k)
    hi = fs / 2 if f_max is None else f_max
    if not f_min < hi:
        raise ValueError(f"{name('f_min')} must be below {name('f_max')} (the band (f_min, "
                         f"f_max] of the multisine), got f_min={f_min:g}, f_max={hi:g} Hz")
    q_lo, q_hi = f_min * n_points / fs, hi * n_points / fs
    tol = 1e-9 * max(1.0, q_hi)
    q0 = math.floor(q_lo + tol) + 1  # the lowest bin above f_min …
    q0 += 1 - q0 % 2  # … that is odd
    if q0 > min(q_hi + tol, (n_points + 1) // 2 - 1):
        raise ValueError(f"{name('f_min')}, {name('f_max')}: the band ({f_min:g}, {hi:g}] Hz "
                         f"holds no odd line of a multisine of {n_points} points at "
                         f"{fs:g} Hz (lines every {fs / n_points:g} Hz, below Nyquist)")


def _check_options(options) -> dict:
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise TypeError(f"reset options must be a dict (keys {list(TASK_OPTION_KEYS)}), got "
                        f"{type(options).__name__}")
    opts = dict(options)
    unknown = set(opts) - set(TASK_OPTION_KEYS)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(map(str, unknown))}; "
                         f"accepted: {list(TASK_OPTION_KEYS)}")
    return opts


def task_kind(options) -> str:
    """``"multisine"``, ``"sine"`` or ``"array"``: which task ``options`` select."""
    kind = _check_options(options).get("task", "multisine")
    if isinstance(kind, str):
        if kind not in ("multisine", "sine"):
            raise ValueError(f"options['task'] must be 'multisine', 'sine' or an array, got "
                             f"{kind!r}")
        return kind
    return "array"


def check_task_options(defaults: TaskDefaults, options, u_max: float) -> dict:
    """Validate ``reset`` options before any state changes (see :func:`make_task`).

    Returns the options as a dict.  Raises ``TypeError``/``ValueError`` naming the option.
    """
    opts = _check_options(options)
    kind = task_kind(opts)
    common = {"task", "x0", "plant_params"}
    extra = set(opts) - _OPTIONS_BY_TASK[kind] - common
    if extra:
        raise ValueError(f"reset option(s) {sorted(extra)} do not apply to a {kind} task "
                         f"(accepted for it: {sorted(_OPTIONS_BY_TASK[kind] | common)})")
    v_max = MAX_TASK_GAIN * u_max
    if kind == "multisine":
        n_points = as_int("options['n_points']", opts.get("n_points", defaults.n_points),
                          ge=4, le=MAX_TASK_SAMPLES)
        n_periods = as_int("options['n_periods']", opts.get("n_periods", defaults.n_periods),
                           ge=1)
        if n_points * n_periods > MAX_TASK_SAMPLES:
            raise ValueError(f"options n_points × n_periods must be <= {MAX_TASK_SAMPLES}, "
                             f"got {n_points} × {n_periods}")
        as_float("options['rms']", opts.get("rms", defaults.rms), gt=0, le=v_max)
        f_max = opts.get("f_max", defaults.f_max)
        if f_max is not None:
            f_max = as_float("options['f_max']", f_max, gt=0)
        f_min = as_float("options['f_min']", opts.get("f_min", 0.0), ge=0)
        check_band(n_points, defaults.fs_outer, f_min, f_max)
        as_int("options['n_f']", opts.get("n_f", defaults.n_f), ge=2)
        as_int("options['lines_seed']", opts.get("lines_seed", defaults.lines_seed), ge=0)
    elif kind == "sine":
        as_float("options['amplitude']", opts.get("amplitude", defaults.sine_amplitude),
                 gt=0, le=v_max)
        as_float("options['frequency']", opts.get("frequency", defaults.sine_frequency),
                 gt=0, lt=defaults.fs_outer / 2)
        as_int("options['n_samples']",
               opts.get("n_samples", defaults.n_points * defaults.n_periods), ge=1,
               le=MAX_TASK_SAMPLES)
    else:
        try:
            arr = np.asarray(opts["task"])
        except ValueError:  # ragged nested sequences
            raise ValueError("options['task'] array must be rectangular: shape (K,) or "
                             "(n_envs, K), every row of the same length K") from None
        if arr.dtype.kind not in "iuf":
            raise TypeError(f"options['task'] array must be real numbers, got dtype "
                            f"{arr.dtype}")
        if arr.ndim not in (1, 2) or arr.shape[-1] < 1 or arr.shape[-1] > MAX_TASK_SAMPLES:
            raise ValueError(f"options['task'] array must have shape (K,) or (n_envs, K) "
                             f"with 1 <= K <= {MAX_TASK_SAMPLES}, got {arr.shape}")
        arr = arr.astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError("options['task'] must be finite")
        if arr.size and np.max(np.abs(arr)) > v_max:
            raise ValueError(f"options['task'] values must satisfy |v| <= {v_max:g} "
                             f"({MAX_TASK_GAIN:g} × the action bound), got max "
                             f"{np.max(np.abs(arr)):g}")
    return opts


def make_task(defaults: TaskDefaults, options: dict | None, rng: np.random.Generator,
              row: int = 0) -> tuple[np.ndarray, MultisineLines | None, dict]:
    """Build the outer-rate task signal of one episode.

    Parameters
    ----------
    defaults : TaskDefaults
    options : dict or None
        ``reset`` options; see :data:`TASK_OPTION_KEYS`.  ``task`` is ``"multisine"``
        (default), ``"sine"``, or an array of outer samples of shape (K,) — or
        (n_envs, K) in a vector environment, of which row ``row`` is used.  Options that
        do not apply to the selected task are rejected (:func:`check_task_options`, which
        the environments call before any state changes).
    rng : numpy.random.Generator
        The environment's generator (phases).
    row : int
        Sub-environment index for a per-environment array task.

    Returns
    -------
    v : ndarray, shape (K,)
        Outer-rate samples.
    lines : MultisineLines or None
        Line sets (at the outer rate) for a multisine task.
    info : dict
        Description of the task (kind and parameters).
    """
    opts = dict(options or {})
    kind = task_kind(opts)
    if kind == "multisine":
        n_points = int(opts.get("n_points", defaults.n_points))
        n_periods = int(opts.get("n_periods", defaults.n_periods))
        f_max = opts.get("f_max", defaults.f_max)
        f_max = None if f_max is None else float(f_max)
        lines = odd_lines(n_points, defaults.fs_outer,
                          np.random.default_rng(int(opts.get("lines_seed",
                                                              defaults.lines_seed))),
                          f_max=f_max, f_min=float(opts.get("f_min", 0.0)),
                          n_f=int(opts.get("n_f", defaults.n_f)))
        rms = float(opts.get("rms", defaults.rms))
        period = multisine(lines, rms, rng)
        v = np.tile(period, n_periods)
        return v, lines, {"kind": "multisine", "rms": rms, "n_points": n_points,
                          "n_periods": n_periods, "f_max": f_max}
    if kind == "sine":
        amp = float(opts.get("amplitude", defaults.sine_amplitude))
        freq = float(opts.get("frequency", defaults.sine_frequency))
        n = int(opts.get("n_samples", defaults.n_points * defaults.n_periods))
        v = sine(amp, freq, defaults.fs_outer, n)
        return v, None, {"kind": "sine", "amplitude": amp, "frequency": freq,
                         "n_samples": n}
    arr = np.asarray(opts["task"], dtype=np.float64)
    if arr.ndim == 2:
        if not 0 <= row < arr.shape[0]:
            raise ValueError(f"options['task'] has {arr.shape[0]} rows, need row {row}")
        arr = arr[row]
    return arr.copy(), None, {"kind": "array", "n_samples": int(arr.size)}
