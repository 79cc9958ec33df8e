"""A screenshot of the viewer (``jax-acc view --scenario FILE.xml``) on a recorded CommonRoad
scenario at one instant of the ACC's closed loop, in headless Chromium (Playwright).

    .venv/bin/python benchmarks/viewer_screenshot.py data/commonroad/USA_US101-3_3_T-1.xml --time 0.15 --out docs/viewer_recorded.png

The viewer runs the closed loop as ``jax-acc view`` does (``jax_acc.viz.playback.recorded_loop``),
is put at ``--time`` on its timeline with the prediction drawn as ``--view`` says, and the page
is captured once the scene has faded in. Prints the instant's filter figures.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time

from jax_acc.viz import page_probes, playback, scene
from jax_acc.viz.app import Viewer

CHROMIUM = "/usr/bin/chromium"


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("scenario", help="a CommonRoad scenario file")
  parser.add_argument("--time", type=float, default=0.15, help="instant of the screenshot [s]")
  parser.add_argument("--view", choices=scene.PREDICTION_VIEWS, default="ghosts")
  parser.add_argument("--out", default="docs/viewer_recorded.png")
  args = parser.parse_args(argv)
  from playwright.sync_api import sync_playwright

  viewer = Viewer(scenario=args.scenario, port=_free_port(), playback=False)
  try:
    t0 = time.perf_counter()
    rec = playback.recorded_loop(viewer.recorded, "acc")
    print(f"{rec.label}: compiled and run in {time.perf_counter() - t0:.1f} s")
    viewer.set_recording(rec)
    viewer._quietly(lambda: setattr(viewer.controls["prediction_view"], "value", args.view))
    viewer.show_instant(args.time)
    viewer.frame_camera()
    out = viewer.output
    print(
      f"t = {viewer.world_time:.2f} s: v = {viewer.inputs_used[0].v:.2f} m/s, s_safe = "
      f"{float(out.s_safe):.2f} m, colliding states {int(out.collision.sum())}/{out.collision.size}"
    )
    with sync_playwright() as p:
      browser = p.chromium.launch(executable_path=CHROMIUM, args=page_probes.CHROMIUM_ARGS)
      page = browser.new_page(viewport={"width": 1600, "height": 1000})
      m, n1 = out.collision.shape
      page_probes.open_page(page, viewer.url, m * n1)
      viewer.frame_camera()
      page_probes.settled_screenshot(page, args.out)
      browser.close()
    print(f"saved {args.out}")
  finally:
    viewer.stop()
  return 0


if __name__ == "__main__":
  sys.exit(main())
