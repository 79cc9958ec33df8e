"""End to end: the viewer in a real headless Chromium (Debian's package), driven by Playwright.

Starts ``jax_acc.viz.app.Viewer`` on a free port, loads the page, waits for the websocket
connection, checks that the scene rendered (a non-blank canvas with the tree's safe and unsafe
states visible), that dragging an obstacle's gizmo moves the obstacle on the server and recomputes,
and that moving a control in the page changes the server's state and the scene. Skips only where no
Chromium is installed (``.ci/run`` installs it) or Playwright is missing.
"""

import base64
import math
import os
import shutil
import socket
import time

import numpy as np
import pytest

from jax_acc.viz import page_probes

CHROMIUM = os.environ.get("JAX_ACC_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
try:
  from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - the test extra installs it
  sync_playwright = None

pytestmark = [
  pytest.mark.skipif(
    not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM} (apt-get install chromium)"
  ),
  pytest.mark.skipif(sync_playwright is None, reason="playwright is not installed"),
]

# WebGL through SwiftShader: headless, no GPU.
ARGS = page_probes.CHROMIUM_ARGS
VIEWPORT = {"width": 1280, "height": 800}
# The 3-D view between the docked panels (left: profiles, right: controls) at VIEWPORT.
CANVAS_REGION = (450, 150, 880, 790)  # left, top, right, bottom


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _wait(condition, timeout=30.0, what="condition"):
  end = time.monotonic() + timeout
  while time.monotonic() < end:
    if condition():
      return
    time.sleep(0.05)
  raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _pixels(page, path):
  """Screenshot through the DevTools protocol (Playwright's own waited ~15 s per first shot of
  a WebGL page here), saved to ``path``; returns the 3-D view's pixels (H, W, 3) int."""
  from PIL import Image

  data = page.context.new_cdp_session(page).send("Page.captureScreenshot", {"format": "png"})
  path.write_bytes(base64.b64decode(data["data"]))
  return np.asarray(Image.open(path).convert("RGB").crop(CANVAS_REGION)).astype(int)


def _near(img, colour, tol=40):
  return int((np.abs(img - np.array(colour)).sum(axis=-1) < tol).sum())


_TREE_CHECKSUM = page_probes.TREE_CHECKSUM


@pytest.fixture(scope="module")
def viewer():
  import jax_acc
  from jax_acc.viz.app import Viewer

  v = Viewer(port=_free_port(), playback=False)
  # Closing in on the paper's obstacle 4, steering left a little: safe and unsafe states.
  v.set_state(jax_acc.State(x=62.0, y=0.0, theta=0.05, delta=0.08, v=5.0, a=0.0), 5.0)
  assert v.output.collision.any() and not v.output.collision.all()
  yield v
  v.stop()


@pytest.fixture(scope="module")
def page(viewer):
  with sync_playwright() as p:
    browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(viewer.url)
    yield page
    browser.close()


def _connected(page, viewer):
  page.get_by_text("Connected", exact=True).wait_for(timeout=30_000)
  _wait(lambda: len(viewer.server.get_clients()) == 1, what="the websocket client")
  m, n1 = viewer.output.collision.shape
  # three.js drew the tree's points (not culled, not still loading).
  page.wait_for_function(
    f"() => window.__viserTestpoints && window.__viserTestpoints.rendererInfo.render.points "
    f">= {m * n1}",
    timeout=30_000,
  )
  # The "software WebGL" notice: closed by a script click (Playwright's click waited ~15 s).
  page.evaluate(
    "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
  )


def _settled_pixels(page, path, timeout=30.0):
  """Screenshots until the tree's safe and unsafe colours show (the scene fades in)."""
  from jax_acc.viz import scene

  end = time.monotonic() + timeout
  while True:
    img = _pixels(page, path)
    if (_near(img, scene.SAFE) > 150 and _near(img, scene.UNSAFE) > 50) or time.monotonic() > end:
      return img
    time.sleep(0.5)


def test_page_connects_and_renders_the_tree(page, viewer, tmp_path):
  from jax_acc.viz import scene

  _connected(page, viewer)
  nodes = page.evaluate("() => Object.keys(window.__viserSceneTree.getState())")
  for name in (
    "/tree/states",
    "/tree/branches",
    "/tree/first_collision",
    "/tree/safe_progress",
    "/ego/body",
    "/ego/ellipse",
    "/reference",
    "/obstacles/3/box",
  ):
    assert name in nodes
  img = _settled_pixels(page, tmp_path / "viewer.png")
  assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 200  # not blank
  assert _near(img, scene.SAFE) > 150, "safe (green) tree states not visible"
  assert _near(img, scene.UNSAFE) > 50, "unsafe (red) tree states not visible"
  assert _near(img, scene.OBSTACLE, 60) > 200, "obstacle not visible"


_PROJECT = """([name, lx, ly, lz]) => {
  const m = window.__viserMutable;
  const p = m.camera.position.clone().set(lx, ly, lz);
  m.nodeRefFromName[name].localToWorld(p);
  p.project(m.camera);
  const r = m.canvas.getBoundingClientRect();
  return [r.left + (p.x + 1) / 2 * r.width, r.top + (1 - p.y) / 2 * r.height];
}"""


