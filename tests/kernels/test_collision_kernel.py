"""The tree-and-first-collision CPU kernel (jax_acc.kernels.first_collision) against its references.

The kernel builds its own float32 tree and runs collision.py's test on it, stopping each branch
at its first collision and culling far boxes. Checked here:

* its tree (the plain C entry ``jax_acc_tree_batch``) against the float64 forward-Euler loop of
  tests/helpers/reference_tree.py, both presets, saturating branches and the speed floor included;
* its collision search alone (``jax_acc_first_collision_batch``) on XLA's tree states: equal to
  the JAX search over collision.collision_matrix everywhere, both tests;
* the kernel as the filter runs it (its own tree): the first colliding stages equal the JAX
  search's but for states within float32 round-off of touching, hits at the culling radius,
  touching boxes, padding slots, the finiteness flag and every batch shape;
* the filter under each ``ACCParams.collision_solver``: its safe progress (which gives the first
  colliding stage, 0 and 1 alike) and s_safe against the numpy reference of
  tests/helpers/reference_tree.py, XLA's tree and collision matrix too, and outputs that do not
  depend on the solver beyond the boundary cases.
"""

from __future__ import annotations

import collections
import ctypes
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import reference_tree as ref
from helpers.reference_tree import ALL_CASES, PRESETS
from helpers.scene_helpers import moving_scenes, random_scenes

import jax_acc
from jax_acc.core import collision, dynamics, prediction, safe_progress, tree
from jax_acc.kernels import build as kernel_build
from jax_acc.kernels import first_collision as collision_kernel

VEH = jax_acc.VehicleParams.passenger()
_P = lambda a: a.ctypes.data_as(ctypes.c_void_p)


@functools.cache
def _lib():
  return ctypes.cdll.LoadLibrary(str(kernel_build.build(collision_kernel.SOURCE)))


def _kernel_tree(delta, v, veh, params, pose=(0.0, 0.0, 0.0)):
  """The kernel's tree (plain C entry): x, y, cos and sin of the heading (B, M, N+1), finite (B,)."""
  delta = np.atleast_1d(np.asarray(delta, np.float32))
  v = np.atleast_1d(np.asarray(v, np.float32))
  batch, m, n = len(delta), params.n_branches, params.n_steps
  prm = np.ascontiguousarray(
    np.broadcast_to(
      np.asarray(
        collision_kernel._param_vector(collision.ellipse_semi_axes(veh, params), veh, params)
      ),
      (batch, 9),
    )
  )
  poses = np.ascontiguousarray(np.broadcast_to(np.asarray(pose, np.float32), (batch, 3)))
  out = [np.zeros((batch, m, n + 1), np.float32) for _ in range(4)]
  finite = np.zeros(batch, np.int32)
  _lib().jax_acc_tree_batch(
    ctypes.c_int64(batch),
    m,
    n,
    _P(delta),
    _P(v),
    _P(poses),
    _P(prm),
    *[_P(o) for o in out],
    _P(finite),
  )
  return (*out, finite.astype(bool))


@pytest.mark.parametrize("name,delta,v", ALL_CASES)
def test_kernel_tree_matches_euler_loop(name, delta, v):
  veh = PRESETS[name]()
  params = jax_acc.ACCParams()
  x, y, c, s, finite = _kernel_tree(delta, v, veh, params)
  want, _ = ref.tree_np(delta, v, veh, params)
  # float32 against float64: the same tolerance as XLA's tree (tests/core/test_tree.py); measured
  # 8e-6 m at most over 2,000 random scenes per preset, as XLA's.
  np.testing.assert_allclose(x[0], want[..., 0], rtol=0, atol=1e-4)
  np.testing.assert_allclose(y[0], want[..., 1], rtol=0, atol=1e-4)
  np.testing.assert_allclose(c[0], np.cos(want[..., 2]), rtol=0, atol=1e-5)
  np.testing.assert_allclose(s[0], np.sin(want[..., 2]), rtol=0, atol=1e-5)
  assert finite[0]


