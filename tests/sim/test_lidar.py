"""The simulated lidar against an independent float64 numpy ray caster (loops over beams, boxes
and edges: ray-segment intersections, not the slab test), and its noise, dropout, range limits
and occlusion."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.sim import lidar
from jax_acc.sim.params import LidarParams

EXACT = LidarParams(range_noise=0.0, dropout=0.0, n_beams=181)


def numpy_cast(pose, boxes, valid, params):
  """(ranges, labels): the first box edge each beam meets, by ray-segment intersection."""
  x0, y0, yaw0 = (float(v) for v in pose)
  n = params.n_beams
  ranges, labels = np.full(n, np.inf), np.full(n, -1)
  for i in range(n):
    phi = yaw0 - params.fov / 2 + params.fov * i / (n - 1)
    dx, dy = math.cos(phi), math.sin(phi)
    for k, (cx, cy, yaw, length, width) in enumerate(np.asarray(boxes, np.float64)):
      if not valid[k]:
        continue
      c, s = math.cos(yaw), math.sin(yaw)
      corners = [
        (
          cx + su * length / 2 * c - sw * width / 2 * s,
          cy + su * length / 2 * s + sw * width / 2 * c,
        )
        for su, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))
      ]
      for e in range(4):
        (ax, ay), (bx, by) = corners[e], corners[(e + 1) % 4]
        ex, ey = bx - ax, by - ay
        den = dx * ey - dy * ex
        if abs(den) < 1e-15:
          continue
        t = ((ax - x0) * ey - (ay - y0) * ex) / den  # along the ray
        u = ((ax - x0) * dy - (ay - y0) * dx) / den  # along the edge
        if t >= 0 and 0 <= u <= 1 and t < ranges[i]:
          ranges[i], labels[i] = t, k
  inside = (ranges < params.range_min) | (ranges > params.range_max)
  ranges[inside], labels[inside] = np.inf, -1
  return ranges, labels


def random_scenes(rng, n, k):
  boxes = np.stack(
    [
      rng.uniform(-6, 6, (n, k)),
      rng.uniform(-6, 6, (n, k)),
      rng.uniform(-math.pi, math.pi, (n, k)),
      rng.uniform(0.1, 2.0, (n, k)),
      rng.uniform(0.1, 1.5, (n, k)),
    ],
    axis=-1,
  )
  poses = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)], -1)
  valid = rng.uniform(size=(n, k)) < 0.85
  return poses, boxes, valid


@jax.jit
def _cast_exact(poses, boxes, valid):
  keys = jax.random.split(jax.random.key(0), poses.shape[0])
  return jax.vmap(lambda p, b, v, k: lidar.cast(p, b, v, EXACT, k))(poses, boxes, valid, keys)


@jax.jit
def _cast_default(pose, boxes, valid, key):
  return lidar.cast(pose, boxes, valid, LidarParams(), key)


def test_cast_matches_numpy_ray_caster():
  rng = np.random.default_rng(1)
  poses, boxes, valid = random_scenes(rng, 12, 6)
  # a sensor inside a box sees nothing from it: keep the origins outside (numpy says t = exit)
  scans = _cast_exact(jnp.asarray(poses, jnp.float32), jnp.asarray(boxes, jnp.float32), valid)
  ranges, labels, hits = np.asarray(scans.ranges), np.asarray(scans.label), np.asarray(scans.hit)
  n_hit = n_cmp = 0
  for i in range(len(poses)):
    inside = [
      abs(math.cos(b[2]) * (poses[i, 0] - b[0]) + math.sin(b[2]) * (poses[i, 1] - b[1])) < b[3] / 2
      and abs(-math.sin(b[2]) * (poses[i, 0] - b[0]) + math.cos(b[2]) * (poses[i, 1] - b[1]))
      < b[4] / 2
      for b in boxes[i]
    ]
    if any(inside[k] and valid[i, k] for k in range(6)):
      continue
    ref_r, ref_l = numpy_cast(poses[i], boxes[i], valid[i], EXACT)
    n_cmp += 1
    # float32 against float64: measured max error 1.3e-5 m over these scenes
    np.testing.assert_allclose(ranges[i][np.isfinite(ref_r)], ref_r[np.isfinite(ref_r)], atol=5e-5)
    np.testing.assert_array_equal(hits[i], np.isfinite(ref_r))
    same = labels[i] == ref_l
    assert same.mean() > 0.99  # measured 1.0; a tie at a shared corner may label either box
    n_hit += int(np.isfinite(ref_r).sum())
  assert n_cmp >= 8 and n_hit > 300  # the comparison reaches many returns


def test_occlusion_hides_the_box_behind():
  front = [2.0, 0.0, 0.0, 0.2, 1.0]
  behind = [4.0, 0.0, 0.0, 0.4, 0.6]  # wholly in the shadow of ``front``
  aside = [4.0, 2.5, 0.0, 0.4, 0.6]
  scan = _cast_exact(
    jnp.zeros((1, 3)), jnp.asarray([[front, behind, aside]]), jnp.ones((1, 3), bool)
  )
  labels = np.asarray(scan.label[0])
  assert 1 not in labels and (labels == 0).sum() > 5 and (labels == 2).sum() > 0
  # the front box's face is at x = 1.9: ranges along beam angle phi are 1.9 / cos(phi)
  r, a = np.asarray(scan.ranges[0])[labels == 0], np.asarray(scan.angles[0])[labels == 0]
  np.testing.assert_allclose(r, 1.9 / np.cos(a), atol=1e-5)


def test_range_limits_noise_and_dropout():
  params = LidarParams()
  # the sensor at x = 0.2; a face at x = 10.1 straight ahead is 9.9 m away (in range), one
  # at y = 10.3 straight left 10.3 m (beyond range_max = 10)
  near = [10.15, 0.0, 0.0, 0.1, 0.5]
  far = [0.2, 10.5, 0.0, 4.0, 0.4]
  keys = jax.random.split(jax.random.key(3), 64)
  scans = jax.vmap(
    lambda k: _cast_default(
      jnp.asarray([0.2, 0.0, 0.0]), jnp.asarray([near, far]), jnp.asarray([True, True]), k
    )
  )(keys)
  label, hit, ranges = np.asarray(scans.label), np.asarray(scans.hit), np.asarray(scans.ranges)
  assert not np.any(label == 1)  # beyond range: no return
  on = label == 0
  assert on.sum() > 64 * 8
  true_r = np.broadcast_to(9.9 / np.cos(np.asarray(scans.angles)), on.shape)
  err = ranges[on & hit] - true_r[on & hit]
  # about 700 samples: the standard deviation is estimated within about 3 %
  assert abs(err.std() - params.range_noise) < 0.2 * params.range_noise
  assert abs(err.mean()) < 0.2 * params.range_noise
  rate = 1.0 - hit[on].mean()  # dropout 1 %
  assert 0.0 < rate < 0.05
  assert np.all(np.isinf(ranges[~hit]))


def test_dropout_rate_and_mount():
  params = LidarParams(dropout=0.3, range_noise=0.0)
  wall = jnp.asarray([[3.0, 0.0, 0.0, 0.2, 20.0]])
  f = jax.jit(
    lambda k: lidar.cast(lidar.sensor_pose(1.0, 0.0, 0.0, params), wall, [True], params, k)
  )
  scan = f(jax.random.key(0))
  on = np.asarray(scan.label) == 0
  assert abs((1 - np.asarray(scan.hit)[on].mean()) - 0.3) < 0.06  # 500+ beams: 3 sigma ~ 0.06
  # the sensor sits mount_x = 0.2 ahead of the centre of mass: the face at x = 2.9 is 1.7 ahead
  centre = np.argmin(np.abs(np.asarray(scan.angles)))
  if bool(scan.hit[centre]):
    assert abs(float(scan.ranges[centre]) - 1.7) < 1e-5


@pytest.mark.parametrize(
  "bad", [dict(n_beams=1), dict(fov=-1.0), dict(dropout=1.5), dict(range_noise=-0.1)]
)
def test_bad_parameters_name_the_field(bad):
  field = next(iter(bad))
  with pytest.raises(ValueError, match=field):
    LidarParams(**bad)


def test_presets():
  assert LidarParams.preset("rc_car") == LidarParams()
  p = LidarParams.passenger()
  assert p.n_beams == 761 and p.range_max == 80.0
  assert abs(math.degrees(p.increment) - 0.25) < 1e-9
  with pytest.raises(ValueError, match="preset"):
    LidarParams.preset("truck")
