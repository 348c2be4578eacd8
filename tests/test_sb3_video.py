"""SB3's render API on the SB3 adapter (baselines/rl/vec_env.py): VecVideoRecorder writes an
mp4 of the environments' own frames."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import fblin_gym  # noqa: F401
from baselines.rl.vec_env import LureSB3VecEnv
from fblin_gym.envs.render import FRAME_SHAPE, RENDER_FPS

ENV = "fblin_gym/Duffing-v0"


def _actions(n, steps, seed=0):
    return np.random.default_rng(seed).normal(0.0, 2.0, (steps, n, 1))


def test_frames_are_the_native_env_frames():
    """get_images() is, pixel for pixel, what gym.make_vec(..., render_mode) draws for the same
    inputs, across an episode end (the adapter resets that row at once, the native env one
    step later: compared before the end and after both have reset)."""
    n, steps = 3, 45
    acts = _actions(n, steps)
    sb3 = LureSB3VecEnv(ENV, n_envs=n, env_kwargs={"n_points": 4}, render_mode="rgb_array",
                        render_envs=2)
    assert sb3.render_mode == "rgb_array" and sb3.metadata["render_fps"] == RENDER_FPS
    assert "rgb_array" in sb3.metadata["render_modes"]
    native = gym.make_vec(ENV, num_envs=n, vectorization_mode="vector_entry_point",
                          render_mode="rgb_array", render_envs=2, n_points=4)
    sb3.seed(7)
    sb3.reset()
    native.reset(seed=7)
    for k in range(30):  # within the first 40-sample episode
        sb3.step(acts[k])
        native.step(acts[k])
        a, b = sb3.get_images(), native.render()
        assert len(a) == 2 and all(f.shape == FRAME_SHAPE and f.dtype == np.uint8 for f in a)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert np.std(a[0]) > 10  # not blank
    tiled = sb3.render()  # SB3 tiles the frames (two frames: one above the other)
    H, W = FRAME_SHAPE[:2]
    assert tiled.shape == (2 * H, W, 3)
    assert np.array_equal(tiled[:H], a[0]) and np.array_equal(tiled[H:], a[1])
    sb3.close()
    native.close()


def test_no_render_mode_draws_nothing():
    sb3 = LureSB3VecEnv(ENV, n_envs=2)
    sb3.reset()
    sb3.step(np.zeros((2, 1)))
    assert sb3.render_mode is None and sb3.get_images() == [None, None]
    with pytest.warns(UserWarning, match="render_mode"):
        assert sb3.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        LureSB3VecEnv(ENV, n_envs=2, render_mode="ansi")
    with pytest.raises(ValueError, match="render_envs"):
        LureSB3VecEnv(ENV, n_envs=2, render_mode="rgb_array", render_envs=3)


def test_vec_video_recorder_writes_a_playable_mp4(tmp_path):
    """SB3's VecVideoRecorder over the adapter: an mp4 whose frames imageio reads back."""
    pytest.importorskip("moviepy")
    iio = pytest.importorskip("imageio.v3")
    from stable_baselines3.common.vec_env import VecVideoRecorder

    n, length = 2, 50
    sb3 = LureSB3VecEnv(ENV, n_envs=n, env_kwargs={"n_points": 4}, render_mode="rgb_array",
                        render_envs=1)
    env = VecVideoRecorder(sb3, str(tmp_path), record_video_trigger=lambda s: s == 0,
                           video_length=length, name_prefix="duffing")
    # the same run without the recorder: the frames the video must hold
    twin = LureSB3VecEnv(ENV, n_envs=n, env_kwargs={"n_points": 4}, render_mode="rgb_array",
                         render_envs=1)
    acts = _actions(n, length + 5)
    for e in (env, twin):
        e.seed(0)
        e.reset()
    expected = [twin.render()]
    for k in range(length + 5):  # an episode ends (40 samples) within the video
        env.step(acts[k])
        twin.step(acts[k])
        expected.append(twin.render())
    env.close()
    twin.close()
    (video,) = tmp_path.glob("duffing-*.mp4")
    frames = iio.imread(video, plugin="FFMPEG", index=None)
    # the reset frame and one per step, each the one rendered sub-environment's frame
    assert frames.shape == (length + 1, *FRAME_SHAPE)
    assert frames.std() > 10
    # the video is lossy: compare 8 x 8 block means; every decoded frame is nearer to its own
    # frame than to the frame half a video away
    def blocks(f):
        H, W = FRAME_SHAPE[:2]
        return f.astype(float).reshape(H // 8, 8, W // 8, 8, 3).mean(axis=(1, 3))

    dec, exp = [blocks(f) for f in frames], [blocks(f) for f in expected[:length + 1]]
    for k in range(length + 1):
        own = np.abs(dec[k] - exp[k]).mean()
        other = np.abs(dec[k] - exp[(k + length // 2) % (length + 1)]).mean()
        assert own < 0.5 * other, (k, own, other)
