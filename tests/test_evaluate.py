"""Evaluation protocol and the reference MPC agents against known answers."""

import json

import numpy as np
import pytest

import fblin_gym  # noqa: F401
from baselines.mpc_ukf import exact_zoh_model, make_oracle
from fblin_gym.agents import make_agent
from fblin_gym.benchmark.open_loop import OpenLoopAgent
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.benchmark.results import format_record, read_json, write_json_atomic
from fblin_gym.envs import env_spec
from fblin_gym.systems import duffing


def _open_loop(spec, n):
    return OpenLoopAgent(spec.observation_layout)


def test_linear_plant_reports_distortions_at_numerical_zero():
    """A linear plant (kq = kc = 0) in steady state has empty detection lines."""
    env_id = "fblin_gym/DuffingIdeal-v0"
    proto = get_protocol(env_id, "quick", n_points=4000, n_realisations=2)
    ev = evaluate(_open_loop, env_id, proto, open_loop=False, sine=False,
                  env_kwargs={"kq": 0.0, "kc": 0.0})
    s = ev.record["summary"]["scoring"]
    assert s["d_tot"] < -150 and s["d_odd"] < -150 and s["d_even"] < -150
    assert s["d_odd_dbmean"] < -150 and s["d_even_dbmean"] < -150
    assert s["linear_dynamics_deviation_db"] < 1e-6
    assert ev.record["metrics"]["linear_tracking_error_pct"] < 1e-6
    assert ev.record["env_overrides"] == {"kq": 0.0, "kc": 0.0}
    assert ev.spec.plant_params["kc"] == 0.0
    # a plant object override is described in the record (JSON), not dropped
    ev2 = evaluate(_open_loop, env_id, proto, open_loop=False, sine=False,
                   env_kwargs={"plant": duffing(kq=0.0, kc=0.0)})
    plant = ev2.record["env_overrides"]["plant"]
    assert plant["type"] == "LureSystem" and plant["E"] == [[0.0, 0.0], [0.0, 0.0]]
    json.dumps(ev2.record, allow_nan=False)
    assert ev2.record["summary"]["scoring"]["d_odd"] == s["d_odd"]  # the same plant


def test_open_loop_duffing_distortions_match_thesis_figure():
    """Figure 3.3a/3.7: odd distortions large around resonance, suppression zero."""
    env_id = "fblin_gym/Duffing-v0"
    ev = evaluate(_open_loop, env_id, "quick", sine=False)
    rec = ev.record
    s = rec["summary"]["scoring"]
    assert -25 < s["d_odd"] < -12 and s["d_even"] < s["d_odd"]
    for k in ("odd", "even", "tot", "odd_dbmean", "even_dbmean", "tot_dbmean"):
        assert s[f"suppression_{k}"] == pytest.approx(0.0, abs=1e-9)
    assert s["dnr_tot"] > 20  # distortions well above the 40 dB-SNR noise floor
    assert rec["version"] == 2 and "env_kwargs" not in rec and rec["env_overrides"] == {}
    proto = env_spec(env_id).protocol("quick")
    assert rec["summary_periods"] == proto.n_periods
    m = rec["metrics"]
    assert not m["terminated"] and m["terminated_at_step"] is None
    assert m["terminated_rows"] == []


def test_factory_gets_the_overridden_spec_of_the_env_it_acts_on():
    """agent_factory(spec, n_envs): the spec carries the env_kwargs; one call per rollout."""
    calls = []

    def factory(spec, n):
        calls.append((spec, n))
        return OpenLoopAgent(spec.observation_layout)

    env_id = "fblin_gym/Duffing-v0"
    proto = get_protocol(env_id, "quick", n_realisations=2)
    ev = evaluate(factory, env_id, proto, open_loop=False, env_kwargs={"noise_std": 1e-5})
    assert [n for _, n in calls] == [2, 1]  # the protocol, then the sine test
    for spec, _ in calls:
        assert spec.noise_std == 1e-5 and dict(spec.overrides) == {"noise_std": 1e-5}
        assert spec.env_id == env_id
    assert ev.spec.noise_std == 1e-5
    # a TaskSpec works as the env too (no registration needed)
    spec = env_spec(env_id).with_overrides(noise_std=1e-5)
    ev2 = evaluate(factory, spec, proto, open_loop=False)
    assert ev2.record["summary"] == ev.record["summary"]
    with pytest.raises(TypeError, match="unknown environment argument"):
        evaluate(factory, env_id, proto, env_kwargs={"bogus": 1})


