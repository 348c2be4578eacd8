"""Task signals ``v`` for an episode: odd random-phase multisine, sine, or user array.

Pure wiring of :mod:`fblin_gym.signals`; every random draw uses the generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..signals import MultisineLines, multisine, odd_lines, sine

__all__ = ["TASK_OPTION_KEYS", "TaskDefaults", "make_task"]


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
        The sine test of SPEC.md section 2.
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


TASK_OPTION_KEYS = ("task", "rms", "n_periods", "n_points", "f_max", "f_min", "n_f",
                    "lines_seed", "amplitude", "frequency", "n_samples", "x0")


def make_task(defaults: TaskDefaults, options: dict | None, rng: np.random.Generator,
              row: int = 0) -> tuple[np.ndarray, MultisineLines | None, dict]:
    """Build the outer-rate task signal of one episode.

    Parameters
    ----------
    defaults : TaskDefaults
    options : dict or None
        ``reset`` options; see :data:`TASK_OPTION_KEYS`.  ``task`` is ``"multisine"``
        (default), ``"sine"``, or an array of outer samples of shape (K,) — or
        (n_envs, K) in a vector environment, of which row ``row`` is used.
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
    unknown = set(opts) - set(TASK_OPTION_KEYS)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; "
                         f"accepted: {list(TASK_OPTION_KEYS)}")
    kind = opts.get("task", "multisine")
    if isinstance(kind, str):
        if kind == "multisine":
            n_points = int(opts.get("n_points", defaults.n_points))
            n_periods = int(opts.get("n_periods", defaults.n_periods))
            if n_periods < 1:
                raise ValueError(f"n_periods must be >= 1, got {n_periods}")
            f_max = opts.get("f_max", defaults.f_max)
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
            if n < 1:
                raise ValueError(f"n_samples must be >= 1, got {n}")
            v = sine(amp, freq, defaults.fs_outer, n)
            return v, None, {"kind": "sine", "amplitude": amp, "frequency": freq,
                             "n_samples": n}
        raise ValueError(f"options['task'] must be 'multisine', 'sine' or an array, got {kind!r}")
    arr = np.asarray(kind, dtype=np.float64)
    if arr.ndim == 2:
        if not 0 <= row < arr.shape[0]:
            raise ValueError(f"options['task'] has {arr.shape[0]} rows, need row {row}")
        arr = arr[row]
    if arr.ndim != 1 or arr.size < 1:
        raise ValueError(f"options['task'] array must have shape (K,) or (n_envs, K), "
                         f"got {np.shape(kind)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("options['task'] must be finite")
    return arr.copy(), None, {"kind": "array", "n_samples": int(arr.size)}
