"""What the browser tests and the latency benchmark run in (and evaluate on) the viewer page.

``CHROMIUM_ARGS`` launch headless Debian Chromium without a sandbox or GPU (WebGL falls back to
SwiftShader); ``TREE_CHECKSUM`` is a JavaScript function returning a checksum of the trajectory
tree's point bytes in the page's scene (``null`` before the tree arrives), so a test can wait
until a recomputed tree has reached the page. ``open_page`` opens the viewer and waits for its
tree; ``settled_screenshot`` saves a screenshot of the page once the scene has faded in
(``benchmarks/viewer_latency.py``, ``viewer_screenshot.py``).
"""

from __future__ import annotations

import base64
import time
from pathlib import Path

CHROMIUM_ARGS = [
  "--no-sandbox",
  "--disable-gpu",
  "--disable-background-networking",
  "--use-angle=swiftshader",
  "--enable-unsafe-swiftshader",
]

TREE_CHECKSUM = """() => {
  const node = window.__viserSceneTree.getState()['/tree/states'];
  if (!node) return null;
  const p = node.message.props;
  const bytes = new Uint8Array(p.points.buffer, p.points.byteOffset, p.points.byteLength);
  let sum = 0;
  for (let i = 0; i < bytes.length; i++) sum = (sum * 31 + bytes[i]) % 1000000007;
  return sum;
}"""


def open_page(page, url: str, tree_points: int, timeout_ms: int = 60_000) -> None:
  """Opens the viewer at ``url`` in a Playwright ``page``: waits until it is connected and its
  scene holds the ``tree_points`` states of the tree (M (N+1)), then closes the notifications
  (they would cover the panel in screenshots)."""
  page.goto(url)
  page.get_by_text("Connected", exact=True).wait_for(timeout=timeout_ms)
  page.wait_for_function(
    "() => window.__viserTestpoints && window.__viserTestpoints"
    f".rendererInfo.render.points >= {tree_points}",
    timeout=timeout_ms,
  )
  page.evaluate(
    "() => document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
  )


def settled_screenshot(page, path: str | Path, timeout: float = 60.0) -> None:
  """Saves a PNG screenshot of a Playwright ``page`` to ``path`` once the scene has faded in
  (the tree's safe states' colour at full strength), through the DevTools protocol
  (Playwright's own capture waited ~15 s per first shot of a WebGL page here).

  Raises:
    RuntimeError: the scene did not fade in within ``timeout`` seconds.
  """
  import numpy as np
  from PIL import Image

  from jax_acc.viz import scene

  path, end = Path(path), time.monotonic() + timeout
  while True:
    data = page.context.new_cdp_session(page).send("Page.captureScreenshot", {"format": "png"})
    path.write_bytes(base64.b64decode(data["data"]))
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    if (np.abs(img - np.array(scene.SAFE)).sum(axis=-1) < 30).sum() > 300:
      return
    if time.monotonic() > end:
      raise RuntimeError("the scene did not fade in")
    time.sleep(1.0)
