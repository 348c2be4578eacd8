"""The task spec: every fact about an environment id in one frozen object.

A :class:`TaskSpec` holds the plant (a :class:`~fblin_gym.systems.plant.Plant`; or the family
and parameters it is built from, with the plant derived), the rates, the noise,
the bounds, the default task, the evaluation protocols with their bands, the identification
protocol, the reference baseline's tuning, the default model file and the tags that put the
id in the benchmark suite.  It is registered with Gymnasium as the ``spec`` keyword of one
generic entry point (:mod:`fblin_gym.envs.registration`), so ``gym.make(id)``,
``gym.make_vec(id)``, :func:`fblin_gym.env_spec` and every command of the package read the
same object, and an id registered by a user (:func:`fblin_gym.register_env`) works
everywhere.  Nothing in the package branches on an id string: what differs between tasks is
a field here.

``gym.make(id, **overrides)`` builds the environment from ``spec.with_overrides(**overrides)``
(:meth:`TaskSpec.with_overrides`): plant parameters of the spec's family (Duffing: ``m, c,
k, kq, kc, D``; beam: ``f1, zeta1, r1, f2, zeta2, r2, kc, delay, fs_sensor``), the spec's
own fields (``dt, np_max, noise_std, u_max, y_max, y_scale, n_sub, plant``) and the default
task's fields (``n_points, rms, n_periods, …``).  The environment's :attr:`task_spec` is the
overridden spec and records what was overridden in :attr:`TaskSpec.overrides`; agents are
built from it, so an override reaches the agent as well as the plant.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from .._validate import as_bool, as_float, as_int
from ..systems import zoh
from ..systems.basis import Basis, as_basis
from ..systems.family import PlantFamily
from ..systems.plant import Plant, check_plant, same_plant
from . import layout
from .tasks import MAX_TASK_GAIN, TaskDefaults

__all__ = ["MAX_EPISODE_SAMPLES", "MAX_MAGNITUDE", "MAX_SUBSTEPS", "MIN_MAGNITUDE",
           "BaselineTuning", "IdentProtocol", "Perturbation", "Protocol", "RobustnessProtocol",
           "TaskSpec", "check_memory", "memory_bytes", "plant_description"]

MIN_MAGNITUDE = 1e-12
MAX_MAGNITUDE = 1e12
"""Range of the action bound ``u_max``, the safe range ``y_max`` and the reward scale
``y_scale`` (in the plant's units): wide enough for any physical unit, narrow enough that
rewards, penalties and targets cannot overflow."""

MAX_SUBSTEPS = 10_000
"""Most RK4 substeps per agent sample (``n_sub``, or the number the stiffness rule needs)."""


MAX_EPISODE_SAMPLES = 100_000_000
"""Longest evaluation episode of a protocol, in agent samples (multisine or sine test)."""

ROLLOUT_BYTES_PER_SAMPLE = 8 * 16
"""Memory a recorded rollout takes per agent sample and sub-environment (the info block,
reward, agent records and their copies, float64)."""


def memory_bytes() -> int | None:
    """Physical memory of the machine [bytes] (None where the platform does not say)."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def check_memory(what: str, nbytes: float, hint: str) -> None:
    """Refuse ``what`` before allocating if it needs more than half the physical memory.

    Raises
    ------
    MemoryError
        No: a ``ValueError`` naming ``what``, the estimate, the memory and ``hint``.
    """
    mem = memory_bytes()
    if mem is not None and nbytes > mem / 2:
        raise ValueError(f"{what} would need about {nbytes / 2**30:.3g} GiB, more than half of "
                         f"this machine's {mem / 2**30:.3g} GiB of memory; {hint}")


def _band(name: str, band) -> tuple[float, float]:
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair (f_lo, f_hi) in Hz, got {band!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
        raise ValueError(f"{name} must satisfy 0 <= f_lo < f_hi, got {band!r}")
    return lo, hi


@dataclass(frozen=True)
class Protocol:
    """A distortion-analysis protocol.

    Attributes
    ----------
    name : str
        ``"thesis"`` (the thesis' sizes) or ``"quick"`` (reduced, for tests and sweeps).
    n_realisations, n_periods, n_transient : int
        R, P and the leading periods dropped as transient.
    band : tuple of float
        Scoring band (f_lo, f_hi] [Hz].
    seed : int
        Sub-environment ``j`` is reset with ``seed + j`` (agent and open loop alike).
    extended_band : tuple of float or None
        A second band reported beside the scoring band.
    resonance_band : tuple of float or None
        A band around the (stiffened) first resonance, reported as ``resonance``.
    n_points : int or None
        Outer samples per period (None: the environment default).
    rms : float or None
        Multisine RMS (None: the environment default).
    sine_seconds, sine_transient_seconds : float
        Duration of the sine test and the leading part excluded from its error.
    """

    name: str
    n_realisations: int
    n_periods: int
    band: tuple[float, float]
    n_transient: int = 1
    seed: int = 0
    extended_band: tuple[float, float] | None = None
    resonance_band: tuple[float, float] | None = None
    n_points: int | None = None
    rms: float | None = None
    # The Duffing target's rigid mode has 2.24 % damping (time constant ≈ 2 s): the first
    # 5 s of the sine test are a transient, measured to add ≈ 4 % to the steady-state error.
    sine_seconds: float = 10.0
    sine_transient_seconds: float = 5.0

    def __post_init__(self):
        object.__setattr__(self, "n_realisations",
                           as_int("n_realisations", self.n_realisations, ge=1))
        object.__setattr__(self, "n_periods", as_int("n_periods", self.n_periods, ge=1))
        object.__setattr__(self, "n_transient", as_int("n_transient", self.n_transient, ge=0))
        object.__setattr__(self, "seed", as_int("seed", self.seed, ge=0))
        object.__setattr__(self, "band", _band("band", self.band))
        for name in ("extended_band", "resonance_band"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _band(name, getattr(self, name)))
        if self.n_points is not None:
            object.__setattr__(self, "n_points", as_int("n_points", self.n_points, ge=8))
        if self.rms is not None:
            object.__setattr__(self, "rms", as_float("rms", self.rms, gt=0))
        object.__setattr__(self, "sine_seconds",
                           as_float("sine_seconds", self.sine_seconds, gt=0))
        object.__setattr__(self, "sine_transient_seconds",
                           as_float("sine_transient_seconds", self.sine_transient_seconds,
                                    ge=0, lt=self.sine_seconds))
        if self.n_periods - self.n_transient < 2:
            raise ValueError("need n_periods - n_transient >= 2 for a noise estimate, got "
                             f"n_periods={self.n_periods}, n_transient={self.n_transient}")

    def replace(self, **changes) -> Protocol:
        """Copy with fields replaced (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready description."""
        d = dataclasses.asdict(self)
        for k in ("band", "extended_band", "resonance_band"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d

    def reset_options(self) -> dict:
        """``reset`` options of the multisine task."""
        opts = {"task": "multisine", "n_periods": self.n_periods}
        if self.n_points is not None:
            opts["n_points"] = self.n_points
        if self.rms is not None:
            opts["rms"] = self.rms
        return opts


@dataclass(frozen=True)
class IdentProtocol:
    """Identification experiment and model structure.

    Attributes
    ----------
    n_realisations, n_periods, n_points : int
        R realisations (the last one is kept for validation) of P periods of N samples at
        the agent rate.
    rms : float
        RMS of the full random-phase multisine [input unit].
    f_max : float or None
        Highest excited frequency [Hz] (None: the agent-rate Nyquist frequency).
    order : int or None
        Model order (None: the plant's order).
    basis : Basis or None
        Model basis (None: derived from the plant, :meth:`TaskSpec.ident_protocol`).
    n_transient : int or None
        Leading periods dropped (None: chosen from the data).
    seed : int
        Seed of the multisine phases and of the environments' noise.
    name : str
    max_nfev : int
        Residual evaluations allowed to the nonlinear Levenberg–Marquardt fit.
    """

    n_realisations: int
    n_periods: int
    n_points: int
    rms: float
    f_max: float | None = None
    order: int | None = None
    basis: Basis | None = None
    n_transient: int | None = 1
    seed: int = 0
    name: str = "thesis"
    max_nfev: int = 200

    def __post_init__(self):
        object.__setattr__(self, "n_realisations",
                           as_int("n_realisations", self.n_realisations, ge=3))
        object.__setattr__(self, "n_periods", as_int("n_periods", self.n_periods, ge=2))
        object.__setattr__(self, "n_points", as_int("n_points", self.n_points, ge=16))
        object.__setattr__(self, "rms", as_float("rms", self.rms, gt=0))
        if self.f_max is not None:
            object.__setattr__(self, "f_max", as_float("f_max", self.f_max, gt=0))
        if self.order is not None:
            object.__setattr__(self, "order", as_int("order", self.order, ge=1, le=64))
        if self.basis is not None:
            object.__setattr__(self, "basis", as_basis(self.basis))
        if self.n_transient is not None:
            object.__setattr__(self, "n_transient",
                               as_int("n_transient", self.n_transient, ge=0,
                                      lt=self.n_periods - 1))
        object.__setattr__(self, "seed", as_int("seed", self.seed, ge=0))
        object.__setattr__(self, "max_nfev", as_int("max_nfev", self.max_nfev, ge=1))

    def replace(self, **changes) -> IdentProtocol:
        """Copy with fields replaced (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-ready description."""
        d = dataclasses.asdict(self)
        d["basis"] = None if self.basis is None else list(self.basis.labels)
        return d


@dataclass(frozen=True)
class BaselineTuning:
    """Tuning of the reference MPC + UKF baseline for a task (thesis Tables 3.2, 4.1).

    Attributes
    ----------
    Q : float
        MPC tracking weight (Ω = Q I).
    R_delta : float
        MPC input-increment weight (Ψ = R_Δ I).
    q_ratio : float
        UKF process noise ``Q_UKF = q_ratio · R_UKF · I`` in the model's (balanced) basis.
    observer_noise : float or None
        Measurement-noise standard deviation the UKF assumes [m] (None: the environment's
        ``noise_std``, so a ``noise_std`` override reaches the observer).
    """

    Q: float
    R_delta: float
    q_ratio: float
    observer_noise: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "Q", as_float("Q", self.Q, gt=0))
        object.__setattr__(self, "R_delta", as_float("R_delta", self.R_delta, gt=0))
        object.__setattr__(self, "q_ratio", as_float("q_ratio", self.q_ratio, gt=0))
        if self.observer_noise is not None:
            object.__setattr__(self, "observer_noise",
                               as_float("observer_noise", self.observer_noise, gt=0))


@dataclass(frozen=True)
class Perturbation:
    """A seeded distribution of a family's plant parameters around their nominal values.

    Every episode of a perturbed task draws each listed parameter as ``nominal × f`` with
    ``f`` uniform in ``ranges[name]`` (in the order of the sorted names, from the
    environment's own generator), so ``reset(seed=s)`` always gives the same plant.

    Attributes
    ----------
    ranges : Mapping of str to (float, float)
        Factor range per family parameter, e.g. ``{"kc": (0.8, 1.2)}``.
    """

    ranges: Mapping

    def __post_init__(self):
        out = {}
        for k, r in dict(self.ranges).items():
            try:
                lo, hi = (float(x) for x in r)
            except (TypeError, ValueError):
                raise TypeError(f"perturbation range of {k!r} must be (low, high) factors, "
                                f"got {r!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"perturbation range of {k!r} must satisfy 0 <= low <= high, "
                                 f"got {r!r}")
            out[str(k)] = (lo, hi)
        if not out:
            raise ValueError("a perturbation needs at least one parameter range")
        object.__setattr__(self, "ranges", MappingProxyType(dict(sorted(out.items()))))

    def draw(self, nominal: Mapping, rng: np.random.Generator) -> dict:
        """One draw: ``{name: nominal[name] × U(low, high)}`` for every listed parameter."""
        return {k: float(nominal[k]) * float(rng.uniform(lo, hi))
                for k, (lo, hi) in self.ranges.items()}

    def corners(self, nominal: Mapping) -> list[dict]:
        """Every corner of the box of ranges (for substep rules and worst cases)."""
        import itertools

        names = list(self.ranges)
        return [{k: float(nominal[k]) * self.ranges[k][c] for k, c in zip(names, combo,
                                                                          strict=True)}
                for combo in itertools.product((0, 1), repeat=len(names))]

    def to_dict(self) -> dict:
        """JSON-ready ranges."""
        return {k: list(v) for k, v in self.ranges.items()}


@dataclass(frozen=True)
class RobustnessProtocol:
    """A fixed, seeded set of perturbed plants, each scored with a distortion protocol.

    Attributes
    ----------
    base : str
        The distortion protocol every plant is scored with (``"thesis"``, ``"quick"``).
    n_random : int
        Plants drawn from the task's :class:`Perturbation` with ``seed``.
    seed : int
        Seed of the draws (independent of the protocol's phase seeds).
    corners : tuple of Mapping
        Extra plants given as factors on nominal parameters, e.g. ``({"kc": 0.8},
        {"kc": 1.2})``.
    """

    base: str = "thesis"
    n_random: int = 8
    seed: int = 2024
    corners: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "n_random", as_int("n_random", self.n_random, ge=0))
        object.__setattr__(self, "seed", as_int("seed", self.seed, ge=0))
        object.__setattr__(self, "corners", tuple(MappingProxyType(dict(c))
                                                  for c in self.corners))
        if self.n_random + len(self.corners) < 1:
            raise ValueError("a robustness protocol needs at least one plant")

    def replace(self, **changes) -> RobustnessProtocol:
        """Copy with fields replaced."""
        return dataclasses.replace(self, **changes)

    def plants(self, nominal: Mapping, perturbation: Perturbation) -> list[tuple[str, dict]]:
        """``(name, parameters)`` of every plant of the set, in order."""
        rng = np.random.default_rng(self.seed)
        out = [(f"draw-{i}", perturbation.draw(nominal, rng)) for i in range(self.n_random)]
        for c in self.corners:
            name = "corner-" + "-".join(f"{k}{v:g}" for k, v in sorted(c.items()))
            out.append((name, {k: float(nominal[k]) * float(v) for k, v in c.items()}))
        return out

    def to_dict(self) -> dict:
        """JSON-ready description."""
        return {"base": self.base, "n_random": self.n_random, "seed": self.seed,
                "corners": [dict(c) for c in self.corners]}


def plant_description(plant) -> dict:
    """JSON-ready description of a plant (for records and leaderboards)."""
    return check_plant(plant).describe()


_SPEC_FIELDS = ("dt", "np_max", "noise_std", "u_max", "y_max", "y_scale", "n_sub", "plant")
_TASK_FIELDS = tuple(f.name for f in dataclasses.fields(TaskDefaults))


def _frozen(m) -> MappingProxyType:
    return MappingProxyType(dict(m or {}))


TRACKS = ("thesis", "robustness", "frontier")
"""Suite tracks of a task (:attr:`TaskSpec.track`; the suite page groups tasks by track)."""


@dataclass(frozen=True, eq=False)
class TaskSpec:
    """Static description of an environment id (the single source of truth).

    Attributes
    ----------
    plant : Plant or None
        The plant (:class:`~fblin_gym.systems.plant.Plant`: a ``LureSystem``, a ``BeamPlant``
        or a user type); its type selects the compiled kernel registered for it
        (``envs/_kernels.py``).  None: built from ``family`` and ``plant_params``.  Given
        with a family, it must be the plant the family builds from ``plant_params``.
    dt : float
        Agent (inner) sample time [s].
    np_max : int
        Agent samples per outer sample (maximum prediction horizon).
    noise_std : float
        Standard deviation of the white Gaussian output noise [m] (0: noiseless).
    ideal : bool
        Whether the observation includes the true plant state.
    u_max : float
        Action bound (plant input clipped to ``[-u_max, u_max]``).
    y_max : float
        Safe range: the episode terminates if ``|y| > y_max`` or the state is not finite.
    y_scale : float
        Reward scale [m]: reward = -((y - y_ref)/y_scale)².
    task : TaskDefaults
        Default task.
    n_sub : int
        RK4 substeps per agent sample (0: use :func:`~fblin_gym.systems.rk4_substeps`).
    env_id : str
        The registered id (``"fblin_gym/Duffing-v0"``).
    family : PlantFamily or None
        The family the plant was built from; its parameters are ``gym.make`` keywords.
    plant_params : Mapping
        The family parameters of ``plant``, completed with the family's defaults (empty
        without a family).
    protocols : Mapping of str to Protocol
        Evaluation protocols, at least ``"thesis"`` and ``"quick"``.
    ident : Mapping of str to IdentProtocol
        Identification protocols ``"thesis"`` and ``"quick"``.
    tuning : BaselineTuning or None
        Reference MPC + UKF tuning.
    default_model : str or None
        Model file of the reference baseline: a path relative to the ``fblin_gym`` package
        (``"data/models/duffing_pnlss.json"``) or an absolute path.
    tags : frozenset of str
        ``"benchmark"`` (the leaderboard suite), ``"realistic"``/``"ideal"``, the family…
    overrides : Mapping
        What ``gym.make`` keywords changed relative to the registered spec (JSON values).
    perturbation : Perturbation or None
        A perturbed task draws its plant's parameters from this distribution at every
        reset (one plant per sub-environment); the spec's plant is the nominal one, which
        is all an agent is told.
    robustness : RobustnessProtocol or None
        The fixed evaluation set of perturbed plants (``fblin-gym evaluate --robustness``).
    reference : Mapping
        Published figures this task is compared with (identification errors, the name of a
        thesis model in :mod:`fblin_gym.ident.thesis_models` to re-score on the same data).
    description : str
        One line for listings.
    track : str
        The suite track the task belongs to (:data:`TRACKS`): ``"thesis"`` (the thesis'
        tasks), ``"robustness"`` (perturbed plants) or ``"frontier"`` (tasks beyond the
        thesis, e.g. plants outside the PNLSS model class).
    """

    plant: Plant | None
    dt: float
    np_max: int
    noise_std: float
    ideal: bool
    u_max: float
    y_max: float
    y_scale: float
    task: TaskDefaults
    n_sub: int = 0
    env_id: str = ""
    family: PlantFamily | None = None
    plant_params: Mapping = field(default_factory=dict)
    protocols: Mapping = field(default_factory=dict)
    ident: Mapping = field(default_factory=dict)
    tuning: BaselineTuning | None = None
    default_model: str | None = None
    tags: frozenset = frozenset()
    overrides: Mapping = field(default_factory=dict)
    perturbation: Perturbation | None = None
    robustness: RobustnessProtocol | None = None
    reference: Mapping = field(default_factory=dict)
    description: str = ""
    track: str = "thesis"

    def __post_init__(self):
        if self.track not in TRACKS:
            raise ValueError(f"track must be one of {list(TRACKS)}, got {self.track!r}")
        self._resolve_plant()
        self._check_numbers()
        if not isinstance(self.task, TaskDefaults):
            raise TypeError(f"task must be a TaskDefaults, got {type(self.task).__name__}")
        v_max = MAX_TASK_GAIN * self.u_max
        for name in ("rms", "sine_amplitude"):
            if getattr(self.task, name) > v_max:
                raise ValueError(f"{name} must be <= {v_max:g} ({MAX_TASK_GAIN:g} × the action "
                                 f"bound u_max = {self.u_max:g}), got "
                                 f"{getattr(self.task, name):g}")
        for name in ("plant_params", "protocols", "ident", "overrides", "reference"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        for name, cls, what in (("protocols", Protocol, "a Protocol"),
                                ("ident", IdentProtocol, "an IdentProtocol")):
            for k, p in getattr(self, name).items():
                if not isinstance(p, cls):
                    raise TypeError(f"{name}[{k!r}] must be {what}")
        object.__setattr__(self, "tags", frozenset(self.tags))
        self._check_perturbation()
        self.substeps()  # a plant too stiff for dt is refused here, not at the first step
        self._check_rates()

    def _check_rates(self) -> None:
        """The task's outer rate is the agent rate over ``np_max``.

        The environment holds each outer sample for ``np_max`` agent samples of ``dt``, and
        the analysis reads the task's lines at ``1 / dt``: a task defined at another rate
        would be scored at frequencies it does not have (refused here, before any run).
        """
        fs = 1.0 / (self.np_max * self.dt)
        if not math.isclose(self.task.fs_outer, fs, rel_tol=1e-9):
            raise ValueError(f"the task's outer rate fs_outer = {self.task.fs_outer:g} Hz must "
                             f"be 1 / (np_max × dt) = {fs:g} Hz (np_max = {self.np_max} agent "
                             f"samples of dt = {self.dt:g} s per outer sample); change dt, "
                             "np_max and fs_outer together")

    def _resolve_plant(self) -> None:
        """Derive the plant from the family (or check that both agree)."""
        fam = self.family
        if fam is None:
            if self.plant is None:
                raise ValueError("a task spec needs a plant or a family (with plant_params), "
                                 "got neither")
            if self.plant_params:
                raise ValueError(f"plant_params {dict(self.plant_params)} need a family; got "
                                 "family=None (pass the family, or plant_params={})")
            check_plant(self.plant)
            return
        if not isinstance(fam, PlantFamily):
            raise TypeError(f"family must be a PlantFamily, got {type(fam).__name__}")
        params = {**fam.params, **dict(self.plant_params or {})}
        built = fam.make(**params)
        object.__setattr__(self, "plant_params", params)
        if self.plant is None:
            object.__setattr__(self, "plant", built)
        elif not same_plant(check_plant(self.plant), built):
            raise ValueError(f"plant and family/plant_params disagree: plant is "
                             f"{type(self.plant).__name__} {self.plant.name!r}, but family "
                             f"{fam.name!r} with plant_params {params} builds another plant; "
                             "give one of them (plant=None derives the plant from the "
                             "family, family=None and plant_params={} keep the plant alone)")

    def _check_numbers(self) -> None:
        object.__setattr__(self, "dt", as_float("dt", self.dt, gt=0))
        object.__setattr__(self, "np_max", as_int("np_max", self.np_max, ge=1, le=10_000))
        object.__setattr__(self, "noise_std", as_float("noise_std", self.noise_std, ge=0))
        object.__setattr__(self, "ideal", as_bool("ideal", self.ideal))
        # bounded magnitudes: the reward -((y - y_ref)/y_scale)², the unsafe penalty and the
        # target driven by tasks up to MAX_TASK_GAIN·u_max all stay finite in float64
        for name in ("u_max", "y_max", "y_scale"):
            object.__setattr__(self, name, as_float(name, getattr(self, name),
                                                    ge=MIN_MAGNITUDE, le=MAX_MAGNITUDE))
        if self.noise_std > self.y_max:
            raise ValueError(f"noise_std must be <= y_max = {self.y_max:g} (noise larger than "
                             f"the safe range), got {self.noise_std:g}")
        object.__setattr__(self, "n_sub", as_int("n_sub", self.n_sub, ge=0, le=MAX_SUBSTEPS))

    def _check_perturbation(self) -> None:
        if self.perturbation is None:
            return
        if not isinstance(self.perturbation, Perturbation):
            raise TypeError("perturbation must be a Perturbation")
        if self.family is None:
            raise ValueError("a perturbed task needs a plant family (its parameters are "
                             "what is perturbed)")
        bad = sorted(set(self.perturbation.ranges) - set(self.family.params))
        if bad:
            raise ValueError(f"perturbed parameter(s) {bad} are not parameters of the "
                             f"{self.family.name} family: {sorted(self.family.params)}")

    # immutable: copies are the object itself (gym.make deep-copies its kwargs)
    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    # mappingproxy fields cannot be pickled: rebuild from plain dicts (environments pickle)
    def __reduce__(self):
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in ("plant_params", "protocols", "ident", "overrides", "reference"):
            kw[name] = dict(kw[name])
        return (_rebuild_spec, (kw,))

    # -- derived facts ------------------------------------------------------------------
    @property
    def name(self) -> str:
        """Short name: the id without its namespace (``Duffing-v0``)."""
        return self.env_id.split("/")[-1] if self.env_id else ""

    @property
    def obs_dim(self) -> int:
        """Length of the observation vector."""
        return layout.obs_dim(self.np_max, self.plant.order, self.ideal)

    @property
    def observation_layout(self) -> dict[str, slice]:
        """Slot names → slices of the observation vector (:mod:`fblin_gym.envs.layout`)."""
        return layout.observation_layout(self.np_max, self.plant.order, self.ideal)

    @property
    def input_unit(self) -> str:
        """Unit of the plant input (N, V)."""
        return self.plant.input_unit

    def target(self, params: Mapping | None = None) -> tuple[np.ndarray, np.ndarray,
                                                               np.ndarray]:
        """Target linear dynamics ``(Ad, Bd, C)`` at the agent rate (no D).

        ``params``: family parameters of the plant actually run (a perturbed task's draw,
        :meth:`plant_for`); its own linear part is the target: the ZOH of ``(A, B)``, or the
        plant's own ``discrete_target(dt)`` if it has one (a linear part that is not a
        continuous state space, such as one with an input delay).
        """
        plant = self.plant_for(params)
        own = getattr(plant, "discrete_target", None)
        if own is not None:
            Ad, Bd, Cr = own(self.dt)
            return np.asarray(Ad), np.asarray(Bd), np.asarray(Cr)
        Ad, Bd = zoh(plant.A, plant.B, self.dt)
        return Ad, Bd, np.array(plant.C)

    def substeps(self) -> int:
        """RK4 substeps used per agent sample (continuous plants).

        A perturbed task uses the largest number any corner of its parameter box needs.
        """
        if self.n_sub > 0 and self.plant.integrated:
            return self.n_sub
        n = self.plant.substeps(self.dt, MAX_SUBSTEPS)  # 0: stepped exactly
        if n and self.perturbation is not None:
            for c in self.perturbation.corners(self.plant_params):
                n = max(n, self.family.make(**{**self.plant_params, **c})
                        .substeps(self.dt, MAX_SUBSTEPS))
        return n

    def plant_for(self, params: Mapping | None):
        """The plant with some family parameters set (absolute values; the rest nominal)."""
        if not params:
            return self.plant
        if self.family is None:
            raise ValueError(f"{self.env_id or 'this task'} has no plant family")
        return self.family.make(**{**self.plant_params, **dict(params)})

    def protocol(self, name: str = "thesis", **changes) -> Protocol:
        """Evaluation protocol ``name`` of this task, with fields changed."""
        if name not in self.protocols:
            raise ValueError(f"protocol must be one of {sorted(self.protocols)} for "
                             f"{self.env_id or 'this task'}, got {name!r}")
        p = self.protocols[name]
        p = p.replace(**changes) if changes else p
        self._check_size(name, p)
        return p

    def _check_size(self, name: str, p: Protocol) -> None:
        """Refuse a protocol whose episodes are too long or too big for this machine."""
        n = p.n_points or self.task.n_points
        samples = max(n * p.n_periods * self.np_max, math.ceil(p.sine_seconds / self.dt))
        if samples > MAX_EPISODE_SAMPLES:
            raise ValueError(f"the {name!r} protocol needs episodes of {samples:.3g} agent "
                             f"samples (n_points = {n}, n_periods = {p.n_periods}, np_max = "
                             f"{self.np_max}, a {p.sine_seconds:g} s sine test at dt = "
                             f"{self.dt:g} s); at most {MAX_EPISODE_SAMPLES:g} are allowed: "
                             "use a longer dt or fewer points")
        check_memory(f"the {name!r} protocol ({p.n_realisations} episodes of {samples} agent "
                     "samples)", p.n_realisations * samples * ROLLOUT_BYTES_PER_SAMPLE,
                     "use a longer dt, fewer points or fewer realisations")

    def model_basis(self) -> Basis:
        """Model basis derived from the plant (the continuous nonlinearity's terms)."""
        bas = self.plant.continuous_lure().basis
        if bas.has_user:
            raise ValueError(f"the plant of {self.env_id or 'this task'} has a user basis "
                             f"term; choose the model basis explicitly (identify --basis, "
                             f"e.g. 'y^3, y^5' or 'y|y|')")
        return bas

    def ident_protocol(self, quick: bool = False, **changes) -> IdentProtocol:
        """Identification protocol with the order and basis filled in from the plant."""
        key = "quick" if quick else "thesis"
        if key not in self.ident:
            raise ValueError(f"{self.env_id or 'this task'} has no {key!r} identification "
                             "protocol")
        p = self.ident[key].replace(**changes) if changes else self.ident[key]
        if p.order is None:
            p = p.replace(order=self.plant.order)
        if p.basis is None:
            p = p.replace(basis=self.model_basis())
        return p

    def plant_kind(self) -> str:
        """What kind of plant the task has: its family's name, else the plant's type and name."""
        if self.family is not None:
            return self.family.name
        return f"{type(self.plant).__name__} {self.plant.name!r}"

    def check_model(self, model) -> None:
        """Refuse a PNLSS model an agent cannot use on this task (``ValueError``).

        * its sample time must be the agent rate ``dt``;
        * the task its meta names (``env_id``, ``data.env_id``; a thesis model's
          ``system``) must have a plant of this task's kind (:meth:`plant_kind`);
        * its input must reach its output through the state
          (:meth:`~fblin_gym.ident.PNLSSModel.input_reaches_output`), the peak gain of that
          path must be within ``1e-6 … 1e6`` times the task's scale ``y_max / u_max`` and the
          feedthrough ``|D|`` at most ``1e6`` times it: an input that cannot reach the
          output, or a gain no plant of the task has, makes every model-based law
          meaningless.
        """
        if abs(model.dt - self.dt) > 1e-12 * self.dt:
            raise ValueError(f"model sample time {model.dt} s does not match the agent rate "
                             f"of {self.env_id} ({self.dt} s)")
        if not model.input_reaches_output():
            raise ValueError("the model's input never reaches its output through the linear "
                             "part (C A^k B = 0 for every k < order)")
        meta = model.meta if isinstance(model.meta, Mapping) else {}
        data = meta.get("data") if isinstance(meta.get("data"), Mapping) else {}
        kind = self.plant_kind()
        for named in dict.fromkeys((meta.get("env_id"), data.get("env_id"))):
            if not isinstance(named, str) or named == self.env_id:
                continue
            from .registration import env_spec, registered_ids

            if named in registered_ids() and env_spec(named).plant_kind() != kind:
                raise ValueError(f"the model was identified on {named} (a "
                                 f"{env_spec(named).plant_kind()} plant), not on a {kind} plant "
                                 f"like {self.env_id or 'this task'}'s; identify one on this "
                                 f"task (fblin-gym identify {self.env_id or 'ENV_ID'})")
        system = meta.get("system")
        if isinstance(system, str) and self.family is not None and system != kind:
            raise ValueError(f"the model describes a {system} plant, not the {kind} plant of "
                             f"{self.env_id or 'this task'}")
        scale = self.y_max / self.u_max
        nyq = 0.5 / self.dt
        freqs = np.concatenate([[0.0], np.geomspace(nyq * 1e-5, nyq * 0.999, 400)])
        with np.errstate(all="ignore"):
            gain = float(np.max(np.abs(model.frf(freqs) - model.D)))  # through the state
        lo, hi = 1e-6 * scale, 1e6 * scale
        unit = f"{self.plant.output_unit}/{self.input_unit}"
        where = self.env_id or "this task"
        if not (math.isfinite(gain) and lo <= gain <= hi):
            raise ValueError(f"the model's dynamics have a peak gain of {gain:.3g} {unit}; a "
                             f"model of {where} needs one in [{lo:.3g}, {hi:.3g}] (1e-6 … 1e6 × "
                             "y_max/u_max): its input hardly reaches its output, or its gains "
                             "are absurd")
        if abs(model.D) > hi:
            raise ValueError(f"the model's feedthrough D = {model.D:.3g} {unit} exceeds "
                             f"{hi:.3g} (1e6 × y_max/u_max of {where})")

    def default_model_path(self) -> Path | None:
        """Absolute path of the default model file (None if the task has none)."""
        if self.default_model is None:
            return None
        p = Path(self.default_model)
        if p.is_absolute():
            return p
        from importlib.resources import files

        return Path(str(files("fblin_gym").joinpath(self.default_model)))

    def overrides_json(self) -> dict:
        """:attr:`overrides` with plant objects described (JSON-ready)."""
        out = {}
        for k, v in self.overrides.items():
            out[k] = plant_description(v) if k == "plant" else v
        return out

    # -- overrides ------------------------------------------------------------------------
    def accepted_overrides(self) -> list[str]:
        """Every keyword :meth:`with_overrides` accepts."""
        fam = list(self.family.params) if self.family is not None else []
        return sorted(set(_SPEC_FIELDS) | set(_TASK_FIELDS) | set(fam))

    def with_overrides(self, **kwargs) -> TaskSpec:
        """The spec with ``gym.make`` keywords applied (validated; see the module docstring).

        Raises
        ------
        TypeError
            An unknown keyword (the message lists the accepted ones) or a wrong type.
        ValueError
            A value out of range.
        """
        if not kwargs:
            return self
        fam_keys = set(self.family.params) if self.family is not None else set()
        bad = set(kwargs) - set(_SPEC_FIELDS) - set(_TASK_FIELDS) - fam_keys
        if bad:
            hint = ""
            if self.family is None and bad & {"m", "c", "k", "kq", "kc", "D"}:
                hint = " (this task's plant has no parameter family: pass plant=...)"
            raise TypeError(f"unknown environment argument(s) {sorted(bad)} for "
                            f"{self.env_id or 'this task'}{hint}; accepted: "
                            f"{self.accepted_overrides()}")
        plant_kw = {k: v for k, v in kwargs.items() if k in fam_keys}
        if plant_kw and "plant" in kwargs:
            raise TypeError(f"pass either plant=... or plant parameters {sorted(plant_kw)}, "
                            "not both")
        changes: dict = {}
        plant_params = dict(self.plant_params)
        family = self.family
        if plant_kw:  # built here: the plant parameters are validated first
            plant_params.update(plant_kw)
            changes["plant"] = self.family.make(**plant_params)
        if "plant" in kwargs:
            changes["plant"] = check_plant(kwargs["plant"])
            family, plant_params = None, {}
        task_kw = {k: v for k, v in kwargs.items() if k in _TASK_FIELDS}
        if task_kw:
            changes["task"] = self.task.replace(**task_kw)
        for k in _SPEC_FIELDS:
            if k in kwargs and k != "plant":
                changes[k] = kwargs[k]
        overrides = dict(self.overrides)
        for k, v in kwargs.items():
            overrides[k] = v if k == "plant" else _json_value(k, v)
        return dataclasses.replace(self, family=family, plant_params=plant_params,
                                   overrides=overrides, **changes)

    def replace(self, **changes) -> TaskSpec:
        """Copy with spec fields replaced (no override bookkeeping; see with_overrides)."""
        return dataclasses.replace(self, **changes)


def _rebuild_spec(kw: dict) -> TaskSpec:
    return TaskSpec(**kw)


def _json_value(name, v):
    if isinstance(v, bool | int | float | str) or v is None:
        return v
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"{name} must be a number, got {v!r} ({type(v).__name__})")