class _Push:
    """Drives the plant with a constant force (at ±20 N the Duffing settles near 5.5 mm)."""

    def __init__(self, n, u):
        self.n, self.u = n, u

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.full((self.n, 1), self.u), state


def test_unsafe_run_has_null_summary_and_termination_metrics():
    env_id = "fblin_gym/Duffing-v0"
    proto = get_protocol(env_id, "quick", n_realisations=2)
    spec = env_spec(env_id)
    ev = evaluate(lambda s, n: _Push(n, s.u_max), env_id, proto, sine=True,
                  env_kwargs={"y_max": 2e-3})
    rec = ev.record
    m = rec["metrics"]
    assert m["terminated"] and m["terminated_rows"] == [0, 1]
    step = m["terminated_at_step"]
    period = (proto.n_points or spec.task.n_points) * spec.np_max
    assert isinstance(step, int) and 0 < step < period  # within the first period
    assert rec["summary"] is None and rec["summary_periods"] == 0
    assert rec["spectra"]["agent"] is None and ev.agent_analysis is None
    assert m["samples_scored"] >= 1
    assert rec["sine"]["terminated"] and rec["sine"]["terminated_at_step"] is not None
    json.dumps(rec, allow_nan=False)
    assert "UNSAFE" in format_record(rec)  # the summary says why there is no score


def test_oracle_quick_suppresses_and_tracks():
    env_id = "fblin_gym/DuffingIdeal-v0"
    ev = evaluate(lambda spec, n: make_oracle(spec, n), env_id, "quick")
    s = ev.record["summary"]["scoring"]
    # quick periods are 10 s: the target's 2 s transient limits the figure to ~40 dB
    assert s["suppression_odd"] > 35 and s["suppression_even"] > 30
    assert s["suppression_odd_dbmean"] > 35
    assert s["linear_dynamics_deviation_db"] < 0.05
    assert ev.record["sine"]["tracking_error_pct"] < 4e-4


@pytest.mark.slow
def test_oracle_thesis_protocol_reaches_thesis_figures():
    """Thesis 3.1.1: ≈ 100 dB suppression over (0, 14] Hz, sine error 2.16e-4 %."""
    env_id = "fblin_gym/DuffingIdeal-v0"
    ev = evaluate(lambda spec, n: make_oracle(spec, n), env_id, "thesis")
    s = ev.record["summary"]["scoring"]
    assert s["suppression_odd"] >= 95 and s["suppression_even"] >= 95
    assert ev.record["sine"]["tracking_error_pct"] <= 4e-4


def test_exact_zoh_model_matches_plant_linear_part():
    spec = env_spec("fblin_gym/DuffingIdeal-v0")
    m = exact_zoh_model(spec)
    Ad, Bd, _ = spec.target()
    np.testing.assert_array_equal(m.A, Ad)
    np.testing.assert_array_equal(m.B, Bd)
    assert m.exponents == (2, 3) and m.E[1, 1] < 0
    # built from the overridden spec: another rate, another plant
    fast = spec.with_overrides(dt=5e-4, np_max=20, kc=2e8)
    m2 = exact_zoh_model(fast)
    Ad2, _, _ = fast.target()
    np.testing.assert_array_equal(m2.A, Ad2)
    assert m2.dt == 5e-4 and m2.meta["env_overrides"]["kc"] == 2e8
    assert m2.E[1, 1] == pytest.approx(m.E[1, 1], rel=0.01)  # ≈ dt·(−kc): both ≈ −1e5
    with pytest.raises(ValueError, match="continuous Lur'e plant"):
        exact_zoh_model(env_spec("fblin_gym/Beam-v0"))


def test_agent_registry_errors():
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("nope", "fblin_gym/Duffing-v0", 1)
    with pytest.raises(ValueError, match="true-state"):
        make_agent("mpc-oracle", "fblin_gym/Duffing-v0", 1)
    with pytest.raises(ValueError, match="does not accept configuration"):
        make_agent("mpc-ukf", "fblin_gym/Duffing-v0", 1, bogus=1)


