"""One lidar frame: scan points coloured by cluster, the fitted boxes and the true boxes.

  .venv/bin/python benchmarks/lidar_figure.py --out docs/lidar_frame.png     # about 10 s

The rc car's sensor (``LidarParams.rc_car()``, ``ClusterParams.rc_car()``) at the origin looking
along +x, eight boxes of the fault sweeps' sizes (scaled to the rc car) from a fixed seed.
"""

from __future__ import annotations

import argparse
import math

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from lidar_quality import polygon, scenes  # noqa: E402  (the benchmarks folder)

from jax_acc.sim import lidar, perception  # noqa: E402
from jax_acc.sim.params import ClusterParams, LidarParams  # noqa: E402


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--seed", type=int, default=3)
  ap.add_argument("--out", default="docs/lidar_frame.png")
  args = ap.parse_args()
  lp, cp = LidarParams.rc_car(), ClusterParams.rc_car()
  boxes = scenes(np.random.default_rng(args.seed), 1, 8, "rc_car")[0]
  boxes[:, 0] *= 0.6  # nearer, so that the boxes are readable at this scale
  scan = lidar.cast(jnp.zeros(3), jnp.asarray(boxes, jnp.float32), jnp.ones(8, bool), lp,
                    jax.random.key(args.seed))  # fmt: skip
  det = perception.detect(scan, lp, cp)
  hit, pts, cluster = (np.asarray(x) for x in (scan.hit, scan.points, det.cluster))
  fig, ax = plt.subplots(figsize=(8, 5.5))
  for i, b in enumerate(boxes):
    x, y = polygon(b).exterior.xy
    ax.fill(x, y, color="0.8", label="true box" if i == 0 else None)
  cmap = plt.get_cmap("tab10")
  for c in np.unique(cluster[cluster >= 0]):
    sel = cluster == c
    ax.plot(pts[sel, 0], pts[sel, 1], ".", ms=3, color=cmap(c % 10))
  for i, (b, v) in enumerate(zip(np.asarray(det.boxes), np.asarray(det.valid), strict=True)):
    if v:
      x, y = polygon(b).exterior.xy
      ax.plot(x, y, "-", color="crimson", lw=1.2, label="fitted box" if i == 0 else None)
  ax.plot(pts[hit & (cluster < 0), 0], pts[hit & (cluster < 0), 1], "k.", ms=2)
  ax.plot([0], [0], "k^", ms=8, label="sensor")
  half = lp.fov / 2
  for a in (-half, half):
    ax.plot([0, 1.5 * math.cos(a)], [0, 1.5 * math.sin(a)], "k:", lw=0.8)
  ax.plot([], [], ".", color=cmap(0), label="returns (colour: cluster)")
  ax.set_aspect("equal")
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
  ax.set_title(
    f"rc-car lidar frame: {lp.n_beams} beams over {math.degrees(lp.fov):.0f} deg, "
    f"{int(hit.sum())} returns, {int(det.valid.sum())} boxes"
  )
  ax.legend(loc="upper left", fontsize=8)
  fig.tight_layout()
  fig.savefig(args.out, dpi=120)
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
