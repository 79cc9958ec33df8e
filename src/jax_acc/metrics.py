"""Closed-loop metrics: the true vehicle rectangle against obstacle rectangles."""

from __future__ import annotations

import jax.numpy as jnp

from jax_acc.params import VehicleParams

__all__ = ["body_box", "boxes_overlap", "body_collisions"]


def body_box(x, y, theta, veh: VehicleParams):
  """(..., 5) box ``[x, y, yaw, length, width]`` of the vehicle body for CoM poses (...)."""
  shift = 0.5 * (veh.front_overhang - veh.rear_overhang)   # body centre ahead of the CoM
  x, y, theta = jnp.broadcast_arrays(x, y, theta)
  length = jnp.full_like(x, veh.length)
  width = jnp.full_like(x, veh.width)
  return jnp.stack([x + shift * jnp.cos(theta), y + shift * jnp.sin(theta), theta, length,
                    width], axis=-1)


def _projection_radius(box, axis_c, axis_s):
  """Half extent of boxes (..., 5) projected on unit axes (cos, sin) of broadcastable shape."""
  c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
  along = jnp.abs(c * axis_c + s * axis_s)
  across = jnp.abs(-s * axis_c + c * axis_s)
  return 0.5 * box[..., 3] * along + 0.5 * box[..., 4] * across


def boxes_overlap(a, b):
  """True where oriented boxes ``a`` and ``b`` (..., 5) overlap (separating-axis test).

  Touching boxes (a gap of exactly 0 on some axis) do not overlap.
  """
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  separated = None
  for box in (a, b):
    c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
    for axis_c, axis_s in ((c, s), (-s, c)):
      gap = jnp.abs(dx * axis_c + dy * axis_s) - (_projection_radius(a, axis_c, axis_s)
                                                 + _projection_radius(b, axis_c, axis_s))
      sep = gap >= 0.0
      separated = sep if separated is None else separated | sep
  return ~separated


def body_collisions(x, y, theta, boxes, valid, veh: VehicleParams):
  """(...,) bool: the body at CoM poses (...) overlaps a valid box of ``boxes`` (K, 5)."""
  body = body_box(x, y, theta, veh)[..., None, :]
  return jnp.any(boxes_overlap(body, boxes) & valid, axis=-1)
