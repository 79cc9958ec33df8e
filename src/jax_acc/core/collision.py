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

``clearance`` is the signed counterpart of ``collision_matrix`` for smooth relaxations
(``jax_acc.core.relaxed``) and safety metrics: a state collides exactly where its clearance is < 0.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jax_acc.core import dynamics
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import Array, ArrayLike, Bool, Float, ScalarLike

__all__ = [
  "ellipse_semi_axes",
  "boxes_to_frame",
  "vectors_to_frame",
  "collision_matrix",
  "clearance",
  "FAR",
]


def ellipse_semi_axes(veh: VehicleParams, params: ACCParams) -> tuple[ScalarLike, ScalarLike]:
  """(a, b): longitudinal and lateral semi-axes of the ego ellipse [m]."""
  a = math.sqrt(2.0) * jnp.maximum(veh.front_overhang, veh.rear_overhang) + params.ellipse_margin
  b = math.sqrt(2.0) * veh.width / 2.0 + params.ellipse_margin
  return a, b


def boxes_to_frame(
  boxes: Float[Array, "*batch boxes 5"], x0: ScalarLike, y0: ScalarLike, theta0: ScalarLike
) -> Float[Array, "*batch boxes 5"]:
  """Maps world-frame boxes (..., K, 5) into the frame of pose ``(x0, y0, theta0)``."""
  x, y = vectors_to_frame(boxes[..., 0] - x0, boxes[..., 1] - y0, theta0)
  return jnp.stack([x, y, boxes[..., 2] - theta0, boxes[..., 3], boxes[..., 4]], axis=-1)


def vectors_to_frame(
  vx: Float[ArrayLike, "*#batch"], vy: Float[ArrayLike, "*#batch"], theta0: ScalarLike
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"]]:
  """World-frame vectors ``(vx, vy)`` (offsets [m], velocities [m/s]) in a frame turned by
  ``theta0`` [rad]."""
  c, s = jnp.cos(theta0), jnp.sin(theta0)
  return c * vx + s * vy, -s * vx + c * vy


def _parallelograms(x, y, theta, boxes, a, b):
  """Each box in each state's unit-disc frame.

  Args:
    x, y, theta: (...S) state poses (same frame as ``boxes``).
    boxes: (K, 5), or (...S, K, 5): boxes per state.

  Returns:
    (cx, cy, ux, uy, wx, wy), each (...S, K): centre and half-edge vectors (along the box's
    length and width) after rotation into the state frame and scaling by (1/a, 1/b).
  """
  # Trigonometry once per state and once per box, materialised before the pairwise part: left
  # to itself XLA:CPU fuses the (elementwise) sines and cosines into the per-pair loop and
  # evaluates them M (N+1) K times, not M (N+1) + K times (docs/performance.md).
  # Stacked and behind an optimization barrier: neither alone kept them out of that loop.
  per_state = dynamics.cos_sin(theta)
  # Per box: the half-edges already scaled by 1/a and 1/b, so the per-pair part has no division.
  inv_a, inv_b = 1.0 / a, 1.0 / b
  half_l, half_w = 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]
  per_box = jax.lax.optimization_barrier(
    jnp.stack(
      [
        boxes[..., 0],
        boxes[..., 1],
        jnp.cos(boxes[..., 2]),
        jnp.sin(boxes[..., 2]),
        half_l * inv_a,
        half_l * inv_b,
        half_w * inv_a,
        half_w * inv_b,
      ],
      -1,
    )
  )
  ct, st = per_state[..., 0, None], per_state[..., 1, None]
  cp, sp = per_box[..., 2], per_box[..., 3]
  dx, dy = per_box[..., 0] - x[..., None], per_box[..., 1] - y[..., None]
  cx = (ct * dx + st * dy) * inv_a
  cy = (ct * dy - st * dx) * inv_b
  cphi = cp * ct + sp * st  # cos(yaw - theta)
  sphi = sp * ct - cp * st  # sin(yaw - theta)
  l_a, l_b, w_a, w_b = (per_box[..., i] for i in range(4, 8))
  return (cx, cy, l_a * cphi, l_b * sphi, -w_a * sphi, w_b * cphi)


def _test_points_r2(cx, cy, ux, uy, wx, wy):
  """Squared unit-disc radii of the 9 test points (4 corners, 4 edge midpoints, centre), in the
  order ``su, sw = -1, 0, 1`` (``su`` outer): ``c + su u + sw w``, written without multiplying
  by 0 or 1 (which XLA would compute)."""
  for px, py in ((cx - ux, cy - uy), (cx, cy), (cx + ux, cy + uy)):
    for qx, qy in ((px - wx, py - wy), (px, py), (px + wx, py + wy)):
      yield qx * qx + qy * qy


