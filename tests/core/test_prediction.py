"""Moving obstacles in the tree check (jax_acc.core.prediction) against numpy references.

The references: the boxes' motion integrated in small steps; the boxes sampled over each tree
stage's window and tested one time at a time with the exact ellipse-rectangle test of
helpers.reference_tree (what "the ego can meet the box while it moves" means); and the
enclosing rectangles written again in numpy from the module's formulas.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import reference_tree as ref
from helpers.scene_helpers import box_motion, explicit_scenes, moving_scenes, random_scenes

import jax_acc
from jax_acc.core import collision, prediction
from jax_acc.core import filter as filter_lib
from jax_acc.core.datatypes import ObstacleMotion, Obstacles, PredictedPoses

VEH = jax_acc.VehicleParams.passenger()
EXACT = jax_acc.ACCParams(collision_test="exact", collision_solver="jax")


def _predict_np(box, velocity, rate, t, steps=20000):
  """The box at time t: its centre integrated in ``steps`` midpoint steps of the rotating
  velocity, its yaw turned by rate * t (float64)."""
  h = t / steps
  s = (np.arange(steps) + 0.5) * h
  vx = velocity[0] * np.cos(rate * s) - velocity[1] * np.sin(rate * s)
  vy = velocity[1] * np.cos(rate * s) + velocity[0] * np.sin(rate * s)
  return np.array([box[0] + h * vx.sum(), box[1] + h * vy.sum(), box[2] + rate * t, box[3], box[4]])


def _predict_closed_np(box, velocity, rate, t):
  """The boxes at times t (...): the closed form of the constant speed and yaw rate motion,
  (..., 5) (numpy, float64; checked against ``_predict_np`` in the first test)."""
  t = np.asarray(t, np.float64)
  if abs(rate) < 1e-9:
    ci, si = t, 0.0 * t
  else:
    ci, si = np.sin(rate * t) / rate, (1.0 - np.cos(rate * t)) / rate
  x = box[0] + velocity[0] * ci - velocity[1] * si
  y = box[1] + velocity[1] * ci + velocity[0] * si
  out = np.empty(t.shape + (5,))
  out[..., 0], out[..., 1], out[..., 2] = x, y, box[2] + rate * t
  out[..., 3], out[..., 4] = box[3], box[4]
  return out


def _swept_np(box, velocity, rate, t_lo, t_hi):
  """The enclosing rectangle of the module docstring, written again in numpy (float64)."""
  mid = _predict_np(box, velocity, rate, 0.5 * (t_lo + t_hi), steps=2000)
  d = t_hi - t_lo
  c, s = math.cos(box[2]), math.sin(box[2])
  v_l, v_w = c * velocity[0] + s * velocity[1], -s * velocity[0] + c * velocity[1]
  speed, w = math.hypot(*velocity), abs(rate)
  sag = speed * w * d * d / 8.0
  grow_l = box[4] / 2 * w * d / 2 + abs(v_l) * d / 2 + sag
  grow_w = box[3] / 2 * w * d / 2 + abs(v_w) * d / 2 + sag
  return np.array([mid[0], mid[1], mid[2], box[3] + 2 * grow_l, box[4] + 2 * grow_w])


def test_predict_boxes_follows_the_integrated_motion():
  """Centre and yaw at 0.3-2 s against a fine midpoint integration of the turning velocity, for
  straight motion, turns, and a yaw rate below the series threshold (1e-4 rad/s)."""
  rng = np.random.default_rng(3)
  box = np.array([3.0, -2.0, 0.4, 4.0, 1.8])
  cases = [((5.0, 1.0), 0.0), ((-3.0, 4.0), 0.5), ((8.0, 0.0), -0.9), ((2.0, -6.0), 5e-5)]
  with jax.enable_x64(True):
    motion = ObstacleMotion(
      velocity=jnp.asarray([v for v, _ in cases], jnp.float64),
      yaw_rate=jnp.asarray([w for _, w in cases], jnp.float64),
    )
    boxes = jnp.asarray(np.tile(box, (len(cases), 1)))
    for t in rng.uniform(0.3, 2.0, 4):
      got = np.asarray(prediction.predict_boxes(boxes, motion, jnp.float64(t)))
      for k, (v, w) in enumerate(cases):
        # Midpoint rule error ~ (t/steps)^2: below 1e-9 m here.
        integrated = _predict_np(box, np.array(v), w, t)
        np.testing.assert_allclose(got[k], integrated, atol=1e-8)
        # ... and the tests' own closed form (used below) against the same integration.
        np.testing.assert_allclose(_predict_closed_np(box, v, w, t), integrated, atol=1e-8)


def test_swept_boxes_hold_every_sampled_position_and_are_exact_for_motion_along_the_box():
  """400 random boxes, motions and windows: every corner of the box at 200 times over its
  window lies in the enclosing rectangle (in its frame, to 1e-9 m); for a box moving along its
  own length without turning, the rectangle is exactly the sampled positions' extent."""
  rng = np.random.default_rng(7)
  n = 400
  boxes = np.stack(
    [
      rng.uniform(-20, 20, n),
      rng.uniform(-20, 20, n),
      rng.uniform(-math.pi, math.pi, n),
      rng.uniform(0.5, 5.0, n),
      rng.uniform(0.5, 2.5, n),
    ],
    -1,
  )
  speed, heading, rate, along = box_motion(rng, n)
  heading = np.where(along, boxes[:, 2], heading)
  rate[: n // 4] = 0.0
  along[: n // 4] = True  # the first quarter: along the box, no turn
  heading[: n // 4] = boxes[: n // 4, 2]
  velocity = np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1)
  t_lo = rng.uniform(0.0, 1.5, n)
  t_hi = t_lo + rng.uniform(0.0, 2.0, n)
  with jax.enable_x64(True):
    motion = ObstacleMotion(velocity=jnp.asarray(velocity), yaw_rate=jnp.asarray(rate))
    swept = jax.vmap(
      lambda b, v, w, lo, hi: prediction.swept_boxes(
        b[None], ObstacleMotion(velocity=v[None], yaw_rate=w[None]), lo[None], hi[None]
      )[0, 0]
    )(jnp.asarray(boxes), motion.velocity, motion.yaw_rate, jnp.asarray(t_lo), jnp.asarray(t_hi))
  swept = np.asarray(swept)
  looseness = []
  for i in range(n):
    np.testing.assert_allclose(
      swept[i], _swept_np(boxes[i], velocity[i], rate[i], t_lo[i], t_hi[i]), atol=1e-7
    )
    times = np.linspace(t_lo[i], t_hi[i], 200)
    corners = np.concatenate(
      [ref.box_corners_np(b) for b in _predict_closed_np(boxes[i], velocity[i], rate[i], times)]
    )
    c, s = math.cos(swept[i, 2]), math.sin(swept[i, 2])
    d = corners - swept[i, :2]
    u, w = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    assert np.all(np.abs(u) <= swept[i, 3] / 2 + 1e-6) and np.all(
      np.abs(w) <= swept[i, 4] / 2 + 1e-6
    )
    if i < n // 4:  # exact: the extent of the sampled corners is the rectangle
      np.testing.assert_allclose(
        [np.ptp(u), np.ptp(w)], [swept[i, 3], swept[i, 4]], rtol=0, atol=1e-6
      )
    looseness.append(swept[i, 3] * swept[i, 4] / max(np.ptp(u) * np.ptp(w), 1e-12))
  # The rectangle's area over the sampled corners' extent in its frame: measured median 1.00,
  # p90 1.31, max 2.13 (boxes that turn over long windows, or move across their length).
  assert max(looseness) < 2.5 and np.percentile(looseness, 90) < 1.5, max(looseness)


@pytest.fixture(scope="module")
def dynamic_scenes():
  """240 random scenes with 4 moving boxes each and their exact-test envelopes (float32)."""
  state, v_des, obs = moving_scenes(240, seed=11)
  env = jax.jit(jax.vmap(lambda s, o: filter_lib.safety_envelope(s, o, VEH, EXACT)))(state, obs)
  return state, obs, jax.tree_util.tree_map(np.asarray, env)


def test_dynamic_check_against_sampled_boxes_and_the_numpy_rectangles(dynamic_scenes):
  """240 scenes, 4 moving boxes each: each tree state's collision flag against (a) the boxes
  sampled at 40 times over the stage's window with the exact test, which the check must never
  miss (it encloses them), and (b) the exact test against the enclosing rectangles written in
  numpy, which it must equal except within float32 round-off of touching (the ellipse scaled
  by 1 -+ 1e-4 brackets it)."""
  state, obs, env = dynamic_scenes
  a, b = ref.ellipse_axes_np(VEH, EXACT)
  horizon, v_max = float(EXACT.horizon), float(EXACT.v_max)
  sampled_hits = flagged = 0
  for i in range(env.collision.shape[0]):
    s = jax.tree_util.tree_map(lambda x: float(x[i]), state)
    tree_states, progress = ref.tree_np(s.delta, s.v, VEH, EXACT, pose=(s.x, s.y, s.theta))
    t_lo = np.minimum(progress[0] / max(v_max, s.v), horizon)  # (N+1,)
    x, y, th = (tree_states[..., j] for j in range(3))  # (M, N+1)
    sampled, inner, outer = (np.zeros(x.shape, bool) for _ in range(3))
    for k in np.nonzero(np.asarray(obs.valid[i]))[0]:
      box = np.asarray(obs.boxes[i, k], np.float64)
      vel = np.asarray(obs.motion.velocity[i, k], np.float64)
      rate = float(obs.motion.yaw_rate[i, k])
      times = t_lo[:, None] + (horizon - t_lo[:, None]) * np.linspace(0.0, 1.0, 40)  # (N+1, 40)
      at = _predict_closed_np(box, vel, rate, times)  # (N+1, 40, 5)
      shrunk = at.copy()
      shrunk[..., 3:] -= 2e-3  # away from touching, which float32 cannot settle
      sampled |= np.any(
        ref.exact_collision_np(x[..., None], y[..., None], th[..., None], shrunk, a, b), -1
      )
      rect = np.stack([_swept_np(box, vel, rate, lo, horizon) for lo in t_lo])  # (N+1, 5)
      inner |= ref.exact_collision_np(x, y, th, rect, a * 0.9999, b * 0.9999)
      outer |= ref.exact_collision_np(x, y, th, rect, a * 1.0001, b * 1.0001)
    got = env.collision[i]
    assert not np.any(sampled & ~got), (i, np.argwhere(sampled & ~got)[:3])
    assert not np.any(inner & ~got), (i, np.argwhere(inner & ~got)[:3])
    assert not np.any(got & ~outer), (i, np.argwhere(got & ~outer)[:3])
    sampled_hits += int(sampled.sum())
    flagged += int(got.sum())
  # The scenes reach the case that matters, contacts the boxes' motion brings about: measured
  # 37,578 sampled contacts; the check flags 49,431 states, 1.32 times as many (the enclosure's
  # looseness and contacts between the 40 samples).
  assert sampled_hits > 20000 and flagged < 1.5 * sampled_hits, (sampled_hits, flagged)


def test_moving_boxes_are_tested_exactly_under_the_point_test(dynamic_scenes):
  """The swept rectangles are many ellipse lengths long, so the point test's nine points miss
  them; boxes that move are tested exactly whatever ``collision_test`` says. Over the 240 scenes
  (every box moves) the point-test filter flags exactly the exact test's states, and the mixed
  clearance is negative exactly there. Hand case (a sweep's run): an oncoming car passing the
  standing ego on a diagonal at 9.4 m/s, 0.5 s from contact; on its swept rectangle the point
  test finds the current state free, the filter's check does not."""
  state, obs, env = dynamic_scenes
  point = jax_acc.ACCParams(collision_solver="jax")  # the default test: "point"
  got = jax.jit(jax.vmap(lambda s, o: filter_lib.safety_envelope(s, o, VEH, point)))(state, obs)
  np.testing.assert_array_equal(np.asarray(got.collision), env.collision)
  i = 7

  @jax.jit
  def mixed_clearance(state, obs, tree_states, progress):
    boxes = prediction.tree_boxes(obs, progress, state.v, point)
    local = collision.boxes_to_frame(boxes, state.x, state.y, state.theta)
    xyt = (tree_states[..., j] for j in range(3))
    return collision.clearance(*xyt, local, obs.valid, VEH, point, exact=prediction.moving(obs))

  one = jax.tree_util.tree_map(lambda x: x[i], (state, obs, got.states, got.progress))
  np.testing.assert_array_equal(np.asarray(mixed_clearance(*one) < 0), env.collision[i])
  assert env.collision[i].any() and not env.collision[i].all()

  @jax.jit
  def oncoming(ego, car):
    env = filter_lib.safety_envelope(ego, car, VEH, point)
    stage0 = prediction.tree_boxes(car, env.progress, ego.v, point)[0]
    local0 = collision.boxes_to_frame(stage0, ego.x, ego.y, ego.theta)
    zero = jnp.zeros(())
    return env.s_safe, collision.collision_matrix(zero, zero, zero, local0, car.valid, VEH, point)

  ego = jax_acc.State(x=14.47, y=0.58, theta=0.07, delta=0.0, v=0.0, a=0.0)
  car = Obstacles.from_boxes([[22.2, 1.0, 3.4713, 4.5, 1.8]], capacity=2).moving([[-8.895, -3.044]])
  s_safe, missed = oncoming(ego, car)
  assert float(s_safe) == 0.0
  assert not bool(missed)  # what the point test alone would have said


@pytest.mark.parametrize("solver", ["jax", "kernel"])
def test_zero_motion_gives_the_static_command_bit_for_bit(solver):
  """256 random scenes (helpers.random_scenes, 8 slots): a motion of zeros gives every output of
  the static filter, bit for bit, with either collision search (the kernel then takes one
  rectangle per stage, all equal to the box); a non-finite velocity or yaw rate of a valid box
  is the fail-safe stop (NON_FINITE), of a padding slot not."""
  state, v_des, obs = random_scenes(256, seed=5)
  still = ObstacleMotion(
    velocity=jnp.zeros(obs.boxes.shape[:-1] + (2,), jnp.float32),
    yaw_rate=jnp.zeros(obs.boxes.shape[:-1], jnp.float32),
  )
  moving = Obstacles(boxes=obs.boxes, valid=obs.valid, motion=still)
  params = jax_acc.ACCParams(collision_solver=solver)
  step = jax.jit(jax.vmap(lambda s, v, o: jax_acc.compute_command(s, v, o, VEH, params)))
  static, zero = step(state, v_des, obs), step(state, v_des, moving)
  for name, x, y in zip(
    static.__dataclass_fields__, jax.tree_util.tree_leaves(static), jax.tree_util.tree_leaves(zero)
  ):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
  assert np.mean(np.any(np.asarray(static.collision), axis=(1, 2))) > 0.3  # boxes in reach
  # The same program with a non-finite velocity or yaw rate: the fail-safe stop (NON_FINITE) in
  # a scene where the slot is a valid box, nothing where it is padding.
  valid = np.asarray(obs.valid)
  with_box = np.nonzero(valid[:, 0])[0][:2]
  without = np.setdiff1d(np.nonzero(~valid[:, -1])[0], with_box)[:1]
  vel = still.velocity.at[with_box[0], 0, 0].set(jnp.nan).at[without[0], -1, 1].set(jnp.nan)
  rate = still.yaw_rate.at[with_box[1], 0].set(jnp.inf)
  bad = step(state, v_des, Obstacles(obs.boxes, obs.valid, ObstacleMotion(vel, rate)))
  non_finite = filter_lib.FAIL_SAFE_CAUSES["non_finite"]
  for i in with_box:
    assert bool(bad.fail_safe[i]) and int(bad.fail_safe_cause[i]) & non_finite, i
  assert not int(bad.fail_safe_cause[without[0]]) & non_finite
  np.testing.assert_array_equal(bad.v_cmd[without[0]], zero.v_cmd[without[0]])


def _rigid(state, obs, angle, shift):
  """The scene turned by ``angle`` about the origin and moved by ``shift``: poses, boxes and
  velocities."""
  c, s = math.cos(angle), math.sin(angle)
  rot = lambda x, y: (c * x - s * y, s * x + c * y)
  x, y = rot(state.x, state.y)
  moved = state.__class__(
    x=x + shift[0],
    y=y + shift[1],
    theta=state.theta + angle,
    delta=state.delta,
    v=state.v,
    a=state.a,
  )
  bx, by = rot(obs.boxes[..., 0], obs.boxes[..., 1])
  boxes = jnp.stack(
    [bx + shift[0], by + shift[1], obs.boxes[..., 2] + angle, obs.boxes[..., 3], obs.boxes[..., 4]],
    -1,
  )
  vx, vy = rot(obs.motion.velocity[..., 0], obs.motion.velocity[..., 1])
  motion = ObstacleMotion(velocity=jnp.stack([vx, vy], -1), yaw_rate=obs.motion.yaw_rate)
  return moved, Obstacles(boxes=boxes, valid=obs.valid, motion=motion)


def test_command_is_invariant_under_a_rigid_motion_of_the_space_time_scene():
  """64 scenes with moving boxes, in float64: turning and moving the whole scene (the ego, the
  boxes and their velocities) changes neither the safe progress nor the command."""
  with jax.enable_x64(True):
    state, v_des, obs = moving_scenes(64, seed=21)
    to64 = lambda t: jax.tree_util.tree_map(
      lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, t
    )
    state, v_des, obs = to64(state), v_des.astype(jnp.float64), to64(obs)
    params = jax_acc.ACCParams(collision_solver="jax")
    step = jax.jit(jax.vmap(lambda s, v, o: jax_acc.compute_command(s, v, o, VEH, params)))
    base = step(state, v_des, obs)
    moved = step(
      *_rigid(state, obs, 0.7, (13.0, -4.0))[:1], v_des, _rigid(state, obs, 0.7, (13.0, -4.0))[1]
    )
    np.testing.assert_allclose(moved.s_safe, base.s_safe, atol=1e-9)
    np.testing.assert_allclose(moved.v_cmd, base.v_cmd, atol=1e-7)
    assert np.mean(np.any(np.asarray(base.collision), axis=(1, 2))) > 0.3  # moving boxes in reach


def test_an_oncoming_box_shortens_the_straight_branch_by_its_travel_over_the_horizon():
  """Hand case: the car at 5 m/s straight along x (the tree reaches p_N = 5 m); a box 3 m wide
  across the lane, its near face 3 m beyond the ellipse's front (semi-axis a) at the start,
  coming at 1 m/s. The straight branch's ellipse at stage n reaches the box once ``p_n + a``
  passes the face at the window's end ``T_H`` (every stage's window ends there; the rectangle
  is exact for motion along the box): ``a + 3 - 1 * T_H``, so the branch's safe progress is
  the progress of the stage before the first ``p_n > 1 m``, against ``p_n > 3 m`` static."""
  params = jax_acc.ACCParams(collision_solver="jax", collision_test="exact")
  state = jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=0.0, v=5.0, a=0.0)
  a, _ = ref.ellipse_axes_np(VEH, params)
  box = Obstacles.from_boxes([[a + 3.0 + 1.0, 0.0, 0.0, 2.0, 3.0]], capacity=2)
  _, progress = ref.tree_np(0.0, 5.0, VEH, params)
  straight = params.n_branches // 2
  p = progress[straight]
  envelope = jax.jit(lambda o: filter_lib.safety_envelope(state, o, VEH, params))
  for speed, room in ((0.0, 3.0), (1.0, 3.0 - float(params.horizon))):
    env = envelope(box.moving([[-speed, 0.0]]))
    first = int(np.argmax(p > room))  # the first stage whose ellipse passes the face
    assert 0 < first < p.size - 1
    assert float(env.safe_progress[straight]) == pytest.approx(p[first - 1], abs=1e-4)


def test_motion_arrays_of_the_wrong_shape_are_refused():
  """Motion arrays of the wrong shape are refused at trace time, with the field named."""
  state = jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=0.0, v=5.0, a=0.0)
  static = Obstacles.from_boxes([[12.0, 0.0, 0.0, 2.0, 3.0]], capacity=2)
  obs = static.moving([[-3.0, 0.0]])
  wrong = Obstacles(
    boxes=obs.boxes,
    valid=obs.valid,
    motion=ObstacleMotion(velocity=jnp.zeros((2, 3)), yaw_rate=jnp.zeros(2)),
  )
  with pytest.raises(ValueError, match="obstacles.motion.velocity"):
    jax_acc.compute_command(state, 5.0, wrong, VEH, jax_acc.ACCParams())
  with pytest.raises(ValueError, match="velocity must have shape"):
    static.moving([[1.0, 2.0, 3.0]])


