"""Compiling the kernels before the work that needs them, visibly.

fblin_gym's hot loops are numba kernels cached on disk (``cache=True``): the first run on a
machine compiles them (about 30 s for the MPC + UKF protocol on 2 cores; the fused closed
loop re-optimises the filter and the controller it calls), later runs load them in well
under a second.  Two helpers keep that from looking like a hang or slowing the main job:

* :func:`warm_up` runs a one-sample-period rollout of the same agent on the same task
  before a protocol, so the progress bars that follow count real work; if it compiles a
  kernel and takes more than a second, it prints ``compiling kernels (first run only) …``
  while it runs (loading cached kernels prints nothing, however long it takes).
* :func:`compile_all` (``fblin-gym compile``) compiles the kernels of every task with every
  reference agent once, split over worker processes, e.g. right after installation; after
  it, no command on a registered task prints that note.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

__all__ = ["REFERENCE_AGENTS", "compile_all", "default_jobs", "warm_up"]

_NOTE = "compiling kernels (first run only; they are cached on disk afterwards) …"


class _Notice:
    """Print a note if the block compiles a kernel and takes longer than ``delay`` seconds.

    numba reports every compilation (not a load from its cache) as a ``numba:compile``
    event; a watcher thread prints the note once the block has run ``delay`` seconds and
    one has started, so a slow load of cached kernels on a busy machine prints nothing.
    """

    def __init__(self, text: str, delay: float = 1.0, stream=None):
        self.text, self.delay = text, delay
        self.stream = stream if stream is not None else sys.stderr
        self.printed = False
        self.compiles = 0
        self._stop = threading.Event()

    def _show(self):
        self.printed = True
        print(self.text, file=self.stream, flush=True)

    def _watch(self):
        if self._stop.wait(self.delay):
            return
        while not self._stop.is_set():
            if self.compiles:
                self._show()
                return
            self._stop.wait(0.05)

    def __enter__(self):
        from numba.core import event

        notice = self

        class _Compiles(event.Listener):
            def on_start(self, ev):
                notice.compiles += 1

            def on_end(self, ev):
                pass

        self._listener = _Compiles()
        event.register("numba:compile", self._listener)
        self.t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        from numba.core import event

        self._stop.set()
        self._thread.join()
        event.unregister("numba:compile", self._listener)
        self.seconds = time.perf_counter() - self.t0
        if self.printed:
            print(f"kernels ready ({self.seconds:.0f} s)", file=self.stream, flush=True)
        return False


def warm_up(agent_factory, spec, env_kwargs: dict | None = None, notice: bool = True,
            stream=None) -> float:
    """Compile what a protocol on ``spec`` with this agent needs; returns the seconds taken.

    Runs the agent and open loop on one sub-environment for two outer periods of a short
    multisine (the same kernels as the protocol, a few hundred samples).  ``spec`` carries
    its overrides (``env_kwargs`` is deprecated: applied to it once).
    """
    from ..envs.registration import spec_with_env_kwargs
    from .open_loop import OpenLoopAgent
    from .rollout import make_vec, rollout

    spec = spec_with_env_kwargs(spec, env_kwargs, "warm_up")
    opts = {"task": "multisine", "n_points": 16, "n_periods": 2}
    with _Notice(_NOTE, stream=stream) if notice else _Null() as n:
        for n_envs in (1, 2):  # batches of 1 (sine test) and of several (the protocol)
            venv = make_vec(spec, n_envs)
            try:
                s = venv.unwrapped.task_spec
                rollout(agent_factory(s, n_envs), venv, seed=0, options=opts)
                rollout(OpenLoopAgent(s.observation_layout), venv, seed=0, options=opts)
            finally:
                venv.close()
    return getattr(n, "seconds", 0.0)


class _Null:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        return False


# -- fblin-gym compile ---------------------------------------------------------------------

def _job(job: str) -> tuple[str, float | None]:
    """Run one compile job; ``(job, seconds)``.

    Seconds are ``None`` if the agent refuses the task (its factory's ``ValueError``:
    nothing of it runs there, so there is nothing to compile).
    """
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    t0 = time.perf_counter()
    from ..agents import make_agent
    from ..envs import env_spec

    kind, _, arg = job.partition(":")
    if kind == "agent":
        env_id, agent = arg.split("|")
        spec = env_spec(env_id)
        try:
            make_agent(agent, spec, 1)
        except ValueError:
            return job, None
        warm_up(lambda s, n: make_agent(agent, s, n), spec, notice=False)
    elif kind == "vector":  # the row-parallel step kernel of large native vector envs
        import numpy as np

        from .rollout import make_vec

        venv = make_vec(env_spec(arg), 4, parallel=True)
        venv.reset(seed=0)
        venv.step(np.zeros((4, 1)))
        venv.close()
    elif kind == "ident":
        from .identification import identify_task

        env_id = arg
        identify_task(env_id, quick=True, n_realisations=3, n_periods=3,
                      n_points=env_spec(env_id).np_max * 200, max_nfev=2)
    return job, time.perf_counter() - t0


FIRST_JOBS = ("agent:fblin_gym/Duffing-v0|mpc-ukf", "agent:fblin_gym/Beam-v0|mpc-ukf",
              "agent:fblin_gym/DuffingIdeal-v0|mpc-oracle",
              "agent:fblin_gym/Duffing-v0|fl-physics-ukf",
              "ident:fblin_gym/Duffing-v0", "ident:fblin_gym/Beam-v0",
              "vector:fblin_gym/Duffing-v0")
"""The jobs that compile most kernels, mostly different ones (so two workers share little
work): the thesis baseline on both plants, the oracle, the UKF law, identification, and the
row-parallel step kernel of large native vector envs (numba caches it whatever the thread
count of the process that compiles it)."""

REFERENCE_AGENTS = {"ideal": ("mpc-oracle", "fl-physics"),
                    "realistic": ("mpc-ukf", "mpc-ukf-robust", "fl-physics-ukf", "fl-physics")}
"""The agents ``fblin-gym compile`` compiles on every task (open loop with each), by
whether the task observes the true state: those with compiled kernels (laws, observers,
fused closed loops).  Learned agents (``sb3``) run their base law and observer through
these kernels."""


def default_jobs() -> tuple[str, ...]:
    """What ``fblin-gym compile`` compiles: :data:`FIRST_JOBS`, then the rest.

    The rest is every reference agent on every registered fblin_gym task (each plant type,
    perturbed or not, noisy or not, with its default model).
    Tasks of one plant type share most kernels; numba compiles each once (the first job
    that needs it writes it to the cache, later ones load it), so the later jobs compile
    only what is their own.
    """
    from ..envs import env_spec, registered_ids

    jobs = list(FIRST_JOBS)
    for env_id in (i for i in registered_ids() if i.startswith("fblin_gym/")):
        spec = env_spec(env_id)
        for agent in REFERENCE_AGENTS["ideal" if spec.ideal else "realistic"]:
            job = f"agent:{env_id}|{agent}"
            if job not in jobs:
                jobs.append(job)
    return tuple(jobs)


def compile_all(jobs=None, workers: int | None = None, progress: bool = True) -> dict:
    """Compile the kernels of ``jobs`` in ``workers`` processes (default: all cores).

    ``jobs`` defaults to :func:`default_jobs`.  Returns ``{job: seconds}`` (``None``: the
    agent does not run on that task).  Kernels are cached on disk by numba, so the
    processes share their work with every later run.
    """
    jobs = default_jobs() if jobs is None else tuple(jobs)
    workers = max(1, min(len(jobs), workers or os.cpu_count() or 1))
    out: dict = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc="compiling kernels", unit="job")
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for job, seconds in ex.map(_job, jobs):
            out[job] = seconds
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(job.split(":", 1)[1][:40])
    if bar is not None:
        bar.close()
    return out