def _point_test(cx, cy, ux, uy, wx, wy):
  """True where one of the 9 test points lies strictly inside the unit disc."""
  hit = None
  for r2 in _test_points_r2(cx, cy, ux, uy, wx, wy):
    inside = r2 < 1.0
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
  origin_inside, d2 = _exact_geometry(cx, cy, ux, uy, wx, wy)
  return origin_inside | (d2 < 1.0)


def _exact_geometry(cx, cy, ux, uy, wx, wy):
  """(origin inside the parallelogram, squared distance from the origin to its edges)."""
  det = ux * wy - uy * wx
  s_num = wx * cy - wy * cx  # s * det, solving u s + w t = -c
  t_num = uy * cx - ux * cy  # t * det
  # A box of zero length or width (det = 0) has no interior: only its edges count.
  origin_inside = (jnp.abs(s_num) <= jnp.abs(det)) & (jnp.abs(t_num) <= jnp.abs(det)) & (det != 0)
  # Edges s = +-1 (direction 2w) and t = +-1 (direction 2u), each from its first corner.
  d2 = jnp.minimum(
    jnp.minimum(
      _segment_dist2(cx + ux - wx, cy + uy - wy, 2 * wx, 2 * wy),
      _segment_dist2(cx - ux - wx, cy - uy - wy, 2 * wx, 2 * wy),
    ),
    jnp.minimum(
      _segment_dist2(cx - ux + wx, cy - uy + wy, 2 * ux, 2 * uy),
      _segment_dist2(cx - ux - wx, cy - uy - wy, 2 * ux, 2 * uy),
    ),
  )
  return origin_inside, d2


@jax.named_scope("jax_acc.collision_matrix")
def collision_matrix(
  x: Float[Array, "*batch"],
  y: Float[Array, "*batch"],
  theta: Float[Array, "*batch"],
  boxes: Float[Array, "*stages boxes 5"],
  valid: Bool[Array, " boxes"],
  veh: VehicleParams,
  params: ACCParams,
  exact: Bool[Array, " boxes"] | None = None,
) -> Bool[Array, "*batch"]:
  """Which states collide with a valid box.

  Args:
    x, y, theta: (...S) state poses in the frame of ``boxes``.
    boxes: (K, 5) ``[x, y, yaw, length, width]``, or boxes per state broadcasting against
      (...S, K, 5) (one rectangle per tree stage for moving obstacles, (N+1, K, 5)).
    valid: (K,) bool.
    exact: (K,) bool or None: boxes tested exactly whatever ``params.collision_test`` says (the
      swept rectangles of moving obstacles, ``prediction.moving``: their length defeats the
      point test's nine points).

  Returns:
    (...S) bool.
  """
  a, b = ellipse_semi_axes(veh, params)
  geometry = _parallelograms(x, y, theta, boxes, a, b)
  if params.collision_test == "exact":
    hit = _exact_test(*geometry)
  elif exact is None:
    hit = _point_test(*geometry)
  else:
    hit = jnp.where(exact, _exact_test(*geometry), _point_test(*geometry))
  return jnp.any(hit & valid, axis=-1)


#: Clearance of a state with no valid box (padding only): finite, so that gradients stay finite.
FAR = 1e6
# The payload code of a box measured with the exact test in a point-test clearance (the nine
# test points are codes 0..8).
_EXACT = 9


def _point_nearest(cx, cy, ux, uy, wx, wy):
  """(min over the 9 test points of r^2 - 1, that point's index 0..8 in ``_test_points_r2``'s
  order: ``su = index // 3 - 1``, ``sw = index % 3 - 1``)."""
  best = index = None
  for i, r2 in enumerate(_test_points_r2(cx, cy, ux, uy, wx, wy)):
    if best is None:
      best, index = r2, jnp.zeros(r2.shape, jnp.int32)
    else:
      closer = r2 < best
      best, index = jnp.where(closer, r2, best), jnp.where(closer, i, index)
  return best - 1.0, index


def _min_with_payload(values, payload):
  """(min over the last axis, the payload of the first minimiser): one variadic reduction, so
  that XLA computes its (elementwise, fused) inputs once and materialises only the result."""

  def pick(a, b):
    (va, pa), (vb, pb) = a, b
    first = (va < vb) | ((va == vb) & (pa < pb))
    return jnp.where(first, va, vb), jnp.where(first, pa, pb)

  init = (jnp.asarray(FAR, values.dtype), jnp.asarray(jnp.iinfo(payload.dtype).max, payload.dtype))
  return jax.lax.reduce((values, payload), init, pick, (values.ndim - 1,))