# --- explicit predicted poses (jax_acc.PredictedPoses) ----------------------------------------


def _interp_np(tau, pose, t):
  """The poses (..., 3) at times t (...): linear between samples, yaw the shorter way (numpy's
  unwrap), held outside [tau_0, tau_P-1]."""
  t = np.asarray(t, np.float64)
  yaw = np.unwrap(pose[:, 2])
  return np.stack(
    [np.interp(t, tau, pose[:, 0]), np.interp(t, tau, pose[:, 1]), np.interp(t, tau, yaw)], -1
  )


def _corners_np(poses, length, width):
  """(..., 4, 2) corners of boxes of the given size at poses (..., 3)."""
  c, s = np.cos(poses[..., 2])[..., None], np.sin(poses[..., 2])[..., None]
  du = np.array([1.0, -1.0, -1.0, 1.0]) * length / 2
  dw = np.array([1.0, 1.0, -1.0, -1.0]) * width / 2
  return np.stack([poses[..., 0:1] + c * du - s * dw, poses[..., 1:2] + s * du + c * dw], -1)


def _explicit_rect_np(box, tau, pose, t_lo, t_hi):
  """explicit_swept_boxes written again with loops (float64): the poses counted in the window
  gathered one by one, their corners projected on the box's axes, the largest turn over the
  segments touching the window."""
  yaw = np.unwrap(pose[:, 2])
  ref_yaw = _interp_np(tau, pose, 0.5 * (t_lo[0] + t_hi[0]))[2]
  axes = np.array([[math.cos(ref_yaw), math.sin(ref_yaw)], [-math.sin(ref_yaw), math.cos(ref_yaw)]])
  out = []
  for lo, hi in zip(t_lo, t_hi):
    poses = [_interp_np(tau, pose, lo), _interp_np(tau, pose, hi)]
    poses += [np.array([*pose[i, :2], yaw[i]]) for i in range(len(tau)) if lo < tau[i] < hi]
    corners = _corners_np(np.stack(poses), box[3], box[4]).reshape(-1, 2)
    proj = (corners - box[:2]) @ axes.T  # (n, 2) on (u, w)
    turn = [
      abs(yaw[i + 1] - yaw[i]) for i in range(len(tau) - 1) if tau[i + 1] > lo and tau[i] < hi
    ]
    sag = math.hypot(box[3] / 2, box[4] / 2) * max(turn, default=0.0) ** 2 / 8
    mid = 0.5 * (proj.min(0) + proj.max(0))
    centre = box[:2] + mid @ axes
    size = proj.max(0) - proj.min(0) + 2 * sag
    out.append([centre[0], centre[1], ref_yaw, size[0], size[1]])
  return np.array(out)


