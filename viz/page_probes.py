"""What the browser tests and the latency benchmark run in (and evaluate on) the viewer page.

``CHROMIUM_ARGS`` launch headless Debian Chromium without a sandbox or GPU (WebGL falls back to
SwiftShader); ``TREE_CHECKSUM`` is a JavaScript function returning a checksum of the trajectory
tree's point bytes in the page's scene (``null`` before the tree arrives), so a test can wait
until a recomputed tree has reached the page.
"""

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
