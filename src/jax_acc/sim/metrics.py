"""Closed-loop metrics: the true vehicle rectangle against obstacle rectangles."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp

from jax_acc.core.datatypes import Obstacles
from jax_acc.core.filter import FAIL_SAFE_CAUSES
from jax_acc.core.params import VehicleParams
from jax_acc.core.typing import Array, ArrayLike, Bool, Float, ScalarLike, Shaped
from jax_acc.sim.traffic import Trajectory, truth_at

if TYPE_CHECKING:
  from jax_acc.sim.loop import Record

__all__ = [
  "body_box",
  "boxes_overlap",
  "body_collisions",
  "box_corners",
  "box_distance",
  "box_signed_distance",
  "closed_loop_metrics",
  "STOP_SPEED",
  "OVERRIDE_TOL",
]


def body_box(
  x: Float[ArrayLike, "#*batch"],
  y: Float[ArrayLike, "#*batch"],
  theta: Float[ArrayLike, "#*batch"],
  veh: VehicleParams,
) -> Float[Array, "*batch 5"]:
  """(..., 5) box ``[x, y, yaw, length, width]`` of the vehicle body for CoM poses (...)."""
  shift = 0.5 * (veh.front_overhang - veh.rear_overhang)  # body centre ahead of the CoM
  x, y, theta = jnp.broadcast_arrays(x, y, theta)
  length = jnp.full_like(x, veh.length)
  width = jnp.full_like(x, veh.width)
  return jnp.stack(
    [x + shift * jnp.cos(theta), y + shift * jnp.sin(theta), theta, length, width], axis=-1
  )


def _projection_radius(box, axis_c, axis_s):
  """Half extent of boxes (..., 5) projected on unit axes (cos, sin) of broadcastable shape."""
  c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
  along = jnp.abs(c * axis_c + s * axis_s)
  across = jnp.abs(-s * axis_c + c * axis_s)
  return 0.5 * box[..., 3] * along + 0.5 * box[..., 4] * across


def boxes_overlap(
  a: Float[Array, "#*batch 5"], b: Float[Array, "#*batch 5"]
) -> Bool[Array, "*batch"]:
  """True where oriented boxes ``a`` and ``b`` (..., 5) overlap (separating-axis test).

  Touching boxes (a gap of exactly 0 on some axis) do not overlap.
  """
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  separated = None
  for box in (a, b):
    c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
    for axis_c, axis_s in ((c, s), (-s, c)):
      gap = jnp.abs(dx * axis_c + dy * axis_s) - (
        _projection_radius(a, axis_c, axis_s) + _projection_radius(b, axis_c, axis_s)
      )
      sep = gap >= 0.0
      separated = sep if separated is None else separated | sep
  return ~separated


def body_collisions(
  x: Float[Array, "*batch"],
  y: Float[Array, "*batch"],
  theta: Float[Array, "*batch"],
  boxes: Float[Array, "*#batch boxes 5"],
  valid: Bool[Array, "*#batch boxes"],
  veh: VehicleParams,
) -> Bool[Array, "*batch"]:
  """(...,) bool: the body at CoM poses (...) overlaps a valid box of ``boxes`` (K, 5), or of
  each pose's own boxes (..., K, 5) with validity (..., K) (moving road users)."""
  body = body_box(x, y, theta, veh)[..., None, :]
  return jnp.any(boxes_overlap(body, boxes) & valid, axis=-1)


def box_corners(box: Float[Array, "*batch 5"]) -> Float[Array, "*batch 4 2"]:
  """(..., 4, 2) corners of boxes (..., 5), counter-clockwise."""
  c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
  hl, hw = 0.5 * box[..., 3], 0.5 * box[..., 4]
  signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
  along = signs[:, 0] * hl[..., None]
  across = signs[:, 1] * hw[..., None]
  x = box[..., 0, None] + c[..., None] * along - s[..., None] * across
  y = box[..., 1, None] + s[..., None] * along + c[..., None] * across
  return jnp.stack([x, y], axis=-1)


