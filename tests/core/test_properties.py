"""Property-based tests (hypothesis) of compute_command over random valid scenes (issue 7, point 2).

Scenes are drawn in the ego frame and placed at a world pose (tests/helpers/scene_helpers.place): speed
in [0, v_max], acceleration in [a_min, a_max], steering up to 1.1 delta_max, desired speed up to
1.2 v_max, 0-7 boxes from 6 m behind to 25 m ahead and 8 m to either side, of 0.3-5 m. In a
*clear* scene every box is pushed out of the reach of the first three tree steps (CLEAR_RADIUS),
so that only the QP can stop the car. Every call goes through one of two compiled programs (point
and exact collision test, capacity 8).

The checks are against independent references where the property is about values: the numpy tree,
collision matrix and safe progress of tests/helpers/reference_tree.py (within its float32 bracket),
the plan integrated again from the filter's jerks, hand-computed progress. A property with an
interesting branch counts the examples that reach it (``Tally``, also hypothesis events: pytest
``-s`` prints the shares) and requires a minimum share, so that a strategy that loses the branch
fails; the measured shares are in each docstring.

``JAX_ACC_PROPERTY_EXAMPLES`` sets the examples per property (default 150; the whole file then
runs in about a minute on 2 cores). Measured tolerances are in docs/robustness.md.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os

import jax.numpy as jnp
import numpy as np
from helpers import reference_tree as ref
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


#: The ego ellipse's long semi-axis (both tests; it encloses the short one) [m].
ELLIPSE_A = ref.ellipse_axes_np(VEH, PARAMS)[0]
#: A box whose bounding circle stays this far from the CoM at the start cannot meet the ellipse
#: before stage 4: the CoM travels at most 3 t_s v_max = 1.5 m by stage 3 (plus 5 cm for float32
#: and the world pose). So s_safe >= p_3 >= 3 t_s v_tree_floor (1 - t_s / T_H) = 0.146 m, above
#: s_safe_min: in such a scene only the QP can give the stop.
CLEAR_RADIUS = ELLIPSE_A + 3 * T_S * PARAMS.v_max + 0.05


def _clear(box):
  """``box`` pushed radially out of CLEAR_RADIUS of the CoM (bounding circle included)."""
  x, y, yaw, length, width = box
  need = CLEAR_RADIUS + 0.5 * math.hypot(length, width)
  r = math.hypot(x, y)
  if r >= need:
    return box
  if r < 1e-6:
    x, y, r = 1.0, 0.0, 1.0
  return (x * need / r, y * need / r, yaw, length, width)


CLEAR_BOX = BOX.map(_clear)


class Tally:
  """How many of a property's examples reached each branch (also reported as hypothesis events).

  ``require`` asserts at the end that a branch got at least a share of the examples, so that a
  strategy (or a bug) that loses the branch fails; below 50 examples (a small
  ``JAX_ACC_PROPERTY_EXAMPLES``) it checks nothing.
  """

  def __init__(self):
    self.counts = collections.Counter()

  def __call__(self, branch):
    self.counts[branch] += 1
    event(branch)

  def share(self, branch):
    return self.counts[branch] / max(sum(self.counts.values()), 1)

  def require(self, branch, minimum):
    total = sum(self.counts.values())
    print({name: f"{count / total:.3f}" for name, count in self.counts.items()}, total)  # -s
    if total >= 50:
      assert self.share(branch) >= minimum, (branch, dict(self.counts))


@dataclasses.dataclass(frozen=True)
class Scene:
  """An ego-frame scene: state, desired speed, boxes (ego frame) and the world pose; ``clear``:
  every box lies beyond CLEAR_RADIUS at the start."""

  v: float
  a: float
  delta: float
  v_des: float
  boxes: tuple
  pose: tuple = (0.0, 0.0, 0.0)
  clear: bool = False

  def inputs(self, pose=None, boxes=None):
    """(State, Obstacles) in float32, world frame: what the filter gets."""
    pose = self.pose if pose is None else pose
    return place(
      list(self.boxes if boxes is None else boxes), pose=pose, v=self.v, a=self.a, delta=self.delta
    )

  def run(self, params=PARAMS, pose=None, boxes=None, v_des=None):
    state, obs = self.inputs(pose, boxes)
    v_des = self.v_des if v_des is None else v_des
    return command(state, jnp.float32(v_des), obs, VEH, params)


@st.composite
def scenes(draw, min_boxes=0, max_boxes=7, clear=False):
  """Random scenes; ``clear``: every box beyond CLEAR_RADIUS at the start (None: drawn, three
  times in four, but hypothesis skews its draws from run to run)."""
  radius, bearing, heading = draw(POSE)
  if clear is None:
    clear = draw(st.sampled_from([True, True, True, False]))
  return Scene(
    v=draw(_floats(0.0, PARAMS.v_max)),
    a=draw(_floats(PARAMS.a_min, PARAMS.a_max)),
    delta=draw(_floats(-1.1 * VEH.delta_max, 1.1 * VEH.delta_max)),
    v_des=draw(_floats(0.0, 1.2 * PARAMS.v_max)),
    boxes=tuple(
      draw(st.lists(CLEAR_BOX if clear else BOX, min_size=min_boxes, max_size=max_boxes))
    ),
    pose=(radius * math.cos(bearing), radius * math.sin(bearing), heading),
    clear=clear,
  )


def _integrate(jerk, v0, a0):
  """(s, v, a) (N+1,) of the plan's jerks (N,) from [0, v0, a0], float64: the exact
  discretisation of piecewise-constant jerk (docs/method.md, step 5), one stage at a time."""
  s, v, a = [0.0], [v0], [a0]
  for j in np.asarray(jerk, np.float64):
    s.append(s[-1] + T_S * v[-1] + T_S**2 / 2 * a[-1] + T_S**3 / 6 * j)
    v.append(v[-1] + T_S * a[-1] + T_S**2 / 2 * j)
    a.append(a[-1] + T_S * j)
  return np.array(s), np.array(v), np.array(a)


def _check_plan(out, state, s_safe_ref):
  """The command of a converged plan: the plan integrated independently from the filter's jerks
  is the plan reported, stays within the (reference) safe progress and meets the hard speed
  bounds, with the reference critical curvature; the command is its first stage."""
  v0 = max(float(state.v), 0.0)
  a0 = float(state.a)
  s, v, a = _integrate(out.jerk, v0, a0)
  scale = max(1.0, float(np.max(np.abs(a))))
  np.testing.assert_allclose(np.asarray(out.progress), s, rtol=0, atol=1e-4 * scale)
  np.testing.assert_allclose(np.asarray(out.velocity), v, rtol=0, atol=1e-4 * scale)
  np.testing.assert_allclose(np.asarray(out.acceleration), a, rtol=0, atol=1e-4 * scale)
  assert np.max(s) <= s_safe_ref + PARAMS.qp_tol_progress, (np.max(s), s_safe_ref)
  # XLA flushes float32 subnormals to 0: a subnormal delta is 0 there (the critical branch's sign).
  delta = float(state.delta) if abs(float(state.delta)) >= np.finfo(np.float32).tiny else 0.0
  kappa = ref.critical_curvature_np(delta, VEH, PARAMS)
  np.testing.assert_allclose(np.asarray(out.kappa_crit), kappa, rtol=1e-5, atol=1e-6)
  v_upper = np.minimum(PARAMS.v_max, np.sqrt(PARAMS.a_lat_max / np.maximum(np.abs(kappa), 1e-9)))
  assert np.all(v[1:] <= v_upper[1:] + PARAMS.qp_tol_speed), np.max(v[1:] - v_upper[1:])
  assert np.all(v[1:] >= PARAMS.v_min - PARAMS.qp_tol_speed), np.min(v[1:])
  assert abs(float(out.v_cmd) - min(max(v[1], 0.0), PARAMS.v_max)) <= 1e-4 * scale
  assert abs(float(out.a_cmd) - a[1]) <= 1e-4 * scale


def test_outputs_finite_and_command_bounded():
  """Every scene: finite outputs, a bounded command, the tree, collision matrix and s_safe of the
  independent numpy reference (within its float32 bracket); in a clear scene nothing collides
  before stage 4. A stop has its cause (s_safe < s_safe_min or an unconverged QP); otherwise the
  plan is checked by ``_check_plan``.

  Share of examples that reach each branch (three in four scenes drawn clear), measured over
  3,000 examples: a plan (no stop) 91.5 %, the stop for want of room 8.0 %, the stop of an
  unconverged QP 0.5 % (85-98 % plans in nine runs of 150; with boxes anywhere, 67-72 %).
  Required: a plan in at least 60 %.
  """
  tally = Tally()

  @SETTINGS
  @given(scenes(clear=None), TESTS)
  def check(scene, params):
    out = scene.run(params)
    assert_finite(out)
    v_cmd = float(out.v_cmd)
    v0 = float(np.float32(scene.v))
    assert 0.0 <= v_cmd <= PARAMS.v_max
    assert v_cmd <= max(scene.v_des, v0 + T_S * max(scene.a, 0.0)) + SPEED_SLACK
    state, obs = scene.inputs()
    large, small = ref.envelope_bracket_np(state, obs, VEH, params)
    np.testing.assert_allclose(
      np.asarray(out.tree)[..., :2], large["states"][..., :2], rtol=0, atol=2e-3
    )
    if ref.check_bracket(large, small, out.safe_progress, out.s_safe, out.collision):
      event("reference bracket not tight")
    if scene.clear:
      assert not bool(jnp.any(out.collision[:, :4]))
      assert float(out.s_safe) >= small["progress"][3] - 1e-5 >= PARAMS.s_safe_min
    if bool(out.fail_safe):
      assert v_cmd == 0.0 and float(out.a_cmd) == 0.0
      if float(out.s_safe) < PARAMS.s_safe_min:
        tally("stop: no room")
        assert small["s_safe"] < PARAMS.s_safe_min + 1e-4
      else:
        tally("stop: QP unconverged")
        assert not bool(out.qp_converged)
    else:
      tally("plan")
      assert bool(out.qp_converged)
      assert large["s_safe"] >= PARAMS.s_safe_min - 1e-4
      _check_plan(out, state, small["s_safe"])
      if float(out.velocity[1]) < 0.0:
        event("plan's v_1 < 0, command clipped to 0")

  check()
  tally.require("plan", 0.6)


def _on_branch(scene, s_safe, branch, fraction, box):
  """``box`` moved onto the tree (the reference, ego frame): centred on the state of ``branch`` at
  a stage ``n`` drawn by ``fraction`` from those whose predecessor lies before ``s_safe``
  (``p_{n-1} < s_safe``; ``n = 0`` too). The centre is a test point and lies in the ellipse, so the
  branch collides by stage ``n``. Returns (box, n, progress)."""
  states, progress = ref.tree_np(np.float32(scene.delta), np.float32(scene.v), VEH, PARAMS)
  last = int(np.argmin(np.abs(progress[0] - s_safe)))  # s_safe = p_last
  n = min(int(fraction * (last + 1)), last)
  x, y = states[branch, n, :2]
  return (float(x), float(y), *box[2:]), n, progress[0]


def test_adding_an_obstacle_never_increases_s_safe():
  """Both collision tests. A random box: the collision matrix only gains entries, s_safe never
  rises. A box centred on the state ``n`` of a branch, ``p_{n-1} < s_safe`` (``_on_branch``):
  that branch collides by stage ``n``, so s_safe falls to at most ``p_{n-1}`` (0 for ``n = 0``).

  Share of examples that reach the lowering branch (s_safe > 0 before; three in four scenes drawn
  clear, where s_safe >= p_3 > 0), measured over 3,000 examples: 91.7 % (81-92 % in four runs of
  150; random boxes alone lowered s_safe in about 23 % of the old test's examples, issue 21).
  Required: at least 60 %.
  """
  tally = Tally()

  @SETTINGS
  @given(
    scenes(max_boxes=7, clear=None),
    BOX,
    st.integers(0, PARAMS.n_branches - 1),
    _floats(0.0, 1.0),
    TESTS,
  )
  def check(scene, extra, branch, fraction, params):
    before = scene.run(params)
    after = scene.run(params, boxes=scene.boxes + (extra,))
    assert bool(jnp.all(after.collision | ~before.collision))
    assert float(after.s_safe) <= float(before.s_safe)
    if float(before.s_safe) == 0.0:
      assert not scene.clear
      tally("s_safe = 0 before")
      return
    tally("box on a branch lowers s_safe")
    box, n, progress = _on_branch(scene, float(before.s_safe), branch, fraction, extra)
    after = scene.run(params, boxes=scene.boxes + (box,))
    assert bool(jnp.all(after.collision | ~before.collision))
    assert bool(jnp.any(after.collision[branch, : n + 1]))
    bound = progress[n - 1] if n > 0 else 0.0
    assert float(after.s_safe) <= bound + 1e-5 < float(before.s_safe), (n, bound)

  check()
  tally.require("box on a branch lowers s_safe", 0.6)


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


def test_higher_desired_speed_never_lowers_the_command():
  """Clear scenes (no box within reach before stage 4), so that s_safe >= p_3 > s_safe_min and
  only the QP can stop: the envelope does not depend on v_des, and where both plans converge a
  higher v_des never lowers the command. A flip to the stop happens only in slack-heavy
  emergency plans (measured a_1 <= -60 m/s^2), whose own command is a hard stop as well.

  Share of examples with both plans converged, measured over 3,000 examples: 99.7 % (95-100 %
  in nine runs of 150; with boxes anywhere, 57 %: the others stopped for want of room).
  Required: at least 85 %.
  """
  tally = Tally()

  @SETTINGS
  @given(scenes(clear=True), _floats(0.001, 5.0), TESTS)
  def check(scene, more, params):
    low = scene.run(params)
    high = scene.run(params, v_des=scene.v_des + more)
    for name in ("s_safe", "safe_progress", "collision", "kappa_crit"):
      np.testing.assert_array_equal(getattr(low, name), getattr(high, name), err_msg=name)
    v0 = max(float(np.float32(scene.v)), PARAMS.v_tree_floor)
    p_3 = T_S * v0 * (3.0 - 3.0 * T_S / PARAMS.horizon)  # three tree steps, by hand
    assert float(low.s_safe) >= p_3 - 1e-5 and p_3 > PARAMS.s_safe_min
    if bool(low.fail_safe) or bool(high.fail_safe):
      tally("a QP unconverged")
      assert not bool(low.qp_converged and high.qp_converged)
      if bool(high.fail_safe) and not bool(low.fail_safe):
        event("fail-safe flip with v_des")
        assert float(low.a_cmd) < PARAMS.a_min
      return
    tally("both plans converged")
    assert float(high.v_cmd) >= float(low.v_cmd) - MONOTONE_SLACK

  check()
  tally.require("both plans converged", 0.85)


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
