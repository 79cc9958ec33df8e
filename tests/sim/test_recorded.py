"""Recorded traffic (jax_acc.sim.recorded): CommonRoad scenarios read with commonroad-io against
the same files read independently, element by element, with xml.etree."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from jax_acc.sim import recorded

DATA = Path(__file__).resolve().parents[2] / "data" / "commonroad"


def _exact(node, tag):
  return float(node.find(tag).find("exact").text)


def _xml_obstacles(path):
  """{id: (length, width, static, {time step: (x, y, orientation, velocity)})} from the XML
  (both formats: 2018's ``<obstacle><role>`` and 2020's ``<dynamicObstacle>`` /
  ``<staticObstacle>``), and the planning problem's initial (x, y, orientation, velocity)."""
  root = ET.parse(path).getroot()
  out = {}
  for node in root:
    if node.tag not in ("obstacle", "dynamicObstacle", "staticObstacle"):
      continue
    role = node.find("role")
    static = node.tag == "staticObstacle" or (role is not None and role.text == "static")
    rect = node.find("shape").find("rectangle")
    states = {}
    for state in [node.find("initialState"), *node.iter("state")]:
      point = state.find("position").find("point")
      velocity = state.find("velocity")
      states[int(_exact(state, "time"))] = (
        float(point.find("x").text),
        float(point.find("y").text),
        _exact(state, "orientation"),
        0.0 if velocity is None else float(velocity.find("exact").text),
      )
    out[int(node.get("id"))] = (
      float(rect.find("length").text),
      float(rect.find("width").text),
      static,
      states,
    )
  start = root.find("planningProblem").find("initialState")
  point = start.find("position").find("point")
  initial = (float(point.find("x").text), float(point.find("y").text))
  initial += (_exact(start, "orientation"), _exact(start, "velocity"))
  return out, initial


@pytest.mark.parametrize("name", ["USA_US101-3_3_T-1", "ZAM_Tutorial-1_2_T-1"])
def test_recorded_boxes_speeds_and_validity_are_the_files(name):
  """Every obstacle of a recorded highway scene (NGSIM US-101: 12 cars, 31 steps) and of the
  tutorial scene (2 cars, 1 parked car): its box at every recorded step is the file's position,
  orientation, length and width, its speed the file's velocity (float32), valid exactly over its
  recorded steps; the yaw rate is the backward difference of the orientation; the ego's start
  is the planning problem's."""
  path = DATA / f"{name}.xml"
  rec = recorded.read_scenario(path, capacity=16)
  xml, initial = _xml_obstacles(path)
  boxes, speed = np.asarray(rec.traffic.boxes), np.asarray(rec.traffic.speed)
  valid, rate = np.asarray(rec.traffic.valid), np.asarray(rec.traffic.yaw_rate)
  dt = float(rec.traffic.dt)
  assert sorted(xml) == sorted(int(i) for i in rec.obstacle_ids if i >= 0)
  assert (rec.obstacle_ids[len(xml) :] == -1).all() and not valid[:, len(xml) :].any()
  steps = max(max(states) for *_, states in xml.values()) + 1
  assert boxes.shape == (steps, 16, 5) and float(rec.traffic.end_time) == pytest.approx(
    (steps - 1) * dt
  )
  for slot, oid in enumerate(rec.obstacle_ids[: len(xml)]):
    length, width, static, states = xml[int(oid)]
    times = range(steps) if static else range(min(states), max(states) + 1)
    np.testing.assert_array_equal(np.nonzero(valid[:, slot])[0], list(times))
    for t in times:
      x, y, yaw, v = states[t] if not static else states[min(states)]
      np.testing.assert_allclose(boxes[t, slot], [x, y, yaw, length, width], rtol=1e-6, atol=1e-4)
      assert speed[t, slot] == pytest.approx(0.0 if static else v, abs=1e-5)
    if not static:
      yaws = [states[t][2] for t in times]
      diff = [math.remainder(b - a, 2 * math.pi) / dt for a, b in zip(yaws, yaws[1:])]
      np.testing.assert_allclose(rate[list(times), slot], [diff[0], *diff], atol=2e-3)
  start = rec.initial
  assert [start.x, start.y, start.theta, start.v] == pytest.approx(list(initial), abs=1e-6)


def _along(lane, point):
  """(distance from ``point`` to the polyline ``lane`` (L, 2), arc length of its foot)."""
  a, b = lane[:-1], lane[1:]
  d = b - a
  u = np.clip(np.sum((point - a) * d, -1) / np.sum(d * d, -1), 0.0, 1.0)
  dist = np.hypot(*(a + u[:, None] * d - point).T)
  i = int(np.argmin(dist))
  arc = np.concatenate([[0.0], np.cumsum(np.hypot(*d.T))])
  return dist[i], arc[i] + u[i] * np.hypot(*d[i])


