"""Gymnasium shells shared by every fblin_gym environment.

The physics is in :mod:`fblin_gym.systems`; this module holds the per-episode
state arrays of a batch of environments (:class:`BatchSim`) and wraps them as a
single :class:`gymnasium.Env` (:class:`LureEnv`, a batch of one) and as a native
:class:`gymnasium.vector.VectorEnv` (:class:`LureVectorEnv`).  Both run the same
compiled kernel, so sub-environment ``j`` of a vector environment reset with
``seed=s`` is bitwise identical to a single environment reset with ``seed=s+j``.

Timing
------
The agent acts at the inner rate ``1/dt``; the outer input ``v(k)`` is held for
``np_max`` agent samples.  At agent sample ``t = k·np_max + i`` the observation holds
the measured output ``y_meas(t)`` (sampled just before the new input), and the
agent's action ``u(t)`` is held over ``[t, t+1)``.  The reward of that step compares
the true output ``y(t+1)`` with the target ``y_ref(t+1)``, the response of the
plant's underlying linear part (without ``D``), ZOH-discretised at ``dt``, to ``v``
(thesis eq. (1.6)).

Observation layout (flat float64 Box; ``env.unwrapped.observation_layout``)
----------------------------------------------------------------------------
The slots are numbered in :mod:`fblin_gym.envs.layout`.

=====  =====================  ===============================================
slot   name                   meaning
=====  =====================  ===============================================
0      ``y_meas``             measured output y(t) + noise [m]
1      ``u_prev``             plant input applied over the previous sample
2      ``v``                  current outer-loop input v(k)
3      ``i``                  sub-sample index i = t mod np_max (0 … np_max-1)
4…     ``y_ref_preview``      np_max slots: y_ref(i+1 … np_max | k) — the
                              np_max-i remaining reference points of the current
                              outer period — then padded with the last of them
…      ``x_true`` (Ideal)     true plant state (n slots)
=====  =====================  ===============================================
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from .._jit import bound_call
from . import _kernels as K
from .layout import IT_K, IT_NCLIP, IT_NOISE, IT_T, N_IT, N_ST, ST_Y_MEAS
from .render import RENDER_FPS, RENDER_MODES, check_render_mode
from .spec import MAX_SUBSTEPS, TaskSpec, check_memory
from .tasks import check_task_options, make_task, task_kind

__all__ = ["INFO_KEYS", "BatchSim", "LureEnv", "LureVectorEnv"]

INFO_KEYS = ("y_true", "y_meas", "y_ref", "v", "u", "clipped")
_NOISE_CHUNK = 4096

AUTO_PROBE_STEPS = 5
"""Timed steps per kernel in one probe of the automatic thread choice (``parallel=None``)."""
AUTO_REPROBE_STEPS = 2000
"""Steps between two probes of the automatic thread choice."""
AUTO_MARGIN = 1.1
"""The split is kept only if its median step is this many times faster than the serial one."""


def prefer_parallel(serial_seconds: float, parallel_seconds: float) -> bool:
    """The automatic thread choice: whether the probe's row-parallel step time wins.

    True if ``parallel_seconds * AUTO_MARGIN < serial_seconds`` (median step times of one
    probe): the split must pay clearly, so that the choice does not flip on noise.
    """
    return parallel_seconds * AUTO_MARGIN < serial_seconds


class BatchSim:
    """State arrays of ``n`` independent episodes and the compiled step.

    Not a Gymnasium object; :class:`LureEnv` and :class:`LureVectorEnv` wrap it.

    ``parallel``: step the rows split over numba's threads (bitwise the same results).
    True/False force it on (where the plant kind has a parallel kernel) or off.  ``None``
    chooses by measurement: from :data:`~fblin_gym.envs._kernels.PARALLEL_MIN_ROWS` rows,
    when the plant kind has a parallel kernel and numba has more than one thread
    (``auto_threads``), the steps are timed in probes of :data:`AUTO_PROBE_STEPS` steps with
    each kernel (alternately) every :data:`AUTO_REPROBE_STEPS` steps, and the split is used
    until the next probe only if its median step time wins (:func:`prefer_parallel`).  The
    two kernels give bitwise the same results, so switching between them at any step changes
    no result; it only follows the cores that are free (a busy machine makes the split slower
    than serial).  ``parallel`` tells which kernel steps now; ``auto_log`` holds the last
    probes ``(serial s, parallel s, split chosen)``.
    """

    def __init__(self, spec: TaskSpec, n: int, parallel: bool | None = None):
        self.spec = spec
        self.n = int(n)
        self.parallel_request = parallel
        p = spec.plant
        per_row = 8 * (_NOISE_CHUNK + spec.obs_dim + spec.np_max + 4 * p.order + N_ST + N_IT
                       + K.N_INFO + 16)
        check_memory(f"the state of {self.n} sub-environments", self.n * per_row,
                     "use fewer sub-environments (num_envs)")
        self._set_kernel()
        self.XS = np.zeros((p.order, n))  # structure-of-arrays plant states
        self.XR = np.zeros((n, p.order))
        self.ST = np.zeros((n, N_ST))
        self.IT = np.zeros((N_IT, n), dtype=np.int64)  # rows IT_*: one counter per row contiguous
        self.V = np.zeros((1, n))  # time-major (K_max, n)
        self.YR = np.zeros((n, spec.np_max))
        self.NB = np.zeros((_NOISE_CHUNK, n))  # time-major
        self.OBS = np.zeros((n, spec.obs_dim))
        self.REW = np.zeros(n)
        self.TERM = np.zeros(n, dtype=np.bool_)
        self.TRUNC = np.zeros(n, dtype=np.bool_)
        self.INFO = np.zeros((K.N_INFO, n))
        self.active = np.ones(n, dtype=np.bool_)
        self._refill = False
        self.any_done = False  # whether the last step ended an episode in some row
        # kernel work arrays: clipped inputs, saved states, finiteness flags
        self._work = (np.zeros(n), np.zeros((p.order, n)), np.ones(n, dtype=np.bool_))
        self._U = np.zeros(n)  # the kernel's input buffer
        self._handed_out = False  # whether OBS, REW, TERM, TRUNC, INFO went to a caller
        self._build_args()
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.lines = [None] * n
        self.task_info: list[dict] = [{}] * n
        self.plant_params: list[dict | None] = [None] * n

    def _set_kernel(self) -> None:
        """Kernel, plant and target arguments: fixed plant, or a plant per row (perturbed)."""
        spec = self.spec
        if spec.perturbation is not None:
            self.rows, self._kernel, self._noise_per_step = K.row_kernel_for(spec, self.n)
            self._plant_args = self.rows.plant_args
            self._ref = self.rows.ref_args
            self.generic_kernel = None
            self.row_kernel = self._kernel
            self.parallel = self.auto_threads = False
            return
        self.rows = None
        self.row_kernel = None
        (self._kernel, self._plant_args, self._noise_per_step,
         self.generic_kernel) = K.kernel_for(spec)
        self._use_parallel_kernel()
        self._cp = np.ascontiguousarray(spec.plant.C)
        Ad, Bd, Cr = spec.target()
        self._ref = (np.ascontiguousarray(Ad), np.ascontiguousarray(Bd),
                     np.ascontiguousarray(Cr))

    # The compiled kernel, its bound overload and the argument bundles are rebuilt from the
    # spec after unpickling.
    def __getstate__(self):
        d = self.__dict__.copy()
        for k in ("_kernel", "_plant_args", "_args", "_step", "consts", "state", "io",
                  "generic_kernel", "row_kernel", "_kernels", "_steps"):
            d.pop(k, None)
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)
        if self.rows is not None:  # keep the drawn plants, rebuild the kernel
            _, self._kernel, self._noise_per_step = K.row_kernel_for(self.spec, 0)
            self._plant_args = self.rows.plant_args
            self._ref = self.rows.ref_args
            self.generic_kernel = None
            self.row_kernel = self._kernel
            self.parallel = self.auto_threads = False
        else:
            (self._kernel, self._plant_args, self._noise_per_step,
             self.generic_kernel) = K.kernel_for(self.spec)
            self._use_parallel_kernel()
            self.row_kernel = None
        self._build_args()

    def _use_parallel_kernel(self) -> None:
        """Step with the plant's row-parallel kernel if ``parallel`` asks for it (see class)."""
        import numba

        want = getattr(self, "parallel_request", None)
        auto = want is None
        if auto:
            want = self.n >= K.PARALLEL_MIN_ROWS and numba.config.NUMBA_NUM_THREADS > 1
        kernel = K.parallel_kernel_for(self.spec) if want else None
        self.auto_threads = auto and kernel is not None
        self._kernels = (self._kernel, kernel)  # serial, row-parallel (or None)
        if self.auto_threads:  # serial until the first probe (at the first step) says
            self.parallel = getattr(self, "parallel", False) is True
            self.auto_log = getattr(self, "auto_log", [])
            self._probe_k, self._probe_t, self._until_probe = 0, ([], []), 0
        else:
            self.parallel = kernel is not None
        if self.parallel:
            self._kernel = kernel

    def _build_args(self) -> None:
        """The kernel's argument bundles, built once (rebuilt when ``V`` is reallocated).

        Building them per step (attribute look-ups, tuple packing) cost ≈ 2 µs of a step.
        The step calls the overload bound to these bundles' types (:func:`bound_call`):
        numba's dispatcher types named tuples slowly.
        """
        s = self.spec
        self.consts = K.EnvConsts(*self._ref, s.np_max, s.u_max, s.y_max, s.y_scale,
                                  s.noise_std, s.ideal)
        self.state = K.EnvState(self.XS, self.XR, self.ST, self.IT, self.V, self.YR, self.NB)
        self.io = K.StepIO(self._U, self.active, self.OBS, self.REW, self.TERM, self.TRUNC,
                           self.INFO, *self._work)
        self._args = K.EnvArgs(self._plant_args, self.consts, self.state, self.io)
        self._step = bound_call(self._kernel, *self._args)
        if self.auto_threads:  # both kernels bound, the current one in _step
            self._steps = tuple(bound_call(k, *self._args) for k in self._kernels)

    def hand_out(self) -> tuple[np.ndarray, ...]:
        """``(OBS, REW, TERM, TRUNC, INFO)`` of the last step, given to the caller to keep.

        No copy is made: the next step (or reset) writes its results into new arrays, so the
        arrays returned here are never written again.  The vector env returns a step's
        results this way.  At 10⁴ envs a copy of the 1.7 MB they hold cost about 100 µs of
        a 500 µs threaded step, on one core (measured in ``benchmarks/env_throughput.py``).
        """
        self._handed_out = True
        return self.OBS, self.REW, self.TERM, self.TRUNC, self.INFO

    def _own_outputs(self, fresh: bool) -> tuple | None:
        """New output arrays in place of handed-out ones (see :meth:`hand_out`).

        ``fresh``: uninitialised arrays, for a step kernel that writes every row (all rows
        active: a step kernel writes all of ``OBS``, ``REW``, ``TERM``, ``TRUNC`` and
        ``INFO`` of every active row); otherwise copies, so that rows nobody writes keep
        their values.  Returns the handed-out arrays (None if there were none).
        """
        if not self._handed_out:
            return None
        old = (self.OBS, self.REW, self.TERM, self.TRUNC, self.INFO)
        new = np.empty_like if fresh else np.copy
        self._set_outputs(*map(new, old))
        self._handed_out = False
        return old

    def _set_outputs(self, OBS, REW, TERM, TRUNC, INFO) -> None:
        self.OBS, self.REW, self.TERM, self.TRUNC, self.INFO = OBS, REW, TERM, TRUNC, INFO
        # positional construction: NamedTuple._replace costs ≈ 2 µs a call
        self.io = K.StepIO(self._U, self.active, OBS, REW, TERM, TRUNC, INFO, *self._work)
        self._args = K.EnvArgs(self._plant_args, self.consts, self.state, self.io)

    # -- episodes -----------------------------------------------------------------
    def reset_rows(self, rows, options: dict | None):
        """Start new episodes in ``rows`` drawing from ``self.rngs[row]``."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return
        self._own_outputs(fresh=False)
        tasks = []
        fixed = None if options is None else options.get("plant_params")
        for r in rows:
            if self.rows is not None:  # a perturbed task: this row's plant first
                params = (dict(fixed) if fixed is not None else
                          self.spec.perturbation.draw(self.spec.plant_params, self.rngs[r]))
                self.rows.set_row(int(r), self.spec.plant_for(params))
                self.plant_params[r] = {**self.spec.plant_params, **params}
            v, lines, info = make_task(self.spec.task, options, self.rngs[r], row=int(r))
            tasks.append(v)
            self.lines[r] = lines
            self.task_info[r] = info
        kmax = max(max(len(v) for v in tasks), self.V.shape[0])
        if kmax > self.V.shape[0]:
            V = np.zeros((kmax, self.n))
            V[: self.V.shape[0]] = self.V
            self.V = V
            self._build_args()
        x0 = None if options is None else options.get("x0")
        for r, v in zip(rows, tasks, strict=True):
            self.V[: len(v), r] = v
            self.V[len(v):, r] = 0.0
            self.IT[IT_K, r] = len(v)
            self.XS[:, r] = 0.0 if x0 is None else self.check_x0(x0)
            self.NB[:, r] = self.rngs[r].standard_normal(_NOISE_CHUNK)
        if self.rows is not None:
            K.reset_rows_per_row(rows, self.state, self.consts, self.rows.out_vector)
        else:
            K.reset_rows(rows, self.state, self.consts, self._cp)
        K.write_obs(self.state, self.consts, self.OBS)

    def check_task_memory(self, options: dict) -> None:
        """Refuse tasks whose signals for every row would not fit in memory (before making them).

        ``options`` are validated reset options (:func:`~fblin_gym.envs.tasks.check_task_options`).
        """
        t = self.spec.task
        kind = task_kind(options)
        if kind == "multisine":
            k = int(options.get("n_points", t.n_points)) * int(options.get("n_periods",
                                                                           t.n_periods))
        elif kind == "sine":
            k = int(options.get("n_samples", t.n_points * t.n_periods))
        else:
            k = int(np.shape(options["task"])[-1])
        check_memory(f"the tasks of {self.n} sub-environments ({k} outer samples each)",
                     3 * 8 * k * self.n, "use shorter tasks or fewer sub-environments")

    def check_x0(self, x0) -> np.ndarray:
        """``options['x0']`` as a finite float64 array of the plant's order (or an error).

        The initial output ``C x0`` must lie in the safe range ``|y| <= y_max``: an episode
        cannot start outside it.
        """
        a = np.asarray(x0)
        n = self.spec.plant.order
        if a.dtype.kind not in "iuf" or a.shape != (n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"options['x0'] must be a finite real array of shape ({n},), got "
                             f"{x0!r}")
        a = a.astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            y0 = float(np.dot(np.asarray(self.spec.plant.C, dtype=np.float64), a))
        if not (np.isfinite(y0) and abs(y0) <= self.spec.y_max):
            raise ValueError(f"options['x0'] gives the initial output y = C x0 = {y0:g}, outside "
                             f"the safe range |y| <= y_max = {self.spec.y_max:g}")
        return a

    @property
    def kernel_args(self) -> K.EnvArgs:
        """The step kernel's argument bundles (shared arrays: the kernel updates them)."""
        return self._args

    def prepare_step(self) -> None:
        """Refill the noise buffers if the last step said so (before a compiled loop)."""
        if self._refill:
            self._refill_noise()
            self._refill = False

    def after_steps(self, code_done: bool) -> None:
        """Bookkeeping after a compiled loop ran some steps (``code_done``: an episode ended)."""
        self._refill = bool(np.any(self.IT[IT_NOISE] > _NOISE_CHUNK - self._noise_per_step))
        self.any_done = code_done

    @property
    def input_buffer(self) -> np.ndarray:
        """The array the step kernel reads its inputs from (``kernel_args`` holds it)."""
        return self._U

    def _refill_noise(self):
        need = np.flatnonzero(self.IT[IT_NOISE] > _NOISE_CHUNK - self._noise_per_step)
        for r in need:
            self.NB[:, r] = self.rngs[r].standard_normal(_NOISE_CHUNK)
            self.IT[IT_NOISE, r] = 0
        self._refill = False

    def step(self, U: np.ndarray) -> None:
        """Advance all active rows by one agent sample with inputs ``U`` (shape (n,)).

        Raises
        ------
        ValueError
            If an input is not finite (nothing is changed then).
        """
        if self._refill:
            # the refill draws from the rows' generators: reject a bad input first, so a
            # rejected step leaves the random streams (and everything else) as they were
            if not np.all(np.isfinite(U)):
                s = self.spec
                raise ValueError(f"action must be finite (plant input in [-{s.u_max}, "
                                 f"{s.u_max}]; larger values are clipped), got {U!r}")
            self._refill_noise()
            self._refill = False
        # One compiled call for the whole batch (split over threads for large batches:
        # ``self.parallel``; at 1000 rows the thread hand-off cost more than the work).
        handed = self._own_outputs(fresh=bool(self.active.all())) if self._handed_out else None
        flags = U.flags if type(U) is np.ndarray else None
        if (handed is not None and flags is not None and U.dtype == np.float64
                and U.shape == self._U.shape and flags.c_contiguous and flags.aligned
                and flags.writeable):  # the numba type of the input buffer
            # The bundles were rebuilt for this step's new outputs anyway: the kernel reads
            # the caller's inputs in place (it never writes them, and they cannot be one of
            # the new outputs) instead of a copy into the input buffer (≈ 3 µs at 10⁴ rows).
            # ``kernel_args`` keeps the input buffer for the compiled loops.
            args = K.EnvArgs(self._plant_args, self.consts, self.state,
                             K.StepIO(U, *self.io[1:]))
        else:
            np.copyto(self._U, U)
            args = self._args
        code = self._auto_step(args) if self.auto_threads else self._step(*args)
        if code < 0:
            if handed is not None:  # nothing changed: the handed-out arrays are current
                self._set_outputs(*handed)
                self._handed_out = True
            s = self.spec
            raise ValueError(f"action must be finite (plant input in [-{s.u_max}, {s.u_max}]; "
                             f"larger values are clipped), got {U!r}")
        self._refill = bool(code & K.CODE_REFILL)
        self.any_done = bool(code & K.CODE_DONE)

    def _auto_step(self, args) -> int:
        """One step under the automatic thread choice (see the class): timed in a probe."""
        if self._until_probe > 0:
            self._until_probe -= 1
            return self._step(*args)
        k = self._probe_k
        par = k % 2  # alternately serial, parallel: both see the same machine load
        t0 = time.perf_counter()
        code = self._steps[par](*args)
        self._probe_t[par].append(time.perf_counter() - t0)
        self._probe_k = k + 1
        if self._probe_k == 2 * AUTO_PROBE_STEPS:
            ts, tp = (float(np.median(t)) for t in self._probe_t)
            self.parallel = prefer_parallel(ts, tp)
            self._kernel = self._kernels[int(self.parallel)]
            self._step = self._steps[int(self.parallel)]
            self.auto_log = [*self.auto_log[-15:], (ts, tp, self.parallel)]
            self._probe_k, self._probe_t = 0, ([], [])
            self._until_probe = AUTO_REPROBE_STEPS
        return code

    def info_row(self, r: int) -> dict[str, Any]:
        """Per-step info of row ``r`` as a dict of Python scalars."""
        row = self.INFO[:, r].tolist()
        return {"y_true": row[0], "y_meas": row[1], "y_ref": row[2], "v": row[3],
                "u": row[4], "clipped": bool(row[5]), "n_clipped": int(self.IT[IT_NCLIP, r]),
                "unsafe": bool(self.TERM[r]), "t": int(self.IT[IT_T, r])}


