"""Environment contract: registration, spaces, checkers, determinism, vector == single."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import fblin_gym
from fblin_gym.envs import env_spec, registered_ids
from fblin_gym.envs.beam import BEAM, BEAM_IDEAL
from fblin_gym.envs.duffing import DUFFING, DUFFING_FEEDTHROUGH, DUFFING_IDEAL
from fblin_gym.systems import duffing, simulate, zoh

# every built-in task (the package's own namespace), whatever tests register later
ALL_IDS = sorted(i for i in registered_ids() if i.startswith("fblin_gym/"))

# Checker warnings that are deliberate design choices, each with its reason:
JUSTIFIED = (
    # the action is a force/voltage in physical units, bounded ±u_max (RL training
    # rescales it with a wrapper, baselines/)
    "symmetric and normalized",
    # observations are physical signals; v is user-supplied, so no finite bound holds
    "minimum value is -infinity",
    "maximum value is infinity",
    # float64 throughout: signals are ~1e-4 m with ~1e-6 m noise and errors ~1e-8 m
    "dtype float64",
)


def _unexpected(caught):
    return [str(w.message) for w in caught
            if not any(j in str(w.message) for j in JUSTIFIED)]
SHORT = {"n_points": 200}  # 2 s episodes at 100 Hz


def _run(env, seed, n, actions, options=SHORT):
    obs, _ = env.reset(seed=seed, options=options)
    out = [obs]
    for t in range(n):
        obs, r, term, trunc, info = env.step(actions[t])
        out.append(np.r_[obs, r, info["y_true"]])
        if term or trunc:
            break
    return np.array(out[1:])


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, n_points=100)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=True)
    assert not _unexpected(caught)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_sb3_check_env(env_id):
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(env_id, n_points=100)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3.check_env(env.unwrapped, warn=True)
    assert not _unexpected(caught)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_layout_and_spaces(env_id):
    env = gym.make(env_id)
    spec = env_spec(env_id)
    lay = env.unwrapped.observation_layout
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.observation_space.dtype == np.float64
    assert env.action_space.shape == (1,)
    assert env.action_space.high[0] == spec.u_max
    assert lay["y_ref_preview"].stop - lay["y_ref_preview"].start == spec.np_max
    assert ("x_true" in lay) == spec.ideal
    covered = sorted(i for s in lay.values() for i in range(s.start, s.stop))
    assert covered == list(range(spec.obs_dim))


def test_unknown_id_and_bad_kwargs():
    with pytest.raises(gym.error.Error):
        gym.make("fblin_gym/Nope-v0")
    with pytest.raises(ValueError, match="unknown environment id"):
        env_spec("fblin_gym/Nope-v0")
    with pytest.raises(TypeError, match="unknown environment argument"):
        gym.make("fblin_gym/Duffing-v0", bogus=1)
    with pytest.raises(ValueError, match="y_scale"):
        gym.make("fblin_gym/Duffing-v0", y_scale=-1.0)


@pytest.mark.parametrize("bad", [np.array([np.nan]), np.array([np.inf]), np.zeros(3),
                                 np.zeros((2, 2))])
def test_bad_actions_raise(bad):
    env = gym.make("fblin_gym/Duffing-v0", n_points=100)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(bad)


def test_bad_options_raise():
    env = gym.make("fblin_gym/Duffing-v0")
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"periods": 3})
    with pytest.raises(ValueError, match="task"):
        env.reset(seed=0, options={"task": "square"})
    with pytest.raises(ValueError, match="finite"):
        env.reset(seed=0, options={"task": np.array([0.0, np.nan])})


def test_every_builtin_id_uses_the_one_generic_entry_point():
    """One entry point for every id; the TaskSpec travels as the ``spec`` keyword."""
    from fblin_gym.envs.core import LureEnv, LureVectorEnv
    from fblin_gym.envs.registration import ENTRY_POINT, VECTOR_ENTRY_POINT

    named = (DUFFING, DUFFING_IDEAL, DUFFING_FEEDTHROUGH, BEAM, BEAM_IDEAL)
    assert {s.env_id for s in named} <= set(ALL_IDS)
    assert all(env_spec(s.env_id) is s for s in named)
    for env_id in ALL_IDS:
        spec = env_spec(env_id)
        assert spec.env_id == env_id
        gspec = gym.spec(spec.env_id)
        assert gspec.entry_point == ENTRY_POINT
        assert gspec.vector_entry_point == VECTOR_ENTRY_POINT
        assert gspec.kwargs["spec"] is spec
        env = gym.make(spec.env_id)
        assert type(env.unwrapped) is LureEnv
        assert env.unwrapped.task_spec is spec  # no overrides: the registered object
        venv = gym.make_vec(spec.env_id, num_envs=2, vectorization_mode="vector_entry_point")
        assert type(venv.unwrapped) is LureVectorEnv
        assert venv.unwrapped.task_spec is spec
    assert set(fblin_gym.benchmark_ids()) <= set(ALL_IDS)


def test_overrides_reach_the_plant_and_are_recorded():
    env = gym.make("fblin_gym/Duffing-v0", kc=3e8, kq=0.0, n_points=100)
    s = env.unwrapped.task_spec
    ref = duffing(kc=3e8, kq=0.0)
    np.testing.assert_array_equal(s.plant.E, ref.E)
    assert s.plant_params["kc"] == 3e8 and s.plant_params["kq"] == 0.0
    assert dict(s.overrides) == {"kc": 3e8, "kq": 0.0, "n_points": 100}
    assert s.task.n_points == 100
    assert env_spec("fblin_gym/Duffing-v0").plant_params["kc"] == 1e8  # registry untouched
    with pytest.raises(TypeError, match="either plant"):
        gym.make("fblin_gym/Duffing-v0", kc=3e8, plant=duffing())


@pytest.mark.parametrize("bad", [np.array([1 + 0j]), np.array([True]), np.array(["a"])])
def test_non_real_actions_raise_type_error(bad):
    env = gym.make("fblin_gym/Duffing-v0", n_points=100)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action"):
        env.unwrapped.step(bad)


def test_reset_options_validated_per_task():
    env = gym.make("fblin_gym/Duffing-v0", n_points=100)
    with pytest.raises(ValueError, match="do not apply"):
        env.reset(seed=0, options={"task": "sine", "rms": 0.1})
    with pytest.raises(ValueError, match="do not apply"):
        env.reset(seed=0, options={"amplitude": 0.1})  # multisine is the default task
    with pytest.raises(TypeError, match="n_periods"):
        env.reset(seed=0, options={"n_periods": 2.7})
    with pytest.raises(TypeError, match="reset options"):
        env.reset(seed=0, options=[("n_periods", 2)])
    venv = gym.make_vec("fblin_gym/Duffing-v0", num_envs=2,
                        vectorization_mode="vector_entry_point", n_points=100)
    with pytest.raises(ValueError, match="unknown reset option"):
        venv.reset(seed=0, options={"periods": 3})
    with pytest.raises(TypeError, match="n_periods"):
        venv.reset(seed=0, options={"n_periods": 2.7})


def test_vector_step_before_reset_and_action_shapes():
    venv = gym.make_vec("fblin_gym/Duffing-v0", num_envs=3,
                        vectorization_mode="vector_entry_point", n_points=100)
    with pytest.raises(RuntimeError):
        venv.step(np.zeros((3, 1)))
    venv.reset(seed=0)
    a = venv.step(np.full((3, 1), 0.1))
    venv.reset(seed=0)
    b = venv.step(np.full(3, 0.1))  # (n,) is accepted as (n, 1)
    assert np.array_equal(a[0], b[0])
    for bad in (np.zeros((3, 2)), np.zeros(2), np.zeros((1, 3)), np.array([0.0, np.nan, 0.0])):
        with pytest.raises(ValueError, match="action"):
            venv.step(bad)


def test_step_before_reset_and_after_end():
    env = gym.make("fblin_gym/Duffing-v0", n_points=10).unwrapped
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1))
    env.reset(seed=0)
    for _ in range(100):
        _, _, term, trunc, _ = env.step(np.zeros(1))
    assert trunc and not term
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1))


def test_clipping_counted():
    env = gym.make("fblin_gym/Duffing-v0", n_points=100)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1e3]))
    assert info["clipped"] and info["u"] == 20.0 and info["n_clipped"] == 1
    _, _, _, _, info = env.step(np.array([0.1]))
    assert not info["clipped"] and info["n_clipped"] == 1


def test_unsafe_terminates_without_nan():
    env = gym.make("fblin_gym/DuffingIdeal-v0", n_points=1000, y_max=1e-4)
    env.reset(seed=0)
    for _ in range(2000):
        obs, r, term, _trunc, info = env.step(np.array([20.0]))
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        if term:
            break
    assert term and info["unsafe"]


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_same_seed_bitwise_identical(env_id):
    rng = np.random.default_rng(1)
    acts = rng.normal(0, 0.2, (500, 1))
    a = _run(gym.make(env_id), 7, 500, acts)
    b = _run(gym.make(env_id), 7, 500, acts)
    c = _run(gym.make(env_id), 8, 500, acts)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)  # different task phases (and noise)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_vector_equals_single(env_id):
    n_envs, T = 4, 700
    rng = np.random.default_rng(2)
    acts = rng.normal(0, 0.2, (T, n_envs, 1))
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point")
    obs_v, _ = venv.reset(seed=11, options=SHORT)
    vrec = []
    for t in range(T):
        obs_v, r, _term, trunc, info = venv.step(acts[t])
        vrec.append(np.c_[obs_v, r, info["y_true"]])
        if trunc.any():
            break
    vrec = np.array(vrec)
    for j in range(n_envs):
        single = _run(gym.make(env_id), 11 + j, T, acts[:, j])
        assert np.array_equal(single, vrec[: len(single), j])


@pytest.mark.parametrize("env_id", ["fblin_gym/Duffing-v0", "fblin_gym/DuffingIdeal-v0",
                                    "fblin_gym/DuffingFeedthrough-v0"])
def test_fused_second_order_kernel_equals_generic(env_id):
    """The Duffing envs step with the fused n = 2 kernel; the generic one agrees bitwise."""
    from fblin_gym._jit import bound_call
    from fblin_gym.envs import _kernels as K

    n_envs, T = 5, 450
    acts = np.random.default_rng(3).normal(0, 8.0, (T, n_envs, 1))  # some clip at ±20 N
    recs = []
    for generic in (False, True):
        venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                            n_points=40, y_max=2e-3)
        sim = venv.unwrapped.sim
        assert sim._kernel is K.step_lure_kernel((2, 3))
        if generic:
            sim._kernel = K.step_lure
            sim._build_args()  # the step calls the overload bound to the kernel
            assert sim._step is bound_call(K.step_lure, *sim.kernel_args)
        obs, _ = venv.reset(seed=5)
        rec = [obs]
        n_term = n_clip = 0
        for t in range(T):
            obs, r, term, trunc, info = venv.step(acts[t])
            rec.append(np.c_[obs, r, term, trunc, info["y_true"], info["u"]])
            n_term += term.sum()
            n_clip += info["clipped"].sum()
        recs.append(np.concatenate([np.ravel(a) for a in rec]))
        assert n_term > 0 and n_clip > 0  # the unsafe and clipping paths ran too
    assert np.array_equal(recs[0], recs[1])


def test_kernel_choice_by_plant_structure():
    """Second-order plants with monomials get the fused kernel; others the generic one."""
    from fblin_gym.envs import _kernels as K
    from fblin_gym.systems import LureSystem

    def plant(exps):
        return LureSystem(A=[[0.0, 1.0], [-500.0, -1.0]], B=[0.0, 1.0], C=[1.0, 0.0], D=0.0,
                          E=np.full((2, len(exps)), -1.0), exponents=exps)

    for exps, kernel in [((), K.step_lure), ((3,), K.step_lure_kernel((3,))),
                         ((2, 11), K.step_lure)]:
        env = gym.make("fblin_gym/Duffing-v0", plant=plant(exps), n_points=20)
        assert env.unwrapped._sim._kernel is kernel
        env.reset(seed=0)
        _, r, _, _, info = env.step(np.array([0.1]))
        assert np.isfinite(r) and info["y_true"] != 0.0


def test_vector_autoreset_next_step():
    venv = gym.make_vec("fblin_gym/Duffing-v0", num_envs=2,
                        vectorization_mode="vector_entry_point", n_points=10)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    venv.reset(seed=0)
    for _ in range(100):
        _, _, _, trunc, _ = venv.step(np.zeros((2, 1)))
    assert trunc.all()
    obs, r, _term, trunc, _ = venv.step(np.zeros((2, 1)))
    assert np.all(r == 0) and not trunc.any() and np.all(obs[:, 3] == 0)


@pytest.mark.parametrize("parallel", [False, True])
def test_vector_step_results_stay_the_callers(parallel):
    """The vector env hands a step's own arrays to the caller (no copy): later steps,
    autoresets, rejected actions and resets never write into them, and each step's values are
    those the env returned at the time (compared with copies taken then)."""
    import copy

    n = 9
    venv = gym.make_vec("fblin_gym/Duffing-v0", num_envs=n, parallel=parallel, y_max=2e-3,
                        vectorization_mode="vector_entry_point")
    venv.reset(seed=0, options={"n_points": 30})  # 0.3 s episodes: autoresets
    rng = np.random.default_rng(4)
    scale = np.where(np.arange(n) % 2, 15.0, 0.02)[:, None]  # odd rows clip and terminate
    kept = []
    for t in range(400):
        out = venv.step(scale * rng.normal(0, 1.0, (n, 1)))
        kept.append((out, copy.deepcopy(out)))
        if t == 100:
            with pytest.raises(ValueError, match="finite"):
                venv.step(np.full((n, 1), np.nan))
    venv.reset(seed=1)
    assert any(o[2].any() for o, _ in kept) and any(o[3].any() for o, _ in kept)
    ids = {id(o[0]) for o, _ in kept}
    assert len(ids) == len(kept)  # a new observation array every step
    for (obs, rew, term, trunc, info), (obs0, rew0, term0, trunc0, info0) in kept:
        for a, b in ((obs, obs0), (rew, rew0), (term, term0), (trunc, trunc0)):
            assert np.array_equal(a, b)
        for k in ("y_true", "y_meas", "y_ref", "v", "u", "clipped", "n_clipped", "unsafe"):
            assert np.array_equal(info[k], info0[k]), k


@pytest.mark.parametrize("parallel", [False, True])
def test_vector_step_reads_any_kind_of_action_array_the_same(parallel):
    """The step reads a plain float64 action array in place and copies any other kind; the
    results are bitwise the same for read-only, strided, float32-exact and reused arrays
    (the previous step's ``info["u"]``) as for a fresh copy, and the actions are never
    written."""
    n = 7
    kinds = ("fresh", "readonly", "strided", "float32", "reused")
    envs = {k: gym.make_vec("fblin_gym/Duffing-v0", num_envs=n, parallel=parallel,
                            vectorization_mode="vector_entry_point") for k in kinds}
    outs = {k: e.reset(seed=3)[0] for k, e in envs.items()}
    rng = np.random.default_rng(5)
    prev_u = {k: None for k in kinds}
    for t in range(60):
        a = np.float32(rng.normal(0, 0.1, (n, 1))).astype(np.float64)
        if t % 3 == 2:  # a step driven by the previous step's applied input
            a = prev_u["fresh"].reshape(n, 1).copy()
        for k, env in envs.items():
            if k == "fresh":
                act = a.copy()
            elif k == "readonly":
                act = a.copy()
                act.flags.writeable = False
            elif k == "strided":
                act = np.repeat(a, 2, axis=1)[:, :1]
            elif k == "float32":
                act = a.astype(np.float32)
            else:
                act = prev_u[k].reshape(n, 1) if t % 3 == 2 else a.copy()
            before = np.array(act, copy=True)
            obs, rew, _term, _trunc, info = env.step(act)
            assert np.array_equal(np.asarray(act), before), k  # never written
            prev_u[k] = info["u"]
            outs[k] = (obs, rew, info["u"])
        ref = outs["fresh"]
        for k in kinds[1:]:
            for x, y in zip(outs[k], ref, strict=True):
                assert np.array_equal(x, y), (k, t)


def test_pickle_roundtrip_continues_identically():
    env = gym.make("fblin_gym/Duffing-v0", n_points=100)
    env.reset(seed=3)
    for _ in range(50):
        env.step(np.array([0.05]))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(50):
        a = env.step(np.array([0.05]))
        b = clone.step(np.array([0.05]))
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]


def test_reference_is_linear_part_response():
    """y_ref is the ZOH response of the linear part (no D) to v held for np_max samples."""
    env = gym.make("fblin_gym/DuffingFeedthrough-v0", n_points=100).unwrapped
    env.reset(seed=5)
    v = env.task_signal
    yref = []
    for _ in range(1000):
        _, _, _, _trunc, info = env.step(np.zeros(1))
        yref.append(info["y_ref"])
    Ad, Bd = zoh(env.task_spec.plant.A, env.task_spec.plant.B, 1e-3)
    x = np.zeros(2)
    expect = []
    for t in range(1000):
        x = Ad @ x + Bd * v[t // 10]
        expect.append(x[0])
    scale = np.std(expect)
    np.testing.assert_allclose(yref, expect, rtol=0, atol=1e-12 * scale)


def test_open_loop_matches_simulate_and_noise_level():
    """With u = v the true output is the plant simulation; y_meas - y_true has σ of the spec."""
    env = gym.make("fblin_gym/Duffing-v0", n_points=400).unwrapped
    env.reset(seed=9)
    v = env.task_signal
    u = np.repeat(v, 10)
    ys, ym = [], []
    for t in range(u.size):
        _, _, _, _trunc, info = env.step(np.array([u[t]]))
        ys.append(info["y_true"])
        ym.append(info["y_meas"])
    y_sim = simulate(duffing(), u, 1e-3, n_sub=env.task_spec.substeps())
    # info y_true at step t is y(t+1)
    # bitwise: the env kernel does simulate()'s floating-point operations in its order
    assert np.array_equal(ys[:-1], y_sim[1:])
    noise = np.asarray(ym) - np.asarray(ys)
    assert abs(np.std(noise) / 3.8e-6 - 1) < 0.03


def test_ideal_observes_true_state():
    env = gym.make("fblin_gym/DuffingIdeal-v0", n_points=100).unwrapped
    obs, _ = env.reset(seed=0)
    lay = env.observation_layout
    for _ in range(30):
        obs, _, _, _, _info = env.step(np.array([0.3]))
    np.testing.assert_array_equal(obs[lay["x_true"]], env.state)
    assert obs[lay["y_meas"]][0] == env.state[0]  # noiseless, D = 0


def test_preview_layout_dynamic_horizon():
    env = gym.make("fblin_gym/DuffingIdeal-v0", n_points=100).unwrapped
    obs, _ = env.reset(seed=0)
    lay = env.observation_layout
    prev0 = obs[lay["y_ref_preview"]].copy()
    for i in range(1, 10):
        obs, _, _, _, info = env.step(np.zeros(1))
        assert obs[lay["i"]][0] == i
        p = obs[lay["y_ref_preview"]]
        np.testing.assert_array_equal(p[: 10 - i], prev0[i:])
        assert np.all(p[10 - i:] == prev0[-1])
        assert info["y_ref"] == prev0[i - 1]


def test_rollout_takes_a_vector_env_an_id_or_a_spec():
    from fblin_gym.benchmark.open_loop import OpenLoopAgent
    from fblin_gym.benchmark.rollout import make_vec, rollout

    spec = env_spec("fblin_gym/Duffing-v0").with_overrides(n_points=50)
    agent = OpenLoopAgent(spec.observation_layout)
    a = rollout(agent, spec, 3, seed=4)
    b = rollout(agent, make_vec("fblin_gym/Duffing-v0", 3, n_points=50), seed=4)
    c = rollout(agent, "fblin_gym/Duffing-v0", 3, seed=4, options={"n_points": 50})
    for r in (b, c):
        for k in ("u", "v", "y_meas", "y_true", "y_ref", "reward"):
            assert np.array_equal(getattr(a, k), getattr(r, k)), k
    assert a.u.shape == (3, 500) and a.terminated_at is None and a.env_id == spec.env_id
    # y_meas_aligned pairs u(t) with y(t): the reset measurement first
    np.testing.assert_array_equal(a.y_meas_aligned()[:, 1:], a.y_meas[:, :-1])
    np.testing.assert_array_equal(a.y_meas_aligned()[:, 0], a.y_meas_initial)
    other = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")])
    with pytest.raises(TypeError, match="fblin_gym vector environment"):
        rollout(agent, other)
    with pytest.raises(ValueError, match="unknown environment id"):
        rollout(agent, "fblin_gym/Nope-v0", 1)


def test_env_name_and_module_prefix_of_an_id():
    from fblin_gym.envs.registration import env_name, split_module_prefix

    assert env_name("fblin_gym/DuffingIdeal-v0") == "DuffingIdeal-v0"
    assert env_name("my.pkg:ns/Beam-v3") == env_name("Beam-v3") == "Beam-v3"
    assert split_module_prefix("my.pkg:ns/Beam-v3") == ("my.pkg", "ns/Beam-v3")
    assert split_module_prefix("ns/Beam-v3") == (None, "ns/Beam-v3")
    with pytest.raises(ValueError, match="module:ns/Name-vN"):
        split_module_prefix("a:b:c")
