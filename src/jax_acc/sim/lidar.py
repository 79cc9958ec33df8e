"""A simulated planar lidar: rays cast from the sensor's pose against the true boxes.

``cast`` sweeps ``LidarParams.n_beams`` beams over the field of view and returns, per beam, the
distance to the nearest true box along it (the first box a ray meets hides the ones behind it:
occlusion), with Gaussian range noise, independent dropouts and the sensor's range limits
(``jax_acc.sim.params.LidarParams``; the model and its presets: docs/perception.md). It is pure
JAX with fixed shapes: ``jax.vmap`` batches poses, worlds and keys. The beams are not
simulated in time: a scan is taken at one instant (no motion distortion), the beam has no
width, and boxes are the only targets (no ground, walls or spurious returns).

``ray_box`` is the slab test it is built on, shared with the obstacle memory's free-space test
(``jax_acc.sim.memory``). tests/sim/test_lidar.py checks ``cast`` against an independent float64
numpy ray caster.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ArrayLike, Float, ScalarLike
from jax_acc.sim.params import LidarParams

__all__ = ["Scan", "beam_angles", "sensor_pose", "ray_box", "cast"]

Array = Any

_TINY = 1e-12  # replaces a zero direction component in the slab test (ray parallel to a side)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Scan:
  """One lidar scan. B = ``LidarParams.n_beams``.

  Attributes:
    ranges: (B,) measured range per beam [m]; ``inf`` where the beam returned nothing.
    hit: (B,) bool, the beam returned (a box within range, not dropped).
    angles: (B,) beam directions in the sensor frame [rad], counter-clockwise from its heading,
      increasing.
    points: (B, 2) the returns, world frame [m]; the sensor's position where ``~hit``.
    label: (B,) int32, the true box the beam met first (-1: none within range), whether or not
      it returned: the simulator's truth, for metrics (perception does not read it).
    origin: (3,) the sensor's pose ``[x, y, yaw]``, world frame [m, rad].
  """

  ranges: Array
  hit: Array
  angles: Array
  points: Array
  label: Array
  origin: Array


def beam_angles(params: LidarParams, dtype=jnp.float32) -> Float[Array, " beams"]:
  """(B,) beam directions in the sensor frame [rad]: ``n_beams`` equal steps over the fov."""
  return jnp.linspace(-0.5, 0.5, params.n_beams, dtype=dtype) * params.fov


def sensor_pose(
  x: ScalarLike, y: ScalarLike, theta: ScalarLike, params: LidarParams
) -> Float[Array, " 3"]:
  """(3,) the sensor's pose ``[x, y, yaw]`` for the car's centre of mass at ``(x, y)`` heading
  ``theta`` (world frame)."""
  x, y, theta = jnp.asarray(x), jnp.asarray(y), jnp.asarray(theta)
  return jnp.stack(
    [x + params.mount_x * jnp.cos(theta), y + params.mount_x * jnp.sin(theta), theta]
  ).astype(jnp.result_type(x, jnp.float32))


def ray_box(
  origin: Float[ArrayLike, " 2"],
  directions: Float[ArrayLike, "rays 2"],
  boxes: Float[ArrayLike, "boxes 5"],
) -> tuple[Float[Array, "rays boxes"], Float[Array, "rays boxes"]]:
  """Where each ray ``origin + t d`` (t >= 0, ``d`` unit vectors) enters and leaves each box.

  Args:
    origin: (2,) ray origin, world frame [m].
    directions: (R, 2) unit directions.
    boxes: (K, 5) ``[x, y, yaw, length, width]`` world frame.

  Returns:
    (t_in, t_out), each (R, K) [m]: the ray's distances at entry (0 when the origin is inside)
    and exit; both ``inf`` where the ray misses the box. Touching a corner or a side counts.
  """
  origin, directions, boxes = jnp.asarray(origin), jnp.asarray(directions), jnp.asarray(boxes)
  c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])  # (K,)
  rx, ry = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
  ox, oy = c * rx + s * ry, -s * rx + c * ry  # origin in each box frame (K,)
  dxw, dyw = directions[:, 0:1], directions[:, 1:2]  # (R, 1)
  dx, dy = c * dxw + s * dyw, -s * dxw + c * dyw  # (R, K)
  safe = lambda d: jnp.where(d >= 0, jnp.maximum(d, _TINY), jnp.minimum(d, -_TINY))
  dx, dy = safe(dx), safe(dy)
  hx, hy = 0.5 * boxes[:, 3], 0.5 * boxes[:, 4]
  tx1, tx2 = (-hx - ox) / dx, (hx - ox) / dx
  ty1, ty2 = (-hy - oy) / dy, (hy - oy) / dy
  t_near = jnp.maximum(jnp.minimum(tx1, tx2), jnp.minimum(ty1, ty2))
  t_far = jnp.minimum(jnp.maximum(tx1, tx2), jnp.maximum(ty1, ty2))
  meets = t_far >= jnp.maximum(t_near, 0.0)
  inf = jnp.asarray(jnp.inf, t_near.dtype)
  return jnp.where(meets, jnp.maximum(t_near, 0.0), inf), jnp.where(meets, t_far, inf)


def cast(
  pose: Float[ArrayLike, " 3"],
  boxes: Float[ArrayLike, "boxes 5"],
  valid: ArrayLike,
  params: LidarParams,
  key: Array,
) -> Scan:
  """One scan from the sensor at ``pose`` (see ``sensor_pose``) of the true boxes.

  Args:
    pose: (3,) sensor pose ``[x, y, yaw]``, world frame [m, rad].
    boxes: (K, 5) true boxes ``[x, y, yaw, length, width]``, world frame.
    valid: (K,) bool; invalid slots are not there.
    params: the sensor.
    key: PRNG key of this scan's range noise and dropouts.

  Returns:
    Scan. A beam returns where its first box is within ``[range_min, range_max]`` (tested on
    the true distance) and it is not dropped; its range is that distance plus the noise (not
    clipped). A sensor inside a box sees it at distance 0: no return.
  """
  pose = jnp.asarray(pose)
  dtype = jnp.result_type(pose, jnp.float32)
  angles = beam_angles(params, dtype)
  world = pose[2] + angles
  directions = jnp.stack([jnp.cos(world), jnp.sin(world)], axis=-1)  # (B, 2)
  t_in, _ = ray_box(pose[:2], directions, jnp.asarray(boxes, dtype))
  t_in = jnp.where(jnp.asarray(valid)[None, :], t_in, jnp.inf)
  first = jnp.argmin(t_in, axis=1).astype(jnp.int32)
  true_range = jnp.min(t_in, axis=1)
  in_range = (true_range >= params.range_min) & (true_range <= params.range_max)
  k_noise, k_drop = jax.random.split(key)
  noise = params.range_noise * jax.random.normal(k_noise, angles.shape, dtype)
  dropped = jax.random.uniform(k_drop, angles.shape, dtype) < params.dropout
  hit = in_range & ~dropped
  ranges = jnp.where(hit, true_range + noise, jnp.inf)
  points = pose[:2] + jnp.where(hit, ranges, 0.0)[:, None] * directions
  label = jnp.where(in_range, first, -1)
  return Scan(ranges=ranges, hit=hit, angles=angles, points=points, label=label, origin=pose)