def _validate_action(action, shape: tuple[int, ...], u_max: float) -> np.ndarray:
    """The action as a float64 array of exactly ``shape`` (or ``(n,)`` for ``(n, 1)``).

    Raises ``ValueError`` for a wrong shape or non-finite entries and ``TypeError`` for
    complex, boolean or non-numeric input; nothing is reshaped but ``(n,)`` ↔ ``(n, 1)``.
    """
    a = np.asarray(action)
    if a.dtype.kind not in "iuf":
        raise TypeError(f"action must be real numbers (plant input, bound ±{u_max:g}), got "
                        f"dtype {a.dtype}")
    a = a.astype(np.float64, copy=False)
    if a.shape != shape:
        if len(shape) == 2 and shape[1] == 1 and a.shape == shape[:1]:
            a = a.reshape(shape)
        else:
            alt = f" or {shape[:1]}" if len(shape) == 2 else ""
            raise ValueError(f"action must have shape {shape}{alt} (plant input, bound "
                             f"±{u_max:g}), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite (plant input in [-{u_max:g}, {u_max:g}], "
                         f"larger values are clipped), got {action!r}")
    return a


def _check_spec(spec) -> TaskSpec:
    if not isinstance(spec, TaskSpec):
        raise TypeError(f"spec must be a fblin_gym TaskSpec (register the id with "
                        f"fblin_gym.register_env), got {type(spec).__name__}")
    return spec


