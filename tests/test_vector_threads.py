"""The row-parallel step kernel of the native vector env: bitwise equal to the serial one."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest

import fblin_gym  # noqa: F401
from fblin_gym.envs import _kernels as K
from fblin_gym.envs.core import BatchSim
from fblin_gym.envs.registration import env_spec


def _run(env_id, n, parallel, steps, seed=3, **kw):
    # a small safe range: the large inputs drive some rows out of it (terminations)
    env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                       parallel=parallel, y_max=2e-3, **kw)
    if parallel is not None:
        assert env.unwrapped.sim.parallel is parallel
    obs, _ = env.reset(seed=seed, options={"n_points": 30})  # 0.3 s episodes: autoresets
    rng = np.random.default_rng(1)
    out = [obs]
    for _ in range(steps):
        # large inputs: clipping, and some rows leave the safe range and terminate
        o, r, term, trunc, info = env.step(rng.normal(0, 15.0, (n, 1)))
        out += [o, r, term, trunc, info["y_true"], info["u"], info["n_clipped"]]
    return out


@pytest.mark.parametrize("env_id", ["fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0",
                                    "fblin_gym/DuffingFeedthrough-v0", "fblin_gym/Beam-v0",
                                    "fblin_gym/BeamIdeal-v0"])
def test_parallel_kernel_is_bitwise_serial(env_id):
    n = 2 * K.PARALLEL_BLOCKS + 5  # uneven blocks
    a = _run(env_id, n, False, 700)
    b = _run(env_id, n, True, 700)
    assert any(x.dtype == bool and x.any() for x in a[3::7])  # some episodes terminated
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_parallel_kernel_with_fewer_rows_than_blocks():
    a = _run("fblin_gym/Duffing-v0", 3, False, 100)
    b = _run("fblin_gym/Duffing-v0", 3, True, 100)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_parallel_generic_kernel_is_bitwise_serial():
    """The generic Lur'e kernel (any order, run-time exponents) and its parallel twin."""
    spec = env_spec("fblin_gym/Duffing-v0").with_overrides(y_max=2e-3)
    n = 70
    sims = [BatchSim(spec, n, parallel=False) for _ in range(2)]
    kernels = (K.step_lure, K.step_lure_kernel(None, parallel=True))
    for sim in sims:
        sim.rngs = [np.random.default_rng(100 + j) for j in range(n)]
        sim.reset_rows(np.arange(n), {"n_points": 30})
    rng = np.random.default_rng(2)
    for _ in range(400):
        U = rng.normal(0, 15.0, n)
        for sim, kern in zip(sims, kernels, strict=True):
            np.copyto(sim.input_buffer, U)
            sim.prepare_step()
            code = kern(*sim.kernel_args)
            assert code >= 0
            sim.after_steps(bool(code & K.CODE_DONE))
    a, b = (s.kernel_args.state + s.kernel_args.io for s in sims)
    assert sims[0].TERM.any()
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_parallel_choice():
    """Chosen by measurement from PARALLEL_MIN_ROWS on (with more than one numba thread),
    forced either way; plant kinds without a parallel kernel step serially."""
    import numba

    spec = env_spec("fblin_gym/Duffing-v0")
    threads = numba.config.NUMBA_NUM_THREADS > 1
    auto = BatchSim(spec, K.PARALLEL_MIN_ROWS)
    assert auto.auto_threads is threads and auto.parallel is False  # serial until a probe
    assert BatchSim(spec, K.PARALLEL_MIN_ROWS - 1).auto_threads is False
    assert BatchSim(spec, K.PARALLEL_MIN_ROWS - 1).parallel is False
    assert BatchSim(spec, K.PARALLEL_MIN_ROWS, parallel=True).auto_threads is False
    assert BatchSim(spec, K.PARALLEL_MIN_ROWS, parallel=False).parallel is False
    assert BatchSim(spec, 2, parallel=True).parallel is True
    assert BatchSim(env_spec("fblin_gym/DuffingPerturbed-v0"), 2, parallel=True).parallel is False
    with pytest.raises(TypeError, match="parallel"):
        gym.make_vec("fblin_gym/Duffing-v0", num_envs=2, vectorization_mode="vector_entry_point",
                     parallel="yes")


def test_parallel_sim_pickles():
    import pickle

    env = gym.make_vec("fblin_gym/Duffing-v0", num_envs=8, vectorization_mode="vector_entry_point",
                       parallel=True)
    env.reset(seed=0)
    sim = pickle.loads(pickle.dumps(env.unwrapped.sim))
    assert sim.parallel is True


def test_automatic_choice_switches_kernels_and_stays_bitwise(monkeypatch):
    """The automatic choice times both kernels in probes and steps with the faster one; every
    switch leaves the results bitwise those of the serial env (short probes here, so the
    kernels alternate many times within the run, across terminations and autoresets)."""
    import numba

    import fblin_gym.envs.core as core

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba runs one thread (NUMBA_NUM_THREADS=1): no automatic split")
    monkeypatch.setattr(K, "PARALLEL_MIN_ROWS", 1)
    monkeypatch.setattr(core, "AUTO_PROBE_STEPS", 2)
    monkeypatch.setattr(core, "AUTO_REPROBE_STEPS", 3)
    # the probes' verdicts alternate (the timing itself is real): both kernels are used
    verdicts = itertools.cycle([True, False])
    monkeypatch.setattr(core, "prefer_parallel", lambda ts, tp: next(verdicts))
    n = 2 * K.PARALLEL_BLOCKS + 5
    a = _run("fblin_gym/Duffing-v0", n, False, 300)
    env = gym.make_vec("fblin_gym/Duffing-v0", num_envs=n, vectorization_mode="vector_entry_point",
                       y_max=2e-3)
    sim = env.unwrapped.sim
    assert sim.auto_threads
    obs, _ = env.reset(seed=3, options={"n_points": 30})
    rng = np.random.default_rng(1)
    b, used = [obs], set()
    for _ in range(300):
        o, r, term, trunc, info = env.step(rng.normal(0, 15.0, (n, 1)))
        b += [o, r, term, trunc, info["y_true"], info["u"], info["n_clipped"]]
        used.add(sim.parallel)
    assert used == {False, True}  # the split was chosen, then dropped, ...
    chosen = [c for _, _, c in sim.auto_log]
    assert True in chosen and False in chosen
    assert any(x.dtype == bool and x.any() for x in a[3::7])
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_prefer_parallel_needs_a_clear_win():
    from fblin_gym.envs.core import AUTO_MARGIN, prefer_parallel

    assert prefer_parallel(1.0, 0.5)
    assert not prefer_parallel(1.0, 1.0 / AUTO_MARGIN)  # within the margin: serial
    assert not prefer_parallel(1.0, 3.0)  # a busy machine: the split is slower
