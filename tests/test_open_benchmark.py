"""The open benchmark: task specs, overrides reaching agents, user plants, ids and data."""

import importlib.util
import json
import re
import shlex
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import fblin_gym
from fblin_gym.agents import agent_names, make_agent
from fblin_gym.benchmark.protocol import evaluate
from fblin_gym.cli import main
from fblin_gym.envs import TaskSpec, env_spec, register_env
from fblin_gym.ident import PeriodicData, identify, load_model, save_npz
from fblin_gym.ident.pnlss import simulate as model_sim
from fblin_gym.signals import full_lines, multisine
from fblin_gym.systems import LureSystem, duffing, simulate
from fblin_gym.systems.basis import Basis

REPO = Path(__file__).resolve().parents[1]
D, DI, B = "fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0", "fblin_gym/Beam-v0"


# -- one spec per id --------------------------------------------------------------------


def test_every_id_is_one_entry_point_with_its_spec():
    for env_id in fblin_gym.registered_ids():
        gs = gym.spec(env_id)
        assert gs.entry_point == "fblin_gym.envs.core:LureEnv"
        assert gs.vector_entry_point == "fblin_gym.envs.core:LureVectorEnv"
        assert gs.kwargs["spec"] is env_spec(env_id)
        assert env_spec(env_id).env_id == env_id
    assert fblin_gym.benchmark_ids() == (D, DI, B)


def test_no_module_branches_on_an_id_string():
    pat = re.compile(r"in env_id|env_id\.(startswith|endswith)|in spec\.name|"
                     r"\"(Beam|Duffing|Ideal)\" in")
    hits = [f"{p}:{i}" for base in ("fblin_gym", "baselines") for p in (REPO / base).rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1) if pat.search(line)]
    assert not hits, hits


def test_fblin_gym_never_imports_baselines():
    hits = [str(p) for p in (REPO / "fblin_gym").rglob("*.py")
            if re.search(r"^\s*(from|import) baselines", p.read_text(), re.M)]
    assert not hits, hits


def test_plant_parameters_are_gym_make_keywords():
    env = gym.make(D, kc=3e8, kq=0.0)
    s = env.unwrapped.task_spec
    np.testing.assert_array_equal(s.plant.E, duffing(kc=3e8, kq=0.0).E)
    assert s.overrides == {"kc": 3e8, "kq": 0.0}
    assert env_spec(D).plant.E[1, 1] == -1e8  # the registered spec is untouched
    beam = gym.make(B, kc=2.4e9, f1=3.7).unwrapped.task_spec.plant
    assert beam.kc == 2.4e9 and beam.modes[0][0] == 3.7
    with pytest.raises(TypeError, match=r"accepted: .*'kc'"):
        gym.make(D, kx=1.0)
    with pytest.raises(TypeError, match="kc must be a real number"):
        gym.make(D, kc="abc")
    with pytest.raises(TypeError, match="np_max must be an integer"):
        gym.make(D, np_max=2.5)


def test_vector_env_with_plant_keywords_matches_single_envs():
    venv = gym.make_vec(D, num_envs=2, vectorization_mode="vector_entry_point", kc=2e8)
    obs, _ = venv.reset(seed=3)
    singles = [gym.make(D, kc=2e8) for _ in range(2)]
    sobs = [e.reset(seed=3 + j)[0] for j, e in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack(sobs))
    for _ in range(50):
        a = obs[:, 2:3] * 1.5
        obs, r, *_ = venv.step(a)
        sr = [e.step(a[j])[1] for j, e in enumerate(singles)]
        np.testing.assert_array_equal(r, sr)


# -- agents are built from the spec of the env they act on -------------------------------


def _built(name, env, n=1, model=None, **overrides):
    spec = env_spec(env).with_overrides(**overrides)
    return make_agent(name, spec, n, model=model), spec


