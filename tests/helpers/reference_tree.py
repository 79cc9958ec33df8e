"""Independent float64 numpy references for the tree, the collision tests and the safe progress.

Written from the method (docs/method.md, steps 1-4) and the module docstrings of
``jax_acc.core.tree`` and ``jax_acc.core.collision``, without calling any ``jax_acc`` function:
``veh`` and ``params`` are only read as plain numbers. Everything here is deliberately the direct,
slow formulation:

* the tree is a forward-Euler *loop* over time (vectorised over branches only), integrated directly
  in whichever frame the start pose is given in (no rotation of a vehicle-frame tree);
* the point test builds the 9 test points in the world and maps them into each state's frame;
* the exact test minimises the ellipse's quadratic form along each box edge in the ego frame and
  checks whether the ego centre lies in the box (a box-frame test);
* the brute-force test samples the rectangle densely and certifies its answer with a bound on the
  sampling error.
"""

from __future__ import annotations

import math

import numpy as np

import jax_acc

SQRT2 = math.sqrt(2.0)


# --------------------------------------------------------------------------------------------
# Tree (docs/method.md, step 1)
# --------------------------------------------------------------------------------------------


def branch_rates_np(params):
  """(M,) ddelta_m = -ddmax + 2*ddmax*m/(M-1)."""
  m_count = int(params.n_branches)
  ddmax = float(params.ddelta_max)
  return np.array([-ddmax + 2.0 * ddmax * m / (m_count - 1) for m in range(m_count)])


def tree_np(delta, v, veh, params, pose=(0.0, 0.0, 0.0), rates=None, order="pose_first"):
  """Forward-Euler tree from the equations, float64.

  Args:
    delta, v: measured steering angle [rad] and speed [m/s].
    pose: start pose (x, y, theta); (0, 0, 0) gives the vehicle frame.
    rates: (R,) steering rates; defaults to the M branch rates.
    order: "pose_first" (the specification) or "delta_first" (a deliberately wrong variant, used to
      show that the tests can tell the two apart).

  Returns:
    states: (R, N+1, 5) [x, y, theta, delta, v].
    progress: (R, N+1) accumulated Euler step lengths sqrt(dx^2 + dy^2).
  """
  lf, lr = float(veh.lf), float(veh.lr)
  dmax = float(veh.delta_max)
  horizon = float(params.horizon)
  n_steps = int(params.n_steps)
  ts = horizon / n_steps
  rates = branch_rates_np(params) if rates is None else np.asarray(rates, np.float64)
  r = rates.shape[0]
  v0 = max(float(v), float(params.v_tree_floor))
  a_stop = -v0 / horizon

  x = np.full(r, float(pose[0]))
  y = np.full(r, float(pose[1]))
  th = np.full(r, float(pose[2]))
  d = np.full(r, min(max(float(delta), -dmax), dmax))
  vv = np.full(r, v0)
  states = np.zeros((r, n_steps + 1, 5))
  progress = np.zeros((r, n_steps + 1))
  for n in range(n_steps + 1):
    states[:, n] = np.stack([x, y, th, d, vv], axis=-1)
    if n == n_steps:
      break
    if order == "delta_first":
      d = np.clip(d + ts * rates, -dmax, dmax)
    beta = np.arctan(lr * np.tan(d) / (lf + lr))
    dx = ts * vv * np.cos(th + beta)
    dy = ts * vv * np.sin(th + beta)
    dth = ts * vv * np.sin(beta) / lr
    x, y, th = x + dx, y + dy, th + dth
    progress[:, n + 1] = progress[:, n] + np.sqrt(dx * dx + dy * dy)
    if order != "delta_first":
      d = np.clip(d + ts * rates, -dmax, dmax)
    vv = np.maximum(vv + ts * a_stop, 0.0)
  return states, progress


def critical_curvature_np(delta, veh, params):
  """(N+1,) kappa_n = sin(beta_n)/lr along the branch with +ddmax if delta > 0 else -ddmax."""
  ddmax = float(params.ddelta_max)
  rate = ddmax if float(delta) > 0 else -ddmax
  states, _ = tree_np(delta, 1.0, veh, params, rates=[rate])
  d = states[0, :, 3]
  lf, lr = float(veh.lf), float(veh.lr)
  beta = np.arctan(lr * np.tan(d) / (lf + lr))
  return np.sin(beta) / lr


# --------------------------------------------------------------------------------------------
# Collision (docs/method.md, step 2)
# --------------------------------------------------------------------------------------------


