"""Scan to obstacles: clusters of consecutive returns, a conservative box around each.

``detect`` turns a ``jax_acc.sim.lidar.Scan`` into at most ``ClusterParams.max_clusters``
boxes (the rules: ``jax_acc.sim.params.ClusterParams`` and docs/perception.md):

1. Segmentation along the scan order (adaptive breakpoints): a return starts a new cluster when
   the previous return (skipping up to ``skip_beams`` beams with none) is farther from it than
   the breakpoint threshold. Returns of a 360-degree scan's last and first beams are not joined. Objects
   closer to each other than the threshold are one cluster (one box around both: conservative).
2. The nearest ``max_clusters`` clusters (by their nearest return) are kept, in that order;
   ``Detections.n_dropped`` counts the others.
3. Box fitting: on a grid of ``n_angles`` yaws over a quarter turn, the cluster's bounding
   rectangle in a yaw's frame; the yaw of least area (``"area"``) or of most points near a side
   (``"closeness"``) is taken, searched coarse to fine (``coarse_fine``: every ``isqrt(A)``-th
   grid yaw, then the grid yaws around the best, 19 of 90; ties to the lowest grid index). The
   rectangle contains every point of the cluster whatever the yaw; the yaw grid and the search
   only cost area (the search finds the full grid's yaw for 83 % of boxes, docs/perception.md).
4. Partial views: a side shorter than ``min_extent`` is extended to it on the far side from the
   sensor (a face seen edge-on has a depth the scan cannot see), then every side moves out by
   ``margin``.

Pure JAX, fixed capacities, no loops over beams or clusters (segment reductions); ``jax.vmap``
batches scans. tests/sim/test_perception.py checks hand cases (an L-shaped view, two boxes
touching in the scan, occlusion, points at the range limit) and the containment of every point.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc.core.datatypes import Obstacles
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ArrayLike, Float
from jax_acc.sim.lidar import Scan
from jax_acc.sim.params import ClusterParams, LidarParams

__all__ = [
  "Detections",
  "segment",
  "fit_boxes",
  "bounding_box",
  "least_area_box",
  "yaw_grid",
  "detect",
]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Detections:
  """The boxes perception found in one scan. C = ``ClusterParams.max_clusters``, B beams.

  Attributes:
    boxes: (C, 5) ``[x, y, yaw, length, width]``, world frame [m, rad], nearest first.
    valid: (C,) bool.
    n_points: (C,) int32, returns in each box's cluster.
    cluster: (B,) int32, each beam's box slot (-1: no return, or its cluster was dropped).
    n_dropped: () int32, clusters beyond the capacity (the farthest), not reported.
  """

  boxes: Array
  valid: Array
  n_points: Array
  cluster: Array
  n_dropped: Array

  def obstacles(self) -> Obstacles:
    """The detections as static ``Obstacles`` (C slots)."""
    return Obstacles(boxes=self.boxes, valid=self.valid)


def segment(scan: Scan, lidar: LidarParams, params: ClusterParams) -> tuple[Array, Array, Array]:
  """Breakpoint segmentation of a scan into at most ``max_clusters`` clusters, nearest first.

  Returns:
    (cluster, n_points, n_dropped): (B,) int32 slot of each beam (-1: none), (C,) int32 returns
    per slot, () int32 clusters dropped for lack of slots.
  """
  n, cap = scan.ranges.shape[0], params.max_clusters
  index = jnp.arange(n, dtype=jnp.int32)
  last = lax.cummax(jnp.where(scan.hit, index, -1))
  prev = jnp.concatenate([jnp.full((1,), -1, jnp.int32), last[:-1]])
  has_prev = prev >= 0
  j = jnp.maximum(prev, 0)
  dphi = (index - prev).astype(scan.ranges.dtype) * lidar.increment
  r_prev = jnp.where(has_prev, scan.ranges[j], 0.0)
  lam = params.breakpoint_angle
  within = (dphi < lam) & (index - prev <= params.skip_beams + 1)
  sin_gap = jnp.sin(jnp.where(within, lam - dphi, 1.0))
  threshold = r_prev * jnp.sin(dphi) / sin_gap + params.breakpoint_sigmas * lidar.range_noise
  gap = jnp.linalg.norm(scan.points - scan.points[j], axis=-1)
  start = scan.hit & (~has_prev | ~within | (gap > threshold))
  seg = jnp.cumsum(start.astype(jnp.int32)) - 1  # cluster index in scan order, for hit beams
  seg = jnp.where(scan.hit, seg, n)  # beams with no return go to a discarded segment
  nearest = jax.ops.segment_min(jnp.where(scan.hit, scan.ranges, jnp.inf), seg, num_segments=n)
  n_seg = jnp.sum(start.astype(jnp.int32))
  k = min(cap, n)
  _, order = lax.top_k(-nearest, k)  # the k nearest segments (empty ones have inf)
  slot_of = jnp.full((n + 1,), -1, jnp.int32).at[order].set(jnp.arange(k, dtype=jnp.int32))
  cluster = jnp.where(scan.hit, slot_of[seg], -1)  # (empty segments own no beam)
  n_points = jax.ops.segment_sum(
    jnp.ones((n,), jnp.int32), jnp.where(cluster >= 0, cluster, cap), num_segments=cap + 1
  )[:cap]
  return cluster, n_points, jnp.maximum(n_seg - k, 0)


def yaw_grid(n_angles: int, dtype=jnp.float32) -> Float[Array, " angles"]:
  """(A,) the yaws tried by the box fits: ``n_angles`` equal steps over a quarter turn [rad]."""
  return jnp.arange(n_angles, dtype=dtype) * (0.5 * math.pi / n_angles)


def _boxes_from_bounds(u0, u1, v0, v1, yaw, origin, params: ClusterParams):
  """Boxes (..., 5), world frame, from bounds in the yaw frame centred at ``origin`` (the
  sensor: so that the far side of each axis is known), after the partial-view and margin
  rules."""
  ext = params.min_extent

  def extend(lo, hi):
    short = hi - lo < ext
    far_high = lo + hi >= 0.0  # the centre lies on the positive side: the far side is ``hi``
    lo2 = jnp.where(short & ~far_high, hi - ext, lo)
    hi2 = jnp.where(short & far_high, lo + ext, hi)
    return lo2 - params.margin, hi2 + params.margin

  u0, u1 = extend(u0, u1)
  v0, v1 = extend(v0, v1)
  cu, cv = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  x = origin[0] + c * cu - s * cv
  y = origin[1] + s * cu + c * cv
  return jnp.stack([x, y, yaw, u1 - u0, v1 - v0], axis=-1)


def fit_boxes(
  points: Float[ArrayLike, "beams 2"],
  cluster: ArrayLike,
  origin: Float[ArrayLike, " 2"],
  params: ClusterParams,
) -> Float[Array, "clusters 5"]:
  """The conservative box of each cluster (module docstring, steps 3-4).

  Args:
    points: (B, 2) returns, world frame [m].
    cluster: (B,) int32 slot per point in ``[0, C)``, -1 for none.
    origin: (2,) the sensor's position (the partial-view rule extends away from it).
    params: the rules (``max_clusters`` = C).

  Returns:
    (C, 5) boxes ``[x, y, yaw, length, width]``, world frame (meaningless for empty slots).
  """
  points, origin = jnp.asarray(points), jnp.asarray(origin)
  cap, n_angles = params.max_clusters, params.n_angles
  grid = yaw_grid(n_angles, points.dtype)  # (A,)
  rel = points - origin
  ids = jnp.where(jnp.asarray(cluster) >= 0, cluster, cap)
  step, offsets = coarse_fine(n_angles)
  if step == 1:  # a small grid: every yaw
    crit, bounds = _criterion(rel, jnp.cos(grid), jnp.sin(grid), ids, params)
    best = jnp.argmax(crit, axis=1)
    yaw = grid[best]
  else:  # the best of every ``step``-th yaw, then the grid yaws around it
    coarse = grid[::step]  # (Ac,)
    crit, _ = _criterion(rel, jnp.cos(coarse), jnp.sin(coarse), ids, params)
    centre = jnp.argmax(crit, axis=1) * step  # (C,) grid index of each cluster's coarse best
    # (C, F) on the grid, wrapped, in grid order: ties go to the lowest grid index, as in one
    # search over the grid (a straight face scores the same at several yaws near its own)
    fine = grid[jnp.sort((centre[:, None] + offsets) % n_angles, axis=1)]
    own = jnp.minimum(ids, cap - 1)  # (points of no cluster: any row, their sums are dropped)
    crit, bounds = _criterion(rel, jnp.cos(fine)[own], jnp.sin(fine)[own], ids, params)
    best = jnp.argmax(crit, axis=1)
    yaw = jnp.take_along_axis(fine, best[:, None], axis=1)[:, 0]
  take = lambda b: jnp.take_along_axis(b, best[:, None], axis=1)[:, 0]
  u0, u1, v0, v1 = bounds
  return _boxes_from_bounds(take(u0), take(u1), take(v0), take(v1), yaw, origin, params)


def coarse_fine(n_angles: int) -> tuple[int, Array]:
  """(step, offsets): the coarse search tries every ``step``-th grid yaw, the fine one the grid
  yaws ``offsets`` (F,) int32 steps from the coarse best, which cover the grid between its
  neighbours. ``step = 1``: one search over the whole grid (where that is no dearer)."""
  step = max(1, math.isqrt(n_angles))
  half = step // 2
  if -(-n_angles // step) + 2 * half + 1 >= n_angles:
    return 1, jnp.zeros((1,), jnp.int32)
  return step, jnp.arange(-half, half + 1, dtype=jnp.int32)


def _criterion(rel, c, s, ids, params: ClusterParams):
  """The fit's criterion (higher: better) of each cluster at each yaw, and its bounds.

  Args:
    rel: (B, 2) points relative to the sensor [m].
    c, s: (Y,) or (B, Y) cos and sin of the yaws tried (per point: its cluster's yaws).
    ids: (B,) int32 cluster slot per point, ``C`` for none.
    params: ``max_clusters`` = C, ``fit``, ``closeness_floor``.

  Returns:
    (crit, (u0, u1, v0, v1)): (C, Y) each, the bounds of each cluster's points in the yaw's
    frame [m].
  """
  cap = params.max_clusters
  u = rel[:, 0:1] * c + rel[:, 1:2] * s  # (B, Y)
  v = -rel[:, 0:1] * s + rel[:, 1:2] * c
  seg = lambda f, x: f(x, ids, num_segments=cap + 1)[:cap]
  u0, u1 = seg(jax.ops.segment_min, u), seg(jax.ops.segment_max, u)  # (C, Y)
  v0, v1 = seg(jax.ops.segment_min, v), seg(jax.ops.segment_max, v)
  if params.fit == "area":
    crit = -(u1 - u0) * (v1 - v0)
  else:  # closeness: points near a side score most (Zhang et al. 2017)
    g = lambda b: b[jnp.minimum(ids, cap - 1)]  # each point's cluster bounds (B, Y)
    du = jnp.minimum(g(u1) - u, u - g(u0))
    dv = jnp.minimum(g(v1) - v, v - g(v0))
    score = 1.0 / jnp.maximum(jnp.minimum(du, dv), params.closeness_floor)
    crit = seg(jax.ops.segment_sum, score)
  return crit, (u0, u1, v0, v1)


def bounding_box(
  points: Float[ArrayLike, "points 2"],
  mask: ArrayLike,
  origin: Float[ArrayLike, " 2"],
  params: ClusterParams,
) -> Float[Array, " 5"]:
  """The least-area box (over the ``n_angles`` yaws) holding the masked ``points`` (P, 2), with
  the partial-view and margin rules of ``params`` (the memory passes ``margin = 0`` and
  ``min_extent`` tiny to bound boxes' corners)."""
  points, mask = jnp.asarray(points), jnp.asarray(mask)
  yaw = yaw_grid(params.n_angles, points.dtype)
  rel = points - jnp.asarray(origin)
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  u = rel[:, 0:1] * c + rel[:, 1:2] * s  # (P, A)
  v = -rel[:, 0:1] * s + rel[:, 1:2] * c
  m = mask[:, None]
  lo = lambda x: jnp.min(jnp.where(m, x, jnp.inf), axis=0)
  hi = lambda x: jnp.max(jnp.where(m, x, -jnp.inf), axis=0)
  return least_area_box(lo(u), hi(u), lo(v), hi(v), yaw, origin, params)


def least_area_box(
  u0: Float[ArrayLike, "*batch yaws"],
  u1: Float[ArrayLike, "*batch yaws"],
  v0: Float[ArrayLike, "*batch yaws"],
  v1: Float[ArrayLike, "*batch yaws"],
  yaw: Float[ArrayLike, "*batch yaws"],
  origin: Float[ArrayLike, " 2"],
  params: ClusterParams,
) -> Float[Array, "*batch 5"]:
  """(..., 5) the box of least area from bounds (..., Y) of points in the frames of the yaws
  ``yaw`` (..., Y) [rad] centred at ``origin`` [m], with the partial-view and margin rules
  (ties: the first yaw)."""
  u0, u1, v0, v1 = (jnp.asarray(b) for b in (u0, u1, v0, v1))
  yaw = jnp.broadcast_to(jnp.asarray(yaw, u0.dtype), u0.shape)
  best = jnp.argmin((u1 - u0) * (v1 - v0), axis=-1)[..., None]
  take = lambda b: jnp.take_along_axis(b, best, axis=-1)[..., 0]
  return _boxes_from_bounds(
    take(u0), take(u1), take(v0), take(v1), take(yaw), jnp.asarray(origin), params
  )


def detect(scan: Scan, lidar: LidarParams, params: ClusterParams) -> Detections:
  """The boxes of one scan (module docstring): segmentation, then one box per cluster."""
  cluster, n_points, n_dropped = segment(scan, lidar, params)
  boxes = fit_boxes(scan.points, cluster, scan.origin[:2], params)
  valid = n_points > 0
  boxes = jnp.where(valid[:, None], boxes, jnp.array([0.0, 0.0, 0.0, 1.0, 1.0], boxes.dtype))
  return Detections(
    boxes=boxes, valid=valid, n_points=n_points, cluster=cluster, n_dropped=n_dropped
  )
