"""The Meshcat replay as a browser shows it: headless Chromium screenshots of ``cdflow_drake.viz.replay_plan``.

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: NUL-terminated JSON on
file descriptors 3 and 4), stdlib only. The page is captured once the scene's meshes have arrived and their count
has stopped changing, so the test does not depend on a guessed load time. Skipped where /usr/bin/chromium is
absent (Debian: ``apt-get install -y chromium``).
"""

from __future__ import annotations

import base64
import io
import json
import os
import select
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from cdflow_drake import viz

CHROMIUM = Path("/usr/bin/chromium")
WINDOW = (1280, 800)  # px
ROBOT_RGBA = (0.95, 0.55, 0.15, 1.0)  # replay_plan's default orange
# Flags this sandboxed, offline machine needs (software WebGL, no network chatter that the closed network refuses).
FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-pipe",
    f"--window-size={WINDOW[0]},{WINDOW[1]}",
)
# JavaScript: the number of three.js meshes in the Meshcat scene (the page's global ``viewer``).
COUNT_MESHES = "(() => { let n = 0; viewer.scene.traverse(o => { if (o.isMesh) n++; }); return n; })()"

needs_chromium = pytest.mark.skipif(
    not CHROMIUM.is_file(), reason=f"{CHROMIUM} not found (Debian: apt-get install -y chromium)"
)


class Browser:
    """Headless Chromium with one page, driven over the DevTools pipe."""

    def __init__(self, url: str, timeout_s: float = 30.0):
        self.timeout_s = timeout_s
        self._profile = tempfile.TemporaryDirectory(prefix="cdflow-chromium-")
        cmd_r, self._cmd_w = os.pipe()  # we write commands, Chromium reads fd 3
        self._resp_r, resp_w = os.pipe()  # Chromium writes fd 4, we read
        args = [str(CHROMIUM), *FLAGS, f"--user-data-dir={self._profile.name}", url]
        self._proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{cmd_r} 4>&{resp_w}', *args],
            pass_fds=(cmd_r, resp_w),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(cmd_r)
        os.close(resp_w)
        self._buf = b""
        self._id = 0
        pages = [t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        if not pages:
            raise RuntimeError("Chromium opened no page")
        self._session = self.call("Target.attachToTarget", targetId=pages[0]["targetId"], flatten=True)["sessionId"]
        # the page's viewport is the window less the (invisible) browser frame: set it to exactly WINDOW
        self.call(
            "Emulation.setDeviceMetricsOverride",
            session=True,
            width=WINDOW[0],
            height=WINDOW[1],
            deviceScaleFactor=1,
            mobile=False,
        )

    def call(self, method: str, session: bool = False, **params):
        """Send one DevTools command and return its result (events in between are dropped)."""
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self._session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout_s
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply["result"]
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._resp_r], [], [], left)[0]:
                raise TimeoutError(f"Chromium did not answer {method} within {self.timeout_s:.0f} s")
            chunk = os.read(self._resp_r, 1 << 20)
            if not chunk:
                raise RuntimeError(f"Chromium closed the DevTools pipe during {method}")
            self._buf += chunk

    def evaluate(self, expression: str):
        res = self.call("Runtime.evaluate", session=True, expression=expression, returnByValue=True)
        return res["result"].get("value")

    def wait_for_scene(self, min_meshes: int, settle_s: float = 1.0) -> int:
        """Wait until the scene holds at least ``min_meshes`` meshes and their count is steady for ``settle_s``."""
        deadline = time.monotonic() + self.timeout_s
        last, since = -1, time.monotonic()
        while time.monotonic() < deadline:
            try:
                n = self.evaluate(COUNT_MESHES) if self.evaluate("typeof viewer") == "object" else 0
            except RuntimeError:  # the page is still navigating (its JavaScript context not there yet)
                n = 0
            if n != last:
                last, since = n, time.monotonic()
            elif n >= min_meshes and time.monotonic() - since >= settle_s:
                return n
            time.sleep(0.2)
        raise TimeoutError(f"the Meshcat page showed {last} meshes after {self.timeout_s:.0f} s (want >= {min_meshes})")

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the page."""
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", session=True, format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def close(self) -> None:
        try:
            self.call("Browser.close")
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        os.close(self._cmd_w)
        os.close(self._resp_r)
        self._profile.cleanup()


def color_mask(img: np.ndarray, rgb, hue_tol: float = 0.035, min_sat: float = 0.45, min_val: float = 0.25):
    """(H, W) bool: pixels of ``rgb``'s hue (within ``hue_tol`` of a turn) and saturated, i.e. that colour under
    any shading of the scene's lights (shading scales brightness, not hue)."""
    from matplotlib.colors import rgb_to_hsv

    hsv = rgb_to_hsv(img / 255.0)
    h0 = rgb_to_hsv(np.asarray(rgb[:3], dtype=np.float64))[0]
    dh = np.abs((hsv[..., 0] - h0 + 0.5) % 1.0 - 0.5)
    return (dh <= hue_tol) & (hsv[..., 1] >= min_sat) & (hsv[..., 2] >= min_val)


