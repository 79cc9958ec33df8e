"""jax_acc.viz.scene: what the viewer draws for a given filter output, checked without a browser."""

import math

import jax
import numpy as np
import pytest

import jax_acc
from jax_acc.core import collision, tree
from jax_acc.sim import metrics, scenarios, traffic
from jax_acc.viz import playback, scene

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


# -- moving road users ------------------------------------------------------------------------

_DT = 0.5
_T = 0.7  # the frame: 40 % of the way from sample 1 (t = 0.5) to sample 2 (t = 1.0)


def _hand_traffic():
  """Five samples (dt = 0.5 s, t = 0..2 s) of four road users, written by hand:
  0 drives straight along its yaw 0.3 at 4 m/s; 1 turns at 0.5 rad/s and 3 m/s, its yaw crossing
  +-pi between samples 1 and 2 (from 3.0 to -3.0: the short way round is +0.283 rad); 2 exists
  only at samples 0 and 1 (gone at the frame); 3 stands."""
  n, k = 5, 4
  t = _DT * np.arange(n)
  boxes = np.zeros((n, k, 5))
  boxes[:, :, 3:] = [4.0, 2.0]
  boxes[:, 0, :3] = np.stack([10 + 4 * np.cos(0.3) * t, 2 + 4 * np.sin(0.3) * t, 0.3 + 0 * t], 1)
  boxes[:, 1, :3] = [
    [20, -3, 2.6],
    [21, -3.5, 3.0],
    [22, -4.5, -3.0],
    [23, -5, -2.7],
    [24, -5, -2.4],
  ]
  boxes[:, 2, :3] = [30, 5, 1.0]
  boxes[:, 3, :3] = [15, -6, -0.2]
  boxes[:, 3, 3:] = [1.0, 0.6]
  speed = np.zeros((n, k))
  speed[:, 0], speed[:, 1], speed[:, 2] = 4.0, [3, 3, 3.5, 3, 3], 2.0
  rate = np.zeros((n, k))
  rate[:, 1] = [0.5, 0.5, 0.4, 0.5, 0.5]
  valid = np.ones((n, k), bool)
  valid[2:, 2] = False
  return boxes, speed, rate, valid


def _trajectory(boxes, speed, rate, valid):
  f = lambda x: np.asarray(x, np.float32)
  return traffic.Trajectory(f(boxes), f(speed), f(rate), valid, f(0.0), f(_DT))


def _lerp(samples, t):
  """Samples (T, ...) at time t: linear between the neighbouring samples (numpy)."""
  i = min(int(t // _DT), len(samples) - 2)
  w = t / _DT - i
  return samples[i] + w * (samples[i + 1] - samples[i])


def _corners(x, y, yaw, length, width):
  """(4, 2) front-left, rear-left, rear-right, front-right corners of a rectangle."""
  c, s = math.cos(yaw), math.sin(yaw)
  out = []
  for u, w in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2),
               (length / 2, -width / 2)):  # fmt: skip
    out.append([x + c * u - s * w, y + s * u + c * w])
  return np.array(out)


def _drawn_corners(lines):
  """(B, 4, 2) the corners of the rectangles a Lines node outlines (each edge's start)."""
  return lines.segments[:, 0, :2].reshape(-1, 4, 2)


_PROGRESS = np.linspace(0.0, 12.0, PARAMS.n_steps + 1)  # a tree's p_n [m], by hand
_V = 6.0


@pytest.fixture(scope="module")
def hand_frame():
  raw = _hand_traffic()
  frame = playback.traffic_frame(_trajectory(*raw), _T, _PROGRESS, _V, PARAMS)
  return raw, frame


