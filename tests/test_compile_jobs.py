"""``fblin-gym compile`` covers every task with every reference agent, and the warm-up's note
appears when numba compiles, not when it loads cached kernels slowly."""

import io
import time

import numba
import pytest

from fblin_gym.benchmark.warmup import (
    _NOTE,
    FIRST_JOBS,
    REFERENCE_AGENTS,
    _Notice,
    default_jobs,
)
from fblin_gym.envs import env_spec, registered_ids


def test_compile_jobs_cover_every_task_and_reference_agent():
    jobs = default_jobs()
    assert len(set(jobs)) == len(jobs) and jobs[:len(FIRST_JOBS)] == FIRST_JOBS
    pairs = {tuple(j.split(":", 1)[1].split("|")) for j in jobs if j.startswith("agent:")}
    ids = [i for i in registered_ids() if i.startswith("fblin_gym/")]
    assert len(ids) >= 13
    for env_id in ids:
        kind = "ideal" if env_spec(env_id).ideal else "realistic"
        for agent in REFERENCE_AGENTS[kind]:
            assert (env_id, agent) in pairs, (env_id, agent)
    # the cases of the README: the robustness protocol, the perturbed beam, the frontier
    for pair in [("fblin_gym/DuffingPerturbed-v0", "mpc-ukf"),
                 ("fblin_gym/BeamPerturbed-v0", "mpc-ukf-robust"),
                 ("fblin_gym/DuffingHysteretic-v0", "mpc-ukf")]:
        assert pair in pairs
    assert {"ident:fblin_gym/Duffing-v0", "ident:fblin_gym/Beam-v0"} <= set(jobs)


def _run(block, delay):
    buf = io.StringIO()
    with _Notice(_NOTE, delay=delay, stream=buf) as n:
        block()
    return buf.getvalue(), n


def test_note_when_a_kernel_compiles():
    def block():
        f = numba.njit(lambda x: x + 1.5)  # a fresh function: compiled here, not cached
        assert f(1.0) == 2.5
        time.sleep(0.3)

    text, n = _run(block, delay=0.0)
    assert n.compiles >= 1 and text.startswith(_NOTE) and "kernels ready" in text


@pytest.mark.parametrize("seconds", [0.3])
def test_no_note_for_slow_work_without_compiling(seconds):
    text, n = _run(lambda: time.sleep(seconds), delay=0.05)
    assert n.compiles == 0 and text == "" and n.seconds >= seconds
