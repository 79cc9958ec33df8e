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

from jax_acc.core.datatypes import ObstacleMotion, Obstacles
from jax_acc.core.params import ACCParams
from jax_acc.core.typing import Array, ArrayLike, Bool, Float, ScalarLike

__all__ = [
  "predict_boxes",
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


def tree_boxes(
  obstacles: Obstacles, progress: Float[Array, " stages"], v: ScalarLike, params: ACCParams
) -> Float[Array, "*stages boxes 5"]:
  """The world-frame boxes the tree is checked against: ``obstacles.boxes`` (K, 5) for static
  obstacles, else one enclosing rectangle per stage and box, (N+1, K, 5), over the windows of
  ``stage_windows(progress, v, params)``."""
  if obstacles.motion is None:
    return obstacles.boxes
  t_lo, t_hi = stage_windows(progress, v, params)
  return swept_boxes(obstacles.boxes, obstacles.motion, t_lo, t_hi)


def moving(obstacles: Obstacles) -> Bool[Array, " boxes"] | None:
  """(K,) bool: the boxes whose predicted motion is not zero; None for static obstacles.

  The tree check tests their swept rectangles with the exact test whatever
  ``ACCParams.collision_test`` says: a rectangle swept over a window is many times the
  ellipse's length, so the point test's nine points (corners, edge midpoints, centre) can lie
  outside the ellipse while the rectangle crosses it. Boxes that do not move keep the chosen
  test, so a zero motion still gives the static command bit for bit.
  """
  if obstacles.motion is None:
    return None
  velocity, rate = obstacles.motion.velocity, obstacles.motion.yaw_rate
  return jnp.any(velocity != 0.0, axis=-1) | (rate != 0.0)
