"""Scan to boxes: hand cases (an L-shaped partial view, a face seen head-on, two boxes touching
in the scan, a box occluded by another, points at the range limit, the capacity) and the
containment of every cluster's points, checked in numpy."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.sim import lidar, perception
from jax_acc.sim.params import ClusterParams, LidarParams

EXACT = LidarParams(range_noise=0.0, dropout=0.0)
NOISY = LidarParams()
RULES = ClusterParams()
ORIGIN = jnp.asarray([0.0, 0.0, 0.0])  # the sensor's pose


def _run(params, rules, boxes, key):
  boxes = jnp.asarray(boxes, jnp.float32)
  scan = lidar.cast(ORIGIN, boxes, jnp.ones(boxes.shape[0], bool), params, key)
  return scan, perception.detect(scan, params, rules)


_exact = jax.jit(lambda boxes: _run(EXACT, RULES, boxes, jax.random.key(0)))
_detect = jax.jit(lambda scan: perception.detect(scan, EXACT, RULES))
_noisy = jax.jit(jax.vmap(lambda boxes, key: _run(NOISY, RULES, boxes, key), in_axes=(None, 0)))


def inside(points, box, tol=1e-5):
  """(P,) bool: the points lie in the box (numpy, float64)."""
  x, y, yaw, length, width = (float(v) for v in box)
  d = np.asarray(points, np.float64) - [x, y]
  u = d[:, 0] * math.cos(yaw) + d[:, 1] * math.sin(yaw)
  v = -d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw)
  return (np.abs(u) <= length / 2 + tol) & (np.abs(v) <= width / 2 + tol)


def coverage(truth, box, n=60):
  """Fraction of the true box's area inside ``box`` (an n x n grid of the true box)."""
  x, y, yaw, length, width = truth
  s = (np.arange(n) + 0.5) / n - 0.5
  u, v = np.meshgrid(s * length, s * width)
  c, si = math.cos(yaw), math.sin(yaw)
  pts = np.stack([x + c * u - si * v, y + si * u + c * v], -1).reshape(-1, 2)
  return inside(pts, box).mean()


def test_l_shaped_view_gives_the_true_box():
  truth = [3.0, 1.0, 0.5, 0.4, 0.25]  # two faces in view
  scan, det = _exact(jnp.asarray([truth]))
  assert int(det.valid.sum()) == 1
  box = np.asarray(det.boxes[0])
  pts = np.asarray(scan.points)[np.asarray(scan.hit)]
  assert inside(pts, box).all()
  # the yaw modulo a quarter turn: measured 1.65 deg off (the 1-degree grid, and the closeness
  # criterion's pull toward the long face, 18 of the 23 points)
  err = (box[2] - truth[2] + math.pi / 4) % (math.pi / 2) - math.pi / 4
  assert abs(err) <= math.radians(2.0)
  # both faces are seen: the box covers the truth, with at most the margin and grid in excess
  assert coverage(truth, box) > 0.97
  area = box[3] * box[4]
  assert area < (0.4 + 2 * RULES.margin + 0.02) * (0.25 + 2 * RULES.margin + 0.02)


def test_face_seen_head_on_is_extended_away_from_the_sensor():
  truth = [2.0, 0.0, 0.0, 0.5, 0.3]  # only the face x = 1.75 is seen (edge-on sides)
  scan, det = _exact(jnp.asarray([truth]))
  assert int(det.valid.sum()) == 1
  box = np.asarray(det.boxes[0])
  near = box[0] - box[3] / 2 if abs(math.cos(box[2])) > 0.5 else box[0] - box[4] / 2
  far = box[0] + box[3] / 2 if abs(math.cos(box[2])) > 0.5 else box[0] + box[4] / 2
  assert abs(near - (1.75 - RULES.margin)) < 1e-4  # the seen face, moved out by the margin
  assert abs(far - (1.75 + RULES.min_extent + RULES.margin)) < 1e-4  # depth: min_extent
  assert inside(np.asarray(scan.points)[np.asarray(scan.hit)], box).all()


def test_two_boxes_touching_in_the_scan_are_two_clusters():
  # b hides behind a's edge: neighbouring beams jump 1 m in depth
  a = [2.0, 0.0, 0.0, 0.2, 0.6]
  b = [3.0, 0.5, 0.0, 0.2, 0.8]
  scan, det = _exact(jnp.asarray([a, b]))
  assert int(det.valid.sum()) == 2
  label, cluster = np.asarray(scan.label), np.asarray(det.cluster)
  for k in (0, 1):  # each true box's returns are one cluster, and no other box's
    ids = set(cluster[(label == k) & np.asarray(scan.hit)])
    assert len(ids) == 1
  assert set(cluster[label == 0]) != set(cluster[label == 1])
  assert int(det.n_points[0]) == int((label == 0).sum())  # the nearer is slot 0