@pytest.mark.parametrize("m,n", [(3, 7), (9, 40), (17, 13), (33, 40)])
def test_kernel_tree_for_other_branch_counts_and_horizons(m, n):
  """Branch counts below, between and above multiples of the 8 lanes (the running sums' scalar
  path, overlapping lane groups, two passes of groups) and stage counts not a multiple of 8."""
  veh = PRESETS["passenger"]()
  params = jax_acc.ACCParams(n_branches=m, n_steps=n)
  for delta, v in ((0.3, 8.0), (-0.7, 0.0)):
    x, y, c, s, finite = _kernel_tree(delta, v, veh, params)
    want, _ = ref.tree_np(delta, v, veh, params)
    assert x.shape == (1, m, n + 1) and finite[0]
    np.testing.assert_allclose(x[0], want[..., 0], rtol=0, atol=1e-4)
    np.testing.assert_allclose(y[0], want[..., 1], rtol=0, atol=1e-4)
    np.testing.assert_allclose(c[0], np.cos(want[..., 2]), rtol=0, atol=1e-5)
    np.testing.assert_allclose(s[0], np.sin(want[..., 2]), rtol=0, atol=1e-5)


@pytest.mark.parametrize("v,max_heading,tol", [(10.0, 100.0, 2e-4), (1e4, 8192.0, 0.05)])
def test_kernel_sine_and_cosine_beyond_a_quarter_turn(v, max_heading, tol):
  """The polynomial sine and cosine with their reduction by pi/4 (headings of hundreds of rad
  on a long horizon), and the std::sin/std::cos fallback beyond 8192 rad (an absurd speed;
  the float32 heading itself is then off by a few 1e-3 rad, hence the tolerance)."""
  veh = PRESETS["rc_car"]()
  params = jax_acc.ACCParams(horizon=60.0 if v < 100 else 2.0, n_steps=200)
  x, y, c, s, finite = _kernel_tree(0.4, v, veh, params)
  want, _ = ref.tree_np(0.4, v, veh, params)
  assert np.abs(want[..., 2]).max() > max_heading and finite[0]
  np.testing.assert_allclose(c[0], np.cos(want[..., 2]), rtol=0, atol=tol)
  np.testing.assert_allclose(s[0], np.sin(want[..., 2]), rtol=0, atol=tol)
  np.testing.assert_allclose(c[0] ** 2 + s[0] ** 2, 1.0, rtol=0, atol=1e-6)


def test_kernel_finiteness_flag_is_the_world_trees():
  params = jax_acc.ACCParams()
  assert _kernel_tree(0.1, 5.0, VEH, params, pose=(1e30, -1e30, 3.0))[-1][0]
  # A finite start pose and a finite vehicle-frame tree (absurd speed), but the world-frame
  # tree overflows float32: as jnp.isfinite(tree.to_world(...)) in the JAX search.
  x = _kernel_tree(0.1, 1e37, VEH, params)[0]
  assert np.all(np.isfinite(x)) and x.max() > 1e36
  assert _kernel_tree(0.1, 1e37, VEH, params, pose=(1e30, 0.0, 0.0))[-1][0]
  assert not _kernel_tree(0.1, 1e37, VEH, params, pose=(3.4e38, 0.0, 0.0))[-1][0]
  # A non-finite parameter makes the tree NaN, as in JAX (clipping and the speed floor
  # propagate NaN, as jnp.clip and jnp.maximum do).
  for field in ("horizon", "ddelta_max", "v_tree_floor"):
    bad = params.replace(**{field: float("nan")})
    assert not _kernel_tree(0.1, 5.0, VEH, bad)[-1][0], field
    assert not np.all(np.isfinite(np.asarray(tree.build_tree(0.1, 5.0, VEH, bad)[0]))), field


