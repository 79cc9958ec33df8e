"""``jax_acc.core.collision.collision_matrix`` against hand-computed geometry and numpy references.

The ego ellipse (docs/method.md, step 2) has semi-axes ``a = sqrt2*max(front, rear overhang)``
(+ ellipse_margin) along the heading and ``b = sqrt2*width/2`` (+ margin) across it:
passenger a = sqrt2*2.681 = 3.7915 m, b = sqrt2*1.0885 = 1.5394 m; rc car a = sqrt2*0.365 =
0.5162 m, b = sqrt2*0.125 = 0.1768 m. Boxes are written below in the ego frame of a pose (``_box``
maps them into the world), so a point (ex, ey) of a box has the ellipse value
``(ex/a)^2 + (ey/b)^2``; < 1 is strictly inside.

``point``: a box collides when one of its 9 test points is strictly inside. ``exact``: when the
closed box meets the open ellipse. Touching is not a collision for either.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import reference_tree as ref

import jax_acc
from jax_acc.core import collision

PRESETS = {"passenger": jax_acc.VehicleParams.passenger, "rc_car": jax_acc.VehicleParams.rc_car}
TESTS = ("point", "exact")
POSE = (3.7, -8.2, 2.3)  # a rotated ego pose (heading 131.8 deg)
_cm = jax.jit(collision.collision_matrix)


def _axes(veh):
  # Closed form, from the geometry table (not from the library).
  a = math.sqrt(2.0) * max(veh.front_overhang, veh.rear_overhang)
  b = math.sqrt(2.0) * veh.width / 2.0
  return a, b


def _box(pose, ex, ey, rel_yaw, length, width):
  """World box [x, y, yaw, length, width] whose centre is (ex, ey) in the ego frame of ``pose``."""
  x0, y0, th0 = pose
  c, s = math.cos(th0), math.sin(th0)
  return [x0 + c * ex - s * ey, y0 + s * ex + c * ey, th0 + rel_yaw, length, width]


def _collides(pose, boxes, veh, test, valid=None, margin=0.0):
  boxes = np.atleast_2d(np.asarray(boxes, np.float64))
  valid = np.ones(len(boxes), bool) if valid is None else np.asarray(valid, bool)
  params = jax_acc.ACCParams(collision_test=test, ellipse_margin=margin)
  out = _cm(
    jnp.float32(pose[0]),
    jnp.float32(pose[1]),
    jnp.float32(pose[2]),
    jnp.asarray(boxes, jnp.float32),
    jnp.asarray(valid),
    veh,
    params,
  )
  assert out.shape == () and out.dtype == jnp.bool_
  return bool(out)


def test_semi_axes_closed_form():
  for _name, make in PRESETS.items():
    veh = make()
    a, b = collision.ellipse_semi_axes(veh, jax_acc.ACCParams())
    np.testing.assert_allclose([float(a), float(b)], _axes(veh), rtol=1e-6)
    a2, b2 = collision.ellipse_semi_axes(veh, jax_acc.ACCParams(ellipse_margin=0.25))
    np.testing.assert_allclose([float(a2), float(b2)], np.add(_axes(veh), 0.25), rtol=1e-6)
  np.testing.assert_allclose(
    _axes(jax_acc.VehicleParams.passenger()), (3.79150, 1.53937), atol=1e-4
  )
  np.testing.assert_allclose(_axes(jax_acc.VehicleParams.rc_car()), (0.51619, 0.17678), atol=1e-4)


@pytest.mark.parametrize("test", TESTS)
@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), POSE])
def test_inside_and_far_outside(name, test, pose):
  veh = PRESETS[name]()
  a, b = _axes(veh)
  # Small box at (0.5a, 0.3b): its centre has value 0.25 + 0.09 = 0.34 < 1 -> collision.
  assert _collides(pose, _box(pose, 0.5 * a, 0.3 * b, 0.7, 0.1 * b, 0.1 * b), veh, test)
  # Small box at (-0.6a, -0.6b) (value 0.72): behind and to the right, still inside.
  assert _collides(pose, _box(pose, -0.6 * a, -0.6 * b, -1.2, 0.1 * b, 0.05 * b), veh, test)
  # Boxes whose nearest point is at least 3a or 3b away: value >= 4 everywhere -> none collides.
  far = [
    _box(pose, 4 * a, 0.0, 0.3, 2 * a, 2 * b),
    _box(pose, 0.0, -4 * b, 1.0, 2 * b, 2 * b),
    _box(pose, -50.0, 70.0, 0.0, 10.0, 10.0),
  ]
  assert not _collides(pose, far, veh, test)


@pytest.mark.parametrize("test", TESTS)
@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), POSE])
def test_touching_boundary(name, test, pose):
  """A box whose nearest point is at scale s of a boundary point of the ellipse.

  At s = 1 the point lies on the boundary only up to float rounding (not asserted: touching is
  not a collision, but float32 cannot tell); s = 0.999 (value 0.998) collides, s = 1.001 (value
  1.002) does not. Each box extends away from the ellipse, so its test point is its nearest point
  and the exact test agrees with the point test.
  """
  veh = PRESETS[name]()
  a, b = _axes(veh)
  l, w = 0.5 * a, 0.5 * b
  for s, expected in ((0.999, True), (1.001, False)):
    # Ahead: rear edge midpoint at (s a, 0); the box covers x >= s a.
    assert _collides(pose, _box(pose, s * a + l / 2, 0.0, 0.0, l, w), veh, test) == expected
    # Behind: front edge midpoint at (-s a, 0).
    assert _collides(pose, _box(pose, -s * a - l / 2, 0.0, 0.0, l, w), veh, test) == expected
    # Left: right edge midpoint at (0, s b); the box covers y >= s b.
    assert _collides(pose, _box(pose, 0.0, s * b + w / 2, 0.0, l, w), veh, test) == expected
    # Corner at s (a cos 40deg, b sin 40deg), box in the quadrant {x >= cx, y >= cy}, where the
    # ellipse value only grows: the corner is the box's nearest point.
    phi = math.radians(40.0)
    cx, cy = s * a * math.cos(phi), s * b * math.sin(phi)
    assert _collides(pose, _box(pose, cx + l / 2, cy + w / 2, 0.0, l, w), veh, test) == expected
    # Same corner in the third quadrant, the box rotated by pi (same footprint).
    assert (
      _collides(pose, _box(pose, -cx - l / 2, -cy - w / 2, math.pi, l, w), veh, test) == expected
    )
  # An ellipse margin of 0.01 a moves the boundary past the s = 1.001 box: value
  # (1.001 a / (1.01 a))^2 = 0.982 < 1.
  assert _collides(pose, _box(pose, 1.001 * a + l / 2, 0.0, 0.0, l, w), veh, test, margin=0.01 * a)


@pytest.mark.parametrize("test", TESTS)
@pytest.mark.parametrize("name", list(PRESETS))
def test_rotated_boxes_and_heading(name, test):
  """Squares at 45 deg to the heading are diamonds in the ego frame: a square of side L centred at
  (c, 0) has its nearest vertex at (c - L/sqrt2, 0)."""
  veh = PRESETS[name]()
  a, b = _axes(veh)
  side = 0.6 * b
  diag = side / math.sqrt(2.0)
  for pose in ((0.0, 0.0, 0.0), POSE, (-20.0, 5.0, -0.8)):
    # Ahead: vertex at 0.99 a (value 0.98) collides; at 1.01 a (1.02) does not (the diamond's
    # edges run away from the ellipse: points (1.01a + t, +-t), value > 1).
    assert _collides(pose, _box(pose, 0.99 * a + diag, 0.0, math.pi / 4, side, side), veh, test)
    assert not _collides(pose, _box(pose, 1.01 * a + diag, 0.0, math.pi / 4, side, side), veh, test)
    # A yaw-blind test would see an axis-aligned square with its rear edge at
    # 0.99a + L(1/sqrt2 - 1/2) > a and call the first case free.
    assert 0.99 * a + side * (1 / math.sqrt(2.0) - 0.5) > a
    # Left: vertex at (0, 0.99 b) / (0, 1.01 b), yaw -45 deg.
    assert _collides(pose, _box(pose, 0.0, 0.99 * b + diag, -math.pi / 4, side, side), veh, test)
    assert not _collides(
      pose, _box(pose, 0.0, 1.01 * b + diag, -math.pi / 4, side, side), veh, test
    )
  # The heading matters: a small box 0.9a ahead along world x collides with heading 0 (value
  # 0.81) but not with heading 90 deg, where it is 0.9a to the right: value (0.9a/b)^2 > 1.
  box = [0.9 * a, 0.0, 0.0, 0.05 * b, 0.05 * b]
  assert (0.9 * a / b) ** 2 > 1.0
  assert _collides((0.0, 0.0, 0.0), box, veh, test)
  assert not _collides((0.0, 0.0, math.pi / 2), box, veh, test)
  # ... and with heading 180 deg it is 0.9a behind: collides again.
  assert _collides((0.0, 0.0, math.pi), box, veh, test)


def _brute_force(pose, box, veh):
  a, b = _axes(veh)
  return ref.brute_force_np(pose[0], pose[1], pose[2], np.asarray(box), a, b)


@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), POSE])
def test_edge_cuts_ellipse_with_all_points_outside(name, pose):
  """A long thin box crossing the ellipse off-centre: the exact test collides, the point test not.

  Longitudinal box: centre (1.5a, 0.5b), length 6a, width 0.1b, aligned with the heading. It spans
  x in [-1.5a, 4.5a] and y in [0.45b, 0.55b], so it contains (0, 0.45b) (value 0.2025). Its test
  points have values: centre (1.5, 0.5) -> 2.5; long-edge midpoints (1.5, 0.45/0.55) -> 2.45/2.55;
  short-edge midpoints and corners at x = -1.5a or 4.5a -> >= 2.25. All outside.
  Lateral box: the same with the axes swapped (centre (0.5a, 1.5b), length 6b, width 0.1a, yaw 90
  deg).
  """
  veh = PRESETS[name]()
  a, b = _axes(veh)
  boxes = [
    _box(pose, 1.5 * a, 0.5 * b, 0.0, 6 * a, 0.1 * b),
    _box(pose, 0.5 * a, 1.5 * b, math.pi / 2, 6 * b, 0.1 * a),
    _box(pose, -1.5 * a, -0.5 * b, math.pi, 6 * a, 0.1 * b),
  ]  # mirrored, yaw 180
  for box in boxes:
    values = ref.point_test_values_np(pose[0], pose[1], pose[2], np.asarray(box), a, b)
    assert np.all(values > 2.0)  # the hand computation above
    r_min, err, grid_err = _brute_force(pose, box, veh)
    assert r_min < 0.7 and grid_err < 1.0  # dense sampling finds an inside point
    assert _collides(pose, box, veh, "exact")
    assert not _collides(pose, box, veh, "point")


@pytest.mark.parametrize("test", TESTS)
@pytest.mark.parametrize("name", list(PRESETS))
def test_padding_never_collides(name, test):
  veh = PRESETS[name]()
  a, b = _axes(veh)
  pose = POSE
  inside = _box(pose, 0.0, 0.0, 0.3, a, b)  # overlaps the ego at its centre
  far = _box(pose, 10 * a, 0.0, 0.0, a, b)
  assert _collides(pose, [inside], veh, test)
  assert not _collides(pose, [inside], veh, test, valid=[False])
  assert not _collides(pose, [inside, far, inside], veh, test, valid=[False, True, False])
  assert _collides(pose, [far, inside], veh, test, valid=[True, True])
  # Obstacles.from_boxes pads with boxes at the world origin (size 1): an ego there must not hit
  # them.
  obs = jax_acc.Obstacles.from_boxes(np.asarray([far]), capacity=8)
  params = jax_acc.ACCParams(collision_test=test)
  for ego in ((0.0, 0.0, 0.0), (0.2, -0.1, 1.0)):
    hit = _cm(
      jnp.float32(ego[0]),
      jnp.float32(ego[1]),
      jnp.float32(ego[2]),
      obs.boxes,
      obs.valid,
      veh,
      params,
    )
    assert not bool(hit)
  # Poses of any shape: (2, 3) states give a (2, 3) matrix.
  xs = jnp.asarray([[0.0, 10 * a, 0.0], [0.0, 0.0, -10 * a]], jnp.float32)
  hit = _cm(
    xs,
    jnp.zeros_like(xs),
    jnp.zeros_like(xs),
    jnp.asarray([[0.0, 0.0, 0.0, a, b]]),
    jnp.asarray([True]),
    veh,
    params,
  )
  np.testing.assert_array_equal(np.asarray(hit), [[True, False, True], [True, True, False]])


@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), POSE])
def test_box_containing_the_ellipse(name, pose):
  veh = PRESETS[name]()
  a, b = _axes(veh)
  # Concentric box 4a x 4a: both tests collide (its centre test point is the ego centre, value 0).
  box = _box(pose, 0.0, 0.0, 0.4, 4 * a, 4 * a)
  assert _collides(pose, box, veh, "point") and _collides(pose, box, veh, "exact")
  # Offset box 40a x 40b centred at (15a, 0): it spans x in [-5a, 35a], y in [-20b, 20b], so it
  # contains the whole ellipse, but its 9 test points are at x in {-5a, 15a, 35a} x
  # y in {-20b, 0, 20b}: values >= 25. The exact test collides (the ego centre is in the box); the
  # point test misses it -- the documented limitation of the paper's test.
  box = _box(pose, 15 * a, 0.0, 0.0, 40 * a, 40 * b)
  values = ref.point_test_values_np(pose[0], pose[1], pose[2], np.asarray(box), a, b)
  assert np.all(values >= 25.0 - 1e-9)
  assert _collides(pose, box, veh, "exact")
  assert not _collides(pose, box, veh, "point")


def _random_pairs(rng, veh, count):
  """Random (pose, world box) pairs, with the boxes placed around the ego ellipse."""
  a, b = _axes(veh)
  poses = np.stack(
    [
      rng.uniform(-30, 30, count),
      rng.uniform(-30, 30, count),
      rng.uniform(-math.pi, math.pi, count),
    ],
    axis=-1,
  )
  boxes = np.zeros((count, 5))
  kind = rng.integers(0, 3, count)
  for i in range(count):
    if kind[i] == 0:  # small to medium boxes close to the ellipse
      length, width = a * rng.uniform(0.05, 2.0), b * rng.uniform(0.05, 2.0)
      ex, ey = a * rng.uniform(-2.0, 2.0), b * rng.uniform(-2.0, 2.0)
    elif kind[i] == 1:  # long thin boxes: edges that cut the ellipse between test points
      length, width = a * rng.uniform(2.0, 6.0), b * rng.uniform(0.02, 0.3)
      ex, ey = a * rng.uniform(-3.0, 3.0), b * rng.uniform(-3.0, 3.0)
    else:  # large boxes, sometimes containing the ellipse
      length, width = a * rng.uniform(1.0, 5.0), a * rng.uniform(1.0, 5.0)
      ex, ey = a * rng.uniform(-4.0, 4.0), a * rng.uniform(-4.0, 4.0)
    boxes[i] = _box(poses[i], ex, ey, rng.uniform(-math.pi, math.pi), length, width)
  return poses, boxes


@pytest.mark.parametrize("name", list(PRESETS))
def test_random_pairs_against_brute_force(name):
  veh = PRESETS[name]()
  a, b = _axes(veh)
  count = 500
  poses, boxes = _random_pairs(np.random.default_rng(1234 + len(name)), veh, count)

  def one(params):
    pair = lambda x, y, th, box: collision.collision_matrix(
      x, y, th, box[None], jnp.ones(1, bool), veh, params
    )
    f = jax.jit(jax.vmap(pair))
    p = jnp.asarray(poses, jnp.float32)
    return np.asarray(f(p[:, 0], p[:, 1], p[:, 2], jnp.asarray(boxes, jnp.float32)))

  got_point = one(jax_acc.ACCParams(collision_test="point"))
  got_exact = one(jax_acc.ACCParams(collision_test="exact"))

  band = 1e-4  # float32 vs float64 on the ellipse value's square root
  bf_hit = np.zeros(count, bool)
  bf_clear = np.zeros(count, bool)
  np_point = np.zeros(count, bool)
  point_clear_cut = np.zeros(count, bool)  # no test point within the band of the boundary
  np_exact = np.zeros(count, bool)
  for i in range(count):
    (x, y, th), box = poses[i], boxes[i]
    r_min, err, grid_err = ref.brute_force_np(x, y, th, box, a, b)
    assert grid_err < 1.0
    bf_hit[i] = r_min < 1.0 - band
    bf_clear[i] = r_min > 1.0 + err + band
    r_pts = np.sqrt(ref.point_test_values_np(x, y, th, box, a, b))
    np_point[i] = np.any(r_pts < 1.0)
    point_clear_cut[i] = np.all(np.abs(r_pts - 1.0) > band)
    np_exact[i] = ref.exact_collision_np(x, y, th, box, a, b)

  decided = bf_hit | bf_clear
  # The brute force decides nearly every pair; the rest lie within its error band of touching.
  assert decided.sum() >= 0.97 * count, decided.sum()
  # The sample is informative: many hits, many misses, and boxes only the exact test catches.
  assert bf_hit.sum() >= 100 and bf_clear.sum() >= 100, (bf_hit.sum(), bf_clear.sum())
  exact_only = decided & bf_hit & ~np_point & point_clear_cut
  assert exact_only.sum() >= 10, exact_only.sum()

  # Exact test (JAX) == brute force, and the analytic numpy reference == brute force.
  np.testing.assert_array_equal(got_exact[decided], bf_hit[decided])
  np.testing.assert_array_equal(np_exact[decided], bf_hit[decided])
  # Point test (JAX) == numpy 9-point test, away from the boundary.
  assert point_clear_cut.sum() >= 0.97 * count
  np.testing.assert_array_equal(got_point[point_clear_cut], np_point[point_clear_cut])
  # A point-test hit is always an exact hit.
  assert not np.any(got_point & ~got_exact)


def test_boxes_to_frame_hand_cases():
  """World boxes in the frame of a pose: hand-computed for a quarter turn, and the inverse of
  ``_box`` (ego frame -> world) for the rotated POSE."""
  out = collision.boxes_to_frame(
    jnp.array([[1.0, 5.0, 0.5 * math.pi + 0.3, 4.0, 2.0]]), 1.0, 2.0, 0.5 * math.pi
  )
  # 3 m straight ahead of a car at (1, 2) facing +y; yaw relative to the heading 0.3.
  np.testing.assert_allclose(np.asarray(out)[0], [3.0, 0.0, 0.3, 4.0, 2.0], atol=1e-6)
  local = np.array([[2.5, -1.25, 0.4, 3.0, 1.0], [-4.0, 3.0, -1.1, 0.5, 2.0]])
  world = np.array([_box(POSE, *row) for row in local])
  out = collision.boxes_to_frame(jnp.asarray(world, jnp.float32), *POSE)
  np.testing.assert_allclose(np.asarray(out), local, atol=2e-5)


@pytest.mark.parametrize("test", TESTS)
def test_clearance_value_and_gradient_against_numpy(test):
  """``clearance``: its value is the numpy minimum over the valid boxes of (point test) the 9
  points' ellipse values, or (exact) the box's minimum ellipse value, minus 1; its gradient in
  the pose is the central difference of that numpy value (float64), where the difference is
  smooth. An invalid box nearer than both valid ones is ignored."""
  veh = PRESETS["passenger"]()
  a, b = _axes(veh)
  params = jax_acc.ACCParams(collision_test=test, ellipse_margin=0.0)
  rng = np.random.default_rng(99)
  poses, boxes = _random_pairs(rng, veh, 120)
  other = _random_pairs(rng, veh, 120)[1]
  # Box 0: the random box; box 1: another; box 2 (invalid): the ego's own footprint.
  near = np.column_stack([poses, np.full((120, 2), 1.0)])
  sets = np.stack([boxes, other, near], axis=1)
  valid = jnp.array([True, True, False])
  value_np = ref.point_test_values_np if test == "point" else ref.exact_min_value_np

  def reference(x, y, th, k):
    v = [value_np(x, y, th, sets[k, j], a, b) for j in range(2)]
    if test == "point":
      v = [np.min(q, axis=-1) for q in v]
    return np.minimum(*v) - 1.0

  f = jax.jit(
    jax.vmap(
      jax.value_and_grad(
        lambda x, y, th, bx: collision.clearance(x, y, th, bx, valid, veh, params),
        argnums=(0, 1, 2),
      )
    )
  )
  p = jnp.asarray(poses, jnp.float32)
  value, grads = f(p[:, 0], p[:, 1], p[:, 2], jnp.asarray(sets, jnp.float32))
  value, grads = np.asarray(value), np.stack([np.asarray(g) for g in grads], -1)
  smooth = 0
  for k in range(len(poses)):
    pose = poses[k].astype(np.float64)
    want = reference(*pose, k)
    np.testing.assert_allclose(value[k], want, rtol=1e-4, atol=1e-4)
    fd = []
    for h in (1e-4, 2e-4):
      step = np.eye(3) * h
      fd.append([(reference(*(pose + e), k) - reference(*(pose - e), k)) / (2 * h) for e in step])
    fd = np.array(fd)
    if np.allclose(fd[0], fd[1], rtol=1e-4, atol=1e-6):  # no kink or tie within 2e-4
      smooth += 1
      np.testing.assert_allclose(grads[k], fd[0], rtol=1e-2, atol=1e-3 * (1 + np.abs(fd[0]).max()))
  # The gradient is checked on most pairs (measured: all 120 for both tests).
  assert smooth >= 80, smooth