def test_dragging_an_obstacle_gizmo_moves_it_on_the_server(page, viewer):
  _connected(page, viewer)
  k = 3  # the paper's obstacle 4, ahead of the car
  x0, y0 = viewer.boxes[k, :2]
  s_before = float(viewer.output.s_safe)
  client = next(iter(viewer.server.get_clients().values()))
  client.camera.position = (x0 - 4.0, y0 - 8.0, 9.0)  # position first: look_at turns it
  client.camera.look_at = (x0, y0, 0.0)
  left, top, right, bottom = CANVAS_REGION
  centre = lambda: page.evaluate(_PROJECT, [f"/obstacles/{k}", 0.0, 0.0, 0.0])
  inside = lambda p: left + 100 < p[0] < right - 100 and top + 100 < p[1] < bottom - 100
  _wait(lambda: inside(centre()), timeout=10.0, what="the camera to look at the obstacle")
  time.sleep(0.5)
  # Grab the gizmo's x arrow and pull it 1.5 m toward the car.
  along = 0.6 * viewer.gizmos[k].scale
  start = page.evaluate(_PROJECT, [f"/obstacles/{k}", along, 0.0, 0.0])
  end = page.evaluate(_PROJECT, [f"/obstacles/{k}", along - 1.5, 0.0, 0.0])
  page.mouse.move(*start)
  page.mouse.down()
  for i in range(1, 11):
    page.mouse.move(
      start[0] + (end[0] - start[0]) * i / 10, start[1] + (end[1] - start[1]) * i / 10
    )
    time.sleep(0.05)
  page.mouse.up()
  _wait(lambda: viewer.boxes[k, 0] < x0 - 1.0, what="the server to see the dragged obstacle")
  assert viewer.boxes[k, 0] == pytest.approx(x0 - 1.5, abs=0.3)
  assert viewer.boxes[k, 1] == pytest.approx(y0, abs=0.05)  # along x only
  _wait(lambda: float(viewer.output.s_safe) < s_before - 0.5, what="a recompute with it")
  viewer.frame_camera()


def test_moving_a_control_changes_server_state_and_scene(page, viewer, tmp_path):
  _connected(page, viewer)
  viewer.frame_camera()
  before_updates = viewer.updates
  before_tree = viewer.output.tree.copy()
  before_sum = page.evaluate(_TREE_CHECKSUM)
  before_img = _settled_pixels(page, tmp_path / "before.png")
  label = page.locator("label", has_text="steering angle")
  row = page.locator("div", has=label).filter(has=page.get_by_role("slider")).last
  thumb = row.get_by_role("slider")
  delta_max = float(thumb.get_attribute("aria-valuemax"))
  thumb.focus()
  start = time.perf_counter()
  page.keyboard.press("End")  # full left lock
  _wait(
    lambda: viewer.inputs_used[0].delta == pytest.approx(math.radians(delta_max), abs=1e-6),
    what="the server to recompute for the new steering angle",
  )
  served = time.perf_counter()
  page.wait_for_function(f"() => ({_TREE_CHECKSUM})() !== {before_sum}", timeout=10_000)
  round_trip = time.perf_counter() - start
  assert viewer.updates > before_updates
  assert viewer.controls["delta"].value == delta_max
  assert not np.allclose(viewer.output.tree, before_tree)
  # The tree bends left: its states end further left than before.
  assert viewer.output.tree[:, -1, 1].mean() > before_tree[:, -1, 1].mean() + 0.1
  time.sleep(0.5)
  after_img = _pixels(page, tmp_path / "after.png")
  changed = (np.abs(after_img - before_img).sum(axis=-1) > 60).sum()
  assert changed > 500, f"only {changed} pixels of the scene changed"
  page.get_by_text(f"v_cmd {float(viewer.output.v_cmd):.2f} m/s").wait_for(timeout=10_000)
  print(
    f"browser round trip (key press to new tree in the page): {1e3 * round_trip:.0f} ms "
    f"(of which the server had the new output after {1e3 * (served - start):.0f} ms)"
  )


def test_a_recorded_scenario_in_the_page(page, viewer, tmp_path):
  """The same page after the viewer switches to the ACC's run on NGSIM US-101 (the closed loop
  of ``jax-acc view --scenario FILE.xml``): the road users, their ghosts, the true boxes ahead
  and the lanes reach the page, the static obstacles' gizmos leave it, and the pixels show the
  road users and the ghosts (the camera framed on the ego)."""
  from pathlib import Path

  from jax_acc.viz import playback, scene

  assert scene.PREDICTED == (255, 127, 14)  # orange, what the pixels below look for

  _connected(page, viewer)
  path = Path(__file__).resolve().parents[2] / "data" / "commonroad" / "USA_US101-3_3_T-1.xml"
  viewer.set_recording(playback.recorded_loop(path, "acc"))
  viewer.show_instant(0.15)
  names = lambda: set(page.evaluate("() => Object.keys(window.__viserSceneTree.getState())"))
  want = {"/traffic/now/0", "/traffic/predicted/0", "/traffic/truth_ahead", "/lanes"}
  _wait(lambda: want <= names() and "/obstacles/0" not in names(), what="the recorded scene")
  assert viewer.output.collision.any()  # the car ahead: unsafe states at t = 0.15 s
  img = _settled_pixels(page, tmp_path / "recorded.png")
  assert _near(img, scene.OBSTACLE, 60) > 200, "road users not visible"
  # The ghosts' thin outlines blend with the white ground: orange hues (no other node has them;
  # about 1,000 such pixels here, 12 in the whole paper screenshot docs/viewer.png).
  r, g, b = img[..., 0], img[..., 1], img[..., 2]
  assert ((r >= 235) & (g - b >= 30) & (r - g >= 30)).sum() > 200, "ghosts not visible"