def test_noise_override_reaches_every_ukf_agent():
    for name in ("mpc-ukf", "fl-physics-ukf", "fl-io", "fl-inverse"):
        agent, spec = _built(name, D, noise_std=1e-5)
        assert spec.noise_std == 1e-5
        assert agent.ukf is not None, name
        assert agent.ukf.R == pytest.approx(1e-10, rel=1e-12), name
        base, _ = _built(name, D)
        assert base.ukf.R == pytest.approx(3.8e-6 ** 2, rel=1e-12), name


def test_rate_override_reaches_the_oracle_and_it_tracks():
    """dt = 0.5 ms with np_max = 20: the oracle's model follows (it ran at 484 % before)."""
    ev = evaluate(lambda spec, n: make_agent("mpc-oracle", spec, n), DI, "quick",
                  env_kwargs={"dt": 5e-4, "np_max": 20}, open_loop=False)
    assert ev.spec.dt == 5e-4 and ev.spec.np_max == 20
    assert ev.record["metrics"]["linear_tracking_error_pct"] <= 0.01
    assert ev.record["env_overrides"] == {"dt": 5e-4, "np_max": 20}


def test_plant_override_reaches_physics_agents():
    agent, spec = _built("fl-physics", D, kc=2e8, kq=1e4)
    assert spec.plant.E[1, 1] == -2e8
    assert agent.config["kc"] == pytest.approx(2e8) and agent.config["kq"] == pytest.approx(1e4)
    oracle, _ = _built("mpc-oracle", DI, kc=2e8)
    from fblin_gym.systems import zoh_input_matrix

    Ed = zoh_input_matrix(spec.plant.A, duffing(kc=2e8).E, 1e-3)
    np.testing.assert_allclose(oracle.model.E, Ed, rtol=1e-12)


def test_every_registered_agent_takes_a_spec():
    for name in agent_names():
        if name == "sb3":
            model = REPO / "baselines/trained/ppo_duffing_s0/model.zip"
            agent, spec = _built(name, D, model=str(model), noise_std=1e-5)
        elif name.startswith("nmpc") and importlib.util.find_spec("casadi") is None:
            continue  # the nmpc extra is not installed
        elif name in ("mpc-oracle", "nmpc-oracle"):
            agent, spec = _built(name, DI, dt=5e-4, np_max=20)
        else:
            agent, spec = _built(name, D, noise_std=1e-5)
        obs = np.zeros((1, spec.obs_dim))
        act, _ = agent.predict(obs, episode_start=np.ones(1, bool))
        assert act.shape == (1, 1) and np.all(np.isfinite(act)), name


def test_unknown_config_key_lists_the_accepted_ones():
    with pytest.raises(ValueError, match=r"accepted: \['Q', 'R_delta', 'cubic_only'"):
        make_agent("mpc-ukf", env_spec(D), 1, bogus=1)


# -- your own plant ----------------------------------------------------------------------


def _two_mass_id():
    import fblin_gym.examples.two_mass as tm

    return tm, f"fblin_gym.examples.two_mass:{tm.ENV_ID}"


def test_user_id_in_module_form_works_everywhere(tmp_path):
    tm, full = _two_mass_id()
    spec = env_spec(full)
    assert spec.plant.order == 4 and spec.default_model is None
    assert "benchmark" not in spec.tags and "user" in spec.tags
    assert spec.ident_protocol().order == 4 and spec.ident_protocol().basis == Basis.powers(3)
    out = tmp_path / "an.json"
    assert main(["analyse", full, "--quick", "--out", str(out), "--no-progress",
                 "--no-plots"]) == 0
    assert json.loads(out.read_text())["env_id"] == tm.ENV_ID


def test_register_env_rejects_a_taken_id_and_bad_plants():
    register_env("test/Soft-v0", duffing(kc=5e7), overwrite=True)
    with pytest.raises(ValueError, match="already registered"):
        register_env("test/Soft-v0", duffing(kc=6e7))
    with pytest.raises(TypeError, match="plant must be"):
        register_env("test/Bad-v0", plant="duffing")
    with pytest.raises(ValueError, match="unknown environment id"):
        env_spec("test/Nope-v0")


