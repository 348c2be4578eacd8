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

A task that raises does not stop the others: its :class:`Outcome` carries the error (type,
message, traceback text).  Ray is an optional dependency (``pip install -e ".[scale]"``);
:func:`ray_available` says whether it is importable.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

__all__ = ["RAY_INSTALL_HINT", "THREAD_ENV", "Outcome", "executor_info", "ray_available",
           "run_tasks"]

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
    """

    index: int
    value: Any = None
    error: BaseException | None = None
    traceback: str | None = None
    seconds: float = 0.0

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


def _ray_call(fn, task):
    """Body of every Ray task (module level, so workers import it by reference)."""
    _limit_threads()
    return fn(task)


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

    return tqdm(total=total, desc=desc if desc else None, unit="task",
                dynamic_ncols=True), True


def run_tasks(fn: Callable, tasks: Iterable, parallel: bool = False, address: str | None = None,
              max_parallel: int | None = None, progress=False,
              desc: str | None = None) -> Iterator[Outcome]:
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

    Yields
    ------
    Outcome
        In input order when sequential, in completion order on Ray.

    Raises
    ------
    ImportError
        ``parallel`` without Ray installed (the message says how to install it).
    """
    tasks = list(tasks)
    max_parallel = _check_max_parallel(max_parallel)
    if parallel:
        if not ray_available():
            raise ImportError(f"running on Ray needs the 'ray' package: {RAY_INSTALL_HINT}")
        yield from _run_ray(fn, tasks, address, max_parallel, progress, desc)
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
        raise ConnectionError(f"cannot reach the Ray cluster at {address} ({e}); start it with "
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
    ray.init(address=address, **kw)
    return ray, True


def _unwrap_ray_error(ray, exc: BaseException) -> BaseException:
    """The user's exception inside a ``RayTaskError`` when Ray can rebuild it."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            return cause
    return exc


def _run_ray(fn, tasks, address, max_parallel, progress, desc) -> Iterator[Outcome]:
    if not tasks:
        return
    ray, started = _start_ray(address, max_parallel)
    bar, owned = _progress_bar(progress, len(tasks), desc)
    remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call).options(
        runtime_env={"env_vars": dict(THREAD_ENV)})
    window = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1)))
    fn_ref = ray.put(fn)
    pending: dict = {}  # ObjectRef -> (index, submitted at)
    todo = list(enumerate(tasks))[::-1]
    try:
        while todo or pending:
            while todo and len(pending) < window:
                i, task = todo.pop()
                pending[remote.remote(fn_ref, task)] = (i, time.perf_counter())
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
        if started:
            ray.shutdown()
