"""Lidar perception against the true boxes: coverage, IoU, false and missed objects.

Random scenes for each vehicle preset (its lidar, ``ClusterParams`` and object sizes: the fault
sweeps' 1-4 m by 1-3 m boxes, yaw within +-0.8 rad, scaled by vehicle length for the rc car),
K boxes placed uniformly ahead of the sensor within 0.9 of its range. For every true box in
view (a beam of the scan of that box alone would return from it):

* coverage: the fraction of its area inside the union of the detected boxes;
* IoU: with the detected box that overlaps it most;
* missed: no detected box overlaps it;
* splits: detected boxes that overlap it.

Each detected box that overlaps no true box is a false object. Boxes are binned by the distance
of their centre from the sensor (quarters of the range) and by occlusion: the fraction of their
own beams (those of the scan of the box alone) that meet another box first; a hidden box (all of
them do) cannot be detected and is counted as missed. Areas are exact
polygon areas (shapely).

  .venv/bin/python benchmarks/lidar_quality.py            # about 10 s on 2 cores

It prints markdown tables and writes benchmarks/results/lidar_quality.json.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from jax_acc.sim import lidar, perception
from jax_acc.sim.params import ClusterParams, LidarParams

SCALE = {"passenger": 1.0, "rc_car": 0.4 / 5.089}  # rc car length / passenger length
OCCLUSION = (
  ("visible", 0.0, 0.0),
  ("occluded <= 50 %", 0.0, 0.5),
  ("occluded 50-99 %", 0.5, 0.999),
  ("hidden (100 %)", 0.999, 1.0),
)


def scenes(rng, n, k, preset):
  s, r = SCALE[preset], LidarParams.preset(preset).range_max
  x = rng.uniform(0.05 * r, 0.9 * r, (n, k))
  y = rng.uniform(-0.3, 0.3, (n, k)) * r
  return np.stack(
    [x, y, rng.uniform(-0.8, 0.8, (n, k)), rng.uniform(1, 4, (n, k)) * s,
     rng.uniform(1, 3, (n, k)) * s], -1,
  )  # fmt: skip


def polygon(box):
  x, y, yaw, length, width = box
  c, s = math.cos(yaw), math.sin(yaw)
  return Polygon(
    [(x + a * length / 2 * c - b * width / 2 * s, y + a * length / 2 * s + b * width / 2 * c)
     for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
  )  # fmt: skip


def make_run(preset, fit):
  lp, cp = LidarParams.preset(preset), ClusterParams.preset(preset).replace(fit=fit)
  pose = jnp.asarray([0.0, 0.0, 0.0])

  def one(boxes, key):
    k = boxes.shape[0]
    scan = lidar.cast(pose, boxes, jnp.ones(k, bool), lp, key)
    det = perception.detect(scan, lp, cp)
    alone = jax.vmap(lambda v: lidar.cast(pose, boxes, v, lp, key).label)(jnp.eye(k, dtype=bool))
    own = jnp.sum(alone == jnp.arange(k)[:, None], axis=1)  # beams of each box alone
    seen = jnp.sum(
      (alone == jnp.arange(k)[:, None]) & (scan.label[None] == jnp.arange(k)[:, None]), 1
    )
    return det.boxes, det.valid, own, seen

  return jax.jit(jax.vmap(one)), lp


def evaluate(preset, fit, n, k, seed):
  run, lp = make_run(preset, fit)
  boxes = scenes(np.random.default_rng(seed), n, k, preset)
  keys = jax.random.split(jax.random.key(seed), n)
  t = time.perf_counter()
  out = jax.block_until_ready(run(jnp.asarray(boxes, jnp.float32), keys))
  elapsed = time.perf_counter() - t
  det_boxes, det_valid, own, seen = (np.asarray(x) for x in out)
  rows, false, n_det = [], 0, 0
  for i in range(n):
    dets = [polygon(b) for b, v in zip(det_boxes[i], det_valid[i], strict=True) if v]
    truths = [polygon(b) for b in boxes[i]]
    n_det += len(dets)
    false += sum(not any(d.intersects(t) for t in truths) for d in dets)
    union = unary_union(dets) if dets else None
    for j, truth in enumerate(truths):
      if own[i, j] == 0:
        continue  # not in view
      hits = [d for d in dets if d.intersects(truth)]
      rows.append(
        dict(
          distance=float(np.hypot(*boxes[i, j, :2])) / lp.range_max,
          occluded=1.0 - seen[i, j] / own[i, j],
          coverage=union.intersection(truth).area / truth.area if union else 0.0,
          iou=max((d.intersection(truth).area / d.union(truth).area for d in hits), default=0.0),
          missed=not hits,
          splits=len(hits),
        )
      )
  return rows, dict(false=false, detections=n_det, scenes=n, boxes=n * k, seconds=elapsed)


def summary(rows):
  if not rows:
    return dict(n=0)
  col = lambda key: np.asarray([r[key] for r in rows], float)
  return dict(
    n=len(rows),
    coverage_mean=float(col("coverage").mean()),
    coverage_p10=float(np.quantile(col("coverage"), 0.1)),
    iou_mean=float(col("iou").mean()),
    missed=float(col("missed").mean()),
    splits_mean=float(col("splits").mean()),
  )


def bands(rows):
  out = {}
  for q in range(4):
    out[f"distance {q * 25}-{q * 25 + 25} %"] = summary(
      [r for r in rows if q / 4 <= r["distance"] < (q + 1) / 4]
    )
  for name, lo, hi in OCCLUSION:
    sel = [r for r in rows if (r["occluded"] == 0.0 if hi == 0.0 else lo < r["occluded"] <= hi)]
    out[name] = summary(sel)
  out["all"] = summary(rows)
  return out


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--scenes", type=int, default=200)
  ap.add_argument("--boxes", type=int, default=8)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out", default="benchmarks/results/lidar_quality.json")
  args = ap.parse_args()
  results = dict(
    machine=dict(python=platform.python_version(), jax=jax.__version__, cpu=platform.processor()),
    settings=vars(args),
    runs={},
  )
  for preset in ("rc_car", "passenger"):
    for fit in ("closeness", "area"):
      rows, totals = evaluate(preset, fit, args.scenes, args.boxes, args.seed)
      table = bands(rows)
      name = f"{preset} {fit}"
      results["runs"][name] = dict(totals=totals, bands=table)
      print(f"\n### {name}: {totals['false']} false of {totals['detections']} detected boxes "
            f"({totals['scenes']} scenes, {totals['boxes']} true boxes)\n")  # fmt: skip
      print(
        "| true boxes | n | coverage mean | coverage p10 | IoU mean | missed | detections each |"
      )
      print("|---|---|---|---|---|---|---|")
      for band, s in table.items():
        if s["n"]:
          print(f"| {band} | {s['n']} | {s['coverage_mean']:.3f} | {s['coverage_p10']:.3f} | "
                f"{s['iou_mean']:.3f} | {100 * s['missed']:.1f} % | {s['splits_mean']:.2f} |")  # fmt: skip
  Path(args.out).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
  main()