def test_lane_centre_line_passes_the_ego_and_runs_on():
  """The ego's lane, through its successors: it passes within 2 m of the ego's start (half a
  lane), without repeated vertices, and runs on at least 20 m beyond it."""
  for path in sorted(DATA.glob("*.xml")):
    rec = recorded.read_scenario(path)
    dist, foot = _along(rec.lane, np.array([rec.initial.x, rec.initial.y]))
    length = np.hypot(*np.diff(rec.lane, axis=0).T)
    assert dist < 2.0 and length.min() > 0.0, (path.name, dist)
    assert length.sum() - foot > 20.0, (path.name, length.sum(), foot)


def test_reading_errors_are_one_line():
  with pytest.raises(FileNotFoundError, match="does not exist"):
    recorded.read_scenario(DATA / "nowhere.xml")
  with pytest.raises(ValueError, match="12 obstacles do not fit capacity=4"):
    recorded.read_scenario(DATA / "USA_US101-3_3_T-1.xml", capacity=4)


def test_lane_run_caps_speeds_and_ends_with_the_recording():
  """The ZAM tutorial starts at 22 m/s (above v_max = 10): the desired and the start speed are
  capped; the run's duration is the recording's last sample time (from the XML's final time
  step times its dt) down to whole 50 ms periods; the operator follows the lane read."""
  path = DATA / "ZAM_Tutorial-1_2_T-1.xml"
  rec = recorded.read_scenario(path)
  root = ET.parse(path).getroot()
  dt = float(root.get("timeStepSize"))
  obstacles, (_, _, _, v0) = _xml_obstacles(path)
  last = max(max(states) for *_, states in obstacles.values())
  run = recorded.lane_run(rec, v_max=10.0, rate_limit=0.5)
  assert v0 > 10.0 and run.v_des == 10.0 and float(run.initial.v) == 10.0
  assert abs(float(run.initial.x) - rec.initial.x) < 1e-4
  end = last * dt
  assert end - 0.05 < run.duration <= end + 1e-9, (run.duration, end)
  assert abs(run.duration / 0.05 - round(run.duration / 0.05)) < 1e-9
  np.testing.assert_allclose(np.asarray(run.operator_model.lane), rec.lane, atol=1e-4)
  slow = recorded.lane_run(rec, v_max=10.0, rate_limit=0.5, v_des=4.0)
  assert slow.v_des == 4.0 and float(slow.initial.v) == 4.0


def _xml_centre_lines(path):
  """{lanelet id: (L, 2) midpoints of the left and right bounds' points} from the XML."""
  bound = lambda node: np.array(
    [[float(p.find("x").text), float(p.find("y").text)] for p in node.findall("point")]
  )
  return {
    int(node.get("id")): 0.5 * (bound(node.find("leftBound")) + bound(node.find("rightBound")))
    for node in ET.parse(path).getroot().findall("lanelet")
  }


@pytest.mark.parametrize("name", ["USA_US101-3_3_T-1", "ARG_Carcarana-4_5_T-1"])
def test_lanelet_centre_lines_are_the_bounds_midpoints(name):
  """Every lanelet of the network (US-101: 12 long lanelets; Carcarana: 368 urban ones), by
  increasing id, its centre line the midpoints of its bounds' points read with xml.etree."""
  path = DATA / f"{name}.xml"
  xml = _xml_centre_lines(path)
  lines = recorded.read_scenario(path).lanelets
  assert len(lines) == len(xml) > 10
  for line, lanelet in zip(lines, sorted(xml)):
    np.testing.assert_allclose(line, xml[lanelet], atol=1e-9)


def test_a_file_that_is_no_commonroad_scenario_is_one_line(tmp_path):
  for name, text in (("empty.xml", ""), ("other.xml", "<root><a/></root>"), ("text.xml", "hi")):
    (tmp_path / name).write_text(text)
    with pytest.raises(ValueError, match=f"^{name} is not a CommonRoad scenario file \\(") as err:
      recorded.read_scenario(tmp_path / name)
    assert "\n" not in str(err.value)