@functools.cache
def _first_both(test):
  """jit(vmap) of (the JAX search on XLA's tree, the kernel with its own tree)."""
  params = jax_acc.ACCParams(collision_test=test)

  def one(state, obs):
    boxes = collision.boxes_to_frame(obs.boxes, state.x, state.y, state.theta)
    states, _ = tree.build_tree(state.delta, state.v, VEH, params)
    x, y, th = states[..., 0], states[..., 1], states[..., 2]
    hits = collision.collision_matrix(x, y, th, boxes, obs.valid, VEH, params)
    pose = jnp.stack([state.x, state.y, state.theta])
    kernel, _ = collision_kernel.tree_first_collision(
      state.delta,
      state.v,
      pose,
      boxes,
      obs.valid,
      collision.ellipse_semi_axes(VEH, params),
      VEH,
      params,
    )
    return safe_progress.first_collision(hits), kernel, x, y, dynamics.cos_sin(th), boxes

  return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("test", ["point", "exact"])
def test_kernel_first_collision_equals_the_jax_search(test):
  state, _, obs = random_scenes(3000, seed=41)
  want, got, x, y, heading, boxes = (np.asarray(a) for a in _first_both(test)(state, obs))
  n1 = jax_acc.ACCParams().n_steps + 1
  # Both kinds are well represented: branches that collide at various stages, and free ones.
  assert 0.2 < np.mean(want < n1) < 0.95 and len(np.unique(want)) > 20
  # The collision search alone, on XLA's tree states: equal everywhere.
  batch, m = want.shape
  a, b = (float(z) for z in collision.ellipse_semi_axes(VEH, jax_acc.ACCParams()))
  axes = np.tile(np.float32([a, b]), (batch, 1))
  valid = np.asarray(obs.valid, np.int32)
  first = np.zeros((batch, m), np.int32)
  _lib().jax_acc_first_collision_batch(
    ctypes.c_int64(batch),
    m,
    n1,
    1,
    boxes.shape[1],
    _P(x),
    _P(y),
    _P(np.ascontiguousarray(heading)),
    _P(np.ascontiguousarray(boxes)),
    _P(valid),
    _P(np.zeros_like(valid)),
    _P(axes),
    int(test == "exact"),
    _P(first),
  )
  np.testing.assert_array_equal(first, want)
  # With its own float32 tree: equal but where a state lies within round-off of touching (1 of
  # 680,000 branches of 40,000 scenes measured; none of these 51,000).
  assert np.sum(got != want) <= 2, np.sum(got != want)


def _to_frame(velocity, theta):
  """(K, 2) world-frame velocities in the frame turned by theta."""
  c, s = jnp.cos(theta), jnp.sin(theta)
  return jnp.stack(
    [c * velocity[:, 0] + s * velocity[:, 1], c * velocity[:, 1] - s * velocity[:, 0]], -1
  )


@functools.cache
def _first_moving():
  """jit(vmap) of both searches on moving boxes (one rectangle per stage,
  ``prediction.tree_boxes``; the moving ones tested exactly, the standing ones by the point
  test), with what the search alone needs."""
  params = jax_acc.ACCParams()  # collision_test "point"

  def one(state, obs):
    states, progress = tree.build_tree(state.delta, state.v, VEH, params)
    x, y, th = states[..., 0], states[..., 1], states[..., 2]
    world = prediction.tree_boxes(obs, progress, state.v, params)
    boxes = collision.boxes_to_frame(world, state.x, state.y, state.theta)
    exact = prediction.moving(obs)
    hits = collision.collision_matrix(x, y, th, boxes, obs.valid, VEH, params, exact)
    still = collision.collision_matrix(x, y, th, boxes, obs.valid & ~exact, VEH, params, exact)
    pose = jnp.stack([state.x, state.y, state.theta])
    axes = collision.ellipse_semi_axes(VEH, params)
    kernel, _ = collision_kernel.tree_first_collision(
      state.delta,
      state.v,
      pose,
      collision.boxes_to_frame(obs.boxes, state.x, state.y, state.theta),
      obs.valid,
      axes,
      VEH,
      params,
      collision_kernel.Sweep(
        _to_frame(obs.motion.velocity, state.theta),
        obs.motion.yaw_rate,
        *prediction.stage_windows(progress, state.v, params),
        exact,
      ),
    )
    first = safe_progress.first_collision
    return first(hits), kernel, first(still), x, y, dynamics.cos_sin(th), boxes, exact

  return jax.jit(jax.vmap(one))


