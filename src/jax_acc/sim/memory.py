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
   box becomes the least-area box (on the perception's yaw grid, searched coarse to fine as
   ``perception.coarse_fine``) holding the held box and every detection overlapping it, seen
   now. A detection that overlaps nothing is held as new.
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
from jax_acc.sim import metrics, perception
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
  ca, sa = jnp.cos(a[:, 2])[:, None], jnp.sin(a[:, 2])[:, None]  # (M, 1)
  cb, sb = jnp.cos(b[:, 2])[None, :], jnp.sin(b[:, 2])[None, :]  # (1, N)
  ha0, ha1 = 0.5 * a[:, 3:4] + gap, 0.5 * a[:, 4:5] + gap  # (M, 1)
  hb0, hb1 = 0.5 * b[None, :, 3], 0.5 * b[None, :, 4]  # (1, N)
  dx, dy = b[None, :, 0] - a[:, 0:1], b[None, :, 1] - a[:, 1:2]  # (M, N)
  # |cos| and |sin| of the relative yaw: |u_a0 . u_b0| = |u_a1 . u_b1|, |u_a0 . u_b1| = |u_a1 . u_b0|
  cc = jnp.abs(ca * cb + sa * sb)
  cs = jnp.abs(sa * cb - ca * sb)
  # on each of the 4 normals (a's axes, b's axes): centre distance <= the two radii
  return (
    (jnp.abs(dx * ca + dy * sa) <= ha0 + hb0 * cc + hb1 * cs)
    & (jnp.abs(dy * ca - dx * sa) <= ha1 + hb0 * cs + hb1 * cc)
    & (jnp.abs(dx * cb + dy * sb) <= ha0 * cc + ha1 * cs + hb0)
    & (jnp.abs(dy * cb - dx * sb) <= ha0 * cs + ha1 * cc + hb1)
  )


def _fuse(held_boxes, detected, meets, ego, cluster_params: ClusterParams):
  """(H, 5) the least-area box (no margin) holding each held box (H, 5) and the detections
  (C, 5) it ``meets`` (H, C): the bounds of the boxes' corners in each yaw's frame, their min /
  max over the boxes fused (exact), the yaw of least area searched coarse to fine on the
  perception's yaw grid (``perception.coarse_fine``: every ``step``-th grid yaw, then the grid
  yaws around the best; ties to the lowest grid index). Whatever the yaw, the box holds every
  corner."""
  dtype = held_boxes.dtype
  n_angles = cluster_params.n_angles
  grid = perception.yaw_grid(n_angles, dtype)  # (A,)
  step, offsets = perception.coarse_fine(n_angles)
  held_rel = metrics.box_corners(held_boxes) - ego  # (H, 4, 2)
  det_rel = metrics.box_corners(detected) - ego  # (C, 4, 2)

  def bounds(rel, c, s):  # rel (..., 4, 2), c / s broadcast to (..., 1, Y): 4 x (..., Y)
    u = rel[..., 0:1] * c + rel[..., 1:2] * s  # (..., 4, Y)
    v = -rel[..., 0:1] * s + rel[..., 1:2] * c
    return jnp.min(u, -2), jnp.max(u, -2), jnp.min(v, -2), jnp.max(v, -2)

  m = meets[:, :, None]  # (H, C, 1)

  def fused(yaw, per_held):  # yaw (Y,) or (H, Y): the fused bounds, 4 x (H, Y)
    c, s = jnp.cos(yaw)[..., None, :], jnp.sin(yaw)[..., None, :]  # (1, Y) or (H, 1, Y)
    held = bounds(held_rel, c, s)
    if per_held:
      c, s = c[:, None], s[:, None]  # (H, 1, 1, Y) against the detections (C, 4, 2)
    det = bounds(det_rel, c, s)  # (C, Y) or (H, C, Y)
    det = [d if per_held else jnp.broadcast_to(d[None], m.shape[:2] + d.shape[-1:]) for d in det]
    lo = lambda h, d: jnp.minimum(h, jnp.min(jnp.where(m, d, jnp.inf), axis=1))
    hi = lambda h, d: jnp.maximum(h, jnp.max(jnp.where(m, d, -jnp.inf), axis=1))
    return lo(held[0], det[0]), hi(held[1], det[1]), lo(held[2], det[2]), hi(held[3], det[3])

  bound = cluster_params.replace(margin=0.0, min_extent=1e-6)
  if step == 1:
    return perception.least_area_box(*fused(grid, False), grid, ego, bound)
  coarse = grid[::step]
  u0, u1, v0, v1 = fused(coarse, False)  # (H, Ac)
  centre = jnp.argmin((u1 - u0) * (v1 - v0), axis=1) * step  # (H,) grid index
  fine = grid[jnp.sort((centre[:, None] + offsets) % n_angles, axis=1)]  # (H, F)
  return perception.least_area_box(*fused(fine, True), fine, ego, bound)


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
