"""jax_acc.viz.scene: what the viewer draws for a given filter output, checked without a browser."""

import math

import jax
import numpy as np
import pytest

import jax_acc
from jax_acc.core import collision, tree
from jax_acc.sim import metrics, scenarios
from jax_acc.viz import scene

VEH = jax_acc.VehicleParams.passenger()
PARAMS = jax_acc.ACCParams()
_step = jax.jit(jax_acc.compute_command)


def _output(state, boxes, params=PARAMS, v_des=5.0):
  obs = jax_acc.Obstacles.from_boxes(boxes, capacity=8)
  return jax.tree.map(np.asarray, _step(state, v_des, obs, VEH, params))


@pytest.fixture(scope="module")
def approach():
  """Closing in on the paper's obstacle 4 (x = 70, y = -2) at 5 m/s, steering left a little:
  some branches collide."""
  state = jax_acc.State(x=62.0, y=0.0, theta=0.05, delta=0.08, v=5.0, a=0.0)
  out = _output(state, scenarios.PAPER_BOXES)
  assert out.collision.any() and not out.collision.all()
  return state, out


@pytest.fixture(scope="module")
def free_road():
  state = jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=-0.05, v=5.0, a=0.0)
  out = _output(state, np.zeros((0, 5)))
  assert not out.collision.any()
  return state, out


def _by_name(nodes):
  return {node.name: node for node in nodes}


def test_obstacle_nodes_one_box_per_obstacle():
  boxes = np.array([[10.0, 2.0, 0.3, 4.0, 2.0], [20.0, -1.0, 0.0, 1.0, 3.0]])
  nodes = scene.obstacle_nodes(boxes)
  assert [n.name for n in nodes] == ["/obstacles/0/box", "/obstacles/1/box"]
  for node, (_, _, _, length, width) in zip(nodes, boxes):
    assert node.dimensions[:2].tolist() == [length, width]
    height = node.dimensions[2]
    assert height > 0 and node.centre.tolist() == [0.0, 0.0, height / 2]  # stands on z = 0
    assert node.yaw == 0.0  # position and yaw live on the parent gizmo
    assert node.colour == scene.OBSTACLE


def test_tree_states_coloured_by_collision(approach):
  state, out = approach
  nodes = _by_name(scene.scene_nodes(out, state, VEH, PARAMS))
  pts = nodes["/tree/states"]
  m, n1 = out.collision.shape
  assert pts.points.shape == (m * n1, 3) and pts.colours.shape == (m * n1, 3)
  np.testing.assert_allclose(pts.points[:, :2], out.tree[..., :2].reshape(-1, 2), atol=1e-6)
  hits = out.collision.reshape(-1)
  assert (pts.colours[hits] == scene.UNSAFE).all()
  assert (pts.colours[~hits] == scene.SAFE).all()
  branches = nodes["/tree/branches"]
  assert branches.segments.shape == (m * (n1 - 1), 2, 3)
  segs = branches.segments.reshape(m, n1 - 1, 2, 3)
  np.testing.assert_allclose(segs[:, :, 0, :2], out.tree[:, :-1, :2], atol=1e-6)
  np.testing.assert_allclose(segs[:, :, 1, :2], out.tree[:, 1:, :2], atol=1e-6)


def test_ego_body_and_ellipse(approach):
  state, out = approach
  nodes = _by_name(scene.scene_nodes(out, state, VEH, PARAMS))
  body = nodes["/ego/body"]
  for veh in (VEH, jax_acc.VehicleParams.rc_car()):  # the metric's body, in numpy
    np.testing.assert_allclose(
      scene.body_box(1.0, -2.0, 0.3, veh), metrics.body_box(1.0, -2.0, 0.3, veh), rtol=1e-6
    )
  shift = 0.5 * (VEH.front_overhang - VEH.rear_overhang)
  np.testing.assert_allclose(
    body.centre[:2],
    [state.x + shift * math.cos(state.theta), state.y + shift * math.sin(state.theta)],
  )
  assert body.yaw == pytest.approx(state.theta)
  np.testing.assert_allclose(body.dimensions[:2], [VEH.length, VEH.width])
  a, b = (float(v) for v in collision.ellipse_semi_axes(VEH, PARAMS))
  pts = nodes["/ego/ellipse"].segments.reshape(-1, 3)[:, :2] - [state.x, state.y]
  c, s = math.cos(state.theta), math.sin(state.theta)
  u, w = c * pts[:, 0] + s * pts[:, 1], -s * pts[:, 0] + c * pts[:, 1]
  np.testing.assert_allclose((u / a) ** 2 + (w / b) ** 2, 1.0, atol=1e-9)