def test_kernel_first_collision_with_moving_boxes_equals_the_jax_search():
  """1,000 scenes, 4 slots, about 30 % of the boxes standing: one rectangle per stage and slot
  and the per-slot choice of the exact test (moving boxes) or the point test (standing ones).
  The kernel's search alone, on XLA's tree states and XLA's rectangles, equals the JAX search
  everywhere; with its own float32 tree and its own rectangles (swept in the vehicle frame) it
  may differ only within round-off of touching."""
  state, _, obs = moving_scenes(1000, seed=45, still_share=0.3)
  out = (np.asarray(a) for a in _first_moving()(state, obs))
  want, got, by_still, x, y, heading, boxes, exact = out
  n1 = jax_acc.ACCParams().n_steps + 1
  assert 0.2 < np.mean(want < n1) < 0.95 and len(np.unique(want)) > 20
  # Both kinds of slot decide first stages: standing boxes (point test) in 108 of the 1,000
  # scenes (93-106 for seeds 46-48), moving ones in most.
  assert np.sum(np.any((by_still == want) & (want < n1), -1)) > 50
  batch, m = want.shape
  a, b = (float(z) for z in collision.ellipse_semi_axes(VEH, jax_acc.ACCParams()))
  first = np.zeros((batch, m), np.int32)
  _lib().jax_acc_first_collision_batch(
    ctypes.c_int64(batch),
    m,
    n1,
    n1,
    boxes.shape[-2],
    _P(x),
    _P(y),
    _P(np.ascontiguousarray(heading)),
    _P(np.ascontiguousarray(boxes)),
    _P(np.asarray(obs.valid, np.int32)),
    _P(exact.astype(np.int32)),
    _P(np.tile(np.float32([a, b]), (batch, 1))),
    0,
    _P(first),
  )
  np.testing.assert_array_equal(first, want)
  # Own tree: measured no difference in 68,000 branches (seeds 45-48).
  assert np.sum(got != want) <= 2, np.sum(got != want)


def test_kernel_swept_rectangles_are_prediction_swept_boxes():
  """The kernel's rectangles (``jax_acc_swept_boxes_batch``) against
  ``prediction.swept_boxes`` on the same inputs: 300 scenes of 4 boxes, turning ones, straight
  ones and ones turning slower than the straight-line series' threshold (1e-4 rad/s), over the
  windows of each scene's tree; equal to float32 round-off (measured max 3.8e-6 m on centres
  and sizes, 2.1e-7 on the yaw's cos and sin), and exactly the box where it does not move."""
  state, _, obs = moving_scenes(300, seed=46, still_share=0.2)
  rate = np.asarray(obs.motion.yaw_rate).copy()
  rate[::7] = 3e-5  # below the series' threshold
  motion = obs.motion.__class__(obs.motion.velocity, jnp.asarray(rate))
  params = jax_acc.ACCParams()

  @jax.jit
  @jax.vmap
  def windows_and_rects(state, boxes, velocity, yaw_rate):
    _, progress = tree.build_tree(state.delta, state.v, VEH, params)
    t_lo, t_hi = prediction.stage_windows(progress, state.v, params)
    m = obs.motion.__class__(velocity, yaw_rate)
    return t_lo, t_hi, prediction.swept_boxes(boxes, m, t_lo, t_hi)

  t_lo, t_hi, want = (
    np.asarray(a) for a in windows_and_rects(state, obs.boxes, motion.velocity, motion.yaw_rate)
  )
  batch, k = obs.valid.shape
  n1 = t_lo.shape[-1]
  got = np.zeros((batch, n1, k, 6), np.float32)
  mot = np.concatenate([np.asarray(motion.velocity), rate[..., None]], -1).astype(np.float32)
  _lib().jax_acc_swept_boxes_batch(
    ctypes.c_int64(batch),
    n1,
    k,
    _P(np.ascontiguousarray(obs.boxes, np.float32)),
    _P(np.ascontiguousarray(mot)),
    _P(np.ascontiguousarray(np.stack([t_lo, t_hi], 1), np.float32)),
    _P(got),
  )
  scale = np.maximum(1.0, np.abs(want[..., [0, 1, 3, 4]]))
  err = np.abs(got[..., [0, 1, 4, 5]] - want[..., [0, 1, 3, 4]]) / scale
  assert err.max() < 2e-5, err.max()
  trig = np.stack([np.cos(want[..., 2]), np.sin(want[..., 2])], -1)
  assert np.abs(got[..., 2:4] - trig).max() < 2e-6
  still = np.all(np.asarray(motion.velocity) == 0, -1) & (rate == 0)
  assert still.sum() > 100 and (rate == 3e-5).sum() > 100
  sel = np.broadcast_to(still[:, None], (batch, n1, k))
  boxes = np.broadcast_to(np.asarray(obs.boxes)[:, None], (batch, n1, k, 5))
  np.testing.assert_array_equal(got[sel][:, [0, 1, 4, 5]], boxes[sel][:, [0, 1, 3, 4]])