def test_road_users_drawn_at_the_frame_are_the_trajectory_interpolation(hand_frame):
  (boxes, speed, rate, valid), frame = hand_frame
  nodes = _by_name(scene.traffic_nodes(frame, VEH, "ghosts"))
  assert sorted(n for n in nodes if n.startswith("/traffic/now/")) == [
    "/traffic/now/0",
    "/traffic/now/1",
    "/traffic/now/3",
  ]  # 2 is gone at the frame
  for k in (0, 1, 3):
    expected = _lerp(boxes[:, k], _T)
    if k == 1:  # the short way round through +-pi
      expected[2] = 3.0 + 0.4 * (2 * math.pi - 6.0)
    box = nodes[f"/traffic/now/{k}"]
    np.testing.assert_allclose(box.centre[:2], expected[:2], atol=1e-5)
    assert math.remainder(box.yaw - expected[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-5)
    np.testing.assert_allclose(box.dimensions[:2], expected[3:], atol=1e-6)
    assert box.dimensions[2] > 0 and box.centre[2] == pytest.approx(box.dimensions[2] / 2)


def test_ghosts_are_the_constant_speed_and_yaw_rate_prediction(hand_frame):
  """Each ghost ``tau`` ahead: user 0 moved ``v tau`` along its heading; user 1 along the arc
  of radius ``v / omega``; the standing user 3 has none. v and omega: interpolated at the frame."""
  (boxes, speed, rate, _), frame = hand_frame
  nodes = _by_name(scene.traffic_nodes(frame, VEH, "ghosts"))
  np.testing.assert_allclose(frame.times, [0.5, 1.0, 1.5, 2.0], atol=1e-6)  # T_H = 2 s
  assert PARAMS.horizon == 2.0
  for g, tau in enumerate(frame.times):
    drawn = _drawn_corners(nodes[f"/traffic/predicted/{g}"])
    assert drawn.shape == (2, 4, 2)  # users 0 and 1, in slot order
    x, y, yaw, length, width = _lerp(boxes[:, 0], _T)
    v = _lerp(speed[:, 0], _T)
    np.testing.assert_allclose(
      drawn[0],
      _corners(x + v * tau * math.cos(yaw), y + v * tau * math.sin(yaw), yaw, length, width),
      atol=1e-4,
    )
    x, y, _, length, width = _lerp(boxes[:, 1], _T)
    yaw = 3.0 + 0.4 * (2 * math.pi - 6.0)
    v, w = _lerp(speed[:, 1], _T), _lerp(rate[:, 1], _T)
    x1 = x + v / w * (math.sin(yaw + w * tau) - math.sin(yaw))
    y1 = y + v / w * (math.cos(yaw) - math.cos(yaw + w * tau))
    np.testing.assert_allclose(drawn[1], _corners(x1, y1, yaw + w * tau, length, width), atol=1e-4)
  colours = [nodes[f"/traffic/predicted/{g}"].colour for g in range(4)]
  assert (
    colours[0] == scene.PREDICTED
    and all(  # lighter for later times
      sum(a) < sum(b) for a, b in zip(colours, colours[1:])
    )
  )


def test_true_boxes_ahead_where_the_recording_knows_them(hand_frame):
  """The truth at the ghosts' times: 0.7 + 0.5 and + 1.0 s lie inside the 2 s of samples,
  + 1.5 and + 2.0 s after them (not drawn)."""
  (boxes, *_), frame = hand_frame
  drawn = scene.traffic_nodes(frame, VEH, "ghosts", True)[-1]
  assert drawn.name == "/traffic/truth_ahead" and drawn.colour == scene.TRUTH_AHEAD
  expected = [
    _corners(*_lerp(boxes[:, k], t))  # no turn through +-pi after 1 s
    for t, k in [(1.2, 0), (1.2, 1), (1.7, 0), (1.7, 1)]
  ]
  # Dashed outlines: every dash lies on an edge of the expected rectangles, and dashes start
  # at each corner.
  ends = drawn.segments[:, :, :2].reshape(-1, 2)
  edges = [(c[i], c[(i + 1) % 4]) for c in expected for i in range(4)]
  cross = lambda u, w: u[0] * w[1] - u[1] * w[0]
  on_edge = lambda p, a, b: (
    abs(cross(b - a, p - a)) / np.linalg.norm(b - a) < 1e-4
    and (-1e-4 <= np.dot(p - a, b - a) / np.dot(b - a, b - a) <= 1 + 1e-4)
  )
  assert all(any(on_edge(p, a, b) for a, b in edges) for p in ends)
  starts = drawn.segments[:, 0, :2]
  for corner in np.concatenate(expected):
    assert np.min(np.hypot(*(starts - corner).T)) < 1e-4


def test_swept_rectangles_hold_the_box_over_each_stage_window(hand_frame):
  """User 0 drives along its length without turning, so its stage-n rectangle is exactly the
  box swept over ``[p_n / max(v_max, v), T_H]``: centred at the window's middle, longer by
  ``v (t_hi - t_lo)``. At the first colliding state's stage every valid user's rectangle is
  drawn (the standing user 3: its box)."""
  (boxes, speed, *_), frame = hand_frame
  first = (2, 10)
  nodes = _by_name(scene.traffic_nodes(frame, VEH, "swept", first=first))
  assert not any(n.startswith("/traffic/predicted") for n in nodes)
  stages = [0, 10, 20, 30, 40]  # SWEPT_STAGES = 5 of the N + 1 = 41
  assert scene.SWEPT_STAGES == 5 and PARAMS.n_steps == 40
  drawn = _drawn_corners(nodes["/traffic/swept"]).reshape(len(stages), 2, 4, 2)
  x, y, yaw, length, width = _lerp(boxes[:, 0], _T)
  v = _lerp(speed[:, 0], _T)
  t_hi = PARAMS.horizon
  for i, n in enumerate(stages):
    t_lo = min(_PROGRESS[n] / max(PARAMS.v_max, _V), t_hi)
    mid, grow = 0.5 * (t_lo + t_hi), v * (t_hi - t_lo)
    expected = _corners(
      x + v * mid * math.cos(yaw), y + v * mid * math.sin(yaw), yaw, length + grow, width
    )
    np.testing.assert_allclose(drawn[i, 0], expected, atol=1e-4)
  at_first = _drawn_corners(nodes["/traffic/swept_at_first_collision"])
  assert at_first.shape == (3, 4, 2) and nodes["/traffic/swept_at_first_collision"].colour == (
    scene.FIRST_COLLISION
  )
  np.testing.assert_allclose(at_first[0], drawn[1, 0], atol=1e-6)  # stage 10
  np.testing.assert_allclose(at_first[2], _corners(15, -6, -0.2, 1.0, 0.6), atol=1e-5)


def test_prediction_views_toggle_what_is_drawn(hand_frame):
  _, frame = hand_frame
  names = lambda view, ahead=False: {
    n.name.rsplit("/", 1)[0] if "/now/" in n.name or "/predicted/" in n.name else n.name
    for n in scene.traffic_nodes(frame, VEH, view, ahead, first=(0, 3))
  }
  now, ghosts = "/traffic/now", "/traffic/predicted"
  swept = {"/traffic/swept", "/traffic/swept_at_first_collision"}
  assert names("none") == {now}
  assert names("ghosts") == {now, ghosts}
  assert names("swept") == {now} | swept
  assert names("both", True) == {now, ghosts, "/traffic/truth_ahead"} | swept
  with pytest.raises(ValueError, match="view must be one of"):
    scene.traffic_nodes(frame, VEH, "everything")


def test_told_standing_boxes_have_no_prediction(hand_frame):
  """``prediction = "static"`` (the paper's filter among moving traffic): the told boxes stand,
  so nothing moves ahead of them and they are checked as they are."""
  raw, _ = hand_frame
  frame = playback.traffic_frame(_trajectory(*raw), _T, _PROGRESS, _V, PARAMS, "static")
  assert not frame.moving.any() and frame.swept.shape == (4, 5)
  np.testing.assert_allclose(frame.swept, frame.boxes)
  assert {n.name for n in scene.traffic_nodes(frame, VEH, "both", True)} == {
    "/traffic/now/0",
    "/traffic/now/1",
    "/traffic/now/3",
  }


def test_the_oracle_s_ghosts_are_the_truth_then(hand_frame):
  """``prediction = "oracle"`` (explicit poses from the trajectory's samples): the ghosts are
  the road users' true boxes at the ghosts' times (``Trajectory.at``), where they exist (before,
  the ghosts called the constant-motion prediction on explicit poses and failed)."""
  raw, _ = hand_frame
  world = _trajectory(*raw)
  frame = playback.traffic_frame(world, _T, _PROGRESS, _V, PARAMS, "oracle")
  truth = world.at(_T + np.asarray(frame.times))
  ok = np.asarray(truth.valid) & np.asarray(frame.valid)[None]
  assert ok.sum() >= 4
  got, want = frame.predicted[ok], np.asarray(truth.boxes)[ok]
  np.testing.assert_allclose(got[:, [0, 1, 3, 4]], want[:, [0, 1, 3, 4]], atol=1e-5)
  # the yaw as an angle (the poses' yaw is unwrapped across +-pi, road user 1 crosses it)
  turn = np.remainder(got[:, 2] - want[:, 2] + np.pi, 2 * np.pi) - np.pi
  np.testing.assert_allclose(turn, 0.0, atol=1e-5)


def test_box_outline_and_lanes_by_hand():
  corners = _drawn_corners(
    scene.Lines("x", scene.box_outline_segments([[1.0, 2.0, math.pi / 2, 4.0, 2.0]]), (0, 0, 0), 1)
  )
  np.testing.assert_allclose(corners[0], [[0, 4], [0, 0], [2, 0], [2, 4]], atol=1e-12)
  lanes = [np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]]), np.array([[5.0, 5.0], [6.0, 5.0]])]
  (node,) = scene.lane_nodes(lanes, VEH)
  assert node.name == "/lanes" and node.segments.shape == (3, 2, 3)
  np.testing.assert_allclose(node.segments[:, :, :2], [[[0, 0], [1, 0]], [[1, 0], [2, 1]],
                                                        [[5, 5], [6, 5]]])  # fmt: skip
  assert scene.lane_nodes([], VEH) == ()