def _check_plant_option(spec: TaskSpec, options: dict) -> None:
    """``options['plant_params']``: perturbed tasks only; family parameters; a valid plant."""
    params = options.get("plant_params")
    if params is None:
        return
    if spec.perturbation is None:
        raise ValueError(f"options['plant_params'] applies only to perturbed tasks; "
                         f"{spec.env_id or 'this task'} has a fixed plant (use gym.make "
                         "keywords to change it)")
    if not isinstance(params, dict):
        raise TypeError(f"options['plant_params'] must be a dict of plant parameters, got "
                        f"{type(params).__name__}")
    bad = sorted(set(params) - set(spec.family.params))
    if bad:
        raise ValueError(f"options['plant_params'] has unknown parameter(s) {bad}; accepted: "
                         f"{sorted(spec.family.params)}")
    plant = spec.plant_for(params)  # validates the values (clear errors naming the parameter)
    if plant.integrated and spec.n_sub == 0:
        # the task integrates every row with the substeps its perturbation box needs: a plant
        # outside the box that needs more would be integrated inaccurately, without a word
        need, have = plant.substeps(spec.dt, MAX_SUBSTEPS), spec.substeps()
        if need > have:
            raise ValueError(f"options['plant_params'] {dict(params)} give a plant that needs "
                             f"{need} RK4 substeps per sample; {spec.env_id or 'this task'} "
                             f"integrates with {have} (enough for its perturbation box)")


