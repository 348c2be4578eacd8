"""Videos of recorded episodes, drawn with the environments' own frames.

:func:`rollout_frames` replays a recorded :class:`~fblin_gym.benchmark.rollout.Rollout`
through :class:`fblin_gym.envs.render.Renderer` (the ``rgb_array`` frames of the
environment), one frame per ``1 / RENDER_FPS`` s of simulated time; :func:`write_video`
writes frames to an mp4 with imageio's ffmpeg plugin (``pip install "fblin_gym[viz]"``).
``fblin-gym evaluate … --video FILE`` uses both for the sine test.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

__all__ = ["VIDEO_SUFFIXES", "check_video_path", "rollout_frames", "write_rollout_video",
           "write_video"]

VIDEO_SUFFIXES = (".mp4",)


def check_video_path(path, what: str = "--video") -> Path:
    """``path`` as a Path ending in ``.mp4`` whose folder exists, with the writer installed."""
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"{what} must end in .mp4, got {str(path)!r}")
    if not p.parent.exists():
        raise ValueError(f"{what} {str(path)!r}: the folder {str(p.parent)!r} does not exist")
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise ValueError(f'{what} needs imageio-ffmpeg: pip install "fblin_gym[viz]"') from None
    return p


def rollout_frames(rollout, spec, row: int = 0) -> Iterator[np.ndarray]:
    """Frames of sub-environment ``row`` of ``rollout`` (a task with spec ``spec``).

    The episode starts at rest (output 0, as every task resets); a frame is drawn after
    every :attr:`~fblin_gym.envs.render.Renderer.frame_every` agent samples, so the video
    plays in real time at :data:`~fblin_gym.envs.render.RENDER_FPS` frames per second.
    """
    from ..envs.render import Renderer

    if not 0 <= row < rollout.y_true.shape[0]:
        raise ValueError(f"row must be in [0, {rollout.y_true.shape[0] - 1}], got {row}")
    r = Renderer(spec, 1)
    r.reset_rows([0], 0.0)
    y, y_ref, u = rollout.y_true[row], rollout.y_ref[row], rollout.u[row]
    yield r.frame(0)
    for t in range(y.shape[0]):
        r.record(y[t:t + 1], y_ref[t:t + 1], u[t:t + 1])
        if (t + 1) % r.frame_every == 0:
            yield r.frame(0)


def write_video(frames: Iterable[np.ndarray], path, fps: float) -> int:
    """Write RGB ``uint8`` frames to an mp4 (H.264) at ``fps``; returns the frame count."""
    import imageio.v2 as imageio

    n = 0
    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=7,
                            macro_block_size=16, ffmpeg_log_level="error") as w:
        for f in frames:
            w.append_data(f)
            n += 1
    return n


def write_rollout_video(rollout, spec, path, row: int = 0) -> int:
    """:func:`write_video` of :func:`rollout_frames`; returns the number of frames."""
    from ..envs.render import RENDER_FPS

    return write_video(rollout_frames(rollout, spec, row), path, RENDER_FPS)