def test_stacked_recordings_read_as_each_recording_until_its_end():
  """Two recordings of other sample times, lengths and obstacle counts (NGSIM US-101, 0.1 s,
  31 steps; the A9, 0.2 s, 30 steps), stacked: each one's Trajectory at 10 ms instants from 0
  to its end (the last sample included) is the unpadded one's (to float32 rounding); a sample after
  its end is no truth (invalid). Each stacked lane holds the read centre line's vertices (in
  its kept stretch), none more than 1 m apart, and runs on along its last segment."""
  import jax

  names = ["USA_US101-3_3_T-1", "DEU_A9-3_1_T-1"]
  scenes = [recorded.read_scenario(DATA / f"{n}.xml", capacity=12) for n in names]
  stack = recorded.stack_recordings(scenes, behind=20.0, ahead=150.0)
  for r, scene in enumerate(scenes):
    end = float(scene.traffic.end_time)
    t = np.append(np.arange(0.0, end, 0.01), [end, end + 0.25])
    one = jax.tree_util.tree_map(lambda x: x[r], stack.traffic)
    at = jax.jit(lambda tr, t: tr.at(t))
    mine, theirs = at(one, t), at(scene.traffic, t)
    np.testing.assert_array_equal(np.asarray(mine.valid[:-1]), np.asarray(theirs.valid[:-1]))
    assert np.asarray(theirs.valid[-2]).any() and not np.asarray(mine.valid[-1]).any()
    valid = np.asarray(theirs.valid[:-1])
    # Equal to float32 rounding (measured: 1.2e-7 rad on 8 yaws; the two shapes' programs
    # round the interpolation differently).
    np.testing.assert_allclose(
      np.asarray(mine.boxes[:-1])[valid], np.asarray(theirs.boxes[:-1])[valid], rtol=1e-6, atol=1e-6
    )
    assert float(stack.end_time[r]) == np.float32(end)
    lane, arc = np.asarray(stack.lane[r]), np.asarray(stack.lane_arc[r])
    assert np.diff(arc).max() <= 1.0 + 1e-4 and np.diff(arc).min() > 0
    _, foot = _along(scene.lane, np.array([scene.initial.x, scene.initial.y]))
    read_arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(scene.lane, axis=0).T))])
    kept = scene.lane[(read_arc > foot - 20.0 + 1.0) & (read_arc < foot + 150.0 - 1.0)]
    gaps = np.hypot(*(kept[:, None, :] - lane[None]).transpose(2, 0, 1)).min(axis=1)
    assert gaps.max() < 1e-3, gaps.max()
    tail = np.diff(lane[-4:], axis=0)
    cross = tail[:-1, 0] * tail[1:, 1] - tail[:-1, 1] * tail[1:, 0]  # straight: no turn
    np.testing.assert_allclose(cross, 0.0, atol=1e-3)
    np.testing.assert_allclose(
      float(stack.start_arc[r]),
      _along(lane, np.array([scene.initial.x, scene.initial.y]))[1],
      atol=1e-3,
    )


def test_lane_start_moves_the_start_along_the_lane():
  """Hand geometry on an L-shaped lane, (0, 0) -> (10, 0) -> (10, 10): a start at (2, 0.5),
  heading 0.1, moved 13 m lies at arc length 15, the point (10, 5) of the second leg, kept
  0.5 m left of it and 0.1 rad off its heading: (9.5, 5), heading pi/2 + 0.1. Moved 0 it is
  the start; moved 3 m along the first leg, (5, 0.5). The host and the traced speed and length
  rules agree."""
  import jax
  import jax.numpy as jnp

  from jax_acc.core.datatypes import State

  lane = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
  arc = jnp.array([0.0, 10.0, 20.0])
  start = State(x=2.0, y=0.5, theta=0.1, delta=0.0, v=3.0, a=0.0)
  move = jax.jit(lambda off: recorded.lane_start(start, lane, arc, 2.0, off))
  for off, want in (
    (13.0, (9.5, 5.0, math.pi / 2 + 0.1)),
    (0.0, (2.0, 0.5, 0.1)),
    (3.0, (5.0, 0.5, 0.1)),
  ):
    got = move(off)
    np.testing.assert_allclose([float(got.x), float(got.y), float(got.theta)], want, atol=1e-5)
    assert float(got.v) == 3.0
  traced = jax.jit(
    lambda e, s, v0, vd: (recorded.run_length(e, s), *recorded.start_speeds(v0, vd, 10.0))
  )
  for e, s, v0, vd in ((3.1, 0.0, 9.65, 12.0), (6.0, 1.37, 22.0, 4.0), (4.0, 0.5, 0.01, 7.0)):
    host = (recorded.run_length(e, s), *recorded.start_speeds(v0, vd, 10.0))
    np.testing.assert_allclose([float(v) for v in traced(e, s, v0, vd)], host, rtol=1e-6)
    assert host[0] == math.floor((e - s) / 0.05 + 1e-6) * 0.05 and host[1:] == (
      min(vd, 10.0),
      min(v0, vd, 10.0),
    )