def test_record_roundtrip_atomic(tmp_path):
    env_id = "fblin_gym/Duffing-v0"
    ev = evaluate(_open_loop, env_id, get_protocol(env_id, "quick", n_realisations=2),
                  sine=False)
    path = write_json_atomic(ev.record, tmp_path / "r.json")
    rec = read_json(path, expect_format="fblin_gym.result")
    assert rec["version"] == 2
    assert rec["summary"]["scoring"]["d_odd"] == pytest.approx(
        ev.record["summary"]["scoring"]["d_odd"])
    assert rec["provenance"]["versions"]["numpy"] == np.__version__
    assert not list(tmp_path.glob(".*.tmp"))
    (tmp_path / "bad.json").write_text('{"format": "fblin_gym.result", ')
    with pytest.raises(ValueError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")


def test_agent_registry_register_build_and_entry_points(monkeypatch, tmp_path):
    """register_agent → agent_names/get_agent/make_agent/check_config; the baselines come
    from the ``fblin_gym.agents`` entry-point group (fblin_gym never imports them)."""
    from importlib import metadata

    from fblin_gym import agents
    from fblin_gym.agents import (
        ENTRY_POINT_GROUP,
        agent_names,
        check_config,
        get_agent,
        register_agent,
    )
    from fblin_gym.cli import main

    monkeypatch.setattr(agents, "_REGISTRY", dict(agents._REGISTRY))  # isolated
    built = []

    def make_scaled(spec, n_envs, model=None, *, gain: float = 1.0):
        """u = gain · v."""
        built.append((spec, n_envs, gain))
        lay = spec.observation_layout

        class Scaled:
            config = {"agent": "scaled", "gain": gain}

            def predict(self, obs, state=None, episode_start=None, deterministic=True):
                return gain * obs[:, lay["v"]], state

        return Scaled()

    entry = register_agent("test-scaled", make_scaled, "u = gain v")
    assert "test-scaled" in agent_names() and get_agent("test-scaled") is entry
    assert entry.config_keys() == ["gain"]
    check_config("test-scaled", {"gain": 2.0})
    with pytest.raises(ValueError, match=r"accepted: \['gain'\]"):
        check_config("test-scaled", {"gian": 2.0})
    with pytest.raises(ValueError, match="already registered"):
        register_agent("test-scaled", lambda spec, n: None)
    register_agent("test-scaled", make_scaled, "again")  # the same factory: idempotent
    with pytest.raises(ValueError, match="without spaces"):
        register_agent("bad name", make_scaled)
    ag = make_agent("test-scaled", "fblin_gym/Duffing-v0", 2, gain=0.5)
    assert ag.config["gain"] == 0.5 and built[-1][0] is env_spec("fblin_gym/Duffing-v0")
    # a registered agent is an --agent of the command line; --env reaches its spec
    out = tmp_path / "r.json"
    assert main(["evaluate", "fblin_gym/Duffing-v0", "--agent", "test-scaled", "--config",
                 "gain=1.0", "--env", "kc=2e8", "--quick", "--out", str(out), "--no-plots",
                 "--no-progress"]) == 0
    rec = json.loads(out.read_text())
    assert rec["agent"]["name"] == "test-scaled" and rec["agent"]["config"] == {"gain": 1.0}
    assert all(spec.plant_params["kc"] == 2e8 for spec, _, _ in built[1:])
    # gain 1 is the open loop: nothing suppressed
    assert rec["summary"]["scoring"]["suppression_tot"] == pytest.approx(0.0, abs=1e-9)
    # the reference baselines are entry points of the registry of baselines/ (installed as
    # fblin_gym_baselines), naming factories in the package the registry was imported as
    eps = {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}
    for name in ("mpc-ukf", "mpc-oracle", "sb3", "fl-physics", "fl-physics-ukf", "fl-io",
                 "fl-inverse"):
        assert name in eps and name in agent_names()
        package = eps[name].split(".registry:")[0]
        assert package in ("baselines", "fblin_gym_baselines")
        assert get_agent(name).factory.startswith(package + ".")