def ellipse_axes_np(veh, params=None, scale=1.0):
  """(a, b) = (sqrt2*max(front, rear overhang), sqrt2*width/2), plus margin, times ``scale``."""
  margin = 0.0 if params is None else float(params.ellipse_margin)
  a = SQRT2 * max(float(veh.front_overhang), float(veh.rear_overhang)) + margin
  b = SQRT2 * float(veh.width) / 2.0 + margin
  return a * scale, b * scale


def box_points_np(box):
  """(9, 2) world test points of box [x, y, yaw, length, width]: 4 corners, 4 midpoints, centre."""
  cx, cy, yaw, length, width = (float(c) for c in box)
  el = np.array([math.cos(yaw), math.sin(yaw)]) * length / 2.0
  ew = np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2.0
  pts = [np.array([cx, cy]) + su * el + sw * ew for su in (-1, 0, 1) for sw in (-1, 0, 1)]
  return np.array(pts)


def box_corners_np(box):
  """(4, 2) world corners of the box, in order around its boundary."""
  cx, cy, yaw, length, width = (float(c) for c in box)
  el = np.array([math.cos(yaw), math.sin(yaw)]) * length / 2.0
  ew = np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2.0
  c = np.array([cx, cy])
  return np.array([c + el + ew, c - el + ew, c - el - ew, c + el - ew])


def _to_ego(px, py, x, y, th):
  """World points (px, py) in the frame of poses (x, y, th); shapes broadcast."""
  c, s = np.cos(th), np.sin(th)
  dx, dy = px - x, py - y
  return c * dx + s * dy, -s * dx + c * dy


def ellipse_value_np(px, py, x, y, th, a, b):
  """(lx/a)^2 + (ly/b)^2 of world points in the ego frames; < 1 means strictly inside."""
  lx, ly = _to_ego(px, py, x, y, th)
  return (lx / a) ** 2 + (ly / b) ** 2


def point_test_values_np(x, y, th, box, a, b):
  """(..., 9) ellipse values of the 9 test points for poses of any shape (...)."""
  pts = box_points_np(box)
  x, y, th = (np.asarray(q, np.float64)[..., None] for q in (x, y, th))
  return ellipse_value_np(pts[:, 0], pts[:, 1], x, y, th, a, b)


def point_collision_np(x, y, th, box, a, b):
  """(...) bool: one of the 9 test points lies strictly inside the ellipse."""
  return np.any(point_test_values_np(x, y, th, box, a, b) < 1.0, axis=-1)


def exact_min_value_np(x, y, th, box, a, b):
  """(...) minimum of the ellipse value over the closed box (0 if the ego centre is in it).

  Poses (...) and boxes (..., 5) ``[x, y, yaw, length, width]`` broadcast (one box: shape (5,)).
  The value is a convex quadratic, so over the box it is minimised either at the ego centre (when
  the centre is inside the box) or on the boundary; along the edge P + t D (t in [0, 1]) in the
  ego frame it is A t^2 + B t + C with A = (Dx/a)^2 + (Dy/b)^2, B = 2 (Px Dx/a^2 + Py Dy/b^2).
  """
  x, y, th = (np.asarray(q, np.float64) for q in (x, y, th))
  box = np.asarray(box, np.float64)
  cx, cy, yaw, length, width = (box[..., j] for j in range(5))
  cu, su = np.cos(yaw), np.sin(yaw)
  # Ego centre in the box frame.
  u = cu * (x - cx) + su * (y - cy)
  w = -su * (x - cx) + cu * (y - cy)
  centre_in_box = (np.abs(u) <= length / 2.0) & (np.abs(w) <= width / 2.0)
  el, ew = (cu * length / 2.0, su * length / 2.0), (-su * width / 2.0, cu * width / 2.0)
  # Corners in order around the boundary, as box_corners_np.
  corners = [
    (cx + sl * el[0] + sw * ew[0], cy + sl * el[1] + sw * ew[1])
    for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))
  ]
  best = np.full(np.broadcast(x, y, th, cx).shape, np.inf)
  for i in range(4):
    p0, p1 = corners[i], corners[(i + 1) % 4]
    px, py = _to_ego(p0[0], p0[1], x, y, th)
    qx, qy = _to_ego(p1[0], p1[1], x, y, th)
    dx, dy = qx - px, qy - py
    qa = (dx / a) ** 2 + (dy / b) ** 2
    qb = 2.0 * (px * dx / a**2 + py * dy / b**2)
    t = np.clip(-qb / (2.0 * qa), 0.0, 1.0)
    val = ((px + t * dx) / a) ** 2 + ((py + t * dy) / b) ** 2
    best = np.minimum(best, val)
  return np.where(centre_in_box, 0.0, best)