@pytest.fixture(scope="module")
def explicit_batch():
  """240 scenes with explicit poses of 4 boxes each, float32, and the exact-test envelopes."""
  state, v_des, obs = explicit_scenes(240, seed=12)
  env = jax.jit(jax.vmap(lambda s, o: filter_lib.safety_envelope(s, o, VEH, EXACT)))(state, obs)
  return state, v_des, obs, jax.tree_util.tree_map(np.asarray, env)


def test_explicit_rectangles_hold_every_interpolated_position(explicit_batch):
  """For 60 of the scenes' boxes (16 irregular samples each, turning up to 0.3 rad between
  samples, starting before now and ending beyond the horizon), over each stage's window: the
  rectangles equal the loop-written reference (to float32 round-off), and every corner of the
  box interpolated at 300 times over the window lies inside (to 1e-4 m); the poses held after
  the last sample and before the first are included. Measured: 6.1e-6 m from the reference."""
  state, _, obs, env = explicit_batch
  checked = 0
  for i in range(60):
    s = jax.tree_util.tree_map(lambda x: float(x[i]), state)
    _, progress = ref.tree_np(s.delta, s.v, VEH, EXACT)
    t_lo = np.minimum(progress[0] / max(float(EXACT.v_max), s.v), float(EXACT.horizon))
    t_hi = np.full_like(t_lo, float(EXACT.horizon))
    tau = np.asarray(obs.motion.time[i] - obs.motion.now[i], np.float64)
    rects = np.asarray(
      prediction.explicit_swept_boxes(
        obs.boxes[i],
        jax.tree_util.tree_map(lambda x: x[i], obs.motion),
        jnp.asarray(t_lo, jnp.float32),
        jnp.asarray(t_hi, jnp.float32),
      )
    )
    for k in np.nonzero(np.asarray(obs.valid[i]))[0]:
      box = np.asarray(obs.boxes[i, k], np.float64)
      pose = np.asarray(obs.motion.pose[i, :, k], np.float64)
      want = _explicit_rect_np(box, tau, pose, t_lo, t_hi)
      np.testing.assert_allclose(rects[:, k, [0, 1, 3, 4]], want[:, [0, 1, 3, 4]], atol=5e-5)
      np.testing.assert_allclose(np.cos(rects[:, k, 2] - want[:, 2]), 1.0, atol=1e-6)
      for n in range(0, len(t_lo), 8):
        times = np.linspace(t_lo[n], t_hi[n], 300)
        corners = _corners_np(_interp_np(tau, pose, times), box[3], box[4]).reshape(-1, 2)
        r = rects[n, k]
        c, sn = math.cos(r[2]), math.sin(r[2])
        d = corners - r[:2]
        u, w = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
        assert np.all(np.abs(u) <= r[3] / 2 + 1e-4) and np.all(np.abs(w) <= r[4] / 2 + 1e-4)
        checked += 1
  assert checked > 500, checked