def _exact_clearance(cx, cy, ux, uy, wx, wy):
  """Squared distance of the parallelogram from the origin minus 1; -1 when it holds the origin."""
  origin_inside, d2 = _exact_geometry(cx, cy, ux, uy, wx, wy)
  return jnp.where(origin_inside, -1.0, d2 - 1.0)


@jax.named_scope("jax_acc.clearance")
def clearance(
  x: Float[Array, "*batch"],
  y: Float[Array, "*batch"],
  theta: Float[Array, "*batch"],
  boxes: Float[Array, "*stages boxes 5"],
  valid: Bool[Array, " boxes"],
  veh: VehicleParams,
  params: ACCParams,
  test: str | None = None,
  exact: Bool[Array, " boxes"] | None = None,
) -> Float[Array, "*batch"]:
  """Signed clearance of states from the valid boxes, in the unit-disc frame of the ellipse.

  For the point test it is ``min(r^2) - 1`` over the 9 test points (r: radius in the ellipse
  scaled to the unit disc), for the exact test the squared unit-disc distance of the box minus 1
  (-1 when the box holds the ellipse's centre); the minimum over valid boxes. Dimensionless, and
  ``clearance < 0`` is exactly ``collision_matrix`` for the same test. Continuous and almost
  everywhere differentiable in the poses, the boxes and ``params.ellipse_margin``.

  The derivative is that of the minimising box (and test point), recomputed for that pair only:
  the value is the full minimum, untouched, and reverse mode does not differentiate the other
  9 K - 1 candidates (far cheaper than differentiating the whole minimum). Ties pick
  the first candidate.

  Args:
    x, y, theta: (...S) state poses in the frame of ``boxes``.
    boxes: (K, 5) ``[x, y, yaw, length, width]``, or boxes per state broadcasting against
      (...S, K, 5) (one rectangle per tree stage for moving obstacles, (N+1, K, 5)).
    valid: (K,) bool.
    test: ``"point"`` or ``"exact"``; default ``params.collision_test``.
    exact: (K,) bool or None: boxes measured with the exact test whatever ``test`` says (as
      for ``collision_matrix``).

  Returns:
    (...S) float; ``FAR`` where no box is valid.
  """
  const = jax.lax.stop_gradient
  test = params.collision_test if test is None else test
  a, b = ellipse_semi_axes(veh, params)
  geometry = _parallelograms(const(x), const(y), const(theta), const(boxes), const(a), const(b))
  k = boxes.shape[-2]
  mixed = test != "exact" and exact is not None
  if test == "exact":
    per_box, point = _exact_clearance(*geometry), jnp.zeros(geometry[0].shape, jnp.int32)
  else:
    per_box, point = _point_nearest(*geometry)  # (...S, K) each
    if mixed:  # the exact boxes carry the point code _EXACT
      per_box = jnp.where(exact, _exact_clearance(*geometry), per_box)
      point = jnp.where(exact, _EXACT, point)
  per_box = jnp.where(valid, per_box, FAR)
  # One reduction over the boxes carrying (box, point) as payload. Materialising the 9 K
  # candidates, or selecting with elementwise ops (which XLA then fused into, and recomputed
  # in, every consumer), cost several times more.
  value, code = _min_with_payload(per_box, point * k + jnp.arange(k, dtype=jnp.int32))
  onehot = jnp.arange(k) == (code % k)[..., None]  # (...S, K)
  nearest = jnp.sum(jnp.where(onehot[..., None], boxes, 0.0), axis=-2)  # (...S, 5)
  cx, cy, ux, uy, wx, wy = (
    g[..., 0] for g in _parallelograms(x, y, theta, nearest[..., None, :], a, b)
  )
  if test == "exact":
    active = _exact_clearance(cx, cy, ux, uy, wx, wy)
  else:
    i = code // k
    su, sw = (i // 3 - 1).astype(cx.dtype), (i % 3 - 1).astype(cx.dtype)
    active = (cx + su * ux + sw * wx) ** 2 + (cy + su * uy + sw * wy) ** 2 - 1.0
    if mixed:
      active = jnp.where(i == _EXACT, _exact_clearance(cx, cy, ux, uy, wx, wy), active)
  active = jnp.where(value < FAR, active, FAR)
  return const(value) + (active - const(active))