def exact_collision_np(x, y, th, box, a, b):
  """(...) bool: the closed box meets the open ellipse (poses and boxes broadcast)."""
  return exact_min_value_np(x, y, th, box, a, b) < 1.0


def brute_force_np(x, y, th, box, a, b, n_edge=4001, n_grid=81):
  """Dense sampling of one box against one ellipse pose (scalars).

  Samples each edge at ``n_edge`` points and the interior on an ``n_grid`` x ``n_grid`` grid and
  returns ``(r_min, err)``: the smallest sampled ``r = sqrt(ellipse value)`` and a bound on how far
  the true minimum of r over the boundary can lie below it (r is Lipschitz with constant
  1/min(a, b) in world distance; every boundary point is within half a spacing of a sample).
  ``r_min < 1`` proves an overlap (that sample lies in the box and strictly inside the ellipse);
  ``r_min > 1 + err`` proves there is none, provided the interior grid is fine enough to find the
  ego centre when it lies in the box (``grid_err < 1``, returned as the third value).
  """
  cx, cy, yaw, length, width = (float(c) for c in box)
  el = np.array([math.cos(yaw), math.sin(yaw)]) * length / 2.0
  ew = np.array([-math.sin(yaw), math.cos(yaw)]) * width / 2.0
  t = np.linspace(-1.0, 1.0, n_edge)
  one = np.ones_like(t)
  s_edge = np.concatenate([t, t, one, -one])
  w_edge = np.concatenate([one, -one, t, t])
  g = np.linspace(-1.0, 1.0, n_grid)
  gs, gw = np.meshgrid(g, g)
  s_all = np.concatenate([s_edge, gs.ravel()])
  w_all = np.concatenate([w_edge, gw.ravel()])
  px = cx + s_all * el[0] + w_all * ew[0]
  py = cy + s_all * el[1] + w_all * ew[1]
  r = np.sqrt(ellipse_value_np(px, py, float(x), float(y), float(th), a, b))
  spacing = max(length, width) / (n_edge - 1)
  err = 0.5 * spacing / min(a, b)
  grid_err = 0.5 * math.hypot(length, width) / (n_grid - 1) / min(a, b)
  return float(r.min()), err, grid_err


def collision_matrix_np(x, y, th, boxes, valid, a, b, test):
  """(...) bool: any valid box collides, with test "point" or "exact"."""
  fn = point_collision_np if test == "point" else exact_collision_np
  hit = np.zeros(np.shape(x), bool)
  for box, ok in zip(np.asarray(boxes, np.float64), np.asarray(valid, bool)):
    if ok:
      hit |= fn(x, y, th, box, a, b)
  return hit


# --------------------------------------------------------------------------------------------
# Safe progress (docs/method.md, step 3)
# --------------------------------------------------------------------------------------------


def safe_progress_np(collision, progress):
  """Per-branch safe progress (M,) and s_safe, by a loop over branches and stages.

  collision: (M, N+1) bool; progress: (N+1,).
  """
  collision = np.asarray(collision, bool)
  m_count, n1 = collision.shape
  per_branch = np.zeros(m_count)
  colliding = []
  for m in range(m_count):
    first = None
    for n in range(n1):
      if collision[m, n]:
        first = n
        break
    if first is None:
      per_branch[m] = progress[-1]
    else:
      per_branch[m] = 0.0 if first == 0 else progress[first - 1]
      colliding.append(per_branch[m])
  s_safe = min(colliding) if colliding else float(progress[-1])
  return per_branch, s_safe


# --- the tree cases shared by the tree, kernel and safe-progress tests ---------------------

PRESETS = {"passenger": jax_acc.VehicleParams.passenger, "rc_car": jax_acc.VehicleParams.rc_car}

# (delta, v) per preset: straight, saturating within the horizon (both signs), beyond delta_max
# (both signs), the speed floor (v = 0 and v = 0.5 plan at 1.0 m/s), top speed.
CASES = {
  "passenger": [
    (0.0, 5.0),
    (0.5, 8.0),
    (-0.5, 3.0),
    (0.9, 6.0),
    (-0.75, 2.0),
    (0.0, 0.0),
    (0.2, 0.5),
    (0.3, 10.0),
    (-0.05, 1.0),
  ],
  "rc_car": [
    (0.0, 5.0),
    (0.4, 8.0),
    (-0.4, 3.0),
    (0.6, 6.0),
    (-0.5, 2.0),
    (0.0, 0.0),
    (-0.2, 0.5),
    (0.3, 10.0),
    (0.05, 1.0),
  ],
}
ALL_CASES = [(name, d, v) for name in PRESETS for d, v in CASES[name]]