def test_boxes_side_by_side_are_one_conservative_cluster():
  a = [2.0, -0.2, 0.0, 0.2, 0.4]
  b = [2.0, 0.2, 0.0, 0.2, 0.4]  # touching a: one face, one cluster, one box around both
  scan, det = _exact(jnp.asarray([a, b]))
  assert int(det.valid.sum()) == 1
  assert inside(np.asarray(scan.points)[np.asarray(scan.hit)], np.asarray(det.boxes[0])).all()


def test_occluded_box_is_not_reported():
  front = [2.0, 0.0, 0.0, 0.2, 1.0]
  hidden = [4.0, 0.0, 0.0, 0.4, 0.5]
  _, det = _exact(jnp.asarray([front, hidden]))
  assert int(det.valid.sum()) == 1
  box = np.asarray(det.boxes[0])
  # the front face, its depth extended to min_extent: 0.08 + 2 * 0.02 of the 0.2 m seen face-on
  assert abs(coverage(front, box) - (RULES.min_extent + RULES.margin) / 0.2) < 0.02
  assert coverage(hidden, box) == 0.0


def test_points_at_the_range_limit():
  # a 3 m face across the 45-degree beam, 9.95 m away there: the beams within acos(9.95 / 10)
  # = 5.7 deg of it return (about 46 of the 69 that meet the face), the others are beyond 10 m
  d = (9.95 + 0.1) / math.sqrt(2.0)
  truth = [d, d, math.pi / 4, 0.2, 3.0]
  scan, det = _exact(jnp.asarray([truth]))
  hit = np.asarray(scan.hit)
  assert 40 <= hit.sum() <= 50 and np.all(np.asarray(scan.ranges)[hit] <= EXACT.range_max)
  assert int(det.valid.sum()) == 1
  assert inside(np.asarray(scan.points)[hit], np.asarray(det.boxes[0])).all()
  _, gone = _exact(jnp.asarray([[11.0, 0.0, 0.0, 1.0, 1.0]]))  # wholly beyond: nothing
  assert int(gone.valid.sum()) == 0


def test_noisy_scans_every_point_is_inside_its_box():
  rng = np.random.default_rng(2)
  boxes = np.stack(
    [rng.uniform(1, 8, 8), rng.uniform(-5, 5, 8), rng.uniform(-3, 3, 8),
     rng.uniform(0.1, 0.5, 8), rng.uniform(0.1, 0.4, 8)], -1,
  )  # fmt: skip
  scans, dets = _noisy(jnp.asarray(boxes, jnp.float32), jax.random.split(jax.random.key(1), 6))
  checked = 0
  for i in range(6):
    cluster, pts = np.asarray(dets.cluster[i]), np.asarray(scans.points[i])
    for c in np.unique(cluster[cluster >= 0]):
      assert inside(pts[cluster == c], np.asarray(dets.boxes[i, c])).all()
      checked += 1
    assert np.all(np.asarray(dets.n_points[i])[np.asarray(dets.valid[i])] > 0)
  assert checked > 6 * 5


_capped = jax.jit(
  lambda boxes: _run(EXACT, RULES.replace(max_clusters=2), boxes, jax.random.key(0))
)


def test_capacity_keeps_the_nearest():
  boxes = [[d, 0.0, 0.0, 0.2, 0.2] for d in (5.0,)] + [
    [3.0, 2.0, 0.0, 0.2, 0.2],
    [1.5, -1.0, 0.0, 0.2, 0.2],
  ]
  scan, det = _capped(jnp.asarray(boxes))
  assert int(det.n_dropped) == 1 and bool(det.valid.all())
  assert np.linalg.norm(np.asarray(det.boxes[0, :2])) < np.linalg.norm(np.asarray(det.boxes[1, :2]))
  assert np.all(np.asarray(det.cluster)[np.asarray(scan.label) == 0] == -1)  # the farthest


@pytest.mark.parametrize(
  "bad", [dict(fit="hull"), dict(max_clusters=0), dict(min_extent=0.0), dict(margin=-1.0)]
)
def test_bad_rules_name_the_field(bad):
  with pytest.raises(ValueError, match=next(iter(bad))):
    ClusterParams(**bad)


def test_free_beams_between_two_returns_split_them():
  # about 3 deg apart in the scan, 2.5 m and 3.2 m away, the beams between them return nothing
  # (with no limit on skipped beams the threshold over that gap is metres and joins them: one
  # cluster, measured)
  a = [3.3, 0.1, 0.0, 0.2, 0.2]
  b = [2.5, 0.4, 0.5, 0.2, 0.2]
  scan, det = _exact(jnp.asarray([a, b]))
  assert int(det.valid.sum()) == 2
  for k in (0, 1):
    ids = set(np.asarray(det.cluster)[np.asarray(scan.label) == k])
    assert len(ids) == 1 and -1 not in ids


def test_dropouts_inside_an_object_do_not_split_it():
  scan, det = _exact(jnp.asarray([[2.0, 0.0, 0.0, 0.2, 0.6]]))
  scan = dataclasses.replace(scan, hit=scan.hit.at[jnp.argmax(scan.hit) + 5].set(False))
  det = _detect(scan)
  assert int(det.valid.sum()) == 1
