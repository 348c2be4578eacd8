"""Render modes (rgb_array, human), the pictures of the plants, videos."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fblin_gym  # noqa: F401
from fblin_gym.envs import env_spec, registered_ids
from fblin_gym.envs.render import (
    BLUE,
    FRAME_SHAPE,
    GREEN,
    ORANGE,
    RED,
    RENDER_FPS,
    Renderer,
    draw_beam,
    draw_mass_spring,
    picture_for,
    register_plant_picture,
)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # human mode: pygame without a display

ALL_IDS = [i for i in registered_ids() if i.startswith("fblin_gym/")]
SHORT = {"n_points": 20}


def _render_warnings(caught):
    return [str(w.message) for w in caught if "render" in str(w.message).lower()]


@pytest.mark.parametrize("mode", ["rgb_array", "human"])
@pytest.mark.parametrize("env_id", ["fblin_gym/Duffing-v0", "fblin_gym/Beam-v0"])
def test_check_env_render(env_id, mode):
    """Gymnasium's check_env render checks (both declared modes are made and rendered)."""
    env = gym.make(env_id, render_mode=mode, n_points=20)
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array", "human"]
    assert env.unwrapped.metadata["render_fps"] == RENDER_FPS
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not _render_warnings(caught)
    env.close()


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_every_task_renders_its_plant(env_id):
    """Every task gives frames; the picture follows the plant type (beam vs mass-spring)."""
    spec = env_spec(env_id)
    beam = type(spec.plant).__name__ == "BeamPlant"
    assert picture_for(spec.plant) is (draw_beam if beam else draw_mass_spring)
    env = gym.make(env_id, render_mode="rgb_array", n_points=20)
    env.reset(seed=0)
    for _ in range(30):
        env.step(np.array([0.5 * spec.u_max]))
    f = env.render()
    assert f.shape == FRAME_SHAPE and f.dtype == np.uint8
    assert (f == GREEN).all(-1).any() and (f == BLUE).all(-1).any()


def test_rendering_leaves_the_dynamics_bitwise_unchanged():
    acts = np.random.default_rng(0).normal(0, 2.0, (300, 1))
    out = {}
    for mode in (None, "rgb_array"):
        env = gym.make("fblin_gym/Duffing-v0", render_mode=mode, n_points=50)
        o, _ = env.reset(seed=4)
        rows = [np.r_[o, 0.0, 0.0]]
        for a in acts:
            o, r, *_, info = env.step(a)
            rows.append(np.r_[o, r, info["y_true"]])
            if mode:
                env.render()
        out[mode] = np.array(rows)
    assert np.array_equal(out[None], out["rgb_array"])


