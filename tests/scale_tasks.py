"""Tasks for the multi-node Ray tests (imported by name on the cluster's workers, whose
PYTHONPATH holds this folder)."""

import os
import time
from pathlib import Path


def slow_once(folder: str) -> str:
    """Write this worker's pid as ``pid_<n>`` (n = how many attempts came before); the first
    attempt then sleeps long enough to be killed, a later one returns at once."""
    d = Path(folder)
    n = len(list(d.glob("pid_*")))
    (d / f"pid_{n}.tmp").write_text(str(os.getpid()))
    os.replace(d / f"pid_{n}.tmp", d / f"pid_{n}")
    if n == 0:
        time.sleep(120)
    return f"done after {n} earlier attempt(s)"


def fails(_task) -> None:
    """An error of the task itself (never retried)."""
    raise ValueError("a cell error")


def sleep(seconds: float) -> float:
    """Sleep (a task that keeps its worker busy); returns ``seconds``."""
    time.sleep(seconds)
    return seconds