def test_ellipse_at_first_colliding_state(approach):
  state, out = approach
  nodes = _by_name(scene.scene_nodes(out, state, VEH, PARAMS))
  # Brute force: the smallest stage index over all branches, lowest branch on ties.
  best = min(
    (n, m)
    for m in range(out.collision.shape[0])
    for n in range(out.collision.shape[1])
    if out.collision[m, n]
  )
  assert scene.first_collision(out.collision) == (best[1], best[0])
  x, y, theta = out.tree[best[1], best[0], :3]
  a, b = (float(v) for v in collision.ellipse_semi_axes(VEH, PARAMS))
  pts = nodes["/tree/first_collision"].segments.reshape(-1, 3)[:, :2] - [x, y]
  c, s = math.cos(theta), math.sin(theta)
  u, w = c * pts[:, 0] + s * pts[:, 1], -s * pts[:, 0] + c * pts[:, 1]
  np.testing.assert_allclose((u / a) ** 2 + (w / b) ** 2, 1.0, atol=1e-6)


def test_safe_progress_marked_on_the_critical_branch(approach):
  state, out = approach
  marker = _by_name(scene.scene_nodes(out, state, VEH, PARAMS))["/tree/safe_progress"]
  m_crit = PARAMS.n_branches - 1  # delta > 0: steering at +ddelta_max
  assert scene.critical_branch(state.delta, PARAMS) == m_crit
  # The critical branch is the one whose curvature the filter returned.
  kappa = np.asarray(jax_acc.core.dynamics.curvature(out.tree[m_crit, :, 3], VEH))
  np.testing.assert_allclose(kappa, out.kappa_crit, atol=1e-5)
  # Independent progress: the tree module's own.
  _, progress = tree.build_tree(state.delta, state.v, VEH, PARAMS)
  np.testing.assert_allclose(scene.tree_progress(out.tree, PARAMS), progress, atol=1e-5)
  s = float(out.s_safe)
  n = int(np.searchsorted(np.asarray(progress), s, side="right")) - 1
  frac = (s - progress[n]) / (progress[n + 1] - progress[n])
  expected = out.tree[m_crit, n, :2] + frac * (
    out.tree[m_crit, n + 1, :2] - out.tree[m_crit, n, :2]
  )
  np.testing.assert_allclose(marker.position[:2], expected, atol=1e-5)
  assert f"{s:.2f}" in marker.label


def test_free_road_has_no_collision_ellipse(free_road):
  state, out = free_road
  nodes = _by_name(scene.scene_nodes(out, state, VEH, PARAMS))
  assert "/tree/first_collision" not in nodes
  assert (nodes["/tree/states"].colours == scene.SAFE).all()
  # No branch collides: s_safe is the full progress, the marker sits at the critical branch's end.
  assert scene.critical_branch(state.delta, PARAMS) == 0
  np.testing.assert_allclose(
    nodes["/tree/safe_progress"].position[:2], out.tree[0, -1, :2], atol=1e-4
  )
  assert "/reference" not in nodes and "/trail" not in nodes


def test_reference_and_trail_when_given(free_road):
  state, out = free_road
  ref = scene.reference_path(scenarios.PAPER_BOXES)
  assert ref[0, 0] < 0 and ref[1, 0] > 105.0 + 2.5 and (ref[:, 1] == 0).all()
  trail = np.stack([np.linspace(-5, 0, 20), np.zeros(20)], axis=1)
  nodes = _by_name(scene.scene_nodes(out, state, VEH, PARAMS, ref, trail))
  dashes = nodes["/reference"].segments
  assert (dashes[:, :, 1] == 0).all() and dashes[:, :, 0].min() >= ref[0, 0] - 1e-9
  assert dashes[:, :, 0].max() <= ref[1, 0] + 1e-9
  np.testing.assert_allclose(nodes["/trail"].segments[:, 0, :2], trail[:-1])