def test_no_render_mode_imports_no_drawing_library():
    """Made and stepped without a render mode, nothing draws and nothing is imported."""
    code = (
        "import sys, numpy as np, gymnasium as gym, fblin_gym\n"
        "e = gym.make('fblin_gym/Duffing-v0', n_points=20); e.reset(seed=0)\n"
        "for _ in range(50): e.step(np.zeros(1))\n"
        "assert e.unwrapped._renderer is None\n"
        "bad = [m for m in ('matplotlib', 'pygame', 'rerun', 'moviepy', 'imageio', 'PIL')\n"
        "       if m in sys.modules]\n"
        "print(bad)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


def test_render_without_mode_warns_and_returns_none():
    env = gym.make("fblin_gym/Duffing-v0", n_points=20)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.unwrapped.render() is None


@pytest.mark.parametrize("bad", ["rgb", "ansi", 3])
def test_bad_render_mode_is_refused(bad):
    from fblin_gym.envs.core import LureEnv, LureVectorEnv

    spec = env_spec("fblin_gym/Duffing-v0")
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        LureEnv(spec, render_mode=bad)
    with pytest.raises(ValueError, match="render_mode must be None or one of"):
        LureVectorEnv(spec, num_envs=2, render_mode=bad)


def _columns(img, color, rows):
    hit = (img[rows[0]:rows[1]] == color).all(-1)
    return np.flatnonzero(hit.any(0))


def test_mass_and_ghost_sit_at_the_output_and_the_target():
    """The mass is right of rest for y > 0 and left for y < 0; the ghost follows y_ref."""
    spec = env_spec("fblin_gym/Duffing-v0")
    r = Renderer(spec)
    r.reset_rows([0], 0.0)
    rest = _columns(r.frame(0), BLUE, (0, 176)).mean()
    Y = 3 * spec.y_scale
    pos = {}
    for y, y_ref in ((Y, -Y), (-Y, Y)):
        r.reset_rows([0], 0.0)
        r.record(np.array([y]), np.array([y_ref]), np.array([0.0]))
        img = r.frame(0)
        pos[y] = (_columns(img, BLUE, (0, 176)).mean(), _columns(img, ORANGE, (0, 176)).mean())
    assert pos[Y][0] > rest + 20 and pos[-Y][0] < rest - 20
    assert pos[Y][1] < rest - 20 and pos[-Y][1] > rest + 20


def test_beam_tip_deflects_with_the_output():
    spec = env_spec("fblin_gym/Beam-v0")
    r = Renderer(spec)
    Y = 2 * spec.y_scale
    tips = {}
    for y in (Y, -Y):
        r.reset_rows([0], 0.0)
        r.record(np.array([y]), np.array([0.0]), np.array([0.0]))
        img = r.frame(0)
        col = _columns(img, BLUE, (0, 176)).max() - 6  # the beam's tip region
        rows = np.flatnonzero((img[:176, col] == BLUE).all(-1))
        tips[y] = rows.mean()
    assert tips[Y] > tips[-Y] + 30  # y > 0 is drawn downwards


def test_strips_follow_the_recorded_signals():
    """A constant y above zero is drawn above the strip's middle; u at its bound fills the
    gauge in red."""
    spec = env_spec("fblin_gym/Duffing-v0")
    r = Renderer(spec)
    r.reset_rows([0], 0.0)
    for _ in range(50):
        r.record(np.array([spec.y_scale]), np.array([-spec.y_scale]), np.array([spec.u_max]))
    img = r.frame(0)
    strip = img[180:252, 12:452]
    blue_rows = np.flatnonzero((strip == BLUE).all(-1).any(1))
    orange_rows = np.flatnonzero((strip == ORANGE).all(-1).any(1))
    assert blue_rows.mean() < 36 < orange_rows.mean()
    gauge = img[258:314, 462:470]
    assert (gauge == RED).all(-1).mean() > 0.9
    assert r.series(0).shape == (3, 50)


def test_strip_history_is_a_ring_of_the_last_samples():
    spec = env_spec("fblin_gym/Duffing-v0")
    r = Renderer(spec, seconds=0.05)  # 50 samples at 1 kHz
    r.reset_rows([0], 0.0)
    for t in range(120):
        r.record(np.array([float(t)]), np.array([0.0]), np.array([0.0]))
    assert np.array_equal(r.series(0)[0], np.arange(70.0, 120.0))


def test_a_registered_picture_is_used():
    calls = []

    class MyPlant:
        pass

    register_plant_picture(MyPlant, lambda *a: calls.append(a))
    assert picture_for(MyPlant()) is not draw_mass_spring
    with pytest.raises(TypeError, match="draw"):
        register_plant_picture(MyPlant, 3)


def test_vector_render_frames_equal_the_single_envs():
    """Sub-env j of a vector env (seed s + j) draws the frame of a single env seeded s + j."""
    n = 3
    venv = gym.make_vec("fblin_gym/Beam-v0", num_envs=n, vectorization_mode="vector_entry_point",
                        render_mode="rgb_array", n_points=20)
    venv.reset(seed=7)
    envs = [gym.make("fblin_gym/Beam-v0", render_mode="rgb_array", n_points=20)
            for _ in range(n)]
    for j, e in enumerate(envs):
        e.reset(seed=7 + j)
    acts = np.random.default_rng(1).normal(0, 0.5, (40, n, 1))
    for a in acts:
        venv.step(a)
        for j, e in enumerate(envs):
            e.step(a[j])
    frames = venv.render()
    assert isinstance(frames, tuple) and len(frames) == n
    for j, e in enumerate(envs):
        assert np.array_equal(frames[j], e.render())
    v2 = gym.make_vec("fblin_gym/Duffing-v0", num_envs=40, vectorization_mode="vector_entry_point",
                      render_mode="rgb_array", render_envs=2, n_points=20)
    v2.reset(seed=0)
    assert len(v2.render()) == 2
    with pytest.raises(ValueError, match="render_envs"):
        gym.make_vec("fblin_gym/Duffing-v0", num_envs=4, vectorization_mode="vector_entry_point",
                     render_mode="rgb_array", render_envs=5)


def test_vector_human_mode_headless():
    venv = gym.make_vec("fblin_gym/Duffing-v0", num_envs=2,
                        vectorization_mode="vector_entry_point", render_mode="human",
                        n_points=20)
    venv.reset(seed=0)
    for _ in range(45):
        venv.step(np.zeros((2, 1)))
    assert venv.render() is None
    assert venv.unwrapped._window.screen.get_size() == (2 * FRAME_SHAPE[1], FRAME_SHAPE[0])
    venv.close()


def test_record_video_writes_a_playable_mp4(tmp_path):
    """Gymnasium's RecordVideo writes an mp4 that imageio reads back frame by frame."""
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    folder = tmp_path / "videos"
    env = RecordVideo(gym.make("fblin_gym/Duffing-v0", render_mode="rgb_array", n_points=6),
                      str(folder), episode_trigger=lambda e: e == 0, disable_logger=True)
    env.reset(seed=0)
    steps = 0
    while True:
        *_, term, trunc, _ = env.step(np.array([2.0]))
        steps += 1
        if term or trunc:
            break
    env.close()
    (video,) = folder.glob("*.mp4")
    frames = _read_video(video)
    assert steps == 60
    assert frames.shape == (steps + 1, *FRAME_SHAPE)  # the reset frame and one per step
    assert frames.std() > 10  # not blank


def _read_video(path):
    """Every frame of a video file, decoded by imageio's ffmpeg plugin."""
    import imageio.v3 as iio

    return iio.imread(path, plugin="FFMPEG", index=None)


def test_rollout_video_plays_in_real_time(tmp_path):
    """A replayed rollout gives one frame per 1/RENDER_FPS s of simulated time."""
    pytest.importorskip("imageio_ffmpeg")
    from fblin_gym.benchmark.open_loop import OpenLoopAgent
    from fblin_gym.benchmark.rollout import make_vec, rollout
    from fblin_gym.viz.video import check_video_path, write_rollout_video

    spec = env_spec("fblin_gym/Duffing-v0")
    venv = make_vec("fblin_gym/Duffing-v0", 1)
    ro = rollout(OpenLoopAgent(spec.observation_layout), venv, seed=0,
                 options={"task": "sine", "n_samples": 50})  # 0.5 s
    path = tmp_path / "sine.mp4"
    n = write_rollout_video(ro, spec, check_video_path(path))
    assert n == 1 + 500 // 20 == 26
    frames = _read_video(path)
    assert frames.shape[0] == n and frames.shape[1:] == FRAME_SHAPE
    with pytest.raises(ValueError, match="--video"):
        check_video_path(tmp_path / "x.avi")
    with pytest.raises(ValueError, match="does not exist"):
        check_video_path(tmp_path / "nope" / "x.mp4")


def test_evaluate_video_records_the_sine_test(tmp_path, capsys):
    """``fblin-gym evaluate … --video FILE``: the quick protocol's 4 s sine test at 50 fps."""
    pytest.importorskip("imageio_ffmpeg")
    import json

    from fblin_gym.cli import main

    out, video = tmp_path / "r.json", tmp_path / "sine.mp4"
    assert main(["evaluate", "fblin_gym/DuffingIdeal-v0", "--agent", "fl-physics", "--quick",
                 "--no-plots", "--no-progress", "--out", str(out), "--video", str(video)]) == 0
    rec = json.loads(out.read_text())
    assert rec["sine"]["seconds"] == 4.0
    frames = _read_video(video)
    assert frames.shape == (1 + 4000 // 20, *FRAME_SHAPE)
    assert "video:" in capsys.readouterr().out


@pytest.mark.parametrize("bad, words", [("clip.avi", ".mp4"), ("nope/clip.mp4", "does not exist")])
def test_evaluate_bad_video_path_exits_2(bad, words, tmp_path, monkeypatch, capsys):
    from fblin_gym.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "fblin_gym/DuffingIdeal-v0", "--agent", "fl-physics", "--quick",
                 "--video", bad]) == 2
    err = capsys.readouterr().err
    assert "--video" in err and words in err
    assert not (tmp_path / "runs").exists()
