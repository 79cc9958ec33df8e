"""Update latency of the viewer (``jax-acc view``) after warm-up, with a headless Chromium
connected, and the screenshot docs/viewer.png.

    .venv/bin/python benchmarks/viewer_latency.py [--updates 200] [--screenshot docs/viewer.png]

One update is what every control change costs on the server: read the controls, the jitted
``compute_command``, build the scene (``jax_acc.viz.scene``) and send it with the three panels
(``Viewer.refresh``, timed inside). Three kinds of change are timed: the desired speed (the
profiles change, the tree does not), the steering angle (the tree changes) and a moved obstacle.
The browser round trip (a key press on the steering slider until the page holds the new tree)
is timed too; it includes the headless SwiftShader renderer's frames. With ``--screenshot`` the
paper scenario's closed loop is run first and shown at ``--time`` (compiles the loop: about a
minute here).
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time

import jax
import numpy as np

import jax_acc
from jax_acc.viz import page_probes, playback
from jax_acc.viz.app import Viewer

CHROMIUM = "/usr/bin/chromium"
ARGS = page_probes.CHROMIUM_ARGS

_TREE_CHECKSUM = page_probes.TREE_CHECKSUM


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _stats(name, seconds):
  ms = 1e3 * np.asarray(seconds)
  return (
    f"| {name} | {len(ms)} | {np.median(ms):.1f} | {np.percentile(ms, 90):.1f} | {ms.max():.1f} |"
  )


def _timed(viewer, change, count):
  """(filter, push) seconds of ``count`` updates, each after ``change(i)`` (applied quietly)."""
  viewer.latencies.clear()
  for i in range(count):
    viewer._quietly(lambda: change(i))
    viewer.refresh()
  return np.array(viewer.latencies)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--updates", type=int, default=200, help="timed updates per kind")
  parser.add_argument("--presses", type=int, default=20, help="timed browser round trips")
  parser.add_argument("--screenshot", help="save a screenshot of the viewer (PNG) here")
  parser.add_argument("--time", type=float, default=10.0, help="instant of the screenshot [s]")
  args = parser.parse_args(argv)
  from playwright.sync_api import sync_playwright

  load0 = os.getloadavg()[0]
  t0 = time.perf_counter()
  viewer = Viewer(port=_free_port(), playback=False)
  print(f"viewer up (filter compiled) in {time.perf_counter() - t0:.1f} s")
  if args.screenshot:
    t0 = time.perf_counter()
    viewer.set_recording(playback.closed_loop("paper", "acc"))
    print(f"closed loop (paper, acc) compiled and run in {time.perf_counter() - t0:.1f} s")
    viewer.show_instant(args.time)
  else:
    viewer.set_state(jax_acc.State(x=62.0, y=0.0, theta=0.05, delta=0.08, v=5.0), 5.0)
  viewer.frame_camera()
  try:
    with sync_playwright() as p:
      browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
      page = browser.new_page(viewport={"width": 1600, "height": 1000})
      m, n1 = viewer.output.collision.shape
      page_probes.open_page(page, viewer.url, m * n1)
      if args.screenshot:
        page_probes.settled_screenshot(page, args.screenshot)
        print(f"saved {args.screenshot}")

      c = viewer.controls
      v_des0, delta0, box0 = c["v_des"].value, c["delta"].value, viewer.boxes[0].copy()
      _timed(viewer, lambda i: setattr(c["v_des"], "value", 3.0 + 0.01 * (i % 100)), 20)
      runs = {
        "desired speed": _timed(
          viewer, lambda i: setattr(c["v_des"], "value", 3.0 + 0.01 * (i % 100)), args.updates
        ),
        "steering angle": _timed(
          viewer, lambda i: setattr(c["delta"], "value", -10.0 + 0.1 * (i % 200)), args.updates
        ),
        "obstacle moved": _timed(
          viewer,
          lambda i: viewer.boxes.__setitem__((0, 0), box0[0] + 0.01 * (i % 100)),
          args.updates,
        ),
      }
      viewer._quietly(
        lambda: (setattr(c["v_des"], "value", v_des0), setattr(c["delta"], "value", delta0))
      )
      viewer.boxes[0] = box0
      viewer.refresh()

      label = page.locator("label", has_text="steering angle")
      thumb = (
        page.locator("div", has=label)
        .filter(has=page.get_by_role("slider"))
        .last.get_by_role("slider")
      )
      thumb.focus()
      frame_ms = page.evaluate(
        "() => new Promise(done => { let n = 0; const t0 = "
        "performance.now(); const tick = () => (++n < 20) ? "
        "requestAnimationFrame(tick) : done((performance.now() - t0) / 20);"
        " requestAnimationFrame(tick); })"
      )
      trips = []
      for k in range(args.presses):
        before = page.evaluate(_TREE_CHECKSUM)
        start = time.perf_counter()
        page.keyboard.press("ArrowLeft" if k % 2 else "ArrowRight")
        page.wait_for_function(
          f"() => ({_TREE_CHECKSUM})() !== {before}", timeout=20_000, polling=10
        )
        trips.append(time.perf_counter() - start)
      browser.close()
  finally:
    viewer.stop()

  load1 = os.getloadavg()[0]
  print(
    f"\nmachine: {os.cpu_count()} CPU cores, load average {load0:.1f} before / "
    f"{load1:.1f} after (1 min); python {sys.version.split()[0]}, jax {jax.__version__}"
  )
  print("| update after warm-up | n | median ms | p90 ms | max ms |")
  print("|---|---|---|---|---|")
  for name, lat in runs.items():
    print(_stats(f"{name}: total", lat.sum(axis=1)))
    print(_stats(f"{name}: filter", lat[:, 0]))
    print(_stats(f"{name}: scene push", lat[:, 1]))
  print(_stats("browser round trip (key press to new tree in the page)", trips))
  print(f"(the page drew a frame every {frame_ms:.0f} ms: headless Chromium, SwiftShader)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