def test_user_function_basis_in_env_and_simulate():
    """A numba ζ(y) supplied by the user: the env and simulate() agree with numpy RK4."""
    from numba import njit

    @njit
    def spring(y):
        return y * abs(y)

    p = LureSystem([[0, 1], [-500, -1]], [0, 1], [1, 0], 0.0, [[0], [-4e4]],
                   Basis([Basis.user(spring, name="ysq")]))
    ref = LureSystem([[0, 1], [-500, -1]], [0, 1], [1, 0], 0.0, [[0], [-4e4]], "y|y|")
    u = 0.3 * np.sin(np.linspace(0, 20, 3000))
    np.testing.assert_allclose(simulate(p, u, 1e-3), simulate(ref, u, 1e-3), rtol=0,
                               atol=1e-15)
    register_env("test/UserZeta-v0", p, overwrite=True)
    env = gym.make("test/UserZeta-v0")
    env.reset(seed=0, options={"task": np.full(100, 0.2)})
    ys = []
    for _ in range(100):
        *_, info = env.step(np.array([0.2]))
        ys.append(info["y_true"])
    np.testing.assert_allclose(ys, simulate(ref, np.full(101, 0.2), 1e-3)[1:], rtol=0,
                               atol=1e-15)


# -- identification from measured data -------------------------------------------------


def _own_plant():
    # not one of the suite's plants: heavier, stiffer, with a signed-quadratic spring
    return LureSystem([[0, 1], [-400.0, -1.5]], [0, 0.5], [1, 0], 0.0, [[0], [-5e4]], "y|y|")


def _own_data(R=6, P=4, N=8000, fs=1000.0, noise=2e-6, seed=0):
    lines = full_lines(N, fs, f_max=40.0)
    u = multisine(lines, 0.3, np.random.default_rng(seed), n_realisations=R)
    u = np.tile(u, (1, P))  # from rest: the first period holds the transient
    y = simulate(_own_plant(), u, 1 / fs)
    y = y + noise * np.random.default_rng(seed + 1).standard_normal(y.shape)
    return PeriodicData(u.reshape(R, P, N), y.reshape(R, P, N), fs)


def _fresh_error(model, plant, N=8000, fs=1000.0):
    lines = full_lines(N, fs, f_max=40.0)
    u = np.tile(multisine(lines, 0.3, np.random.default_rng(99), n_realisations=1)[0], 4)
    y = simulate(plant, u, 1 / fs)
    yh = model_sim(model, u)
    return 100 * np.std(y[-N:] - yh[-N:]) / np.std(y[-N:])


def test_identify_data_file_recovers_own_simulation(tmp_path):
    data = _own_data()
    path = save_npz(data, tmp_path / "data.npz")
    out = tmp_path / "m.json"
    assert main(["identify", "--data", str(path), "--order", "2", "--basis", "y|y|",
                 "--out", str(out), "--no-progress", "--no-plots"]) == 0
    m = load_model(out)
    assert m.basis == Basis.parse("y|y|")
    choices = m.meta["report"]["choices"]
    assert choices["n_transient"] >= 1 and choices["n_transient_from"] == "data"
    assert choices["excited_from"] == "data"
    assert _fresh_error(m, _own_plant()) <= 2.0


def test_identify_api_finds_lines_and_transient_itself():
    data = _own_data(R=4)
    m, rep = identify(data.u, data.y, data.fs, "y|y|", 2)
    assert rep["choices"]["excited_from"] == "data" and rep["err_nl_pct"] < 3.0
    lines = full_lines(8000, 1000.0, f_max=40.0)
    assert rep["choices"]["n_excited"] == lines.excited.size
    assert rep["choices"]["n_transient"] >= 1
    assert _fresh_error(m, _own_plant()) <= 3.0


@pytest.mark.parametrize("bad, match", [
    (lambda d: (d.u[:1], d.y[:1]), "single realisation"),
    (lambda d: (d.u, d.y[:, :, :-1]), "shape"),
    (lambda d: (d.u + np.random.default_rng(0).standard_normal(d.u.shape), d.y),
     "not periodic"),
])
def test_identify_bad_data_says_what_is_wrong(bad, match):
    d = _own_data(R=3, P=3, N=512)
    u, y = bad(d)
    with pytest.raises(ValueError, match=match):
        identify(u, y, d.fs, "y|y|", 2)