def _plant_info(sim, rows) -> dict:
    if sim.rows is None:
        return {}
    names = sorted(sim.spec.family.params)
    return {k: np.array([sim.plant_params[r][k] for r in rows]) for k in names}


def _check_seed(seed):
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or int(seed) < 0:
        raise TypeError(f"seed must be None or an integer >= 0, got {seed!r}")
    return int(seed)


class LureEnv(gym.Env):
    """Single environment of any fblin_gym task: a batch of one :class:`BatchSim` row.

    Parameters
    ----------
    spec : TaskSpec
        The task (registered ids pass it through Gymnasium's ``kwargs``).
    render_mode : {None, "rgb_array", "human"}
        ``"rgb_array"``: :meth:`render` returns the current frame (the mechanism, its
        target as a ghost, strips of ``y`` against ``y_ref`` and of the input against its
        bound; :mod:`fblin_gym.envs.render`); ``"human"``: the frames are shown in a window
        (pygame) while the environment steps.  None (default): nothing is recorded or drawn.
    **overrides
        ``gym.make`` keywords (:meth:`TaskSpec.with_overrides`): plant parameters, rates,
        noise, bounds, task defaults.

    Attributes
    ----------
    task_spec : TaskSpec
        The spec with the overrides applied: the facts an agent must be built from.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": RENDER_FPS}

    def __init__(self, spec: TaskSpec, render_mode: str | None = None, **overrides):
        self.render_mode = check_render_mode(render_mode)
        self.task_spec = _check_spec(spec).with_overrides(**overrides)
        s = self.task_spec
        self._sim = BatchSim(s, 1)
        self._renderer = _make_renderer(s, 1, self.render_mode)
        self._window = None
        self.observation_space = spaces.Box(-np.inf, np.inf, (s.obs_dim,), np.float64)
        self.action_space = spaces.Box(-s.u_max, s.u_max, (1,), np.float64)
        self.observation_layout = s.observation_layout
        self._needs_reset = True
        self._closed = False

    def close(self):
        """End the environment: ``reset`` and ``step`` raise afterwards; close any window."""
        self._closed = True
        self._needs_reset = True
        if getattr(self, "_window", None) is not None:
            self._window.close()
            self._window = None
        super().close()

    @property
    def task_lines(self):
        """Line sets (outer rate) of the current multisine task, or None."""
        return self._sim.lines[0]

    @property
    def task_signal(self) -> np.ndarray:
        """Outer-rate samples of the current task."""
        return self._sim.V[: self._sim.IT[IT_K, 0], 0].copy()

    @property
    def state(self) -> np.ndarray:
        """True plant state (copy)."""
        return self._sim.XS[:, 0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options`` selects the task (see :mod:`fblin_gym.envs.tasks`)."""
        if self._closed:
            raise RuntimeError("the environment is closed (make a new one)")
        seed = _check_seed(seed)
        options = check_task_options(self.task_spec.task, options, self.task_spec.u_max)
        kind = options.get("task")
        if kind is not None and not isinstance(kind, str) and np.ndim(kind) == 2 \
                and np.shape(kind)[0] != 1:
            raise ValueError(f"options['task'] has {np.shape(kind)[0]} rows; a single "
                             "environment takes one task, of shape (K,) or (1, K)")
        _check_plant_option(self.task_spec, options)
        if options.get("x0") is not None:
            self._sim.check_x0(options["x0"])
        self._sim.check_task_memory(options)
        super().reset(seed=seed)
        self._sim.rngs[0] = self.np_random
        self._sim.reset_rows(np.zeros(1, dtype=np.int64), options)
        self._needs_reset = False
        if self._renderer is not None:
            self._renderer.reset_rows([0], _outputs(self._sim, 1))
            if self.render_mode == "human":
                self.render()
        info = {"task": self._sim.task_info[0], "y_meas": self._sim.ST[0, ST_Y_MEAS]}
        if self._sim.rows is not None:
            info["plant_params"] = dict(self._sim.plant_params[0])
        return self._sim.OBS[0].copy(), info

    def step(self, action):
        """Apply the plant input ``action`` (shape (1,)) for one agent sample."""
        if self._needs_reset:
            if self._closed:
                raise RuntimeError("the environment is closed (make a new one)")
            raise RuntimeError("call reset() before step() (no episode is running)")
        if type(action) is np.ndarray and action.shape == (1,) and action.dtype == np.float64:
            u = action  # finiteness is checked by the kernel
        else:
            u = _validate_action(action, (1,), self.task_spec.u_max)
        sim = self._sim
        sim.step(u)
        if self._renderer is not None:
            self._render_step()
        term = bool(sim.TERM[0])
        trunc = bool(sim.TRUNC[0])
        if term or trunc:
            self._needs_reset = True
        return sim.OBS[0].copy(), float(sim.REW[0]), term, trunc, sim.info_row(0)

    def _render_step(self) -> None:
        r = self._renderer
        INFO = self._sim.INFO
        r.record(INFO[K.I_YTRUE], INFO[K.I_YREF], INFO[K.I_U])
        if self.render_mode == "human" and r.steps % r.frame_every == 0:
            self.render()

    def render(self):
        """The current frame (``rgb_array``: an (H, W, 3) uint8 array; ``human``: shown, None).

        Without a render mode, Gymnasium's warning and None.
        """
        if self.render_mode is None:
            gym.logger.warn(f"render() was called without a render mode; make the "
                            f"environment with render_mode in {list(RENDER_MODES)}")
            return None
        frame = self._renderer.frame(0)
        if self.render_mode == "rgb_array":
            return frame
        if self._window is None:
            from .render import HumanWindow

            self._window = HumanWindow(self.task_spec.env_id or "fblin_gym")
        self._window.show(frame)
        return None