@functools.cache
def _full_both(moving):
  """jit(vmap) of the kernel's full outputs (``tree_full``, vehicle and world frame) beside
  tree.build_tree, collision.collision_matrix (on XLA's tree and on the kernel's states) and
  ``tree_first_collision``; static boxes (point test) or moving ones (swept by the kernel)."""
  params = jax_acc.ACCParams()

  def one(state, obs):
    states, progress = tree.build_tree(state.delta, state.v, VEH, params)
    now = collision.boxes_to_frame(obs.boxes, state.x, state.y, state.theta)
    boxes, sweep, exact = now, None, None
    if moving:
      exact = prediction.moving(obs)
      world = prediction.tree_boxes(obs, progress, state.v, params)
      boxes = collision.boxes_to_frame(world, state.x, state.y, state.theta)
      sweep = collision_kernel.Sweep(
        _to_frame(obs.motion.velocity, state.theta),
        obs.motion.yaw_rate,
        *prediction.stage_windows(progress, state.v, params),
        exact,
      )
    matrix = lambda s: collision.collision_matrix(
      s[..., 0], s[..., 1], s[..., 2], boxes, obs.valid, VEH, params, exact
    )
    pose = jnp.stack([state.x, state.y, state.theta])
    args = (state.delta, state.v, pose, now, obs.valid, collision.ellipse_semi_axes(VEH, params))
    fast = collision_kernel.tree_first_collision(*args, VEH, params, sweep)
    full = collision_kernel.tree_full(*args, VEH, params, sweep)
    world = collision_kernel.tree_full(*args, VEH, params, sweep, world=True)[2]
    to_world = tree.to_world(full[2], state.x, state.y, state.theta)
    return states, matrix(states), fast, full, matrix(full[2]), world, to_world

  return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("moving", [False, True])
