"""An ``evaluate --rerun`` recording opened in rerun's web viewer (headless Chromium).

The viewer is the one shipped with rerun-sdk (``rerun --web-viewer``, on the loopback
interface only); the browser is Debian's chromium, with the software WebGL renderer.  On
open, both spectrum views must draw: their bars (the excited lines in goldenrod) fill two
separate view areas of the screenshot, and the console has no timeline warning.
"""

import io
import os
import signal
import subprocess
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest

pytest.importorskip("rerun")

from conftest import free_port

from fblin_gym.agents import make_agent
from fblin_gym.benchmark.protocol import evaluate, get_protocol
from fblin_gym.viz.rerun_log import log_evaluation

ENV = "fblin_gym/Duffing-v0"
# the excited lines' bars are goldenrod (rerun_log), drawn semi-transparent: hue ≈ 43°
HUE = (36 / 360, 50 / 360)


@pytest.fixture(scope="module")
def rrd(tmp_path_factory):
    proto = get_protocol(ENV, "quick", n_realisations=2, n_points=400, sine_seconds=1.0,
                         sine_transient_seconds=0.5)
    ev = evaluate(lambda spec, n: make_agent("fl-physics", spec, n), ENV, proto)
    return log_evaluation(ev, tmp_path_factory.mktemp("rr") / "run.rrd")


@pytest.fixture()
def viewer(rrd):
    """URL of rerun's web viewer showing ``rrd`` (a server process on 127.0.0.1)."""
    import shutil

    exe = shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun executable (rerun-sdk) is not on PATH")
    web, grpc = free_port(), free_port()
    env = {**os.environ, "BROWSER": "true"}  # the server must not start a browser itself
    proc = subprocess.Popen([exe, "--bind", "127.0.0.1", "--web-viewer", "--web-viewer-port",
                             str(web), "--port", str(grpc), str(rrd)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.fail("rerun's web viewer did not start")
                time.sleep(0.3)
        src = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
        yield f"http://127.0.0.1:{web}/?url={src}"
    finally:
        # the `rerun` script runs the viewer binary as its child: end the whole group
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _bar_rows(png: bytes) -> np.ndarray:
    """Per screenshot row, the number of pixels of the excited lines' bar colour."""
    from matplotlib.colors import rgb_to_hsv
    from matplotlib.image import imread

    hsv = rgb_to_hsv(imread(io.BytesIO(png), format="png")[..., :3])
    near = (hsv[..., 0] >= HUE[0]) & (hsv[..., 0] <= HUE[1]) & (hsv[..., 1] > 0.4) \
        & (hsv[..., 2] > 0.4)
    return near.sum(axis=1)


def _bands(rows: np.ndarray, min_px: int = 3) -> list[tuple[int, int]]:
    """Runs of consecutive screenshot rows holding bars: ``(first, last)``."""
    out, start = [], None
    for y, on in enumerate(rows >= min_px):
        if on and start is None:
            start = y
        if not on and start is not None:
            out.append((start, y - 1))
            start = None
    if start is not None:
        out.append((start, len(rows) - 1))
    return out


def test_spectrum_views_draw_on_open(viewer, chromium):
    drv = chromium
    drv.get_log("browser")
    drv.get(viewer)
    rows = np.zeros(1)
    deadline = time.monotonic() + 90  # wasm start-up and the software renderer are slow
    while time.monotonic() < deadline:
        time.sleep(3)
        rows = _bar_rows(drv.get_screenshot_as_png())
        tall = [b for b in _bands(rows) if b[1] - b[0] >= 40]
        if len(tall) >= 2:
            break
    # two spectrum views (open loop, agent), one above the other, each with its bars
    tall = [b for b in _bands(rows) if b[1] - b[0] >= 40]
    assert len(tall) >= 2, f"spectrum bars drawn in {_bands(rows)} (rows of the screenshot)"
    assert rows.sum() > 1000
    log = [e["message"] for e in drv.get_log("browser")]
    assert not [m for m in log if "not found" in m and "imeline" in m], log