def test_first_collision_hand_cases():
  assert scene.first_collision(np.zeros((3, 4), bool)) is None
  hits = np.zeros((3, 4), bool)
  hits[2, 1] = hits[1, 1] = hits[0, 3] = True
  assert scene.first_collision(hits) == (1, 1)


def test_quaternion_yaw_round_trip():
  for yaw in (-3.0, -0.4, 0.0, 0.7, 2.9):
    q = scene.yaw_to_wxyz(yaw)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert scene.wxyz_to_yaw(q) == pytest.approx(yaw)


def test_dashes_cover_half_the_line():
  dashes = scene.dashed_segments([0.0, 0.0], [10.0, 0.0], 0.5)
  lengths = np.linalg.norm(dashes[:, 1] - dashes[:, 0], axis=1)
  assert len(dashes) == 10 and np.allclose(lengths, 0.5)


def test_speed_panel(approach):
  state, out = approach
  plot = scene.speed_panel(out, 4.0, PARAMS)
  s_safe = float(out.s_safe)
  series = {s.label: s.values for s in plot.series}
  line = series["s_safe"]
  finite = np.flatnonzero(np.isfinite(line))
  assert finite.tolist() == [len(plot.x) - 2, len(plot.x) - 1] and (plot.x[finite] == s_safe).all()
  assert tuple(line[finite]) == plot.y_range  # spans the whole plot height
  keep = np.isfinite(series["optimised v"])
  np.testing.assert_allclose(plot.x[keep], out.progress)
  np.testing.assert_allclose(series["optimised v"][keep], out.velocity)
  assert (series["v_des"] == 4.0).all()
  bound = series["v bound (lateral)"][keep]
  np.testing.assert_allclose(
    bound, np.minimum(PARAMS.v_max, np.sqrt(PARAMS.a_lat_max / np.abs(out.kappa_crit))), rtol=1e-6
  )
  lo, hi = plot.y_range
  assert lo <= min(out.velocity.min(), 0) and hi >= max(out.velocity.max(), 4.0)
  assert plot.x_range[1] > plot.x.max()


def test_steering_panel(approach):
  state, out = approach
  plot = scene.steering_panel(out, state, PARAMS)
  assert len(plot.series) == PARAMS.n_branches
  critical = plot.series[-1]
  assert critical.label == "critical" and critical.colour == scene.UNSAFE
  np.testing.assert_allclose(critical.values, np.degrees(out.tree[-1, :, 3]))
  np.testing.assert_allclose(plot.x, scene.tree_progress(out.tree, PARAMS))
  all_deg = np.degrees(out.tree[..., 3])
  assert plot.y_range[0] <= all_deg.min() and plot.y_range[1] >= all_deg.max()


def test_acceleration_panel_limits_follow_params(approach):
  state, out = approach
  params = PARAMS.replace(a_min=-5.0)
  plot = scene.acceleration_panel(out, params)
  series = {s.label: s.values for s in plot.series}
  n1 = out.acceleration.shape[0]
  np.testing.assert_allclose(plot.x[:n1], out.kappa_crit * out.velocity**2, rtol=1e-6)
  np.testing.assert_allclose(series["plan"][:n1], out.acceleration)
  assert np.isnan(series["plan"][n1:]).all() and np.isnan(series["limits"][:n1]).all()
  corners = set(zip(plot.x[n1:].round(6), series["limits"][n1:].round(6)))
  lat = round(params.a_lat_max, 6)
  assert corners == {(-lat, -5.0), (lat, -5.0), (lat, params.a_max), (-lat, params.a_max)}
  assert series["now"][0] == out.acceleration[0] and np.isnan(series["now"][1:]).all()
  assert plot.y_range[0] <= -5.0 and plot.y_range[1] >= params.a_max
