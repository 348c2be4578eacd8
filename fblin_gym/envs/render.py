"""Frames of an environment, drawn with numpy alone (render modes ``rgb_array``, ``human``).

A frame (:data:`FRAME_SHAPE`, RGB ``uint8``) has three panels:

- top: the mechanism at the current output ``y``, with the linear target's position
  ``y_ref`` as an orange ghost.  The picture is chosen from the plant's type
  (:func:`picture_for`): a beam (:class:`~fblin_gym.systems.BeamPlant`) is drawn clamped,
  with its actuator (green arrow: the input) and the cubic spring at its tip (red); every
  other plant as a mass on a linear spring (grey) and a nonlinear spring (red) with the
  input force as a green arrow.  A plant type can bring its own picture
  (:func:`register_plant_picture`);
- middle: the last :attr:`Renderer.n_hist` samples of ``y`` (blue) against ``y_ref``
  (orange), on a range that follows them;
- bottom: the input ``u`` (green) with its bound ``±u_max`` (red lines when in range) and,
  at the right edge, a gauge of ``|u| / u_max`` (red when clipped).

The rasteriser is a few numpy primitives (lines, rectangles, discs; no text), so drawing
needs no library and an environment created without a render mode never touches this
module's state.  ``human`` mode shows the frames in a pygame window (imported on the first
frame; ``pip install "fblin_gym[viz]"``), at :data:`RENDER_FPS` frames per second of
simulated time, paced to real time.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FRAME_SHAPE", "RENDER_FPS", "RENDER_MODES", "HumanWindow", "Renderer",
           "check_render_mode", "picture_for", "register_plant_picture"]

RENDER_MODES = ("rgb_array", "human")
RENDER_FPS = 50
"""Frames per second of simulated time: ``human`` mode shows one frame every
``1 / (RENDER_FPS · dt)`` agent samples, and a video of an episode written by
``fblin-gym evaluate --video`` plays in real time at this rate."""
FRAME_H, FRAME_W = 320, 480
FRAME_SHAPE = (FRAME_H, FRAME_W, 3)

# panels: (top, bottom) rows of the mechanism, output strip and input strip
_MECH = (0, 176)
_YSTRIP = (180, 252)
_USTRIP = (256, 316)
_X0, _X1 = 12, FRAME_W - 28  # strip columns (the gauge sits right of _X1)

BG = (248, 248, 246)
PANEL = (236, 238, 242)
GRID = (200, 204, 212)
INK = (60, 64, 72)
BLUE = (31, 119, 180)
ORANGE = (255, 127, 14)
GREEN = (44, 160, 44)
RED = (214, 39, 40)
GREY = (128, 128, 128)


def check_render_mode(render_mode) -> str | None:
    """``render_mode`` if it is None or one of :data:`RENDER_MODES`, else a ValueError."""
    if render_mode is None or (isinstance(render_mode, str) and render_mode in RENDER_MODES):
        return render_mode
    raise ValueError(f"render_mode must be None or one of {list(RENDER_MODES)}, got "
                     f"{render_mode!r}")


# -- rasteriser ---------------------------------------------------------------------------

def _polyline_points(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels along the polyline through ``(x, y)`` (at most one pixel apart)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.size == 1:
        return np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    dx, dy = np.diff(x), np.diff(y)
    steps = np.maximum(np.ceil(np.maximum(np.abs(dx), np.abs(dy))), 1.0).astype(np.int64)
    seg = np.repeat(np.arange(dx.size), steps)
    first = np.repeat(np.cumsum(steps) - steps, steps)
    t = (np.arange(seg.size) - first) / np.repeat(steps, steps)
    px = np.append(x[seg] + t * dx[seg], x[-1])
    py = np.append(y[seg] + t * dy[seg], y[-1])
    return np.rint(px).astype(np.int64), np.rint(py).astype(np.int64)


class Canvas:
    """An RGB ``uint8`` image with the drawing primitives of a frame (pixel coordinates)."""

    def __init__(self, height: int = FRAME_H, width: int = FRAME_W, color=BG):
        self.img = np.empty((height, width, 3), dtype=np.uint8)
        self.img[:] = color
        self.h, self.w = height, width

    def rect(self, x0, y0, x1, y1, color, alpha: float = 1.0) -> None:
        """Fill the rectangle ``[x0, x1) × [y0, y1)`` (clipped to the image)."""
        x0, x1 = (int(np.clip(round(v), 0, self.w)) for v in sorted((x0, x1)))
        y0, y1 = (int(np.clip(round(v), 0, self.h)) for v in sorted((y0, y1)))
        if x1 <= x0 or y1 <= y0:
            return
        if alpha >= 1.0:
            self.img[y0:y1, x0:x1] = color
        else:
            sub = self.img[y0:y1, x0:x1].astype(np.float64)
            sub += alpha * (np.asarray(color, dtype=np.float64) - sub)
            self.img[y0:y1, x0:x1] = np.rint(sub).astype(np.uint8)

    def frame_rect(self, x0, y0, x1, y1, color, width: int = 1) -> None:
        """The outline of a rectangle."""
        self.polyline([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color, width)

    def polyline(self, x, y, color, width: int = 1) -> None:
        """A line of ``width`` pixels through the points ``(x, y)``."""
        px, py = _polyline_points(x, y)
        self._plot(px, py, color, width)

    def dashed_hline(self, x0, x1, y, color, dash: int = 6) -> None:
        """A horizontal dashed line at row ``y``."""
        xs = np.arange(int(x0), int(x1))
        xs = xs[(xs - int(x0)) % (2 * dash) < dash]
        self._plot(xs, np.full(xs.size, round(y)), color, 1)

    def disc(self, cx, cy, r, color) -> None:
        """A filled disc."""
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 1, self.h)
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 1, self.w)
        if x1 <= x0 or y1 <= y0:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        self.img[y0:y1, x0:x1][(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = color

    def arrow(self, x0, y0, x1, y1, color, width: int = 2, head: float = 7.0) -> None:
        """An arrow from ``(x0, y0)`` to ``(x1, y1)`` (nothing for a zero length)."""
        d = np.hypot(x1 - x0, y1 - y0)
        if d < 1.0:
            return
        self.polyline([x0, x1], [y0, y1], color, width)
        ux, uy = (x1 - x0) / d, (y1 - y0) / d
        hl = min(head, d)
        for s in (1.0, -1.0):
            hx = x1 - hl * ux + s * 0.5 * hl * uy
            hy = y1 - hl * uy - s * 0.5 * hl * ux
            self.polyline([x1, hx], [y1, hy], color, width)

    def _plot(self, px, py, color, width: int) -> None:
        if width > 1:
            o = np.arange(width) - (width - 1) // 2
            ox, oy = np.meshgrid(o, o)
            px = (px[:, None] + ox.ravel()[None]).ravel()
            py = (py[:, None] + oy.ravel()[None]).ravel()
        keep = (px >= 0) & (px < self.w) & (py >= 0) & (py < self.h)
        self.img[py[keep], px[keep]] = color


def _zigzag(x0, x1, y, amp, n: int = 8, lead: float = 8.0):
    """Points of a spring from ``x0`` to ``x1`` at row ``y`` (straight leads at both ends)."""
    if x1 - x0 < 2 * lead + 2:
        return np.array([x0, x1]), np.array([y, y])
    xs = np.linspace(x0 + lead, x1 - lead, 2 * n + 1)
    ys = y + amp * np.array([0.0] + [(-1.0) ** k for k in range(2 * n - 1)] + [0.0])
    return np.concatenate([[x0], xs, [x1]]), np.concatenate([[y], ys, [y]])


# -- pictures of the mechanisms --------------------------------------------------------------

def draw_mass_spring(cv: Canvas, box, y: float, y_ref: float, u: float, y_range: float,
                     u_range: float) -> None:
    """A mass on a linear spring (grey) and a nonlinear spring (red), force ``u`` (green).

    The mass moves right for ``y > 0``; ``y_range`` is the displacement drawn as 40 % of
    the free travel, ``u_range`` the force drawn as a 60-pixel arrow.
    """
    x0, y0, x1, y1 = box
    mid = 0.5 * (y0 + y1)
    wall = x0 + 24
    size = 0.42 * (y1 - y0)
    travel = 0.5 * (x1 - wall) - size
    rest = wall + 0.5 * (x1 - wall) - 0.5 * size

    def at(v):
        return rest + float(np.clip(v / y_range, -2.2, 2.2)) * 0.4 * travel

    cv.rect(x0 + 8, y0 + 10, wall, y1 - 10, GREY)  # the wall
    floor = mid + 0.5 * size + 3
    cv.polyline([wall, x1 - 8], [floor, floor], GREY, 2)
    xm = at(y)
    top, bot = mid - 0.22 * size, mid + 0.22 * size
    cv.polyline(*_zigzag(wall, xm, top, 7), GREY, 2)
    cv.polyline(*_zigzag(wall, xm, bot, 7, n=5), RED, 3)
    xg = at(y_ref)
    cv.rect(xg, mid - 0.5 * size, xg + size, mid + 0.5 * size, ORANGE, alpha=0.25)
    cv.frame_rect(xg, mid - 0.5 * size, xg + size, mid + 0.5 * size, ORANGE, 2)
    cv.rect(xm, mid - 0.5 * size, xm + size, mid + 0.5 * size, BLUE)
    cv.arrow(xm + size, mid, xm + size + 60.0 * float(np.clip(u / u_range, -1, 1)), mid,
             GREEN, 3)


def draw_beam(cv: Canvas, box, y: float, y_ref: float, u: float, y_range: float,
              u_range: float) -> None:
    """A clamped beam, its actuator (green arrow: ``u``) and the cubic spring at its tip.

    The tip deflects downwards for ``y > 0`` along the static cantilever shape; ghost
    (orange): the target's tip position.
    """
    x0, y0, x1, y1 = box
    mid = y0 + 0.42 * (y1 - y0)
    clamp = x0 + 30
    tip = x1 - 40
    xi = np.linspace(0.0, 1.0, 60)
    shape = 0.5 * xi * xi * (3.0 - xi)
    amp = 0.3 * (y1 - y0)  # the tip's deflection at y = y_range

    def line(v):
        return mid + float(np.clip(v / y_range, -1.5, 1.5)) * amp * shape

    cv.rect(x0 + 8, y0 + 14, clamp, y1 - 14, GREY)
    ground = y1 - 12
    cv.polyline([clamp, x1 - 8], [ground, ground], GREY, 2)
    xs = clamp + xi * (tip - clamp)
    ghost = line(y_ref)
    cv.polyline(xs, ghost, ORANGE, 2)
    cv.disc(xs[-1], ghost[-1], 5, ORANGE)
    beam = line(y)
    cv.polyline(xs, beam, BLUE, 5)
    # actuator at a third of the span: a block on the ground pushing the beam
    ka = 20
    cv.rect(xs[ka] - 10, ground - 22, xs[ka] + 10, ground, INK)
    cv.polyline([xs[ka], xs[ka]], [ground - 22, beam[ka]], INK, 2)
    cv.arrow(xs[ka] + 22, beam[ka], xs[ka] + 22,
             beam[ka] - 40.0 * float(np.clip(u / u_range, -1, 1)), GREEN, 3)
    # the cubic spring from the tip to the ground
    zx, zy = _zigzag(beam[-1], ground, xs[-1], 6, n=5, lead=5)
    cv.polyline(zy, zx, RED, 3)
    cv.disc(xs[-1], beam[-1], 5, BLUE)


_PICTURES: dict = {}


def register_plant_picture(plant_type, draw) -> None:
    """Draw plants of ``plant_type`` with ``draw(canvas, box, y, y_ref, u, y_range, u_range)``.

    ``box`` is the panel ``(x0, y0, x1, y1)`` in pixels; see :func:`draw_mass_spring`.
    """
    if not callable(draw):
        raise TypeError(f"draw must be callable, got {type(draw).__name__}")
    _PICTURES[plant_type] = draw


def picture_for(plant):
    """The picture of ``plant``: the registered one of its type, else the mass and springs."""
    for typ, draw in _PICTURES.items():
        if isinstance(plant, typ):
            return draw
    return draw_mass_spring


def _register_builtin() -> None:
    from ..systems import BeamPlant

    register_plant_picture(BeamPlant, draw_beam)


_register_builtin()


# -- the renderer of an environment ----------------------------------------------------------

class Renderer:
    """Recent samples of ``m`` sub-environments and their frames.

    Parameters
    ----------
    spec : TaskSpec
        The task (plant picture, bounds, scales, rate).
    m : int
        Number of sub-environments recorded (1 for a single environment).
    seconds : float
        Length of the strips in simulated time (at most 4096 samples).
    """

    def __init__(self, spec, m: int = 1, seconds: float = 2.0):
        self.spec = spec
        self.m = int(m)
        self.draw = picture_for(spec.plant)
        self.n_hist = int(np.clip(round(seconds / spec.dt), 16, 4096))
        self.hist = np.zeros((3, self.n_hist, self.m))  # y, y_ref, u (ring buffer)
        self.count = np.zeros(self.m, dtype=np.int64)
        self.pos = 0  # next slot of the ring buffer (shared: every row records each step)
        self.now = np.zeros((3, self.m))  # current y, y_ref, u
        self.frame_every = max(1, round(1.0 / (RENDER_FPS * spec.dt)))
        self.steps = 0

    def reset_rows(self, rows, y0) -> None:
        """Start new episodes in ``rows`` at output ``y0`` (no history, target and input 0)."""
        rows = np.asarray(rows, dtype=np.int64)
        rows = rows[rows < self.m]
        self.count[rows] = 0
        self.now[:, rows] = 0.0
        self.now[0, rows] = np.asarray(y0, dtype=np.float64)[: rows.size] if np.ndim(y0) \
            else y0

    def record(self, y, y_ref, u) -> None:
        """Append one sample of every recorded row (arrays of at least ``m`` entries)."""
        m = self.m
        now = self.now
        now[0] = y[:m]
        now[1] = y_ref[:m]
        now[2] = u[:m]
        self.hist[:, self.pos] = now
        self.pos = (self.pos + 1) % self.n_hist
        np.minimum(self.count + 1, self.n_hist, out=self.count)
        self.steps += 1

    def series(self, j: int) -> np.ndarray:
        """The recorded ``(y, y_ref, u)`` of row ``j``, oldest first, shape (3, count)."""
        c = int(self.count[j])
        idx = (self.pos - c + np.arange(c)) % self.n_hist
        return self.hist[:, idx, j]

    def frame(self, j: int = 0) -> np.ndarray:
        """The frame of row ``j`` (:data:`FRAME_SHAPE`, uint8)."""
        s = self.spec
        y, y_ref, u = self.now[:, j]
        hist = self.series(j)
        ys = np.concatenate([hist[:2].ravel(), [y, y_ref]])
        ys = ys[np.isfinite(ys)]
        y_range = max(s.y_scale, 1.15 * float(np.max(np.abs(ys))) if ys.size else 0.0)
        us = np.concatenate([hist[2], [u]])
        us = us[np.isfinite(us)]
        u_range = float(np.clip(1.25 * np.max(np.abs(us)) if us.size else 0.0,
                                1e-3 * s.u_max, s.u_max))
        cv = Canvas()
        cv.rect(0, _MECH[0], FRAME_W, _MECH[1], PANEL)
        self.draw(cv, (0, _MECH[0], FRAME_W, _MECH[1]), y, y_ref, u, y_range, u_range)
        self._strip(cv, _YSTRIP, [(hist[1], ORANGE, 3), (hist[0], BLUE, 1)], y_range)
        lo, hi = _USTRIP
        mid = 0.5 * (lo + hi)
        self._strip(cv, _USTRIP, [(hist[2], GREEN, 1)], u_range)
        if s.u_max <= u_range * 1.0001:  # the bound is inside the strip's range
            for sign in (1.0, -1.0):
                cv.dashed_hline(_X0, _X1, mid - sign * (s.u_max / u_range) * 0.5 * (hi - lo - 4),
                                RED)
        frac = float(np.clip(abs(u) / s.u_max, 0.0, 1.0)) if np.isfinite(u) else 1.0
        gx0, gx1 = _X1 + 8, FRAME_W - 8
        cv.rect(gx0, lo, gx1, hi, PANEL)
        cv.rect(gx0, hi - frac * (hi - lo), gx1, hi, RED if frac >= 1.0 else GREEN)
        cv.frame_rect(gx0, lo, gx1 - 1, hi - 1, INK)
        return cv.img

    def _strip(self, cv: Canvas, rows, traces, rng: float) -> None:
        lo, hi = rows
        mid = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo - 4)
        cv.rect(_X0, lo, _X1, hi, PANEL)
        cv.polyline([_X0, _X1], [mid, mid], GRID, 1)
        for v, color, width in traces:
            if v.size == 0:
                continue
            x = _X1 - (v.size - 1 - np.arange(v.size)) * (_X1 - _X0) / (self.n_hist - 1)
            w = np.where(np.isfinite(v), v, 0.0)
            cv.polyline(x, mid - np.clip(w / rng, -1.0, 1.0) * half, color, width)
        cv.frame_rect(_X0, lo, _X1 - 1, hi - 1, INK)


def tile(frames) -> np.ndarray:
    """Frames side by side in a grid of ``ceil(sqrt(k))`` columns (empty cells blank)."""
    frames = list(frames)
    k = len(frames)
    cols = int(np.ceil(np.sqrt(k)))
    rows = -(-k // cols)
    out = np.full((rows * FRAME_H, cols * FRAME_W, 3), 255, dtype=np.uint8)
    for i, f in enumerate(frames):
        r, c = divmod(i, cols)
        out[r * FRAME_H:(r + 1) * FRAME_H, c * FRAME_W:(c + 1) * FRAME_W] = f
    return out


class HumanWindow:
    """A pygame window showing frames, paced to :data:`RENDER_FPS` (pygame imported lazily)."""

    def __init__(self, title: str):
        self.title = title
        self.screen = None
        self.clock = None
        self._pg = None

    def show(self, img: np.ndarray) -> None:
        """Show ``img`` (H, W, 3) and wait for the frame's turn."""
        if self._pg is None:
            import os

            os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
            try:
                import pygame
            except ImportError as e:
                raise ImportError('render_mode="human" needs pygame: pip install '
                                  '"fblin_gym[viz]" (or pip install pygame)') from e
            self._pg = pygame
            pygame.display.init()  # the display only (no audio device is opened)
            pygame.display.set_caption(self.title)
            self.clock = pygame.time.Clock()
        pg = self._pg
        h, w = img.shape[:2]
        if self.screen is None or self.screen.get_size() != (w, h):
            self.screen = pg.display.set_mode((w, h))
        pg.event.pump()
        surf = pg.surfarray.make_surface(np.ascontiguousarray(np.transpose(img, (1, 0, 2))))
        self.screen.blit(surf, (0, 0))
        pg.display.flip()
        self.clock.tick(RENDER_FPS)

    def close(self) -> None:
        """Close the window (if one was opened)."""
        if self._pg is not None and self.screen is not None:
            self._pg.display.quit()
        self.screen = None
        self._pg = None