def test_identify_data_that_never_settles_is_refused():
    """A slow, overdamped mode (60 s time constant) measured with 0.4 s periods."""
    slow = LureSystem([[0, 1], [-1.0, -60.0]], [0, 1], [1, 0], 0.0, [[0], [-1e3]], "y|y|")
    lines = full_lines(400, 1000.0, f_max=40.0)
    u = np.tile(multisine(lines, 0.3, np.random.default_rng(0), n_realisations=3), (1, 4))
    y = simulate(slow, u, 1e-3) + 1e-7 * np.random.default_rng(1).standard_normal(u.shape)
    with pytest.raises(ValueError, match="steady state"):
        identify(u.reshape(3, 4, 400), y.reshape(3, 4, 400), 1000.0, "y|y|", 2)


def test_quick_identification_is_worth_having():
    """identify --quick on Duffing-v0: ≤ 3 % against a fresh noiseless multisine."""
    from fblin_gym.benchmark.identification import identify_task

    model, _, spec = identify_task(D, quick=True)
    lines = full_lines(10000, 1000.0, f_max=50.0)
    u = np.tile(multisine(lines, 0.12, np.random.default_rng(7), n_realisations=1)[0], 4)
    y = simulate(spec.plant, u, 1e-3)
    err = 100 * np.std(y[-10000:] - model_sim(model, u)[-10000:]) / np.std(y[-10000:])
    assert err <= 3.0  # its compute time is measured by benchmarks/identify_speed.py


def test_model_file_carries_overrides(tmp_path):
    out = tmp_path / "m.json"
    assert main(["identify", D, "--quick", "--env", "kc=1.2e8", "--out", str(out),
                 "--no-progress", "--no-plots"]) == 0
    m = load_model(out)
    assert m.meta["env_overrides"] == {"kc": 1.2e8}
    assert json.loads(out.read_text())["env_overrides"] == {"kc": 1.2e8}


def test_task_spec_is_frozen_and_shared_by_copies():
    import copy

    s = env_spec(D)
    assert copy.deepcopy(s) is s
    with pytest.raises(AttributeError):
        s.dt = 2e-3
    assert isinstance(s, TaskSpec)


def test_readme_worked_example_runs(tmp_path, monkeypatch):
    """The README's "Bring your own plant and data" commands, exactly as written."""
    text = (REPO / "README.md").read_text()
    block = text.split("<!-- byo:start -->")[1].split("<!-- byo:end -->")[0]
    blocks = re.findall(r"```(bash|python)\n(.*?)```", block, re.DOTALL)
    assert [k for k, _ in blocks] == ["bash", "python", "bash"]
    monkeypatch.chdir(tmp_path)
    for kind, code in blocks:  # in the order given
        if kind == "python":
            exec(compile(code, "README byo block", "exec"), {})
            continue
        for line in code.splitlines():
            line = line.split("#")[0].strip()
            if not line:
                continue
            argv = shlex.split(line)
            assert argv[0] == "fblin-gym"
            assert main([*argv[1:], "--no-progress", "--no-plots"]) == 0, line
    assert not (tmp_path / "my_data.npz").exists()  # the data go under runs/
    two_mass = load_model(tmp_path / "runs/two_mass.json")
    assert two_mass.order == 4 and two_mass.meta["fit"]["err_nl_pct"] < 3.0
    (rec,) = (tmp_path / "runs").glob("TwoMass-v0_mpc-ukf_*/record.json")
    s = json.loads(rec.read_text())["summary"]["scoring"]
    assert s["suppression_odd"] > 10 and s["dnr_tot"] < 1.0  # down to the noise floor
    own = load_model(tmp_path / "runs/my_model.json")
    assert _fresh_error(own, _own_plant()) <= 2.0
