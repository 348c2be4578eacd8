"""Compiling the kernels before the work that needs them, visibly.

fblin_gym's hot loops are numba kernels cached on disk (``cache=True``): the first run on a
machine compiles them (about 30 s for the MPC + UKF protocol on 2 cores; the fused closed
loop re-optimises the filter and the controller it calls), later runs load them in well
under a second.  Two helpers keep that from looking like a hang or slowing the main job:

* :func:`warm_up` runs a one-sample-period rollout of the same agent on the same task
  before a protocol, so the progress bars that follow count real work; if it takes more
  than a second it prints ``compiling kernels (first run only) …`` while it runs.
* :func:`compile_all` (``fblin-gym compile``) compiles the kernels of the benchmark tasks
  and reference agents once, split over worker processes, e.g. right after installation.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

__all__ = ["compile_all", "warm_up"]

_NOTE = "compiling kernels (first run only; they are cached on disk afterwards) …"


class _Notice:
    """Print a note if the block takes longer than ``delay`` seconds (from a timer thread)."""

    def __init__(self, text: str, delay: float = 1.0, stream=None):
        self.text, self.delay = text, delay
        self.stream = stream if stream is not None else sys.stderr
        self.printed = False
        self._timer = None

    def _show(self):
        self.printed = True
        print(self.text, file=self.stream, flush=True)

    def __enter__(self):
        self.t0 = time.perf_counter()
        self._timer = threading.Timer(self.delay, self._show)
        self._timer.daemon = True
        self._timer.start()
        return self

    def __exit__(self, *exc):
        self._timer.cancel()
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

def _job(job: str) -> tuple[str, float]:
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    t0 = time.perf_counter()
    from ..agents import make_agent
    from ..envs import env_spec

    kind, _, arg = job.partition(":")
    if kind == "agent":
        env_id, agent = arg.split("|")
        warm_up(lambda s, n: make_agent(agent, s, n), env_spec(env_id), notice=False)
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


DEFAULT_JOBS = ("agent:fblin_gym/Duffing-v0|mpc-ukf", "agent:fblin_gym/Beam-v0|mpc-ukf",
                "agent:fblin_gym/DuffingIdeal-v0|mpc-oracle",
                "agent:fblin_gym/Duffing-v0|fl-physics-ukf",
                "ident:fblin_gym/Duffing-v0", "ident:fblin_gym/Beam-v0",
                "vector:fblin_gym/Duffing-v0")
"""What ``fblin-gym compile`` compiles: the reference agents on the benchmark tasks (with
their environment kernels and the fused closed loops), the identification kernels and the
row-parallel step kernel of large vector environments (numba caches it whatever the thread
count of the process that compiles it)."""


def compile_all(jobs=DEFAULT_JOBS, workers: int | None = None, progress: bool = True) -> dict:
    """Compile the kernels of ``jobs`` in ``workers`` processes (default: all cores).

    Returns ``{job: seconds}``.  Kernels are cached on disk by numba, so the processes
    share their work with every later run.
    """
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