def test_kernel_full_outputs_are_build_tree_and_collision_matrix(moving):
  """The kernel's second handler (``tree_full``): its tree states [x, y, theta, delta, v] are
  tree.build_tree's to float32 round-off (measured max 4.8e-6, 2.9e-6 m, 8.3e-7 rad, 1.2e-7
  rad, 9.5e-7 m/s on 3,000 static scenes; the same on moving ones), in the world frame
  tree.to_world of them (measured max 7.6e-6 m), its hits collision.collision_matrix on its
  own states exactly (every state tested, culling never drops a hit) and on XLA's tree but
  within round-off of touching (measured: none), first and finite those of
  ``tree_first_collision``."""
  if moving:
    state, _, obs = moving_scenes(1000, seed=45, still_share=0.3)
  else:
    state, _, obs = random_scenes(3000, seed=41)
  out = jax.tree_util.tree_map(np.asarray, _full_both(moving)(state, obs))
  states, want, (first, finite), full, on_own, world, to_world = out
  got_first, got_finite, got_states, got_hits = full
  assert 0.1 < np.mean(want) < 0.6
  tol = np.float32([2e-5, 2e-5, 4e-6, 1e-6, 4e-6])
  err = np.max(np.abs(got_states - states), axis=(0, 1, 2))
  assert np.all(err <= tol), err
  np.testing.assert_allclose(world, to_world, rtol=0, atol=5e-5)
  np.testing.assert_array_equal(got_hits, on_own)
  assert np.sum(got_hits != want) <= 2, np.sum(got_hits != want)
  np.testing.assert_array_equal(got_first, first)
  np.testing.assert_array_equal(got_finite, finite)
  np.testing.assert_array_equal(got_first, safe_progress.first_collision(got_hits))


def test_filter_tree_derivatives_with_the_kernel_are_xla_trees():
  """With the kernel writing ``FilterOutput.tree``, its derivatives (a ``custom_jvp``) are those
  of XLA's tree: the derivative along delta, v and a parameter equals that of
  tree.to_world(tree.build_tree(...)) (the same formula; float32 round-off)."""
  state, v_des, obs = random_scenes(1, seed=47)
  take = lambda t: jax.tree_util.tree_map(lambda v: v[0], t)
  state, v_des, obs = take(state), take(v_des), take(obs)
  params = jax_acc.ACCParams(collision_solver="kernel")

  def kernel_tree(d, v, horizon):
    s = state.replace(delta=d, v=v)
    return jax_acc.compute_command(s, v_des, obs, VEH, params.replace(horizon=horizon)).tree

  def xla_tree(d, v, horizon):
    states, _ = tree.build_tree(d, v, VEH, params.replace(horizon=horizon))
    return tree.to_world(states, state.x, state.y, state.theta)

  primals = (state.delta, state.v, jnp.float32(params.horizon))
  got = jax.jit(jax.jacfwd(kernel_tree, argnums=(0, 1, 2)))(*primals)
  want = jax.jit(jax.jacfwd(xla_tree, argnums=(0, 1, 2)))(*primals)
  for g, w in zip(got, want):
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-4)
    assert np.max(np.abs(w)) > 0.1


def _scene(boxes, capacity=4, **state):
  obs = jax_acc.Obstacles.from_boxes(boxes, capacity=capacity)
  st = jax_acc.State(
    **{"x": 0.0, "y": 0.0, "theta": 0.0, "delta": 0.0, "v": 0.0, "a": 0.0, **state}
  )
  batch = lambda t: jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], t)
  return batch(st), batch(obs)


@pytest.mark.parametrize("test", ["point", "exact"])
def test_hits_at_the_culling_radius_and_touching_boxes(test):
  """A long thin box whose far end just reaches into the ellipse's tip is the farthest hit the
  culling must keep; the same box moved out until it only touches collides for neither."""
  params = jax_acc.ACCParams(collision_test=test)
  a, _ = collision.ellipse_semi_axes(VEH, params)
  a = float(a)
  length, width = 6.0, 0.02
  for inside, expect in ((1e-3, True), (-1e-3, False)):
    # Along the heading: the box spans [a - inside, a - inside + length] on the x axis.
    centre = a - inside + length / 2
    state, obs = _scene([[centre, 0.0, 0.0, length, width]], v=0.0)
    want, got = (np.asarray(x)[0] for x in _first_both(test)(state, obs)[:2])
    np.testing.assert_array_equal(got, want)
    assert bool(want[0] == 0) == expect, (inside, want)
  # Diagonal far box just out of reach at every state of a standing car: nothing to find.
  far = a + 0.5 * math.hypot(3.0, 2.0) + 0.5
  state, obs = _scene([[far / math.sqrt(2), far / math.sqrt(2), math.pi / 4, 3.0, 2.0]])
  want, got = (np.asarray(x)[0] for x in _first_both(test)(state, obs)[:2])
  np.testing.assert_array_equal(got, want)
  assert np.all(want == params.n_steps + 1)


