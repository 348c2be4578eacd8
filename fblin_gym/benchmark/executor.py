"""Run independent tasks one after another or on Ray, yielding results as they complete.

One small executor for every batch of evaluations (``fblin-gym sweep``, ``fblin-gym
leaderboard --rerun``, ``python -m baselines.run_all --ray``)::

    for out in run_tasks(fn, tasks, parallel=True, max_parallel=2, progress=True):
        if out.ok:
            use(out.index, out.value)
        else:
            report(out.index, out.error_type, out.error_message)

* **Sequential** (``parallel=False``, the default): ``fn(task)`` runs in this process, lazily:
  a task starts only when the previous outcome has been consumed, so stopping the loop (or
  raising from it) stops the work.
* **Ray** (``parallel=True``): every task is one Ray task (1 CPU).  Ray is started locally
  with all cores (``max_parallel`` cores if given) unless it is already initialised in this
  process or ``address`` names a cluster to join (``"auto"``, ``"HOST:6379"``, as printed
  by ``ray start --head``).  At most ``max_parallel`` tasks are in flight.  A Ray instance
  started here is shut down at the end; one found running is left alone.  The workers run
  with ``NUMBA_NUM_THREADS=1``, ``OMP_NUM_THREADS=1`` (and the BLAS equivalents) and
  ``torch.set_num_threads(1)``, so N workers use N cores.

* **Retries** (``retries``, default 2): a task whose worker process died (killed, out of
  memory) or whose node was lost is run again by Ray, up to ``retries`` more times
  (``max_retries``; ``retry_exceptions`` stays off, so an error raised by the task itself is
  never retried).  Every outcome says how many times its task started
  (:attr:`Outcome.attempts`).
* **Same code everywhere**: before the first task, one probe per alive node reports the
  fblin_gym version, git commit and a digest of the package's source
  (:func:`code_identity`); a node that differs from the driver is refused with
  :class:`ClusterError` unless ``allow_mixed``.  ``runtime_env`` (Ray's ``working_dir``,
  ``pip``, ``py_modules``, ``env_vars``; :func:`load_runtime_env` reads one from a file) is
  given to every task and to the probes, so a shipped working directory is what is checked.

A task that raises does not stop the others: its :class:`Outcome` carries the error (type,
message, traceback text).  Ray is started only when there is at least one task.  Ray is an
optional dependency (``pip install -e ".[scale]"``); :func:`ray_available` says whether it
is importable.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import socket
import subprocess
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_RETRIES", "RAY_INSTALL_HINT", "THREAD_ENV", "ClusterError", "Outcome",
           "code_identity", "executor_info", "load_runtime_env", "ray_available", "run_tasks"]

DEFAULT_RETRIES = 2
"""Default number of times a task whose worker or node died is run again."""

RAY_INSTALL_HINT = 'pip install -e ".[scale]"  (or: pip install ray)'
"""How to install the optional Ray dependency."""

THREAD_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1"}
"""Environment of every Ray worker: one thread per worker, so N workers use N cores."""


@dataclass
class Outcome:
    """What one task produced.

    Attributes
    ----------
    index : int
        Position of the task in the input sequence.
    value : object
        ``fn(task)`` (None if it raised).
    error : BaseException or None
        The exception raised by ``fn`` (on Ray: the original exception when Ray can rebuild
        it, else Ray's own error, e.g. a worker that died).
    traceback : str or None
        Text of the traceback (the remote one on Ray).
    seconds : float
        Wall time from submission (Ray) or start (sequential) to completion.
    attempts : int or None
        How many times the task started (more than 1 after a worker crash or a lost node
        on Ray; None if Ray could not tell).
    executor : dict
        :func:`executor_info` of the driver while the task ran (``{"kind": "local"}`` when
        sequential).
    """

    index: int
    value: Any = None
    error: BaseException | None = None
    traceback: str | None = None
    seconds: float = 0.0
    attempts: int | None = 1
    executor: dict = field(default_factory=lambda: {"kind": "local"})

    @property
    def ok(self) -> bool:
        """Whether the task returned normally."""
        return self.error is None

    @property
    def error_type(self) -> str | None:
        """Class name of the error (None if the task succeeded)."""
        return None if self.error is None else type(self.error).__name__

    @property
    def error_message(self) -> str | None:
        """First line of the error's message (None if the task succeeded)."""
        if self.error is None:
            return None
        text = str(self.error).strip()
        return text.splitlines()[0] if text else self.error_type


class ClusterError(ValueError):
    """The Ray cluster cannot be used (unreachable, or nodes running different code).

    A ``ValueError``: the commands report it in one line with exit status 2, as every
    problem found before any work starts.
    """


def ray_available() -> bool:
    """Whether Ray can be imported (the ``scale`` extra)."""
    return importlib.util.find_spec("ray") is not None


def executor_info() -> dict:
    """Where the calling code runs, for a record's provenance.

    ``{"kind": "ray", "ray": version, "address": GCS address, "node_ip", "node_id"}`` inside
    a Ray worker or a driver connected to Ray, else ``{"kind": "local"}``.
    """
    ray = sys.modules.get("ray")
    if ray is None or not getattr(ray, "is_initialized", lambda: False)():
        return {"kind": "local"}
    info = {"kind": "ray", "ray": ray.__version__}
    try:
        info["address"] = ray.get_runtime_context().gcs_address
    except Exception:  # pragma: no cover - depends on the Ray version
        info["address"] = None
    try:
        info["node_ip"] = ray.util.get_node_ip_address()
        info["node_id"] = ray.get_runtime_context().get_node_id()
    except Exception:  # pragma: no cover
        info.setdefault("node_ip", None)
    return info


def _limit_threads() -> None:
    """One thread for the numerical libraries already loaded in this worker."""
    for k, v in THREAD_ENV.items():
        os.environ[k] = v
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    numba = sys.modules.get("numba")
    if numba is not None:
        try:
            numba.set_num_threads(1)
        except Exception:  # pragma: no cover - threading layer not available
            pass


def _ray_call(fn, task, index=None, counter=None):
    """Body of every Ray task (module level, so workers import it by reference)."""
    if counter is not None:  # count this attempt before any work (a crash still counts)
        import ray

        ray.get(counter.begin.remote(index))
    _limit_threads()
    return fn(task)


class _AttemptCounter:
    """Ray actor (0 CPUs): how many times each task started."""

    def __init__(self):
        self.n: dict = {}

    def begin(self, index) -> int:
        self.n[index] = self.n.get(index, 0) + 1
        return self.n[index]

    def get(self, index) -> int:
        return self.n.get(index, 0)


def _check_retries(retries) -> int:
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be an int >= 0, got {retries!r}")
    return retries


# -- the code every node runs -----------------------------------------------------------------


def code_identity() -> dict:
    """What code this process runs: fblin_gym version, git commit, source digest, node.

    ``git_commit`` is None outside a git checkout (an installed wheel, a shipped
    ``working_dir``); ``source_sha256`` hashes every ``.py`` file of the package (path
    and bytes), so it also tells apart uncommitted changes.
    """
    import fblin_gym

    pkg = Path(fblin_gym.__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, cwd=pkg)
        commit = out.stdout.strip() if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        commit = None
    h = hashlib.sha256()
    for f in sorted(pkg.rglob("*.py")):
        h.update(f.relative_to(pkg).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
    return {"fblin_gym": getattr(fblin_gym, "__version__", None), "git_commit": commit,
            "source_sha256": h.hexdigest(), "path": str(pkg), "host": socket.gethostname()}


def _differences(mine: dict, theirs: dict) -> list[str]:
    out = []
    for k in ("fblin_gym", "git_commit", "source_sha256"):
        a, b = mine.get(k), theirs.get(k)
        if k == "git_commit" and (a is None or b is None):
            continue  # unknown on one side (no checkout): the source digest decides
        if a != b:
            out.append(f"{k} {b!r} (driver: {a!r})")
    return out


def _check_code(ray, runtime_env: dict, allow_mixed: bool, timeout: float = 600.0) -> list:
    """Probe every alive node; :class:`ClusterError` on a difference (unless allowed)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    mine = code_identity()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    probe = ray.remote(num_cpus=0, max_retries=1)(code_identity)
    refs = {probe.options(runtime_env=runtime_env, scheduling_strategy=
                          NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote():
            n for n in nodes}
    try:
        found = dict(zip(refs, ray.get(list(refs), timeout=timeout), strict=True))
    except Exception as e:
        raise ClusterError(f"could not check the code on the cluster's nodes: "
                           f"{type(e).__name__}: {str(e).strip().splitlines()[0]}") from None
    bad = []
    for ref, node in refs.items():
        diff = _differences(mine, found[ref])
        if diff:
            bad.append(f"node {node.get('NodeManagerAddress')} ({found[ref]['path']}): "
                       + ", ".join(diff))
    if bad and not allow_mixed:
        raise ClusterError("the cluster's nodes do not all run the driver's fblin_gym: "
                           + "; ".join(bad) + "; install the same version and commit on every "
                           "node, ship it with --runtime-env (working_dir), or pass "
                           "--allow-mixed")
    return bad


def load_runtime_env(path) -> dict:
    """Read a Ray ``runtime_env`` (JSON, or YAML with PyYAML) from ``path``.

    The object may hold Ray's ``working_dir``, ``py_modules``, ``pip``, ``conda``,
    ``env_vars``, ``excludes`` keys (others are refused).  A relative ``working_dir`` or
    ``py_modules`` entry is a folder relative to the current directory, as Ray reads it.

    Raises
    ------
    ValueError
        A missing or unreadable file, or not an object of those keys (names ``--runtime-env``).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--runtime-env {path}: no such file")
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:
        raise ValueError(f"--runtime-env {path}: not valid JSON/YAML ({type(e).__name__})") \
            from None
    allowed = ("working_dir", "py_modules", "pip", "conda", "env_vars", "excludes", "uv")
    if not isinstance(data, dict):
        raise ValueError(f"--runtime-env {path}: must hold an object with keys {list(allowed)}")
    bad = sorted(set(data) - set(allowed))
    if bad:
        raise ValueError(f"--runtime-env {path}: unknown key(s) {bad}; accepted: "
                         f"{list(allowed)}")
    for key in ("working_dir",):
        if key in data and not (isinstance(data[key], str) and (
                "://" in data[key] or Path(data[key]).is_dir())):
            raise ValueError(f"--runtime-env {path}: {key} {data[key]!r} is not a folder")
    return data


def _task_runtime_env(runtime_env: dict | None) -> dict:
    env = dict(runtime_env or {})
    env["env_vars"] = {**dict(THREAD_ENV), **dict(env.get("env_vars") or {})}
    return env


def _check_max_parallel(max_parallel) -> int | None:
    if max_parallel is None:
        return None
    if isinstance(max_parallel, bool) or not isinstance(max_parallel, int) or max_parallel < 1:
        raise ValueError(f"max_parallel must be an int >= 1, got {max_parallel!r}")
    return max_parallel


def _progress_bar(progress, total: int, desc: str | None):
    """``(bar, owned)``: a tqdm bar made here (closed here) or the caller's object."""
    if progress is None or progress is False:
        return None, False
    if hasattr(progress, "update"):
        return progress, False
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc if desc else None, unit="task", dynamic_ncols=True,
                bar_format=BAR_FORMAT), True


BAR_FORMAT = ("{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}, ETA {remaining}, "
              "{rate_fmt}{postfix}]")
"""tqdm layout of the executor's bars (and ``sweep``'s): done/total, elapsed time, ETA."""


def run_tasks(fn: Callable, tasks: Iterable, parallel: bool = False, address: str | None = None,
              max_parallel: int | None = None, progress=False,
              desc: str | None = None, retries: int = DEFAULT_RETRIES,
              runtime_env: dict | None = None,
              allow_mixed: bool = False) -> Iterator[Outcome]:
    """Run ``fn(task)`` for every task; yield an :class:`Outcome` per task as each completes.

    Parameters
    ----------
    fn : callable
        A module-level function (or a ``functools.partial`` of one) of one argument; on Ray
        it and the tasks are pickled to the workers.
    tasks : iterable
        The arguments, one per task.
    parallel : bool
        Run on Ray (see the module docstring); False: one after another in this process.
    address : str, optional
        Ray cluster to join (implies nothing unless ``parallel``); default: a local Ray.
    max_parallel : int, optional
        At most this many tasks at once (and, for a local Ray started here, its CPUs).
    progress : bool or tqdm-like
        Show a tqdm bar over the tasks, or update the given object (``.update(1)`` per task).
    desc : str, optional
        Label of the bar.
    retries : int
        On Ray: times a task whose worker or node died is run again (default 2).
    runtime_env : dict, optional
        On Ray: the tasks' ``runtime_env`` (the thread variables are added).
    allow_mixed : bool
        On Ray: go on when nodes run other code than the driver (only warned about).

    Yields
    ------
    Outcome
        In input order when sequential, in completion order on Ray.

    Raises
    ------
    ImportError
        ``parallel`` without Ray installed (the message says how to install it).
    ClusterError
        The cluster cannot be reached, or its nodes run other code (before any task).
    """
    tasks = list(tasks)
    max_parallel = _check_max_parallel(max_parallel)
    retries = _check_retries(retries)
    if parallel:
        if not ray_available():
            raise ImportError(f"running on Ray needs the 'ray' package: {RAY_INSTALL_HINT}")
        yield from _run_ray(fn, tasks, address, max_parallel, progress, desc, retries,
                            runtime_env, allow_mixed)
    else:
        yield from _run_sequential(fn, tasks, progress, desc)


def _run_sequential(fn, tasks, progress, desc) -> Iterator[Outcome]:
    bar, owned = _progress_bar(progress, len(tasks), desc)
    try:
        for i, task in enumerate(tasks):
            t0 = time.perf_counter()
            try:
                value = fn(task)
            except Exception as e:
                out = Outcome(i, error=e, traceback=traceback.format_exc(),
                              seconds=time.perf_counter() - t0)
            else:
                out = Outcome(i, value=value, seconds=time.perf_counter() - t0)
            if bar is not None:
                bar.update(1)
            yield out
    finally:
        if owned:
            bar.close()


def _check_reachable(address: str | None, timeout: float = 5.0) -> None:
    """Fail fast on a ``HOST:PORT`` nobody listens at (Ray itself retries for minutes)."""
    if not address or "://" in address or address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"Ray address must be 'auto' or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as e:
        raise ClusterError(f"cannot reach the Ray cluster at {address} ({e}); start it with "
                              "'ray start --head' or check the address") from None


def _start_ray(address, max_parallel):
    """Initialise Ray if needed; returns ``(ray, started_here)``."""
    import ray

    if ray.is_initialized():
        return ray, False
    _check_reachable(address)
    kw: dict = {"include_dashboard": False, "log_to_driver": False,
                "logging_level": logging.WARNING, "configure_logging": True}
    if address is None:  # a new local instance, even if a cluster runs on this machine
        address = "local"
        if max_parallel is not None:
            kw["num_cpus"] = min(max_parallel, os.cpu_count() or max_parallel)
    try:
        ray.init(address=address, **kw)
    except (ConnectionError, RuntimeError, TimeoutError) as e:
        raise ClusterError(f"cannot join the Ray cluster at {address}: "
                           f"{str(e).strip().splitlines()[0] if str(e).strip() else e}") \
            from None
    return ray, True


def _unwrap_ray_error(ray, exc: BaseException) -> BaseException:
    """The user's exception inside a ``RayTaskError`` when Ray can rebuild it."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            return cause
    return exc


def _run_ray(fn, tasks, address, max_parallel, progress, desc, retries=DEFAULT_RETRIES,
             runtime_env=None, allow_mixed=False) -> Iterator[Outcome]:
    if not tasks:
        return
    ray, started = _start_ray(address, max_parallel)
    bar = owned = counter = None
    pending: dict = {}  # ObjectRef -> (index, submitted at)
    try:
        env = _task_runtime_env(runtime_env)
        _check_code(ray, env, allow_mixed)
        where = executor_info()
        counter = _attempt_counter(ray)
        bar, owned = _progress_bar(progress, len(tasks), desc)
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(
            _ray_call).options(runtime_env=env)
        window = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1)))
        fn_ref = ray.put(fn)
        todo = list(enumerate(tasks))[::-1]
        while todo or pending:
            while todo and len(pending) < window:
                i, task = todo.pop()
                pending[remote.remote(fn_ref, task, i, counter)] = (i, time.perf_counter())
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i, t0 = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as e:
                    err = _unwrap_ray_error(ray, e)
                    out = Outcome(i, error=err, traceback=str(e),
                                  seconds=time.perf_counter() - t0)
                else:
                    out = Outcome(i, value=value, seconds=time.perf_counter() - t0)
                out.attempts = _attempts(ray, counter, i)
                out.executor = dict(where)
                if bar is not None:
                    bar.update(1)
                yield out
    finally:
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # pragma: no cover - already finished or gone
                pass
        if owned:
            bar.close()
        if counter is not None:
            try:
                ray.kill(counter)
            except Exception:  # pragma: no cover - already gone
                pass
        if started:
            ray.shutdown()


def _attempt_counter(ray):
    """The attempt counter of this run (on the driver's node when possible)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    node = ray.get_runtime_context().get_node_id()
    actor = ray.remote(num_cpus=0, max_restarts=0)(_AttemptCounter)
    return actor.options(name=f"fblin_gym-attempts-{uuid.uuid4().hex}",
                         scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=True)
                         ).remote()


def _attempts(ray, counter, index) -> int | None:
    try:
        return int(ray.get(counter.get.remote(index), timeout=30)) or None
    except Exception:  # pragma: no cover - the counter's node was lost
        return None