def _make_renderer(spec, m: int, render_mode):
    """A :class:`~fblin_gym.envs.render.Renderer` of ``m`` rows, or None without a mode."""
    if render_mode is None:
        return None
    from .render import Renderer

    return Renderer(spec, m)


def _outputs(sim, m: int) -> np.ndarray:
    """The true outputs ``C x`` of the first ``m`` rows (at a reset: no input applied yet)."""
    C = np.asarray(sim.spec.plant.C, dtype=np.float64)
    return C @ sim.XS[:, :m]


class LureVectorEnv(gym.vector.VectorEnv):
    """Native vector environment: ``num_envs`` plants stepped in one compiled call.

    Autoreset mode: ``NEXT_STEP`` (the step after an episode ends resets that
    sub-environment and ignores its action).  ``reset(seed=s)`` seeds sub-environment
    ``j`` with ``s + j``, as :class:`gymnasium.vector.SyncVectorEnv` does.

    Parameters
    ----------
    spec : TaskSpec
    num_envs : int
    render_mode : {None, "rgb_array", "human"}
        As for :class:`LureEnv`; :meth:`render` returns a tuple of frames, one per rendered
        sub-environment (``rgb_array``), or shows them tiled in one window (``human``).
    render_envs : int, optional
        How many sub-environments are recorded and rendered: the first ``render_envs``
        (default: all of them, up to 16).
    parallel : bool or None
        Step the rows split over numba's threads (bitwise the same results as serial).
        ``None`` (default): from :data:`~fblin_gym.envs._kernels.PARALLEL_MIN_ROWS`
        sub-environments on, when numba runs more than one thread (``NUMBA_NUM_THREADS``),
        the split is used while it measures faster than serial (timed probes every
        :data:`AUTO_REPROBE_STEPS` steps; :class:`BatchSim`); ``False``: always serial;
        ``True``: always split.
    **overrides
        As for :class:`LureEnv`.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": RENDER_FPS,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, spec: TaskSpec, num_envs: int = 1, render_mode: str | None = None,
                 render_envs: int | None = None, parallel: bool | None = None, **overrides):
        from .._validate import as_int

        num_envs = as_int("num_envs", num_envs, ge=1, le=10_000_000)
        render_mode = check_render_mode(render_mode)
        render_envs = (min(num_envs, 16) if render_envs is None
                       else as_int("render_envs", render_envs, ge=1, le=num_envs))
        overrides.pop("max_episode_steps", None)
        self.task_spec = _check_spec(spec).with_overrides(**overrides)
        s = self.task_spec
        self.num_envs = num_envs
        self.render_mode = render_mode
        if parallel is not None and not isinstance(parallel, bool):
            raise TypeError(f"parallel must be None, True or False, got {parallel!r}")
        self._sim = BatchSim(s, self.num_envs, parallel=parallel)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (s.obs_dim,), np.float64)
        self.single_action_space = spaces.Box(-s.u_max, s.u_max, (1,), np.float64)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_layout = s.observation_layout
        self._autoreset = np.zeros(self.num_envs, dtype=np.bool_)
        self._any_autoreset = False
        self._options: dict | None = None
        self._needs_reset = True
        self._ashape = (self.num_envs, 1)
        ones = np.ones(self.num_envs, dtype=np.bool_)
        ones.setflags(write=False)
        self._masks = {"_" + k: ones for k in (*INFO_KEYS, "n_clipped", "unsafe")}
        self._renderer = _make_renderer(s, render_envs, render_mode)
        self._window = None

    @property
    def task_lines(self):
        """Line sets of the sub-environments' current multisine tasks (list)."""
        return list(self._sim.lines)

    @property
    def sim(self) -> BatchSim:
        """The batch state (read-only use: counters, info block, task lengths)."""
        return self._sim

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset every sub-environment (``seed`` int → ``seed + j``, or a list)."""
        if self.closed:
            raise RuntimeError("the environment is closed (make a new one)")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            seeds = [_check_seed(seed) + j for j in range(self.num_envs)]
        elif isinstance(seed, list | tuple):
            seeds = [_check_seed(sd) for sd in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed list must have {self.num_envs} entries, got {len(seeds)}")
        else:
            raise TypeError(f"seed must be None, an integer >= 0 or a list of them, got "
                            f"{seed!r}")
        options = check_task_options(self.task_spec.task, options, self.task_spec.u_max)
        _check_plant_option(self.task_spec, options)
        if options.get("x0") is not None:
            self._sim.check_x0(options["x0"])
        kind = options.get("task")
        if kind is not None and not isinstance(kind, str) and np.ndim(kind) == 2 \
                and np.shape(kind)[0] != self.num_envs:
            raise ValueError(f"options['task'] has {np.shape(kind)[0]} rows, need "
                             f"{self.num_envs} (one per sub-environment)")
        self._sim.check_task_memory(options)
        for j, sd in enumerate(seeds):
            if sd is not None or self._sim.rngs[j] is None:
                self._sim.rngs[j], _ = seeding.np_random(sd)
        self._options = options
        self._sim.reset_rows(np.arange(self.num_envs), options)
        self._autoreset[:] = False
        self._any_autoreset = False
        self._needs_reset = False
        if self._renderer is not None:
            m = self._renderer.m
            self._renderer.reset_rows(np.arange(m), _outputs(self._sim, m))
            if self.render_mode == "human":
                self.render()
        info = {"y_meas": self._sim.ST[:, ST_Y_MEAS].copy()}
        pinfo = _plant_info(self._sim, range(self.num_envs))
        if pinfo:
            info["plant_params"] = pinfo
        return self._sim.OBS.copy(), info

    def step(self, actions):
        """Step every sub-environment; ``actions`` has shape (num_envs, 1) or (num_envs,)."""
        if self._needs_reset:
            if self.closed:
                raise RuntimeError("the environment is closed (make a new one)")
            raise RuntimeError("call reset() before step()")
        a = actions
        if not (type(a) is np.ndarray and a.dtype == np.float64 and a.shape == self._ashape):
            a = _validate_action(actions, self._ashape, self.task_spec.u_max)
        U = a.reshape(self.num_envs)
        if not U.flags.c_contiguous:
            U = np.ascontiguousarray(U)
        sim = self._sim
        if self._any_autoreset:
            # validated here, before any state changes: a rejected action leaves the env as
            # it was (the kernel's own check would fire after `active` was changed)
            if not np.all(np.isfinite(U)):
                _validate_action(U, (self.num_envs,), self.task_spec.u_max)
            rows = np.flatnonzero(self._autoreset)
            sim.active[:] = ~self._autoreset
            try:
                sim.step(U)
            finally:
                sim.active[:] = True
            sim.reset_rows(rows, self._options)
            if self._renderer is not None:
                self._render_step(rows)
            sim.REW[rows] = 0.0
            sim.TERM[rows] = False
            sim.TRUNC[rows] = False
            # the kernel saw the reset rows' stale flags: recompute on this rare path
            sim.any_done = bool(sim.TERM.any() or sim.TRUNC.any())
        else:
            sim.step(U)
            if self._renderer is not None:
                self._render_step(None)
        self._any_autoreset = sim.any_done
        if sim.any_done:
            np.logical_or(sim.TERM, sim.TRUNC, out=self._autoreset)
        else:
            self._autoreset[:] = False
        # the step's own arrays, not copies: the next step writes into new ones (hand_out)
        obs, rew, term, trunc, info = sim.hand_out()
        # one dict literal (rows of INFO in INFO_KEYS order): cheaper than zip + updates
        infos = {"y_true": info[K.I_YTRUE], "y_meas": info[K.I_YMEAS], "y_ref": info[K.I_YREF],
                 "v": info[K.I_V], "u": info[K.I_U], "clipped": info[K.I_CLIP] > 0,
                 "n_clipped": sim.IT[IT_NCLIP].copy(), "unsafe": term.copy(), **self._masks}
        return obs, rew, term, trunc, infos

    def _render_step(self, reset_rows) -> None:
        r = self._renderer
        INFO = self._sim.INFO
        r.record(INFO[K.I_YTRUE], INFO[K.I_YREF], INFO[K.I_U])
        if reset_rows is not None:  # autoreset rows start their strips afresh
            rows = reset_rows[reset_rows < r.m]
            r.reset_rows(rows, _outputs(self._sim, self.num_envs)[rows])
        if self.render_mode == "human" and r.steps % r.frame_every == 0:
            self.render()

    def render(self):
        """Frames of the rendered sub-environments.

        ``rgb_array``: a tuple of (H, W, 3) uint8 arrays; ``human``: shown tiled in one
        window, None; without a render mode, Gymnasium's warning and None.
        """
        if self.render_mode is None:
            gym.logger.warn(f"render() was called without a render mode; make the "
                            f"environment with render_mode in {list(RENDER_MODES)}")
            return None
        frames = tuple(self._renderer.frame(j) for j in range(self._renderer.m))
        if self.render_mode == "rgb_array":
            return frames
        from .render import HumanWindow, tile

        if self._window is None:
            self._window = HumanWindow(self.task_spec.env_id or "fblin_gym")
        self._window.show(tile(frames))
        return None

    def close_extras(self, **kwargs):
        """End the environment: ``reset`` and ``step`` raise afterwards; close any window."""
        self._needs_reset = True
        if getattr(self, "_window", None) is not None:
            self._window.close()
            self._window = None