def test_padding_slots_never_collide():
  boxes = np.zeros((1, 4, 5), np.float32)
  boxes[0, :, 3:] = 10.0  # huge boxes on the car ...
  obs = jax_acc.Obstacles(boxes=jnp.asarray(boxes), valid=jnp.zeros((1, 4), bool))  # ... padding
  state = jax.tree_util.tree_map(
    lambda v: jnp.asarray(v, jnp.float32)[None], jax_acc.State(x=0.0, y=0.0, v=5.0)
  )
  want, got = (np.asarray(x) for x in _first_both("point")(state, obs)[:2])
  assert np.all(got == want) and np.all(got == jax_acc.ACCParams().n_steps + 1)


@pytest.mark.parametrize("m,n,test", [(17, 40, "point"), (9, 13, "exact")])
def test_filter_outputs_do_not_depend_on_the_collision_solver(m, n, test):
  """Each solver's safe progress against the numpy reference (tests/helpers/reference_tree.py:
  its own float64 tree in the world frame, collision test and loop over branches), within its
  float32 bracket: the kernel's (its own tree and search) and the JAX search's (XLA's tree and
  collision matrix, both also checked). The filter's outputs then agree between the solvers."""
  state, v_des, obs = random_scenes(400, seed=43)
  outs = {}
  for solver in ("kernel", "jax"):
    params = jax_acc.ACCParams(
      collision_solver=solver, collision_test=test, n_branches=m, n_steps=n
    )
    f = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))
    outs[solver] = f(state, v_des, obs, VEH, params)
  outs = {solver: jax.tree_util.tree_map(np.asarray, out) for solver, out in outs.items()}
  get = lambda solver, name: getattr(outs[solver], name)
  state, obs = jax.tree_util.tree_map(np.asarray, (state, obs))
  take = lambda t, i: jax.tree_util.tree_map(lambda v: v[i], t)
  borderline, kinds = 0, collections.Counter()
  for i in range(400):
    large, small = ref.envelope_bracket_np(take(state, i), take(obs, i), VEH, params)
    np.testing.assert_allclose(get("jax", "tree")[i, ..., :2], large["states"][..., :2], atol=1e-4)
    for solver in ("kernel", "jax"):
      ref.check_bracket(
        large,
        small,
        get(solver, "safe_progress")[i],
        get(solver, "s_safe")[i],
        msg=f"scene {i}, {solver}",
      )
    borderline += ref.check_bracket(large, small, collision=get("jax", "collision")[i])
    first = small["first"]
    kinds["collides at the start"] += int(np.any(first == 0))
    kinds["collides later"] += int(np.any((first > 0) & (first <= n)))
    kinds["free branch"] += int(np.any(first == n + 1))
  # Every kind of branch is well represented (scenes with a branch colliding at the start, later,
  # never: 75, 155, 281 of 400 measured for 17-40-point, 79, 149, 275 for 9-13-exact); the
  # bracket decides all but a few scenes (20 and 2 of 400 measured borderline, as in
  # tests/core/test_safe_progress.py: bounded by 10 %).
  assert min(kinds.values()) >= 40, kinds
  assert borderline <= 40, borderline
  # The tree and the collision matrix: the kernel's (its second handler) against XLA's, float32
  # round-off (measured max 7.6e-6 m) and equal but within round-off of touching (none here).
  np.testing.assert_allclose(get("kernel", "tree"), get("jax", "tree"), rtol=0, atol=5e-5)
  assert np.sum(get("kernel", "collision") != get("jax", "collision")) <= 2
  # The kernel's own tree may flip a state within round-off of touching (not in these scenes).
  same = np.all(get("kernel", "safe_progress") == get("jax", "safe_progress"), axis=-1)
  assert np.sum(~same) <= 1
  for name in ("v_cmd", "a_cmd", "s_safe", "safe_progress", "fail_safe"):
    np.testing.assert_array_equal(get("kernel", name)[same], get("jax", name)[same], err_msg=name)


