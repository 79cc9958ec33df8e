"""The obstacle memory: object permanence across missed detections, carried as a pytree.

A detection (``jax_acc.sim.perception.Detections``) is held in the world frame, where the car's
odometry puts it, after perception stops reporting it (``jax_acc.sim.params.MemoryParams``; the
rules: docs/perception.md). ``init`` makes an empty memory and ``update`` steps it with one
frame's detections and scan:

1. Expiry: a box not seen for more than ``hold_time`` is released.
2. Growth: a held box is told to the filter with every side moved out by
   ``odom_drift * travelled + shape_growth * age`` (``travelled``: how far the car drove since the
   box was last seen [m]; ``age``: for how long [s]), the pose and shape uncertainty.
3. Fusion: a detection that overlaps a held, grown box (within ``gate``) refreshes it: the held
   box becomes the least-area box (on the perception's yaw grid) holding the held box and every
   detection overlapping it, seen now. A detection that overlaps nothing is held as new.
4. Release when seen free: a held box that no detection overlaps is released when at least
   ``free_beams`` returns passed at least ``free_depth`` through it and came back from beyond
   its far side, and no return of the scan lies inside it (a return there is the object, missed).
5. Capacity: the ``capacity`` boxes nearest the car are kept; ``n_overflow`` counts the others.

With ``hold_time = 0`` (``MemoryParams.none()``) every box of an earlier frame expires before
fusion: the memory tells exactly each frame's detections, the paper's behaviour. The simulated
odometry is exact (the car's true pose); the growth stands for a real car's drift. Static
obstacles are assumed: a held moving object stays where it was seen, and fusion holds the union
of where it was seen while it stays in view.

Pure JAX with fixed shapes; ``jax.vmap`` batches memories. tests/sim/test_memory.py steps hand
sequences: hold, growth, fusion, release by time and by free space, and the no-memory setting.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jax_acc.core.datatypes import Obstacles
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ArrayLike, Float, ScalarLike
from jax_acc.sim import perception
from jax_acc.sim.lidar import Scan, ray_box
from jax_acc.sim.params import ClusterParams, MemoryParams

__all__ = ["ObstacleMemory", "init", "update", "held", "overlap"]

Array = Any

_PAD = (0.0, 0.0, 0.0, 1.0, 1.0)  # a harmless box for empty slots


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class ObstacleMemory:
  """The held boxes. H = ``MemoryParams.capacity``.

  Attributes:
    boxes: (H, 5) ``[x, y, yaw, length, width]`` as last fused, world frame (before growth).
    valid: (H,) bool.
    last_seen: (H,) time a detection last refreshed the box [s].
    travelled: (H,) distance the car drove since [m].
    seen: (H,) bool, refreshed by the latest frame.
    t: () time of the latest update [s].
    ego: (2,) the car's position at the latest update, world frame [m].
    n_overflow: () int32, boxes the latest update could not hold (the farthest).
  """

  boxes: Array
  valid: Array
  last_seen: Array
  travelled: Array
  seen: Array
  t: Array
  ego: Array
  n_overflow: Array


def init(
  capacity: int, ego: Float[ArrayLike, " 2"], t: ScalarLike = 0.0, dtype=jnp.float32
) -> ObstacleMemory:
  """An empty memory of ``capacity`` slots, the car at ``ego`` (2,) at time ``t``."""
  return ObstacleMemory(
    boxes=jnp.tile(jnp.asarray(_PAD, dtype), (capacity, 1)),
    valid=jnp.zeros((capacity,), bool),
    last_seen=jnp.zeros((capacity,), dtype),
    travelled=jnp.zeros((capacity,), dtype),
    seen=jnp.zeros((capacity,), bool),
    t=jnp.asarray(t, dtype),
    ego=jnp.asarray(ego, dtype),
    n_overflow=jnp.int32(0),
  )


def _grow(boxes, amount):
  return boxes.at[..., 3:5].add(2.0 * amount[..., None])


def _growth(memory: ObstacleMemory, params: MemoryParams):
  age = memory.t - memory.last_seen
  return params.odom_drift * memory.travelled + params.shape_growth * age


def held(memory: ObstacleMemory, params: MemoryParams) -> Obstacles:
  """What the memory tells the filter: the held boxes grown by their uncertainty (H slots)."""
  boxes = jnp.where(
    memory.valid[:, None], _grow(memory.boxes, _growth(memory, params)), memory.boxes
  )
  return Obstacles(boxes=boxes, valid=memory.valid)


def overlap(a: Float[ArrayLike, "m 5"], b: Float[ArrayLike, "n 5"], gap: ScalarLike = 0.0) -> Array:
  """(M, N) bool: box ``a_i`` grown by ``gap`` on every side meets box ``b_j`` (separating-axis
  test; touching counts)."""
  a, b = jnp.asarray(a), jnp.asarray(b)
  axes = lambda x: jnp.stack(
    [jnp.stack([jnp.cos(x[:, 2]), jnp.sin(x[:, 2])], -1),
     jnp.stack([-jnp.sin(x[:, 2]), jnp.cos(x[:, 2])], -1)], axis=1,
  )  # (K, 2 axes, 2)  # fmt: skip
  ua, ub = axes(a), axes(b)
  ha = 0.5 * a[:, 3:5] + gap  # (M, 2)
  hb = 0.5 * b[:, 3:5]
  d = b[None, :, :2] - a[:, None, :2]  # (M, N, 2)
  normals = jnp.concatenate(
    [jnp.broadcast_to(ua[:, None], d.shape[:2] + (2, 2)),
     jnp.broadcast_to(ub[None, :], d.shape[:2] + (2, 2))], axis=2,
  )  # (M, N, 4, 2)  # fmt: skip
  # radius of a box with axes U (2, 2) and half sizes h (2,) along normal n: sum_k h_k |U_k . n|
  ra = jnp.sum(ha[:, None, None, :] * jnp.abs(jnp.einsum("mnad,mkd->mnak", normals, ua)), axis=-1)
  rb = jnp.sum(hb[None, :, None, :] * jnp.abs(jnp.einsum("mnad,nkd->mnak", normals, ub)), axis=-1)
  dist = jnp.abs(jnp.einsum("mnad,mnd->mna", normals, d))
  return jnp.all(dist <= ra + rb, axis=-1)


def _corners(boxes):
  """(..., 4, 2) corners of boxes (..., 5)."""
  c, s = jnp.cos(boxes[..., 2]), jnp.sin(boxes[..., 2])
  hl, hw = 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]
  su = jnp.asarray([1.0, -1.0, -1.0, 1.0], boxes.dtype)
  sw = jnp.asarray([1.0, 1.0, -1.0, -1.0], boxes.dtype)
  dx = su * hl[..., None] * c[..., None] - sw * hw[..., None] * s[..., None]
  dy = su * hl[..., None] * s[..., None] + sw * hw[..., None] * c[..., None]
  return jnp.stack([boxes[..., 0:1] + dx, boxes[..., 1:2] + dy], axis=-1)


def _fuse(held_boxes, detected, meets, ego, cluster_params: ClusterParams):
  """(H, 5) the least-area box (perception's yaw grid, no margin) holding each held box (H, 5)
  and the detections (C, 5) it ``meets`` (H, C).

  The same box as ``perception.bounding_box`` of the held box's corners and the meeting
  detections' corners, computed as the bounds of each box's 4 corners in the A yaw frames
  (once per box), then the min / max over the meeting detections' bounds: (H, C, A) work
  instead of (H, 4 + 4C, A) (min and max are exact, so the bounds are the same)."""
  dtype = held_boxes.dtype
  yaw = perception.yaw_grid(cluster_params.n_angles, dtype)  # (A,)
  c, s = jnp.cos(yaw), jnp.sin(yaw)

  def bounds(boxes):  # (K, 5) -> 4 x (K, A): min / max of the corners' u, then v
    rel = _corners(boxes) - ego  # (K, 4, 2)
    u = rel[..., 0:1] * c + rel[..., 1:2] * s  # (K, 4, A)
    v = -rel[..., 0:1] * s + rel[..., 1:2] * c
    return jnp.min(u, 1), jnp.max(u, 1), jnp.min(v, 1), jnp.max(v, 1)

  hu0, hu1, hv0, hv1 = bounds(held_boxes)
  du0, du1, dv0, dv1 = bounds(detected)
  m = meets[:, :, None]  # (H, C, 1)
  lo = lambda h, d: jnp.minimum(h, jnp.min(jnp.where(m, d[None], jnp.inf), axis=1))
  hi = lambda h, d: jnp.maximum(h, jnp.max(jnp.where(m, d[None], -jnp.inf), axis=1))
  bound = cluster_params.replace(margin=0.0, min_extent=1e-6)
  return perception.least_area_box(
    lo(hu0, du0), hi(hu1, du1), lo(hv0, dv0), hi(hv1, dv1), ego, bound
  )


def update(
  memory: ObstacleMemory,
  detections: perception.Detections,
  scan: Scan,
  ego: Float[ArrayLike, " 2"],
  t: ScalarLike,
  params: MemoryParams,
  cluster_params: ClusterParams,
) -> ObstacleMemory:
  """One frame (module docstring, steps 1-5).

  Args:
    memory: the memory before this frame.
    detections: this frame's boxes (C slots).
    scan: this frame's scan (its free space releases boxes).
    ego: (2,) the car's position now (odometry), world frame [m].
    t: () now [s].
    params: the memory's rules.
    cluster_params: the perception's (the yaw grid of the fused boxes).

  Returns:
    The memory after this frame.
  """
  dtype = memory.boxes.dtype
  ego, t = jnp.asarray(ego, dtype), jnp.asarray(t, dtype)
  cap = params.capacity
  travelled = memory.travelled + jnp.linalg.norm(ego - memory.ego)
  age = t - memory.last_seen
  valid = memory.valid & (age <= params.hold_time)
  grown = dataclasses.replace(memory, travelled=travelled, t=t)
  grown_boxes = _grow(memory.boxes, _growth(grown, params))
  # 3. fusion
  meets = overlap(grown_boxes, detections.boxes, params.gate)
  meets = meets & valid[:, None] & detections.valid[None, :]  # (H, C)
  refreshed = jnp.any(meets, axis=1)
  fused = _fuse(memory.boxes, detections.boxes, meets, ego, cluster_params)
  boxes = jnp.where(refreshed[:, None], fused, memory.boxes)
  # 4. release when seen free
  world = scan.origin[2] + scan.angles
  directions = jnp.stack([jnp.cos(world), jnp.sin(world)], axis=-1)
  t_in, t_out = ray_box(scan.origin[:2], directions, memory.boxes)  # (B, H)
  r = scan.ranges[:, None]
  through = scan.hit[:, None] & (r > t_out) & (t_out - t_in >= params.free_depth)
  # A return inside the box is the object seen (undetected: a missed frame), not free space:
  # beams through the part of a grown or fused box beyond the object do not release it.
  inside = jnp.any(scan.hit[:, None] & (r >= t_in) & (r <= t_out), axis=0)
  free = (jnp.sum(through.astype(dtype), axis=0) >= params.free_beams) & ~inside
  valid = valid & (refreshed | ~free)
  # 5. the new detections, then the nearest ``capacity`` boxes
  new = detections.valid & ~jnp.any(meets, axis=0)
  all_boxes = jnp.concatenate([boxes, detections.boxes])
  all_valid = jnp.concatenate([valid, new])
  all_seen = jnp.concatenate([refreshed, new])
  all_last = jnp.concatenate([memory.last_seen, jnp.full(new.shape, t)])
  all_last = jnp.where(all_seen, t, all_last)
  all_travelled = jnp.where(all_seen, 0.0, jnp.concatenate([travelled, jnp.zeros(new.shape)]))
  distance = jnp.where(all_valid, jnp.linalg.norm(all_boxes[:, :2] - ego, axis=-1), jnp.inf)
  _, keep = jax.lax.top_k(-distance, cap)
  kept_valid = all_valid[keep]
  pad = jnp.asarray(_PAD, dtype)
  return ObstacleMemory(
    boxes=jnp.where(kept_valid[:, None], all_boxes[keep], pad),
    valid=kept_valid,
    last_seen=all_last[keep].astype(dtype),
    travelled=all_travelled[keep].astype(dtype),
    seen=all_seen[keep] & kept_valid,
    t=t,
    ego=ego,
    n_overflow=jnp.sum(all_valid.astype(jnp.int32)) - jnp.sum(kept_valid.astype(jnp.int32)),
  )