# --- one filter scene: tree, collision, safe progress, bracketed against float32 round-off -----

#: Relative change of both semi-axes that brackets the float32 filter's collision matrix: float32
#: against float64 moves a state by about 1e-5 m, well inside 1e-4 a (4e-4 m for the passenger car).
SCALE = 1e-4


def envelope_np(state, obstacles, veh, params, scales=(1.0,)):
  """Steps 1-3 of the method for one scene, from the filter's own inputs read as float64.

  Args:
    state: a ``jax_acc.State`` (world frame; its fields read as plain numbers, a speed below 0
      read as 0 as the filter does); obstacles: a ``jax_acc.Obstacles`` (world frame).
    scales: factors on both semi-axes of the ellipse; one result per factor (one tree for all).

  Returns:
    list of dicts, one per scale: ``states`` (M, N+1, 5) world-frame tree, ``progress`` (N+1,),
    ``collision`` (M, N+1) bool, ``safe_progress`` (M,), ``s_safe``, and ``first`` (M,) the first
    colliding stage of each branch (N+1 where none).
  """
  f = lambda name: float(np.asarray(getattr(state, name), np.float64))
  pose = (f("x"), f("y"), f("theta"))
  states, progress = tree_np(f("delta"), max(f("v"), 0.0), veh, params, pose=pose)
  boxes = np.asarray(obstacles.boxes, np.float64)
  valid = np.asarray(obstacles.valid, bool)
  x, y, th = states[..., 0], states[..., 1], states[..., 2]
  results = []
  for scale in scales:
    a, b = ellipse_axes_np(veh, params, scale=scale)
    collision = collision_matrix_np(x, y, th, boxes, valid, a, b, params.collision_test)
    per_branch, s_safe = safe_progress_np(collision, progress[0])
    n1 = collision.shape[1]
    first = np.where(collision.any(axis=1), np.argmax(collision, axis=1), n1)
    results.append(
      dict(
        states=states,
        progress=progress[0],
        collision=collision,
        safe_progress=per_branch,
        s_safe=s_safe,
        first=first,
      )
    )
  return results


def envelope_bracket_np(state, obstacles, veh, params, scale=SCALE):
  """``envelope_np`` with the ellipse grown and shrunk by ``scale``: (large, small).

  More collisions only lower the safe progress, so for the float32 filter ``collision(small) <=
  collision <= collision(large)`` and ``safe_progress(large) <= safe_progress <=
  safe_progress(small)`` (and the first stages likewise), whatever the round-off; where the two
  agree, the filter must match them.
  """
  large, small = envelope_np(state, obstacles, veh, params, (1.0 + scale, 1.0 - scale))
  return large, small


def check_bracket(large, small, safe_progress=None, s_safe=None, collision=None, tol=1e-4, msg=""):
  """Asserts that a filter's outputs lie within ``envelope_bracket_np``'s (large, small), and equal
  them where the two agree; ``tol`` [m] on progress (float32 against float64). Returns whether
  the scene is borderline (the two disagree somewhere, so only the bounds were asserted)."""
  tight = np.array_equal(large["collision"], small["collision"])
  if collision is not None:
    collision = np.asarray(collision, bool)
    assert not np.any(small["collision"] & ~collision), f"{msg}: a collision missed"
    assert not np.any(collision & ~large["collision"]), f"{msg}: a collision too many"
    if tight:
      np.testing.assert_array_equal(collision, small["collision"], err_msg=msg)
  if safe_progress is not None:
    got = np.asarray(safe_progress, np.float64)
    assert np.all(got >= large["safe_progress"] - tol), (
      f"{msg}: {got} below {large['safe_progress']}"
    )
    assert np.all(got <= small["safe_progress"] + tol), (
      f"{msg}: {got} above {small['safe_progress']}"
    )
  if s_safe is not None:
    got = float(s_safe)
    assert large["s_safe"] - tol <= got <= small["s_safe"] + tol, (
      f"{msg}: s_safe {got} outside [{large['s_safe']}, {small['s_safe']}]"
    )
  return not tight