def _point_segment_distance(p, a, b):
  """Distance from points p (..., 2) to segments a-b (..., 2).

  Written per component: sums over the size-2 coordinate axis made XLA's CPU backend hand the
  whole corner-edge computation to a library fusion that took most of a closed loop's time.
  """
  abx, aby = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  apx, apy = p[..., 0] - a[..., 0], p[..., 1] - a[..., 1]
  t = jnp.clip((apx * abx + apy * aby) / jnp.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
  dx, dy = apx - t * abx, apy - t * aby
  return jnp.sqrt(dx * dx + dy * dy)


def box_distance(
  a: Float[Array, "#*batch 5"], b: Float[Array, "#*batch 5"]
) -> Float[Array, "*batch"]:
  """(...,) Euclidean distance between oriented boxes ``a`` and ``b`` (..., 5); 0 if they overlap.

  For disjoint convex polygons the distance is attained between a corner of one and an edge of
  the other: the minimum over the 2 x 4 x 4 corner-edge pairs.
  """
  ca, cb = box_corners(a), box_corners(b)
  dists = []
  for p, q in ((ca, cb), (cb, ca)):
    start = q[..., None, :, :]  # (..., 1, 4 edges, 2)
    end = jnp.roll(q, -1, axis=-2)[..., None, :, :]
    dists.append(jnp.min(_point_segment_distance(p[..., :, None, :], start, end), axis=(-2, -1)))
  return jnp.where(boxes_overlap(a, b), 0.0, jnp.minimum(*dists))


def box_signed_distance(
  a: Float[Array, "#*batch 5"], b: Float[Array, "#*batch 5"]
) -> Float[Array, "*batch"]:
  """(...,) signed distance between oriented boxes ``a`` and ``b`` (..., 5) [m]: their distance
  (``box_distance``) where disjoint, minus the penetration depth where they overlap.

  The penetration depth is the smallest translation that separates them: for two convex polygons
  it is along one of their edge normals, so it is the smallest overlap of the projections on the
  4 axes of the separating-axis test. Continuous across contact (0 there from both sides).
  """
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  overlaps = []
  for box in (a, b):
    c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
    for axis_c, axis_s in ((c, s), (-s, c)):
      reach = _projection_radius(a, axis_c, axis_s) + _projection_radius(b, axis_c, axis_s)
      overlaps.append(reach - jnp.abs(dx * axis_c + dy * axis_s))
  depth = jnp.min(jnp.stack(overlaps, axis=-1), axis=-1)
  # Every projection overlapping (depth > 0) is boxes_overlap's test, on the same projections.
  return jnp.where(depth > 0.0, -depth, box_distance(a, b))


#: Speed below which the car counts as stopped [m/s].
STOP_SPEED = 0.01
#: The controller overrode the operator when its speed command is this far below the desired
#: speed the vehicle holds [m/s].
OVERRIDE_TOL = 0.1


def closed_loop_metrics(
  rec: Record,
  obstacles: Obstacles | Trajectory,
  veh: VehicleParams,
  v_des: ScalarLike,
  controller_steps: int = 5,
  until: ScalarLike | None = None,
) -> dict[str, Shaped[Array, ""]]:
  """Per-run safety and comfort metrics of one closed loop (``simulate``'s Record).

  Args:
    rec: the run's ``Record`` (``t, x, y, theta, v, a, v_cmd, v_des_link, fail_safe`` are read);
      ``t`` is the time at the end of each plant step, so ``t[0]`` is the step length.
    obstacles: the true obstacles (K,): static boxes, or moving road users (a Trajectory, read
      at each plant sample's time; no contact counts where the truth is unknown).
    v_des: () the operator's desired speed [m/s].
    controller_steps: plant steps per controller step (5 at 20 Hz).
    until: () the run's end [s], a whole number of controller periods (None: the record's end).
      Every metric covers only the plant samples at ``t <= until`` (to half a plant step) and
      the controller periods they make up: a run on a recording that ends before the record
      (``jax_acc.studies.families``, ``[recorded]``) is measured over the recording only.

  Returns:
    dict of () arrays:
      collision (bool): the body rectangle overlapped a true obstacle rectangle at a plant step;
      collision_time [s] (NaN if none); collision_moving (bool): such a contact at a step
      whose speed was at least ``STOP_SPEED`` (the ego moved into contact or was hit while
      moving: what the filter must prevent); collision_front (bool): a contact with a box that
      began at such a step with the box's centre ahead of the body's centre along the heading
      (the ego drove into it; a road user that runs into its back or side from behind, and
      then on through it, is not counted here);
      collision_standing (bool): a contact that began at
      a step whose speed was below it (hit while standing, which no speed filter prevents; only
      moving road users cause it; a car that drives into a box and stops in it counts as moving
      only); min_clearance [m]: smallest body-obstacle distance over
      the run (0 on contact; NaN without obstacles); stopped (bool): the speed fell below
      ``STOP_SPEED``; stop_time [s] and stop_distance [m, path length] of the first standstill
      (NaN if none); distance [m]; mean_speed_ratio: mean v / v_des; override_share: share of
      plant steps with ``v_cmd < v_des_link - OVERRIDE_TOL`` (counts comfort-limited speed-up
      too); peak_decel [m/s^2]: max of -(50 ms mean acceleration) (the plant reaches each
      speed command within one 10 ms step, so its instantaneous acceleration sits at its clamp;
      the 50 ms mean is the speed change per controller period); peak_jerk [m/s^3]: max change
      of the 50 ms mean acceleration per 50 ms; fail_safe_count: controller steps with the
      fail-safe stop; fail_safe_<cause> for each cause of ``jax_acc.core.filter.FAIL_SAFE_CAUSES``
      (no_room, qp, non_finite, reversing): controller steps whose fail-safe had that cause (a
      step may have several); plan_peak_decel, plan_peak_jerk: the peaks over the controller
      periods that followed the plan (no fail-safe; a jerk counts when both periods it spans
      did), 0 if none; fail_safe_peak_decel, fail_safe_peak_jerk: over the rest (a jerk whose
      periods include a fail-safe one), 0 if none.
  """
  dt = rec.t[0]
  body = body_box(rec.x, rec.y, rec.theta, veh)[:, None, :]
  boxes, valid = truth_at(obstacles, rec.t)  # (T, K, 5), (T, K)
  # The samples and controller periods measured (all of them without ``until``: the masks
  # below then leave every value as it was).
  keep = None if until is None else rec.t <= until + 0.5 * dt
  keep_period = None if keep is None else keep.reshape(-1, controller_steps).all(axis=1)
  only = lambda x, mask: x if mask is None else x & mask
  mean = lambda x: jnp.mean(x) if keep is None else jnp.sum(jnp.where(keep, x, 0)) / keep.sum()
  touching = boxes_overlap(body, boxes) & valid
  hit = only(jnp.any(touching, axis=-1), keep)
  ahead = (boxes[..., 0] - body[..., 0]) * jnp.cos(rec.theta)[:, None] + (
    boxes[..., 1] - body[..., 1]
  ) * jnp.sin(rec.theta)[:, None] > 0.0
  # Contacts that begin at a step (per box): a recorded road user drives on through the ego,
  # so where its centre is when the contact ends says nothing.
  began = touching & ~jnp.concatenate([jnp.zeros_like(touching[:1]), touching[:-1]])
  clearance = jnp.where(valid, box_distance(body, boxes), jnp.inf).min(axis=-1)
  clearance = clearance if keep is None else jnp.where(keep, clearance, jnp.inf)
  nan = jnp.full((), jnp.nan, rec.v.dtype)
  first = lambda mask, values: jnp.where(mask.any(), values[jnp.argmax(mask)], nan)
  travelled = jnp.cumsum(rec.v if keep is None else jnp.where(keep, rec.v, 0.0)) * dt
  still = rec.v < STOP_SPEED
  a_mean = rec.a.reshape(-1, controller_steps).mean(axis=1)
  jerk = jnp.abs(jnp.diff(a_mean)) / (controller_steps * dt)
  min_clear = clearance.min()
  fail_safe = only(rec.fail_safe[::controller_steps], keep_period)
  cause = rec.fail_safe_cause[::controller_steps]
  cause = cause if keep_period is None else jnp.where(keep_period, cause, 0)
  planned = only(~rec.fail_safe[::controller_steps], keep_period)
  planned_pair = planned[1:] & planned[:-1]
  measured_pair = None if keep_period is None else keep_period[1:] & keep_period[:-1]
  peak = lambda x, mask: jnp.max(jnp.where(mask, x, 0.0), initial=0.0)
  failed_pair = ~planned_pair if measured_pair is None else ~planned_pair & measured_pair
  by_cause = {
    f"fail_safe_{name}": jnp.sum((cause & bit) != 0) for name, bit in FAIL_SAFE_CAUSES.items()
  }
  return dict(
    collision=hit.any(),
    collision_time=first(hit, rec.t),
    collision_moving=jnp.any(hit & ~still),
    collision_front=jnp.any(only(jnp.any(began & ahead, axis=-1), keep) & ~still),
    collision_standing=jnp.any(hit & ~jnp.concatenate([jnp.zeros(1, bool), hit[:-1]]) & still),
    min_clearance=jnp.where(jnp.isfinite(min_clear), min_clear, nan),
    stopped=only(still, keep).any(),
    stop_time=first(only(still, keep), rec.t),
    stop_distance=first(only(still, keep), travelled),
    distance=travelled[-1],
    mean_speed_ratio=mean(rec.v) / jnp.maximum(v_des, 1e-6),
    override_share=mean(rec.v_cmd < rec.v_des_link - OVERRIDE_TOL),
    peak_decel=jnp.max(-a_mean if keep is None else jnp.where(keep_period, -a_mean, -jnp.inf)),
    peak_jerk=jnp.max(jerk, initial=0.0) if keep is None else peak(jerk, measured_pair),
    fail_safe_count=jnp.sum(fail_safe),
    **by_cause,
    plan_peak_decel=peak(-a_mean, planned),
    plan_peak_jerk=peak(jerk, planned_pair),
    fail_safe_peak_decel=peak(-a_mean, fail_safe),
    fail_safe_peak_jerk=peak(jerk, failed_pair),
  )
