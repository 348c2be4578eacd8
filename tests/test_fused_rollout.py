"""A compiled closed-loop rollout (agent and environment in one numba loop) records exactly
what the Python loop of ``predict`` and ``step`` calls records, on nominal and perturbed
tasks (a plant drawn per row) of both plant families, on the beam with delayed
commands, and on the Duffing plants on a Bouc–Wen spring, behind a dead zone and behind a
backlash (whose transmitted force is a plant state the two loops must carry alike)."""

import numpy as np
import pytest

from fblin_gym.agents import make_agent
from fblin_gym.benchmark.rollout import make_vec, rollout
from fblin_gym.envs import env_spec

FIELDS = ("u", "v", "y_meas", "y_true", "y_ref", "reward", "n_clipped", "terminated",
          "y_meas_initial")


def _rollout(env_id, agent_name, use_fused, n=3, opts=None):
    venv = make_vec(env_spec(env_id), n)
    try:
        agent = make_agent(agent_name, venv.unwrapped.task_spec, n)
        return rollout(agent, venv, seed=4, options=opts, use_fused=use_fused)
    finally:
        venv.close()


# points per period: long enough for a noise refill (every 4096 samples) inside the loop
@pytest.mark.parametrize(("env_id", "n_points"), [
    ("fblin_gym/Duffing-v0", 500), ("fblin_gym/DuffingPerturbed-v0", 500),
    ("fblin_gym/Beam-v0", 900), ("fblin_gym/BeamPerturbed-v0", 900),
    ("fblin_gym/BeamDelay-v0", 900), ("fblin_gym/DuffingHysteretic-v0", 500),
    ("fblin_gym/DuffingDeadzone-v0", 500), ("fblin_gym/DuffingBacklash-v0", 500)])
def test_fused_rollout_records_what_the_python_loop_records(env_id, n_points):
    opts = {"task": "multisine", "n_periods": 1, "n_points": n_points}
    fused = _rollout(env_id, "mpc-ukf", True, opts=opts)
    plain = _rollout(env_id, "mpc-ukf", False, opts=opts)
    assert fused.fused and not plain.fused
    assert fused.n_steps == plain.n_steps > 4096
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(fused, name), getattr(plain, name), err_msg=name)
    np.testing.assert_array_equal(fused.extra["y_filt"], plain.extra["y_filt"])
    assert np.all(np.isfinite(fused.y_true)) and np.std(fused.y_true) > 1e-5


def test_perturbed_rows_keep_their_own_plants_in_the_compiled_loop():
    """Each row of a perturbed task is scored against its own drawn plant: different rows,
    different responses to the same input would show in y_true − y_ref."""
    opts = {"task": "multisine", "n_periods": 1, "n_points": 200}
    ro = _rollout("fblin_gym/DuffingPerturbed-v0", "mpc-ukf", True, opts=opts)
    assert ro.fused
    assert len({float(x) for x in np.round(np.std(ro.y_ref, axis=1), 12)}) == 3
