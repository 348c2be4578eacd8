"""Training-reward options (baselines/rl/rewards.py) and residuals on the MPC base laws."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from baselines.rl import train_ppo
from baselines.rl.config import parse_args
from baselines.rl.rewards import ActionPenalty, RelativeToBase
from baselines.rl.train_env import _raw_train_env, make_train_env
from fblin_gym.benchmark.conditions import Y_TRUE_REWARD

TINY = ["--env-id", "fblin_gym/Duffing-v0", "--n-points", "20", "--n-envs", "2",
        "--base-agent", "fl-physics", "--action-scale", "0.05"]


def _args(*extra):
    return parse_args(train_ppo.Args, [*TINY, *extra])


def _pair(args, seed=5):
    a, b = _raw_train_env(args, None), _raw_train_env(args, None)
    for v in (a, b):
        v.seed(seed)
        v.reset()
    return a, b


def test_relative_reward_is_the_gain_over_the_base_law_on_the_same_episode():
    args = _args("--reward", "relative-to-base")
    rel = RelativeToBase(_raw_train_env(args, None), _raw_train_env(args, None))
    rel.seed(5)
    rel.reset()
    main, base = _pair(args)  # independent copies: the policy's run and the base law's
    rng = np.random.default_rng(0)
    zero = np.zeros((2, 1))
    n_done = 0
    for t in range(260):  # crosses the end of the first episodes (200 agent steps)
        a = zero if t < 30 else rng.uniform(-1, 1, (2, 1))
        _, r, d, _ = rel.step(a)
        _, r_main, d_main, _ = main.step(a)
        _, r_base, _, _ = base.step(zero)
        if t < 30:
            assert np.all(r == 0.0)  # a = 0 is the base law, bitwise
        np.testing.assert_array_equal(r, (r_main - r_base).astype(np.float32))
        np.testing.assert_array_equal(d, d_main)
        n_done += int(d.sum())
    assert n_done == 2 and rel.desynced == 0
    assert np.any(r != 0.0)


def test_action_penalty_subtracts_smoothness_and_gain_and_restarts_each_episode():
    args = _args()
    pen = ActionPenalty(_raw_train_env(args, None), smooth=2.0, gain=0.5)
    pen.seed(5)
    pen.reset()
    plain, _ = _pair(args)
    rng = np.random.default_rng(1)
    prev = np.zeros(2)
    for _ in range(230):
        a = rng.uniform(-1, 1, (2, 1))
        _, r, d, _ = pen.step(a)
        _, r0, _, _ = plain.step(a)
        want = r0 - (2.0 * (a[:, 0] - prev) ** 2 + 0.5 * a[:, 0] ** 2)
        np.testing.assert_allclose(r, want.astype(np.float32), rtol=1e-6, atol=1e-9)
        prev = np.where(d, 0.0, a[:, 0])
    with pytest.raises(ValueError, match="must be >= 0"):
        ActionPenalty(_raw_train_env(args, None), smooth=-1.0)


def test_reward_options_are_validated_and_labelled_as_training_only():
    with pytest.raises(ValueError, match="reward must be one of"):
        _args("--reward", "distortion").validate()
    with pytest.raises(ValueError, match="needs action_mode='residual'"):
        parse_args(train_ppo.Args, ["--action-mode", "absolute", "--action-scale", "1",
                                    "--reward", "relative-to-base"]).validate()
    with pytest.raises(ValueError, match=r"smooth-penalty must be in \[0, "):
        _args("--smooth-penalty", "-0.1").validate()
    assert _args().privileged_training() == [Y_TRUE_REWARD]
    rel = _args("--reward", "relative-to-base").privileged_training()
    assert rel[0] == Y_TRUE_REWARD and "relative to the base law" in rel[1]
    venv = make_train_env(_args("--reward", "relative-to-base", "--smooth-penalty", "0.1"))
    try:
        assert isinstance(venv.venv, ActionPenalty)
        assert isinstance(venv.venv.venv, RelativeToBase)
    finally:
        venv.close()


@pytest.mark.parametrize("base", ["mpc-ukf", "mpc-ukf-robust"])
def test_a_zero_residual_on_an_mpc_base_law_is_that_law(base):
    """The MPC laws serve as base laws: u = u_base + scale·0 is the law's own input."""
    from fblin_gym.agents import make_agent
    from fblin_gym.envs import env_spec
    from fblin_gym.envs.wrappers import action_law

    spec = env_spec("fblin_gym/Duffing-v0")
    law = action_law("residual", 0.05, spec, 2,
                     base=lambda s, n: make_agent(base, s, n))
    alone = make_agent(base, spec, 2)
    args = _args("--base-agent", base)
    venv = _raw_train_env(parse_args(train_ppo.Args, [*TINY[:6], "--action-scale", "0.05"]),
                          None)  # u = v + scale·a: a plain environment to drive both
    venv.seed(3)
    obs = venv.reset()
    start = np.ones(2, dtype=bool)
    for _ in range(40):
        u = law(obs, np.zeros((2, 1)), start)
        u_alone, _ = alone.predict(obs, episode_start=start)
        np.testing.assert_array_equal(u, u_alone)
        start = np.zeros(2, dtype=bool)
        obs, *_ = venv.step(np.zeros((2, 1)))
    assert args.base_spec()["agent"] == base


def test_recurrent_ppo_trains_saves_and_acts_with_its_hidden_state(tmp_path):
    """RecurrentPPO: the rebuilt policy acts as the trained model, keeping its LSTM state."""
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import RecurrentPPO

    from baselines.rl import train_rppo
    from baselines.rl.policy import load_sb3_agent
    from fblin_gym.envs import env_spec

    out = tmp_path / "run"
    cfg = train_rppo.main(["--env-id", "fblin_gym/Duffing-v0", "--n-points", "20",
                           "--n-envs", "2", "--n-steps", "64", "--batch-size", "32",
                           "--n-epochs", "2", "--total-timesteps", "128", "--net-arch", "8",
                           "--lstm-hidden-size", "4", "--zero-init", "false",
                           "--eval-freq", "0", "--final-eval", "false", "--progress", "false",
                           "--out-dir", str(out), "--log-dir", str(out)])
    assert cfg["algo"] == "rppo" and cfg["policy"]["class"] == "MlpLstmPolicy"
    spec = env_spec("fblin_gym/Duffing-v0")
    agent = load_sb3_agent(out / "model.zip", spec, 2)
    fresh = load_sb3_agent(out / "model.zip", spec, 2)
    model = RecurrentPPO.load(out / "model.zip", device="cpu")  # our own file: trusted
    venv = _raw_train_env(parse_args(train_ppo.Args, [*TINY[:6], "--action-scale", "0.2"]),
                          None)
    venv.seed(11)
    obs = venv.reset()
    state, start = None, np.ones(2, dtype=bool)
    differs = False
    for _ in range(60):
        u, _ = agent.predict(obs, episode_start=start)
        a, state = model.predict(agent.normaliser(obs), state=state, episode_start=start,
                                 deterministic=True)
        np.testing.assert_array_equal(u, obs[:, 2:3] + 0.2 * np.clip(a, -1, 1))
        u0, _ = fresh.predict(obs, episode_start=np.ones(2, dtype=bool))  # no memory
        differs |= not np.array_equal(u, u0)
        start = np.zeros(2, dtype=bool)
        obs, *_ = venv.step(np.zeros((2, 1)))
    assert differs  # the hidden state changes the action