def robust_box(mask: np.ndarray, q: float = 0.5) -> tuple[float, float]:
    """(width, height) as fractions of the image of the box holding the mask's pixels between the ``q`` and
    ``100 - q`` percentiles in each direction (thin stray lines, such as the world axes, do not widen it)."""
    ys, xs = np.nonzero(mask)
    x0, x1 = np.percentile(xs, [q, 100 - q])
    y0, y1 = np.percentile(ys, [q, 100 - q])
    return (x1 - x0) / mask.shape[1], (y1 - y0) / mask.shape[0]


@pytest.fixture(scope="module")
def problem():
    import motionbenchmaker_data as mbm

    return mbm.load_problem("table_pick_panda", 4)


def test_color_mask_picks_the_hue():
    img = np.array([[[242, 140, 38], [121, 70, 19], [191, 191, 191], [217, 26, 51], [64, 115, 217]]], dtype=np.uint8)
    # the robot orange, lit and in shadow; grey obstacle; red trace; blue marker
    np.testing.assert_array_equal(color_mask(img, ROBOT_RGBA)[0], [True, True, False, False, False])


@needs_chromium
def test_replay_in_chromium_shows_the_orange_robot_framed(problem, tmp_path):
    try:
        meshcat = viz.start_meshcat()
    except Exception as exc:  # no free port / sockets not allowed
        pytest.skip(f"Meshcat could not start: {type(exc).__name__}: {exc}")
    path = np.linspace(problem.start, problem.goal, 6)
    replay = viz.replay_plan(problem, path, meshcat, speed=2.0, fps=10, show_trace=False, robot_color=ROBOT_RGBA)
    n_geometries = len(problem.obstacles) + 11  # obstacles and the robot's 11 links, one mesh or more each
    browser = Browser(replay.url)
    try:
        n_meshes = browser.wait_for_scene(min_meshes=n_geometries)
        img = browser.screenshot()
    finally:
        browser.close()
    from PIL import Image

    Image.fromarray(img).save(tmp_path / "replay.png")  # kept by pytest for a look when this fails
    assert img.shape == (WINDOW[1], WINDOW[0], 3)
    assert n_meshes >= n_geometries
    robot = color_mask(img, ROBOT_RGBA)
    share = robot.mean()
    # The robot covers about 4.7 % of the pixels (Chromium 156, SwiftShader); a robot left grey (only the world
    # axes' x line orange) gives about 0.01 %, under the lower bound. The upper bound fails if the obstacles (the
    # table top among them) took the robot's colour too.
    assert 0.02 < share < 0.25, f"{100 * share:.2f} % of the pixels have the robot's colour"
    width, height = robust_box(robot)
    # the robot's box is about 0.22 x 0.51 of the frame (~0.08 x 0.11 under Meshcat's default camera, unframed)
    assert height > 0.3 and width * height > 0.06, f"robot box {width:.2f} x {height:.2f} of the frame"
