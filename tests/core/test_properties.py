"""Property-based tests (hypothesis) of compute_command over random valid scenes (issue 7, point 2).

Scenes are drawn in the ego frame and placed at a world pose (tests/helpers/scene_helpers.place): speed
in [0, v_max], acceleration in [a_min, a_max], steering up to 1.1 delta_max, desired speed up to
1.2 v_max, 0-7 boxes from 6 m behind to 25 m ahead and 8 m to either side, of 0.3-5 m.
Every call goes through one of two compiled programs (point and exact collision test, capacity 8).

``JAX_ACC_PROPERTY_EXAMPLES`` sets the examples per property (default 150; the whole file then
runs in about a minute on 2 cores). Measured tolerances are in docs/robustness.md.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax.numpy as jnp
import numpy as np
from helpers.scene_helpers import EXACT, PARAMS, VEH, assert_finite, command, place
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import jax_acc

SETTINGS = settings(
  max_examples=int(os.environ.get("JAX_ACC_PROPERTY_EXAMPLES", "150")),
  deadline=None,
  suppress_health_check=[HealthCheck.too_slow],
)
T_S = PARAMS.t_s
#: The command may exceed max(v_des, v) only by the acceleration it carries over one step.
SPEED_SLACK = 0.05
#: Non-monotonicity of v_cmd in v_des allowed between two converged plans [m/s]; measured worst
#: 0.0056 m/s (slack-heavy plans; the soft terms' optimum is not monotone in v_des).
MONOTONE_SLACK = 0.01


def _floats(lo, hi):
  return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


BOX = st.tuples(
  _floats(-6.0, 25.0),
  _floats(-8.0, 8.0),
  _floats(-math.pi, math.pi),
  _floats(0.3, 5.0),
  _floats(0.3, 5.0),
)
POSE = st.tuples(
  st.sampled_from([0.0, 50.0, 10_000.0]), _floats(-math.pi, math.pi), _floats(-math.pi, math.pi)
)
TESTS = st.sampled_from([PARAMS, EXACT])


@dataclasses.dataclass(frozen=True)
class Scene:
  """An ego-frame scene: state, desired speed, boxes (ego frame) and the world pose."""

  v: float
  a: float
  delta: float
  v_des: float
  boxes: tuple
  pose: tuple = (0.0, 0.0, 0.0)

  def run(self, params=PARAMS, pose=None, boxes=None, v_des=None):
    pose = self.pose if pose is None else pose
    state, obs = place(
      list(self.boxes if boxes is None else boxes), pose=pose, v=self.v, a=self.a, delta=self.delta
    )
    v_des = self.v_des if v_des is None else v_des
    return command(state, jnp.float32(v_des), obs, VEH, params)


@st.composite
def scenes(draw, min_boxes=0, max_boxes=7):
  radius, bearing, heading = draw(POSE)
  return Scene(
    v=draw(_floats(0.0, PARAMS.v_max)),
    a=draw(_floats(PARAMS.a_min, PARAMS.a_max)),
    delta=draw(_floats(-1.1 * VEH.delta_max, 1.1 * VEH.delta_max)),
    v_des=draw(_floats(0.0, 1.2 * PARAMS.v_max)),
    boxes=tuple(draw(st.lists(BOX, min_size=min_boxes, max_size=max_boxes))),
    pose=(radius * math.cos(bearing), radius * math.sin(bearing), heading),
  )


@SETTINGS
@given(scenes(), TESTS)
def test_outputs_finite_and_command_bounded(scene, params):
  out = scene.run(params)
  assert_finite(out)
  v_cmd = float(out.v_cmd)
  v0 = float(np.float32(scene.v))
  assert 0.0 <= v_cmd <= PARAMS.v_max
  assert v_cmd <= max(scene.v_des, v0 + T_S * max(scene.a, 0.0)) + SPEED_SLACK
  if bool(out.fail_safe):
    assert v_cmd == 0.0 and float(out.a_cmd) == 0.0
  else:
    # The plan that gave the command stops within the safe progress.
    assert float(out.s_safe) >= PARAMS.s_safe_min
    assert float(jnp.max(out.progress)) <= float(out.s_safe) + PARAMS.qp_tol_progress
    # The command is the plan's v_1, clipped to [0, v_max] only by the QP's own tolerances.
    v1 = float(out.velocity[1])
    assert PARAMS.v_min - PARAMS.qp_tol_speed <= v1 <= PARAMS.v_max + PARAMS.qp_tol_speed
    if v1 < 0.0:
      event("plan's v_1 < 0, command clipped to 0")


@SETTINGS
@given(scenes(max_boxes=7), BOX, TESTS)
def test_adding_an_obstacle_never_increases_s_safe(scene, extra, params):
  """Exact, both collision tests: the collision matrix only gains entries."""
  before = scene.run(params)
  after = scene.run(params, boxes=scene.boxes + (extra,))
  assert bool(jnp.all(after.collision | ~before.collision))
  assert float(after.s_safe) <= float(before.s_safe)


@SETTINGS
@given(scenes(min_boxes=1), st.integers(0, 6), _floats(1.0, 3.0), _floats(1.0, 3.0))
def test_enlarging_a_box_never_increases_s_safe_with_the_exact_test(scene, index, grow_l, grow_w):
  index %= len(scene.boxes)
  x, y, yaw, length, width = scene.boxes[index]
  boxes = list(scene.boxes)
  boxes[index] = (x, y, yaw, length * grow_l, width * grow_w)
  before = scene.run(EXACT)
  after = scene.run(EXACT, boxes=boxes)
  assert bool(jnp.all(after.collision | ~before.collision))
  assert float(after.s_safe) <= float(before.s_safe)


def test_enlarging_a_box_can_increase_s_safe_with_the_point_test():
  """Why the property above is for the exact test only: the paper's 9 test points of a longer
  box lie further apart and can straddle the ellipse (docs/method.md, step 2)."""
  scene = Scene(v=5.0, a=0.0, delta=0.0, v_des=5.0, boxes=((9.0, 0.0, 0.0, 1.0, 1.0),))
  longer = ((9.0, 0.0, 0.0, 30.0, 1.0),)
  assert float(scene.run(PARAMS).s_safe) < float(scene.run(PARAMS, boxes=longer).s_safe)
  assert float(scene.run(EXACT, boxes=longer).s_safe) <= float(scene.run(EXACT).s_safe)


@SETTINGS
@given(scenes(), _floats(0.001, 5.0), TESTS)
def test_higher_desired_speed_never_lowers_the_command(scene, more, params):
  low = scene.run(params)
  high = scene.run(params, v_des=scene.v_des + more)
  if bool(low.fail_safe) or bool(high.fail_safe):
    # s_safe does not depend on v_des: only the solver's convergence can differ. A flip to the
    # stop happens only in slack-heavy emergency plans (measured a_1 <= -60 m/s^2), whose own
    # command is a hard stop as well.
    assert float(low.s_safe) == float(high.s_safe)
    if bool(high.fail_safe) and not bool(low.fail_safe):
      event("fail-safe flip with v_des")
      assert not bool(high.qp_converged) and float(low.a_cmd) < PARAMS.a_min
    return
  assert float(high.v_cmd) >= float(low.v_cmd) - MONOTONE_SLACK


def _margin_bracket(scene, params, world, radius):
  """Float32 world coordinates at ``radius`` move each box by about 1.5 ulp(radius) relative to
  the ego; that is within an ellipse-margin change of ``margin`` (semi-axis ratio 2.5 included),
  so the world-frame collision matrix lies between those of the ego-frame scene with the
  ellipse shrunk and grown by ``margin``."""
  margin = 1e-4 + 1e-6 * radius  # 1 cm at 10 km
  lo = scene.run(params.replace(ellipse_margin=-margin), pose=(0.0, 0.0, 0.0))
  hi = scene.run(params.replace(ellipse_margin=margin), pose=(0.0, 0.0, 0.0))
  assert bool(jnp.all(world.collision | ~lo.collision))
  assert bool(jnp.all(hi.collision | ~world.collision))
  assert float(hi.s_safe) <= float(world.s_safe) <= float(lo.s_safe)


@SETTINGS
@given(scenes(), TESTS)
def test_translated_and_rotated_scene_gives_the_same_command(scene, params):
  """The filter works in the ego frame: only the boxes' float32 world coordinates differ.

  Where the collision matrices agree the command is bitwise the same (the QP sees identical
  data); they differ only where a test point lies within float32 rounding of the ellipse
  (checked by the margin bracket). The world-frame tree agrees to 2 ulp of the coordinates:
  2e-3 m at 10 km.
  """
  local = scene.run(params, pose=(0.0, 0.0, 0.0))
  world = scene.run(params)
  x0, y0, th0 = scene.pose
  radius = math.hypot(x0, y0)
  if bool(jnp.all(local.collision == world.collision)):
    for name in ("v_cmd", "a_cmd", "s_safe", "fail_safe"):
      assert np.asarray(getattr(local, name)) == np.asarray(getattr(world, name)), name
  else:
    event(f"collision matrices differ at radius {radius:.0f} m")
    _margin_bracket(scene, params, world, radius)
  tree = np.asarray(local.tree, np.float64)
  c, s = math.cos(th0), math.sin(th0)
  expected = np.stack(
    [x0 + c * tree[..., 0] - s * tree[..., 1], y0 + s * tree[..., 0] + c * tree[..., 1]], axis=-1
  )
  ulp = float(np.spacing(np.float32(max(radius, 1.0) + 30.0)))
  np.testing.assert_allclose(np.asarray(world.tree)[..., :2], expected, rtol=0, atol=2 * ulp + 2e-5)
  np.testing.assert_allclose(np.asarray(world.tree)[..., 2], tree[..., 2] + th0, rtol=0, atol=2e-6)


@SETTINGS
@given(scenes(), st.lists(BOX, min_size=8, max_size=8), TESTS)
def test_zero_obstacles_give_the_free_road_command(scene, padding, params):
  """No valid box: whatever the padding holds (boxes on the car, NaN), the same command as the
  empty set; no collision; s_safe is the tree's full progress; only the QP can flag fail-safe."""
  state, empty = place([], pose=scene.pose, v=scene.v, a=scene.a, delta=scene.delta)
  v_des = jnp.float32(scene.v_des)
  free = command(state, v_des, empty, VEH, params)
  _, junk = place(padding, pose=scene.pose)
  junk = jax_acc.Obstacles(boxes=junk.boxes.at[3].set(jnp.nan), valid=jnp.zeros(8, bool))
  out = command(state, v_des, junk, VEH, params)
  assert_finite(out)
  for name in ("v_cmd", "a_cmd", "s_safe", "fail_safe"):
    assert np.asarray(getattr(out, name)) == np.asarray(getattr(free, name)), name
  assert not bool(jnp.any(out.collision))
  v0 = max(float(np.float32(scene.v)), PARAMS.v_tree_floor)
  full = sum(T_S * max(v0 - n * T_S * v0 / PARAMS.horizon, 0.0) for n in range(PARAMS.n_steps))
  np.testing.assert_allclose(float(out.s_safe), full, rtol=1e-5)
  assert bool(out.fail_safe) == (not bool(out.qp_converged))
  # Cruising straight at up to 6 m/s (where stopping within the tree's v0 T_H / 2 needs no
  # braking beyond a_min), the free road keeps the speed.
  cruise = min(scene.v, 6.0)
  state, empty = place([], pose=scene.pose, v=cruise)
  out = command(state, jnp.float32(cruise), empty, VEH, params)
  assert not bool(out.fail_safe) and abs(float(out.v_cmd) - cruise) < 0.02