def test_explicit_dynamic_check_against_sampled_boxes(explicit_batch):
  """240 scenes: no tree state collides with the box interpolated at 40 times over its stage's
  window (its size shrunk by 2 mm, away from touching) unless the check flags it, and the
  scenes reach such contacts."""
  state, _, obs, env = explicit_batch
  a, b = ref.ellipse_axes_np(VEH, EXACT)
  horizon, v_max = float(EXACT.horizon), float(EXACT.v_max)
  sampled_hits = 0
  for i in range(env.collision.shape[0]):
    s = jax.tree_util.tree_map(lambda x: float(x[i]), state)
    tree_states, progress = ref.tree_np(s.delta, s.v, VEH, EXACT, pose=(s.x, s.y, s.theta))
    t_lo = np.minimum(progress[0] / max(v_max, s.v), horizon)
    x, y, th = (tree_states[..., j] for j in range(3))
    tau = np.asarray(obs.motion.time[i] - obs.motion.now[i], np.float64)
    sampled = np.zeros(x.shape, bool)
    for k in np.nonzero(np.asarray(obs.valid[i]))[0]:
      box = np.asarray(obs.boxes[i, k], np.float64)
      pose = np.asarray(obs.motion.pose[i, :, k], np.float64)
      times = t_lo[:, None] + (horizon - t_lo[:, None]) * np.linspace(0.0, 1.0, 40)  # (N+1, 40)
      at = _interp_np(tau, pose, times)
      size = np.broadcast_to([box[3] - 2e-3, box[4] - 2e-3], at.shape[:-1] + (2,))
      at = np.concatenate([at, size], -1)  # (N+1, 40, 5)
      sampled |= np.any(
        ref.exact_collision_np(x[..., None], y[..., None], th[..., None], at, a, b), -1
      )
    assert not np.any(sampled & ~env.collision[i]), (
      i,
      np.argwhere(sampled & ~env.collision[i])[:3],
    )
    sampled_hits += int(sampled.sum())
  assert sampled_hits > 10000, sampled_hits


