"""Moving obstacles in the tree check: where a predicted box can be while the ego can be there.

The safety notion is **passive safety**: the ego must never *move* into contact; an obstacle
that runs into the ego while it stands is counted apart (the simulator's metrics) and cannot
be prevented by a speed filter. A tree state of stage ``n`` (progress ``p_n``) is then unsafe
when the ego's ellipse there overlaps the box at *any* time the ego can pass that state while
moving, not only at the tree's own time ``n t_s``: the executed plan brakes harder than the
tree and arrives later, and may even run faster for a while. The window of stage ``n`` is

    [t_lo_n, T_H],   t_lo_n = p_n / max(v_max, v)

* ``t_lo_n``: no plan reaches ``p_n`` sooner, because every plan keeps ``v <= v_max`` (a hard
  bound of the velocity QP) or brakes from a speed ``v`` above it;
* ``T_H``: every plan is at rest at the horizon's end (it stops within ``s_safe`` by then), so a
  contact after ``T_H`` is one with a standing ego. Between replans the argument repeats from
  each new state.

The check encloses all the box's positions over the window in one rectangle per stage and
obstacle (``swept_boxes``) and tests the ellipse against it with the static test of
``jax_acc.core.collision``, so its cost is the static check's, with one box per stage instead of
one per obstacle. The rectangle is centred on the box at the window's middle time ``t_m``,
turned as it is then, with half-extents grown by (``D = t_hi - t_lo``, ``(v_l, v_w)`` the
velocity in the box's frame, constant under the prediction, ``|omega|`` the yaw rate)::

    half_l + half_w |omega| D / 2 + |v_l| D / 2 + |v| |omega| D^2 / 8
    half_w + half_l |omega| D / 2 + |v_w| D / 2 + |v| |omega| D^2 / 8

(the box turned by at most ``|omega| D / 2`` from ``t_m`` fits the first two terms; the centre
moves along its arc at most ``|v| D / 2`` along the tangent at ``t_m``, split on the box's axes,
and at most the arc's sagitta ``|v| |omega| D^2 / 8`` off it). It contains every position
exactly for a box that moves along its own length without turning (a car in its lane), and
loosely otherwise; tests/core/test_prediction.py measures how loosely against a sampled
reference. A static box (zero motion) keeps its rectangle: the static check.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jax_acc.core.datatypes import ObstacleMotion, Obstacles, PredictedPoses
from jax_acc.core.params import ACCParams
from jax_acc.core.typing import Array, ArrayLike, Bool, Float, ScalarLike

__all__ = [
  "predict_boxes",
  "boxes_at",
  "interpolate_poses",
  "explicit_swept_boxes",
  "arc_displacement",
  "stage_windows",
  "swept_boxes",
  "tree_boxes",
  "moving",
]

# Below this yaw rate [rad/s] the arc is computed as a straight line (its series), so that the
# prediction is smooth and exact at omega = 0.
_SMALL_RATE = 1e-4


def predict_boxes(
  boxes: Float[Array, "*batch boxes 5"], motion: ObstacleMotion, t: Float[Array, "*batch"]
) -> Float[Array, "*batch boxes 5"]:
  """The boxes at time ``t`` [s] after now under the constant speed and yaw rate prediction.

  Args:
    boxes: (..., K, 5) ``[x, y, yaw, length, width]`` now.
    motion: velocity (K, 2) [m/s] and yaw rate (K,) [rad/s].
    t: (...) time [s], broadcast against the boxes' leading axes.

  Returns:
    (..., K, 5): the centre moved along its arc ``int_0^t R(omega s) v ds``, the yaw turned by
    ``omega t``, the size unchanged.
  """
  t = jnp.asarray(t)[..., None]
  vx, vy, w = motion.velocity[..., 0], motion.velocity[..., 1], motion.yaw_rate
  dx, dy = arc_displacement(vx, vy, w, t)
  angle = w * t
  return jnp.stack(
    [
      boxes[..., 0] + dx,
      boxes[..., 1] + dy,
      boxes[..., 2] + angle,
      jnp.broadcast_to(boxes[..., 3], dx.shape),
      jnp.broadcast_to(boxes[..., 4], dx.shape),
    ],
    axis=-1,
  )


def arc_displacement(
  vx: Float[ArrayLike, "*#batch"],
  vy: Float[ArrayLike, "*#batch"],
  yaw_rate: Float[ArrayLike, "*#batch"],
  t: Float[ArrayLike, "*#batch"],
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"]]:
  """(dx, dy) [m]: how far a point moves in ``t`` [s] when its velocity ``(vx, vy)`` [m/s]
  turns at ``yaw_rate`` [rad/s]: ``int_0^t R(omega s) v ds``, with the straight line's series
  where the rate is small (smooth and exact at 0)."""
  w = jnp.asarray(yaw_rate)
  angle = w * t
  small = jnp.abs(w) < _SMALL_RATE
  safe_w = jnp.where(small, 1.0, w)
  # int_0^t cos(w s) ds and int_0^t sin(w s) ds, with their series where w is small.
  c_int = jnp.where(small, t - w**2 * t**3 / 6.0, jnp.sin(angle) / safe_w)
  s_int = jnp.where(small, w * t**2 / 2.0, (1.0 - jnp.cos(angle)) / safe_w)
  return vx * c_int - vy * s_int, vy * c_int + vx * s_int


def stage_windows(
  progress: Float[Array, " stages"], v: ScalarLike, params: ACCParams
) -> tuple[Float[Array, " stages"], Float[Array, " stages"]]:
  """(t_lo, t_hi), each (N+1,): the times [s] at which the ego can pass each tree stage while
  moving: from ``p_n / max(v_max, v)`` to the horizon ``T_H`` (module docstring)."""
  t_lo = progress / jnp.maximum(params.v_max, v)
  t_hi = jnp.broadcast_to(jnp.asarray(params.horizon, progress.dtype), progress.shape)
  return jnp.minimum(t_lo, t_hi), t_hi


@jax.named_scope("jax_acc.swept_boxes")
def swept_boxes(
  boxes: Float[Array, "boxes 5"],
  motion: ObstacleMotion,
  t_lo: Float[Array, " stages"],
  t_hi: Float[Array, " stages"],
) -> Float[Array, "stages boxes 5"]:
  """One rectangle per stage and box that holds every position of the box over its window.

  Args:
    boxes: (K, 5) now, world frame.
    motion: the boxes' prediction.
    t_lo, t_hi: (S,) windows [s], ``t_lo <= t_hi``.

  Returns:
    (S, K, 5) rectangles ``[x, y, yaw, length, width]`` (module docstring); equal to ``boxes``
    where the motion is zero.
  """
  t_mid = 0.5 * (t_lo + t_hi)
  centre = predict_boxes(boxes, motion, t_mid)  # (S, K, 5)
  span = (t_hi - t_lo)[:, None]  # (S, 1)
  speed = jnp.hypot(motion.velocity[:, 0], motion.velocity[:, 1])
  # The velocity in the box's own frame (constant under the prediction).
  c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
  v_l = c * motion.velocity[:, 0] + s * motion.velocity[:, 1]
  v_w = -s * motion.velocity[:, 0] + c * motion.velocity[:, 1]
  w = jnp.abs(motion.yaw_rate)
  half_l, half_w = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
  sagitta = speed * w * span**2 / 8.0
  grow_l = half_w * w * span / 2.0 + jnp.abs(v_l) * span / 2.0 + sagitta
  grow_w = half_l * w * span / 2.0 + jnp.abs(v_w) * span / 2.0 + sagitta
  return jnp.stack(
    [
      centre[..., 0],
      centre[..., 1],
      centre[..., 2],
      boxes[:, 3] + 2.0 * grow_l,
      boxes[:, 4] + 2.0 * grow_w,
    ],
    axis=-1,
  )


def _unwrapped(pose: Float[Array, "samples boxes 3"]) -> Float[Array, "samples boxes 3"]:
  """The poses with each box's yaw made continuous over the samples (every step the shorter
  way round), so that linear interpolation turns the shorter way."""
  yaw = pose[..., 2]
  step = jnp.remainder(jnp.diff(yaw, axis=0) + jnp.pi, 2.0 * jnp.pi) - jnp.pi
  yaw = jnp.concatenate([yaw[:1], yaw[:1] + jnp.cumsum(step, axis=0)], axis=0)
  return pose.at[..., 2].set(yaw)


def interpolate_poses(
  tau: Float[Array, " samples"], pose: Float[Array, "samples boxes 3"], t: Float[Array, " times"]
) -> Float[Array, "times boxes 3"]:
  """The poses at times ``t`` [s] (T,), linear between the samples at ``tau`` (P,), increasing,
  held before the first and after the last; ``pose`` (P, K, 3) with continuous yaw
  (``_unwrapped``)."""
  if tau.shape[0] == 1:
    return jnp.broadcast_to(pose[0], t.shape + pose.shape[1:])
  i = jnp.clip(jnp.searchsorted(tau, t, side="right") - 1, 0, tau.shape[0] - 2)
  gap = tau[i + 1] - tau[i]
  w = jnp.clip((t - tau[i]) / jnp.where(gap > 0, gap, 1.0), 0.0, 1.0)[:, None, None]
  return pose[i] + w * (pose[i + 1] - pose[i])


_CORNERS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))


@jax.named_scope("jax_acc.explicit_swept_boxes")
def explicit_swept_boxes(
  boxes: Float[Array, "boxes 5"],
  predicted: PredictedPoses,
  t_lo: Float[Array, " stages"],
  t_hi: Float[Array, " stages"],
) -> Float[Array, "stages boxes 5"]:
  """One rectangle per stage and box that holds the box over its window, for explicit poses.

  Each box's rectangles share one orientation, its predicted yaw at the middle of the first
  window (exact for a box that keeps its heading, a car in its lane). A rectangle holds the
  corners of every sample inside the window and of the box interpolated at the window's two
  ends, grown on every side by ``r dpsi^2 / 8``, ``r`` the box's half diagonal and ``dpsi`` the
  largest turn between two samples over the window: between two samples a corner runs within
  that distance of the chord between its two positions (the sagitta of a turn by ``dpsi``), so
  the box, the convex hull of its corners, stays inside. The windows all end at ``t_hi`` (the
  horizon, ``stage_windows``), so each is a suffix of the samples: the extents are suffix
  minima and maxima over the samples, O(P + S) per box.

  Args:
    boxes: (K, 5) now, world frame (the sizes; the centres are the reference of the
      projections, for float32 precision far from the origin).
    predicted: the poses (P, K, 3) at ``time`` (P,), read relative to ``now``.
    t_lo, t_hi: (S,) windows [s] after now, ``t_lo <= t_hi``, ``t_hi`` the same for all.

  Returns:
    (S, K, 5) rectangles ``[x, y, yaw, length, width]``.
  """
  tau = predicted.time - predicted.now  # (P,)
  pose = _unwrapped(predicted.pose)  # (P, K, 3)
  half = 0.5 * boxes[:, 3:5]  # (K, 2)
  ref_yaw = interpolate_poses(tau, pose, 0.5 * (t_lo[:1] + t_hi[:1]))[0, :, 2]  # (K,)
  cu, su = jnp.cos(ref_yaw), jnp.sin(ref_yaw)
  signs = jnp.asarray(_CORNERS, boxes.dtype)  # (4, 2)

  def extents(p):
    """(..., K, 3) poses -> their corners' (u_min, u_max, w_min, w_max) on the box's axes
    about its centre now, each (..., K)."""
    c, s = jnp.cos(p[..., 2])[..., None], jnp.sin(p[..., 2])[..., None]
    du, dv = signs[:, 0] * half[:, None, 0], signs[:, 1] * half[:, None, 1]  # (K, 4)
    x = (p[..., 0] - boxes[:, 0])[..., None] + c * du - s * dv
    y = (p[..., 1] - boxes[:, 1])[..., None] + s * du + c * dv
    u = cu[:, None] * x + su[:, None] * y
    w = -su[:, None] * x + cu[:, None] * y
    return u.min(-1), u.max(-1), w.min(-1), w.max(-1)

  inf = jnp.asarray(jnp.inf, boxes.dtype)
  # Samples strictly inside (t_lo, t_hi): suffix extrema from the first sample after t_lo, the
  # samples at or beyond t_hi left out.
  before_end = (tau < t_hi[0])[:, None]  # (P, 1)
  sample = extents(pose)  # 4 x (P, K)
  first = jnp.searchsorted(tau, t_lo, side="right")  # (S,) first sample after t_lo

  def suffix(values, reduce, empty):
    masked = jnp.where(before_end, values, empty)
    run = reduce(masked[::-1], axis=0)[::-1]  # run[i] = reduce over samples i..P-1
    padded = jnp.concatenate([run, jnp.full((1,) + run.shape[1:], empty)], axis=0)
    return padded[first]  # (S, K)

  lo_end, hi_end = (
    extents(interpolate_poses(tau, pose, t_lo)),
    extents(interpolate_poses(tau, pose, t_hi)),
  )
  u_lo = jnp.minimum(jnp.minimum(lo_end[0], hi_end[0]), suffix(sample[0], jax.lax.cummin, inf))
  u_hi = jnp.maximum(jnp.maximum(lo_end[1], hi_end[1]), suffix(sample[1], jax.lax.cummax, -inf))
  w_lo = jnp.minimum(jnp.minimum(lo_end[2], hi_end[2]), suffix(sample[2], jax.lax.cummin, inf))
  w_hi = jnp.maximum(jnp.maximum(lo_end[3], hi_end[3]), suffix(sample[3], jax.lax.cummax, -inf))
  # The largest turn between samples over the window: segments from the one holding t_lo on,
  # those starting at or beyond t_hi left out.
  if tau.shape[0] > 1:
    turn = jnp.abs(jnp.diff(pose[..., 2], axis=0))  # (P-1, K)
    turn = jnp.where((tau[:-1] < t_hi[0])[:, None], turn, 0.0)
    run = jax.lax.cummax(turn[::-1], axis=0)[::-1]
    run = jnp.concatenate([run, jnp.zeros((1,) + run.shape[1:], run.dtype)], axis=0)
    dpsi = run[jnp.clip(first - 1, 0, tau.shape[0] - 1)]  # (S, K)
  else:
    dpsi = jnp.zeros(t_lo.shape + half.shape[:1], boxes.dtype)
  sagitta = jnp.hypot(half[:, 0], half[:, 1]) * dpsi**2 / 8.0
  u_mid, w_mid = 0.5 * (u_lo + u_hi), 0.5 * (w_lo + w_hi)
  swept = jnp.stack(
    [
      boxes[:, 0] + cu * u_mid - su * w_mid,
      boxes[:, 1] + su * u_mid + cu * w_mid,
      jnp.broadcast_to(ref_yaw, u_mid.shape),
      u_hi - u_lo + 2.0 * sagitta,
      w_hi - w_lo + 2.0 * sagitta,
    ],
    axis=-1,
  )
  still = ~_poses_move(boxes, predicted)
  return jnp.where(still[:, None], boxes, swept)


def _poses_move(boxes: Float[Array, "boxes 5"], predicted: PredictedPoses) -> Bool[Array, " boxes"]:
  """(K,) bool: some predicted pose differs from the box now."""
  return jnp.any(predicted.pose != boxes[None, :, :3], axis=(0, 2))


def boxes_at(obstacles: Obstacles, t: ScalarLike) -> Float[Array, "boxes 5"]:
  """(K, 5) where the obstacles' prediction puts the boxes ``t`` [s] after now: static boxes
  where they are, ``predict_boxes`` for a constant speed and yaw rate, the poses interpolated
  (``interpolate_poses``) for explicit ones, the sizes kept."""
  motion = obstacles.motion
  if motion is None:
    return obstacles.boxes
  if isinstance(motion, PredictedPoses):
    t = jnp.asarray(t, obstacles.boxes.dtype)[None]
    pose = interpolate_poses(motion.time - motion.now, _unwrapped(motion.pose), t)[0]
    return jnp.concatenate([pose, obstacles.boxes[:, 3:]], axis=-1)
  return predict_boxes(obstacles.boxes, motion, t)


def tree_boxes(
  obstacles: Obstacles, progress: Float[Array, " stages"], v: ScalarLike, params: ACCParams
) -> Float[Array, "*stages boxes 5"]:
  """The world-frame boxes the tree is checked against: ``obstacles.boxes`` (K, 5) for static
  obstacles, else one enclosing rectangle per stage and box, (N+1, K, 5), over the windows of
  ``stage_windows(progress, v, params)`` (``swept_boxes`` for a constant speed and yaw rate,
  ``explicit_swept_boxes`` for explicit poses)."""
  if obstacles.motion is None:
    return obstacles.boxes
  t_lo, t_hi = stage_windows(progress, v, params)
  if isinstance(obstacles.motion, PredictedPoses):
    return explicit_swept_boxes(obstacles.boxes, obstacles.motion, t_lo, t_hi)
  return swept_boxes(obstacles.boxes, obstacles.motion, t_lo, t_hi)


def moving(obstacles: Obstacles) -> Bool[Array, " boxes"] | None:
  """(K,) bool: the boxes whose predicted motion is not zero (explicit poses: some pose differs
  from the box now); None for static obstacles.

  The tree check tests their swept rectangles with the exact test whatever
  ``ACCParams.collision_test`` says: a rectangle swept over a window is many times the
  ellipse's length, so the point test's nine points (corners, edge midpoints, centre) can lie
  outside the ellipse while the rectangle crosses it. Boxes that do not move keep the chosen
  test, so a zero motion still gives the static command bit for bit.
  """
  if obstacles.motion is None:
    return None
  if isinstance(obstacles.motion, PredictedPoses):
    return _poses_move(obstacles.boxes, obstacles.motion)
  velocity, rate = obstacles.motion.velocity, obstacles.motion.yaw_rate
  return jnp.any(velocity != 0.0, axis=-1) | (rate != 0.0)