def test_batch_shapes_unbatched_nested_and_empty():
  state, v_des, obs = random_scenes(12, seed=44)
  params = jax_acc.ACCParams(collision_solver="kernel")
  flat = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
    state, v_des, obs, VEH, params
  )
  take = lambda t, i: jax.tree_util.tree_map(lambda v: v[i], t)
  one = jax.jit(jax_acc.compute_command)(take(state, 5), v_des[5], take(obs, 5), VEH, params)
  np.testing.assert_array_equal(np.asarray(one.safe_progress), np.asarray(flat.safe_progress[5]))
  shape = lambda t: jax.tree_util.tree_map(lambda v: v.reshape((3, 4) + v.shape[1:]), t)
  nested = jax.jit(
    jax.vmap(
      jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)),
      in_axes=(0, 0, 0, None, None),
    )
  )(shape(state), shape(v_des), shape(obs), VEH, params)
  np.testing.assert_array_equal(
    np.asarray(nested.safe_progress).reshape(12, -1), np.asarray(flat.safe_progress)
  )
  empty = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
    *jax.tree_util.tree_map(lambda v: v[:0], (state, v_des, obs)), VEH, params
  )
  assert empty.safe_progress.shape == (0, params.n_branches)


def _hlo(params, dtype=np.float32, capacity=8):
  state, v_des, obs = random_scenes(2, seed=0, dtype=dtype, capacity=capacity)
  f = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  return jax.jit(f).lower(state, v_des, obs, VEH, params).as_text()


def test_solver_selection_and_fallback(monkeypatch):
  assert collision_kernel.TARGET in _hlo(jax_acc.ACCParams())
  # Moving obstacles take the kernel too (one rectangle per stage).
  state, v_des, obs = moving_scenes(2, seed=0)
  f = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  lowered = jax.jit(f).lower(state, v_des, obs, VEH, jax_acc.ACCParams(collision_solver="kernel"))
  assert collision_kernel.TARGET in lowered.as_text()
  assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(collision_solver="jax"))
  # More obstacle slots than the kernel takes: the JAX search, or an error where insisted on.
  assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(), capacity=70)
  with pytest.raises(ValueError, match="obstacle slots"):
    _hlo(jax_acc.ACCParams(collision_solver="kernel"), capacity=70)
  with pytest.raises(ValueError, match="collision_solver"):
    jax_acc.ACCParams(collision_solver="fast")
  monkeypatch.setattr(collision_kernel.KERNEL, "load", lambda: (False, "no compiler here (test)"))
  monkeypatch.setattr(collision_kernel.KERNEL, "warned", False)
  with pytest.warns(RuntimeWarning, match="no compiler here"):
    assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(qp_solver="jax"))
  with pytest.raises(RuntimeError, match="no compiler here"):
    _hlo(jax_acc.ACCParams(collision_solver="kernel"))


def test_kernel_builds_from_source_into_an_empty_cache(monkeypatch, tmp_path):
  import ctypes

  from jax_acc.kernels import build as kernel_build

  monkeypatch.setenv("JAX_ACC_CACHE_DIR", str(tmp_path))
  path = kernel_build.build(collision_kernel.SOURCE)
  assert path.parent == tmp_path and path.is_file()
  lib = ctypes.cdll.LoadLibrary(str(path))
  for symbol in (
    "JaxAccTreeFirstCollision",
    "jax_acc_tree_first_collision_batch",
    "jax_acc_tree_batch",
    "jax_acc_first_collision_batch",
  ):
    assert hasattr(lib, symbol), symbol
  mtime = path.stat().st_mtime_ns
  assert kernel_build.build(collision_kernel.SOURCE) == path and path.stat().st_mtime_ns == mtime