@functools.cache
def _step(params):
  return jax.jit(jax.vmap(lambda s, v, o: jax_acc.compute_command(s, v, o, VEH, params)))


def test_explicit_poses_of_a_straight_constant_motion_give_the_ctrv_command():
  """Boxes moving along their own length without turning, told once as ObstacleMotion and once
  as poses sampled from it every 50 ms over [0, 2.1] s: the same rectangles (both exact then),
  so the same safe progress and command but within float32 round-off (measured: the same in
  all 200 scenes)."""
  state, v_des, obs = moving_scenes(200, seed=31)
  yaw = obs.boxes[..., 2]
  speed = jnp.linalg.norm(obs.motion.velocity, axis=-1)
  velocity = speed[..., None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
  ctrv = Obstacles(obs.boxes, obs.valid, ObstacleMotion(velocity, jnp.zeros_like(speed)))
  tau = jnp.arange(43, dtype=jnp.float32) * 0.05
  pose = obs.boxes[:, None, :, :3] + jnp.concatenate(
    [tau[None, :, None, None] * velocity[:, None], jnp.zeros(velocity.shape[:1] + (43, 4, 1))], -1
  )
  explicit = Obstacles(
    obs.boxes, obs.valid, PredictedPoses(jnp.broadcast_to(tau, (200, 43)), pose, jnp.zeros(200))
  )
  params = jax_acc.ACCParams(collision_solver="jax")
  a, b = _step(params)(state, v_des, ctrv), _step(params)(state, v_des, explicit)
  np.testing.assert_allclose(b.s_safe, a.s_safe, atol=2e-3)
  np.testing.assert_allclose(b.v_cmd, a.v_cmd, atol=2e-3)
  assert np.mean(np.asarray(a.s_safe) < np.asarray(a.tree[:, 0, -1, 0]) - 0.1) > 0.2  # boxes matter


@pytest.mark.parametrize("solver", ["jax", "kernel"])
def test_explicit_command_is_invariant_under_a_shift_of_the_time_origin(solver, explicit_batch):
  """The same scenes with every sample time and ``now`` shifted by 2 s (exact in float32 for
  these times) and by 1000 s (times rounded to 6e-5 s): the same command, bit for bit for the
  exact shift, within the rounding's effect for the other (measured: bit for bit too); the
  kernel takes the rectangles per stage and agrees with the JAX search."""
  state, v_des, obs, _ = explicit_batch
  step = _step(jax_acc.ACCParams(collision_solver=solver))
  base = step(state, v_des, obs)
  for shift, tol in ((2.0, 0.0), (1000.0, 1e-3)):
    m = obs.motion
    moved = Obstacles(obs.boxes, obs.valid, PredictedPoses(m.time + shift, m.pose, m.now + shift))
    out = step(state, v_des, moved)
    np.testing.assert_allclose(out.s_safe, base.s_safe, atol=tol)
    np.testing.assert_allclose(out.v_cmd, base.v_cmd, atol=tol)
  if solver == "kernel":
    jax_out = _step(jax_acc.ACCParams(collision_solver="jax"))(state, v_des, obs)
    same = np.all(np.asarray(base.safe_progress) == np.asarray(jax_out.safe_progress), -1)
    assert np.sum(~same) <= 2, np.sum(~same)
  assert np.mean(np.asarray(base.s_safe) < 0.99 * np.asarray(base.tree[:, 0, -1, 0])) > 0.2


def test_explicit_command_is_invariant_under_a_rigid_motion():
  """64 scenes in float64: turning and moving the whole scene (the ego, the boxes and every
  predicted pose) changes neither the safe progress nor the command."""
  with jax.enable_x64(True):
    state, v_des, obs = explicit_scenes(64, seed=22)
    to64 = lambda t: jax.tree_util.tree_map(
      lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, t
    )
    state, v_des, obs = to64(state), v_des.astype(jnp.float64), to64(obs)
    angle, shift = 0.7, (13.0, -4.0)
    c, s = math.cos(angle), math.sin(angle)
    rot = lambda x, y: (c * x - s * y + shift[0], s * x + c * y + shift[1])
    moved_state = state.replace(
      x=rot(state.x, state.y)[0], y=rot(state.x, state.y)[1], theta=state.theta + angle
    )
    bx, by = rot(obs.boxes[..., 0], obs.boxes[..., 1])
    boxes = obs.boxes.at[..., 0].set(bx).at[..., 1].set(by).at[..., 2].add(angle)
    px, py = rot(obs.motion.pose[..., 0], obs.motion.pose[..., 1])
    pose = jnp.stack([px, py, obs.motion.pose[..., 2] + angle], -1)
    moved = Obstacles(boxes, obs.valid, PredictedPoses(obs.motion.time, pose, obs.motion.now))
    step = _step(jax_acc.ACCParams(collision_solver="jax"))
    base, out = step(state, v_des, obs), step(moved_state, v_des, moved)
    np.testing.assert_allclose(out.s_safe, base.s_safe, atol=1e-9)
    np.testing.assert_allclose(out.v_cmd, base.v_cmd, atol=1e-7)


@pytest.mark.parametrize("solver", ["jax", "kernel"])
def test_poses_that_stand_give_the_static_command_bit_for_bit(solver):
  """Poses that all equal the boxes now: the static filter's outputs bit for bit; a non-finite
  pose of a valid box or a non-finite time is the fail-safe stop (NON_FINITE), a non-finite
  pose of a padding slot not; wrong shapes are refused with the field named."""
  state, v_des, obs = random_scenes(128, seed=6)
  pose = jnp.broadcast_to(obs.boxes[:, None, :, :3], (128, 5, 8, 3))
  times = jnp.broadcast_to(jnp.linspace(0.0, 2.0, 5), (128, 5))
  standing = Obstacles(obs.boxes, obs.valid, PredictedPoses(times, pose, jnp.zeros(128)))
  step = _step(jax_acc.ACCParams(collision_solver=solver))
  static, still = step(state, v_des, obs), step(state, v_des, standing)
  for i, (x, y) in enumerate(
    zip(jax.tree_util.tree_leaves(static), jax.tree_util.tree_leaves(still), strict=True)
  ):
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=str(i))
  valid = np.asarray(obs.valid)
  with_box = np.nonzero(valid[:, 0])[0][:2]
  without = np.setdiff1d(np.nonzero(~valid[:, -1])[0], with_box)[:1]
  bad_pose = pose.at[with_box[0], 2, 0, 1].set(jnp.nan).at[without[0], 2, -1, 0].set(jnp.inf)
  bad_time = times.at[with_box[1], 3].set(jnp.nan)
  bad = step(
    state,
    v_des,
    Obstacles(obs.boxes, obs.valid, PredictedPoses(bad_time, bad_pose, jnp.zeros(128))),
  )
  non_finite = filter_lib.FAIL_SAFE_CAUSES["non_finite"]
  for i in with_box:
    assert bool(bad.fail_safe[i]) and int(bad.fail_safe_cause[i]) & non_finite, i
  assert not int(bad.fail_safe_cause[without[0]]) & non_finite
  one = jax.tree_util.tree_map(lambda x: x[0], standing)
  s0 = jax.tree_util.tree_map(lambda x: x[0], state)
  wrong = Obstacles(
    one.boxes, one.valid, PredictedPoses(one.motion.time, one.motion.pose[:, :3], one.motion.now)
  )
  with pytest.raises(ValueError, match=r"obstacles.motion.pose must have shape \(5, 8, 3\)"):
    jax_acc.compute_command(s0, 5.0, wrong, VEH, jax_acc.ACCParams())
  empty = Obstacles(
    one.boxes, one.valid, PredictedPoses(jnp.zeros(0), jnp.zeros((0, 8, 3)), one.motion.now)
  )
  with pytest.raises(ValueError, match=r"obstacles.motion.time must have shape \(P,\) with P >= 1"):
    jax_acc.compute_command(s0, 5.0, empty, VEH, jax_acc.ACCParams())
