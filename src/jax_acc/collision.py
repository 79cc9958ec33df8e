"""Collision check of tree states against obstacle boxes, with the ego vehicle as an ellipse.

The ego ellipse is centred at the CoM, aligned with the heading, with semi-axes
``a = sqrt(2)*max(front_overhang, rear_overhang) + margin`` (longitudinal) and
``b = sqrt(2)*width/2 + margin`` (lateral): the smallest ellipse of that aspect ratio around the
body. Every test works in the state's ellipse frame scaled to the unit disc (``x/a``, ``y/b``),
where the box becomes a parallelogram ``c + s*u + t*w``, ``|s|, |t| <= 1``.

Two tests, selected by ``ACCParams.collision_test``:

* ``"point"`` (the paper's): the box collides when one of its 9 test points (4 corners,
  4 edge midpoints, centre) lies strictly inside the ellipse.
* ``"exact"``: the box collides when it overlaps the open ellipse, i.e. the origin lies in the
  parallelogram or the parallelogram's distance to the origin is below 1. Touching is not a
  collision, as for the point test. It catches boxes whose edge cuts the ellipse while all nine
  test points lie outside.

Padding slots (``valid = False``) never collide.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jax_acc.params import ACCParams, VehicleParams

__all__ = ["ellipse_semi_axes", "boxes_to_frame", "collision_matrix"]


def ellipse_semi_axes(veh: VehicleParams, params: ACCParams):
  """(a, b): longitudinal and lateral semi-axes of the ego ellipse [m]."""
  a = math.sqrt(2.0) * jnp.maximum(veh.front_overhang, veh.rear_overhang) + params.ellipse_margin
  b = math.sqrt(2.0) * veh.width / 2.0 + params.ellipse_margin
  return a, b


def boxes_to_frame(boxes, x0, y0, theta0):
  """Maps world-frame boxes (K, 5) into the frame of pose ``(x0, y0, theta0)``."""
  c, s = jnp.cos(theta0), jnp.sin(theta0)
  dx, dy = boxes[:, 0] - x0, boxes[:, 1] - y0
  return jnp.stack([c * dx + s * dy, -s * dx + c * dy, boxes[:, 2] - theta0,
                    boxes[:, 3], boxes[:, 4]], axis=-1)


def _parallelograms(x, y, theta, boxes, a, b):
  """Each box in each state's unit-disc frame.

  Args:
    x, y, theta: (...S) state poses (same frame as ``boxes``).
    boxes: (K, 5).

  Returns:
    (cx, cy, ux, uy, wx, wy), each (...S, K): centre and half-edge vectors (along the box's
    length and width) after rotation into the state frame and scaling by (1/a, 1/b).
  """
  ct, st = jnp.cos(theta)[..., None], jnp.sin(theta)[..., None]
  cp, sp = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
  dx, dy = boxes[:, 0] - x[..., None], boxes[:, 1] - y[..., None]
  cx = (ct * dx + st * dy) / a
  cy = (ct * dy - st * dx) / b
  cphi = cp * ct + sp * st  # cos(yaw - theta)
  sphi = sp * ct - cp * st  # sin(yaw - theta)
  half_l, half_w = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
  return (cx, cy, half_l * cphi / a, half_l * sphi / b, -half_w * sphi / a, half_w * cphi / b)


def _point_test(cx, cy, ux, uy, wx, wy):
  """True where one of the 9 test points lies strictly inside the unit disc."""
  hit = None
  for su in (-1.0, 0.0, 1.0):
    px, py = cx + su * ux, cy + su * uy
    for sw in (-1.0, 0.0, 1.0):
      qx, qy = px + sw * wx, py + sw * wy
      inside = qx * qx + qy * qy < 1.0
      hit = inside if hit is None else hit | inside
  return hit


def _segment_dist2(px, py, dx, dy):
  """Squared distance from the origin to the segment ``p + t d``, t in [0, 1] (a point if d = 0)."""
  dd = dx * dx + dy * dy
  t = jnp.clip(-(px * dx + py * dy) / jnp.where(dd > 0, dd, 1.0), 0.0, 1.0)
  qx, qy = px + t * dx, py + t * dy
  return qx * qx + qy * qy


def _exact_test(cx, cy, ux, uy, wx, wy):
  """True where the parallelogram ``c + s u + t w`` (|s|,|t| <= 1) meets the open unit disc."""
  det = ux * wy - uy * wx
  s_num = wx * cy - wy * cx     # s * det, solving u s + w t = -c
  t_num = uy * cx - ux * cy     # t * det
  # A box of zero length or width (det = 0) has no interior: only its edges count.
  origin_inside = ((jnp.abs(s_num) <= jnp.abs(det)) & (jnp.abs(t_num) <= jnp.abs(det))
                   & (det != 0))
  # Edges s = +-1 (direction 2w) and t = +-1 (direction 2u), each from its first corner.
  d2 = jnp.minimum(
      jnp.minimum(_segment_dist2(cx + ux - wx, cy + uy - wy, 2 * wx, 2 * wy),
                  _segment_dist2(cx - ux - wx, cy - uy - wy, 2 * wx, 2 * wy)),
      jnp.minimum(_segment_dist2(cx - ux + wx, cy - uy + wy, 2 * ux, 2 * uy),
                  _segment_dist2(cx - ux - wx, cy - uy - wy, 2 * ux, 2 * uy)))
  return origin_inside | (d2 < 1.0)


@jax.named_scope("jax_acc.collision_matrix")
def collision_matrix(x, y, theta, boxes, valid, veh: VehicleParams, params: ACCParams):
  """Which states collide with a valid box.

  Args:
    x, y, theta: (...S) state poses in the frame of ``boxes``.
    boxes: (K, 5) ``[x, y, yaw, length, width]``.
    valid: (K,) bool.

  Returns:
    (...S) bool.
  """
  a, b = ellipse_semi_axes(veh, params)
  geometry = _parallelograms(x, y, theta, boxes, a, b)
  test = _exact_test if params.collision_test == "exact" else _point_test
  return jnp.any(test(*geometry) & valid, axis=-1)
