"""Shared helpers of the robustness tests (test_validation, test_properties, test_edge_cases).

Scenes are described in the ego frame (CoM at the origin, heading 0) and placed at a world pose
in float64 before the cast to the filter's float32, the way a caller builds them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jax_acc

VEH = jax_acc.VehicleParams.passenger()
RC = jax_acc.VehicleParams.rc_car()
PARAMS = jax_acc.ACCParams()
EXACT = PARAMS.replace(collision_test="exact")
CAPACITY = 8

#: One compiled program per (static params, shapes); params are arguments, so float fields such
#: as ``ellipse_margin`` change without recompiling.
command = jax.jit(jax_acc.compute_command)
batched = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))


def place(local_boxes, pose=(0.0, 0.0, 0.0), capacity=CAPACITY, dtype=jnp.float32, **state):
  """State and Obstacles of an ego-frame scene placed at world ``pose = (x0, y0, theta0)``.

  Args:
    local_boxes: (K, 5) ``[x, y, yaw, length, width]`` in the ego frame.
    state: ``delta``, ``v``, ``a`` (pose fields come from ``pose``).

  Returns:
    (State, Obstacles), float ``dtype``.
  """
  x0, y0, th0 = (float(p) for p in pose)
  boxes = np.array(local_boxes, np.float64).reshape(-1, 5)
  c, s = np.cos(th0), np.sin(th0)
  world = boxes.copy()
  world[:, 0] = x0 + c * boxes[:, 0] - s * boxes[:, 1]
  world[:, 1] = y0 + s * boxes[:, 0] + c * boxes[:, 1]
  world[:, 2] = boxes[:, 2] + th0
  fields = dict(x=x0, y=y0, theta=th0, delta=0.0, v=0.0, a=0.0)
  fields.update(state)
  st = jax_acc.State(**{k: jnp.asarray(v, dtype) for k, v in fields.items()})
  return st, jax_acc.Obstacles.from_boxes(world, capacity=capacity, dtype=dtype)


def f32(tree):
  """Every leaf as a float32 array: one jit signature for all the tests' calls (Python floats
  are weakly typed and would compile a second program)."""
  return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), tree)


def non_finite_leaves(out):
  """Paths of the leaves of ``out`` that hold a non-finite value (empty when all are finite)."""
  return [
    jax.tree_util.keystr(path)
    for path, leaf in jax.tree_util.tree_leaves_with_path(out)
    if not np.all(np.isfinite(np.asarray(leaf, np.float64)))
  ]


def assert_finite(out, context=""):
  bad = non_finite_leaves(out)
  assert not bad, f"non-finite outputs {bad} {context}"


def assert_stop(out, context="", cause=None):
  """The fail-safe stop: flag set, zero command, every output finite; with ``cause`` (a bit of
  ``jax_acc.core.filter.FAIL_SAFE_CAUSES``), that bit is among the causes reported."""
  assert bool(out.fail_safe), context
  assert int(out.fail_safe_cause) != 0, context
  if cause is not None:
    assert int(out.fail_safe_cause) & cause, (context, int(out.fail_safe_cause))
  assert float(out.v_cmd) == 0.0 and float(out.a_cmd) == 0.0, context
  assert_finite(out, context)


def take(tree, i):
  return jax.tree_util.tree_map(lambda x: x[i], tree)


def stack(trees):
  return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def random_scenes(count, seed=0, capacity=8, dtype=np.float32):
  """Batched State, v_des and Obstacles of random scenes around random poses."""
  rng = np.random.default_rng(seed)
  x0, y0 = rng.uniform(-50, 50, count), rng.uniform(-50, 50, count)
  th = rng.uniform(-np.pi, np.pi, count)
  v = rng.uniform(0.0, 10.0, count)
  state = jax_acc.State(
    x=x0, y=y0, theta=th, delta=rng.uniform(-0.5, 0.5, count), v=v, a=rng.uniform(-2.0, 1.5, count)
  )
  k = rng.integers(0, capacity + 1, count)
  ahead, side = rng.uniform(2.0, 25.0, (count, capacity)), rng.uniform(-7, 7, (count, capacity))
  boxes = np.zeros((count, capacity, 5))
  boxes[..., 0] = x0[:, None] + np.cos(th)[:, None] * ahead - np.sin(th)[:, None] * side
  boxes[..., 1] = y0[:, None] + np.sin(th)[:, None] * ahead + np.cos(th)[:, None] * side
  boxes[..., 2] = rng.uniform(-np.pi, np.pi, (count, capacity))
  boxes[..., 3:] = rng.uniform(0.5, 4.0, (count, capacity, 2))
  valid = np.arange(capacity)[None, :] < k[:, None]
  state = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), state)
  obs = jax_acc.Obstacles(boxes=jnp.asarray(boxes, dtype), valid=jnp.asarray(valid))
  return state, jnp.asarray(rng.uniform(0.0, 10.0, count), dtype), obs


def box_motion(rng, k, along_share=0.5, turning_share=0.5):
  """(K,) speeds up to 10 m/s, headings, yaw rates up to 0.6 rad/s for about ``turning_share``
  of the boxes (else 0), and whether each box moves along its own yaw (``along_share``)."""
  speed = rng.uniform(0.0, 10.0, k)
  heading = rng.uniform(-np.pi, np.pi, k)
  rate = np.where(rng.uniform(size=k) < turning_share, rng.uniform(-0.6, 0.6, k), 0.0)
  return speed, heading, rate, rng.uniform(size=k) < along_share


def moving_scenes(count, seed, capacity=4, still_share=0.0):
  """Random scenes (``random_scenes``, float32) with a random motion of every box (``box_motion``:
  along the box's yaw, forwards or backwards, for about half of them), but for about
  ``still_share`` of the boxes, which stand (zero motion)."""
  state, v_des, obs = random_scenes(count, seed=seed, capacity=capacity, dtype=np.float32)
  rng = np.random.default_rng(seed + 1)
  n = count * capacity
  speed, heading, rate, along = box_motion(rng, n)
  yaw = np.asarray(obs.boxes[..., 2]).ravel()
  heading = np.where(along, yaw + np.where(rng.uniform(size=yaw.size) < 0.5, 0.0, np.pi), heading)
  if still_share > 0.0:
    still = np.random.default_rng(seed + 2).uniform(size=n) < still_share
    speed, rate = np.where(still, 0.0, speed), np.where(still, 0.0, rate)
  velocity = np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1)
  motion = jax_acc.ObstacleMotion(
    velocity=jnp.asarray(velocity.reshape(count, capacity, 2), jnp.float32),
    yaw_rate=jnp.asarray(rate.reshape(count, capacity), jnp.float32),
  )
  return state, v_des, jax_acc.Obstacles(boxes=obs.boxes, valid=obs.valid, motion=motion)


def explicit_scenes(count, seed, capacity=4, samples=16, now=0.0):
  """Random scenes (``random_scenes``, float32) with explicit predicted poses of every box
  (``jax_acc.PredictedPoses``): ``samples`` irregular times over [now - 0.2, now + 2.4] s (they
  begin before now and end beyond the 2 s horizon), along which each box drives forwards at a
  speed that changes at random (0-10 m/s) and turns by up to 0.3 rad between samples; the first
  pose before now is placed so that the pose at now (linear interpolation) is close to the box."""
  state, v_des, obs = random_scenes(count, seed=seed, capacity=capacity, dtype=np.float32)
  rng = np.random.default_rng(seed + 3)
  gaps = rng.uniform(0.05, 0.3, (count, samples - 1))
  gaps *= 2.6 / gaps.sum(-1, keepdims=True)
  rel = np.concatenate([np.zeros((count, 1)), np.cumsum(gaps, -1)], -1) - 0.2  # (B, P)
  boxes = np.asarray(obs.boxes, np.float64)
  speed = rng.uniform(0.0, 10.0, (count, 1, capacity)) * rng.uniform(
    0.5, 1.5, (count, samples - 1, capacity)
  )
  turn = rng.uniform(-0.3, 0.3, (count, samples - 1, capacity))
  yaw = boxes[None, :, :, 2].swapaxes(0, 1) + np.concatenate(
    [np.zeros((count, 1, capacity)), np.cumsum(turn, 1)], 1
  )  # (B, P, K)
  mid = 0.5 * (yaw[:, 1:] + yaw[:, :-1])
  step = speed * gaps[..., None]
  dx = np.concatenate([np.zeros((count, 1, capacity)), np.cumsum(step * np.cos(mid), 1)], 1)
  dy = np.concatenate([np.zeros((count, 1, capacity)), np.cumsum(step * np.sin(mid), 1)], 1)
  # Shift so that the first interval's interpolation passes the box now at rel = 0.
  w = (0.0 - rel[:, 0]) / (rel[:, 1] - rel[:, 0])  # (B,)
  x0 = boxes[:, None, :, 0] - w[:, None, None] * dx[:, 1:2]
  y0 = boxes[:, None, :, 1] - w[:, None, None] * dy[:, 1:2]
  pose = np.stack([x0 + dx, y0 + dy, yaw], -1)  # (B, P, K, 3)
  predicted = jax_acc.PredictedPoses(
    time=jnp.asarray(rel + now, jnp.float32),
    pose=jnp.asarray(pose, jnp.float32),
    now=jnp.full((count,), now, jnp.float32),
  )
  return state, v_des, jax_acc.Obstacles(boxes=obs.boxes, valid=obs.valid, motion=predicted)
