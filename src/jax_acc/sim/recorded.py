"""Recorded traffic: CommonRoad scenarios as the simulator's truth.

``read_scenario`` reads a CommonRoad XML file with ``commonroad-io`` (the library of the field)
and gives what the closed loop needs: every obstacle's recorded boxes as a
``jax_acc.sim.traffic.Trajectory`` at the file's own sample time (dynamic obstacles follow their
recording; static ones stand), the ego's initial state from the planning problem, and the
centre line of the ego's lane followed through its successors (what a simulated operator
tracks), and every lanelet's centre line (what a viewer draws of the road). A file that is no
CommonRoad scenario is a one-line ``ValueError``. Nothing is extrapolated: the Trajectory ends with the recording (its ``end_time``), a
road user is valid only between its first and last recorded step, and a closed loop on it is to
end there.

What is recorded and what is derived (host side, numpy):

* a box: the obstacle's rectangle (length along its orientation, width) centred on the
  recorded position, turned by the recorded orientation (an uncertain position, a shape in the
  file, by its centre; an uncertain value, an interval, by its middle);
* speed: the recorded velocity (CommonRoad's speed along the orientation);
* yaw rate: the backward difference of the recorded orientation over one sample (what an
  observer has seen by then; the first sample of each obstacle takes the second's), the
  difference wrapped to (-pi, pi]. (The recorded trajectories carry no yaw rate.)

Vendored scenarios, their licence and sizes: ``data/commonroad/README.md`` of the repository.

For families of runs on recordings (``jax_acc.studies.families``, the ``[recorded]`` section):
``stack_recordings`` pads several recordings to one shape and stacks them (a pytree a vmapped
scenario generator indexes), ``lane_pose`` and ``lane_start`` place the ego along the ego lane's
centre line, ``start_speeds`` and ``run_length`` are the rules ``lane_run`` applies (the desired
and the start speed capped, the run ended with the recording), written once for host floats and
traced arrays alike.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core.datatypes import State
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.sim import operator
from jax_acc.sim.loop import CONTROLLER_DT
from jax_acc.sim.traffic import Trajectory

__all__ = [
  "RecordedScenario",
  "RecordedRun",
  "RecordingStack",
  "DATA",
  "read_scenario",
  "lane_centre_line",
  "lanelet_centre_lines",
  "lane_run",
  "stack_recordings",
  "lane_pose",
  "lane_start",
  "start_speeds",
  "run_length",
]

#: The vendored CommonRoad scenarios of a source checkout (``data/commonroad/``).
DATA = Path(__file__).resolve().parents[3] / "data" / "commonroad"


@dataclasses.dataclass(frozen=True)
class RecordedScenario:
  """A CommonRoad scenario read for the closed loop.

  Attributes:
    name: the scenario's id (e.g. ``"USA_US101-3_3_T-1"``).
    traffic: every obstacle's truth, (T, K) at the file's sample time from t = 0 (K: the
      obstacles, padded to the capacity asked for).
    obstacle_ids: (K,) int, the CommonRoad id of each slot (-1: padding).
    initial: the ego's initial state (position, heading, speed; steering and acceleration 0).
    lane: (L, 2) the centre line of the ego's lane from its start through its successors [m].
    source: the file read.
    lanelets: the centre line (L_i, 2) of every lanelet of the road network, by increasing
      lanelet id [m] (what a viewer draws of the road).
  """

  name: str
  traffic: Trajectory
  obstacle_ids: np.ndarray
  initial: State
  lane: np.ndarray
  source: Path
  lanelets: tuple[np.ndarray, ...] = ()


def _wrap(angle):
  return np.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def _point(position):
  """A recorded position: a point, or an uncertain one (a shape): its centre."""
  centre = getattr(position, "center", position)
  if hasattr(centre, "x") and hasattr(centre, "y"):  # a shapely point
    return np.array([float(centre.x), float(centre.y)])
  return np.asarray(centre, float)


def _value(value):
  """A recorded scalar, or an uncertain one (an interval): its middle."""
  if hasattr(value, "start") and hasattr(value, "end"):
    return 0.5 * (float(value.start) + float(value.end))
  return float(value)


def _open(path):
  try:
    from commonroad.common.file_reader import CommonRoadFileReader
  except ImportError as err:  # a dependency of the package; a clear line if it is missing
    raise ImportError(
      f"reading CommonRoad scenarios needs the commonroad-io package ({err})"
    ) from None
  try:
    return CommonRoadFileReader(os.fspath(path)).open()
  except Exception as err:  # the reader's own errors: XML syntax, an unknown format version, ...
    text = " ".join(str(err).split()) or type(err).__name__
    raise ValueError(f"{Path(path).name} is not a CommonRoad scenario file ({text})") from err


def _states(obstacle):
  """The obstacle's recorded states by time step (the initial state and its trajectory)."""
  states = {obstacle.initial_state.time_step: obstacle.initial_state}
  prediction = getattr(obstacle, "prediction", None)
  trajectory = getattr(prediction, "trajectory", None)
  if trajectory is not None:
    states.update({s.time_step: s for s in trajectory.state_list})
  return states


def lane_centre_line(network, position: Sequence[float], max_lanelets: int = 50) -> np.ndarray:
  """(L, 2) centre line of the lanelet holding ``position`` and its successors (the first
  successor at each step), joined without repeated vertices.

  Raises:
    ValueError: no lanelet holds ``position``.
  """
  found = network.find_lanelet_by_position([np.asarray(position, float)])[0]
  if not found:
    raise ValueError(f"no lanelet holds the ego's initial position {list(position)}")
  lanelet, points, seen = network.find_lanelet_by_id(found[0]), [], set()
  while lanelet is not None and lanelet.lanelet_id not in seen and len(seen) < max_lanelets:
    seen.add(lanelet.lanelet_id)
    vertices = np.asarray(lanelet.center_vertices, float)
    if points and np.allclose(points[-1][-1], vertices[0]):
      vertices = vertices[1:]
    points.append(vertices)
    following = lanelet.successor
    lanelet = network.find_lanelet_by_id(following[0]) if following else None
  return np.concatenate(points)


def lanelet_centre_lines(network) -> tuple[np.ndarray, ...]:
  """The centre line (L_i, 2) of every lanelet of a CommonRoad lanelet network, by increasing
  lanelet id [m]: commonroad-io's ``center_vertices``, the midpoints of the left and right
  bounds' vertices."""
  lanelets = sorted(network.lanelets, key=lambda lanelet: lanelet.lanelet_id)
  return tuple(np.asarray(lanelet.center_vertices, float) for lanelet in lanelets)


def read_scenario(
  path: str | os.PathLike, capacity: int | None = None, dtype=jnp.float32
) -> RecordedScenario:
  """Reads a CommonRoad scenario file (module docstring).

  Args:
    path: the XML file.
    capacity: obstacle slots of the Trajectory (default: the scenario's obstacle count, at
      least 1).
    dtype: float dtype of the Trajectory.

  Raises:
    FileNotFoundError: no such file.
    ValueError: not a CommonRoad scenario file, no planning problem, more obstacles than ``capacity``, an obstacle that is
      not a rectangle or whose shape is shifted from its reference point.
  """
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"CommonRoad scenario {str(path)!r} does not exist")
  scenario, problems = _open(path)
  if not problems.planning_problem_dict:
    raise ValueError(f"{path.name}: no planning problem (the ego's initial state)")
  problem = next(iter(problems.planning_problem_dict.values()))
  obstacles = list(scenario.dynamic_obstacles) + list(scenario.static_obstacles)
  n_dynamic = len(scenario.dynamic_obstacles)
  k = max(len(obstacles), 1) if capacity is None else capacity
  if len(obstacles) > k:
    raise ValueError(f"{path.name}: {len(obstacles)} obstacles do not fit capacity={k}")
  recorded = [_states(o) for o in obstacles]
  last = max([max(r) for r in recorded] + [0])
  steps = last + 1
  boxes = np.tile(np.array([0.0, 0.0, 0.0, 1.0, 1.0]), (steps, k, 1))
  speed, rate = np.zeros((steps, k)), np.zeros((steps, k))
  valid = np.zeros((steps, k), bool)
  ids = np.full(k, -1)
  for slot, (obstacle, states) in enumerate(zip(obstacles, recorded)):
    shape = obstacle.obstacle_shape
    if not (hasattr(shape, "length") and hasattr(shape, "width")):
      raise ValueError(f"{path.name}: obstacle {obstacle.obstacle_id} is not a rectangle")
    if getattr(shape, "origin_x_shift", 0.0):
      raise ValueError(f"{path.name}: obstacle {obstacle.obstacle_id} has a shifted shape")
    ids[slot] = obstacle.obstacle_id
    static = slot >= n_dynamic
    times = sorted(states)
    span = range(0, steps) if static else range(times[0], times[-1] + 1)
    if not static and len(times) != len(span):
      raise ValueError(f"{path.name}: obstacle {obstacle.obstacle_id} skips time steps")
    for step in span:
      s = states[times[0]] if static else states[step]
      boxes[step, slot] = [*_point(s.position), _value(s.orientation), shape.length, shape.width]
      speed[step, slot] = 0.0 if static else _value(getattr(s, "velocity", 0.0) or 0.0)
      valid[step, slot] = True
      if not static and step > span[0]:
        rate[step, slot] = _wrap(boxes[step, slot, 2] - boxes[step - 1, slot, 2]) / scenario.dt
    if not static and len(span) > 1:
      rate[span[0], slot] = rate[span[0] + 1, slot]
  start = problem.initial_state
  initial = State(
    x=float(start.position[0]),
    y=float(start.position[1]),
    theta=float(start.orientation),
    delta=0.0,
    v=float(getattr(start, "velocity", 0.0) or 0.0),
    a=0.0,
  )
  traffic = Trajectory(
    boxes=jnp.asarray(boxes, dtype),
    speed=jnp.asarray(speed, dtype),
    yaw_rate=jnp.asarray(rate, dtype),
    valid=jnp.asarray(valid),
    t0=jnp.asarray(0.0, dtype),
    dt=jnp.asarray(scenario.dt, dtype),
  )
  lane = lane_centre_line(scenario.lanelet_network, start.position)
  return RecordedScenario(
    name=str(scenario.scenario_id),
    traffic=traffic,
    obstacle_ids=ids,
    initial=initial,
    lane=lane,
    source=path,
    lanelets=lanelet_centre_lines(scenario.lanelet_network),
  )


class RecordedRun(NamedTuple):
  """What ``jax_acc.sim.loop.simulate`` takes for the ego's closed loop on a recording.

  Attributes:
    initial: the ego's start (the planning problem's state, float32, speed at most ``v_des``).
    world: the recording (``RecordedScenario.traffic``).
    operator_model: the operator following the ego lane's centre line (kind ``LANE``).
    v_des: the operator's desired speed [m/s].
    duration: the run's length [s]: the recording's end, down to whole 50 ms controller
      periods, so that the run never outlasts the truth.
  """

  initial: State
  world: Trajectory
  operator_model: operator.Operator
  v_des: float
  duration: float


def lane_run(
  recording: RecordedScenario, v_max: float, rate_limit: float, v_des: float | None = None
) -> RecordedRun:
  """The closed loop on a recording as ``benchmarks/recorded_figure.py`` and the viewer run it.

  The ego starts at the planning problem's state, the operator (kind ``LANE``) follows the ego
  lane's centre line at ``v_des`` (default: the recorded start speed), and both the desired and
  the start speed are capped at ``v_max`` (``ACCParams.v_max``): a start above the filter's
  speed limit is outside what the filter is made for (the ZAM tutorial starts at 22 m/s).

  Args:
    recording: from ``read_scenario``.
    v_max: the filter's speed limit [m/s].
    rate_limit: the operator's steering-rate clamp [rad/s] (``SimParams.operator_steer_rate``).
    v_des: the operator's desired speed [m/s] (default: the recorded start speed).
  """
  v0 = float(recording.initial.v)
  v_des, v_start = (
    float(v) for v in start_speeds(v0, v0 if v_des is None else float(v_des), v_max)
  )
  start = recording.initial.replace(v=v_start)
  op = operator.Operator(
    kind=jnp.int32(operator.LANE),
    v_des=v_des,
    rate_limit=rate_limit,
    lane=jnp.asarray(recording.lane, jnp.float32),
  )
  duration = float(run_length(float(recording.traffic.end_time)))
  return RecordedRun(
    initial=jax.tree_util.tree_map(jnp.float32, start),
    world=recording.traffic,
    operator_model=op,
    v_des=v_des,
    duration=duration,
  )


def _xp(*values):
  """numpy for host numbers (float64, as ``lane_run`` computes), jax.numpy for arrays and
  tracers (a vmapped family's draws): one rule for both."""
  return jnp if any(isinstance(v, jax.Array) for v in values) else np


def start_speeds(v_start, v_des, v_max):
  """(desired speed, start speed) [m/s] of a run on a recording: the desired speed capped at the
  filter's limit ``v_max`` (``ACCParams.v_max``) and the start speed (the recording's) capped at
  the desired speed. A start above the filter's limit is outside what it is made for: the ZAM
  tutorial starts at 22 m/s and, braking to 10 m/s, is rear-ended by its recorded follower."""
  xp = _xp(v_start, v_des, v_max)
  v_des = xp.minimum(v_des, v_max)
  return v_des, xp.minimum(v_start, v_des)


def run_length(end_time, start_time=0.0):
  """[s] How long a run on a recording lasts when it starts ``start_time`` [s] into it: to the
  recording's last sample ``end_time`` [s], down to whole controller periods (50 ms), so that the
  run never outlasts the truth."""
  xp = _xp(end_time, start_time)
  return xp.floor((end_time - start_time) / CONTROLLER_DT + 1e-6) * CONTROLLER_DT


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class RecordingStack:
  """R recordings padded to one shape and stacked: what a vmapped family indexes.

  Attributes:
    traffic: the recordings' truth, boxes (R, T, K, 5), speed, yaw_rate, valid (R, T, K),
      ``t0`` (R,) (0) and ``dt`` (R,) (each file's sample time). A recording shorter than T is
      padded with one copy of its last sample (valid as it was, so that ``Trajectory.at`` at
      the recording's end reads that sample as the unpadded recording does), then with invalid
      samples; slots beyond its obstacles are invalid. Between its first and last sample every
      recording reads exactly as ``read_scenario`` gives it.
    end_time: (R,) each recording's last sample time [s].
    initial: (R,) the planning problems' start states.
    lane: (R, W, 2) the ego lane's centre line: vertices inserted so that none are more than
      ``spacing`` apart (the same polyline), cut to the stretch from ``behind`` metres before
      the start's foot point to ``ahead`` metres after it (where the lane is that long), then
      extended along its last segment to W vertices (as ``operator.lane_point`` runs on).
    lane_arc: (R, W) arc length of each vertex along ``lane`` [m].
    lane_normal: (R, W, 2) unit left normal at each vertex (the mean of its segments').
    start_arc: (R,) arc length of the point of ``lane`` nearest the planning problem's start.
    n_dynamic: (R,) int32 obstacles of each recording that move, enter or leave.
    n_static: (R,) int32 the others (standing over the whole recording).
  """

  traffic: Trajectory
  end_time: jax.Array
  initial: State
  lane: jax.Array
  lane_arc: jax.Array
  lane_normal: jax.Array
  start_arc: jax.Array
  n_dynamic: jax.Array
  n_static: jax.Array


def _densify(points: np.ndarray, spacing: float) -> np.ndarray:
  out = [points[:1]]
  for a, b in zip(points[:-1], points[1:]):
    n = max(int(math.ceil(np.hypot(*(b - a)) / spacing - 1e-9)), 1)
    out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
  return np.concatenate(out)


def _foot(lane: np.ndarray, point: np.ndarray) -> float:
  """Arc length of the point of the polyline ``lane`` nearest ``point``."""
  a, d = lane[:-1], np.diff(lane, axis=0)
  u = np.clip(np.sum((point - a) * d, -1) / np.sum(d * d, -1), 0.0, 1.0)
  i = int(np.argmin(np.hypot(*(a + u[:, None] * d - point).T)))
  arc = np.concatenate([[0.0], np.cumsum(np.hypot(*d.T))])
  return float(arc[i] + u[i] * np.hypot(*d[i]))


def stack_recordings(
  recordings: Sequence[RecordedScenario],
  spacing: float = 1.0,
  behind: float = 20.0,
  ahead: float = 300.0,
  dtype=jnp.float32,
) -> RecordingStack:
  """Recordings (from ``read_scenario`` with one ``capacity``) as a ``RecordingStack``; host side.

  Raises:
    ValueError: no recordings, or recordings of different capacities.
  """
  if not recordings:
    raise ValueError("no recordings to stack")
  capacity = {r.traffic.capacity for r in recordings}
  if len(capacity) != 1:
    raise ValueError(f"recordings of different capacities {sorted(capacity)}: read them alike")
  steps = max(r.traffic.boxes.shape[0] for r in recordings) + 1
  fields = dict(boxes=[], speed=[], yaw_rate=[], valid=[])
  lanes, starts, n_dynamic, n_static = [], [], [], []
  for r in recordings:
    tr = jax.tree_util.tree_map(np.asarray, r.traffic)
    n = tr.boxes.shape[0]
    for name in fields:
      x = getattr(tr, name)
      pad = np.repeat(x[-1:], steps - n, axis=0)
      if name == "valid":
        pad[1:] = False
      fields[name].append(np.concatenate([x, pad]))
    lane = _densify(np.asarray(r.lane, float), spacing)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(lane, axis=0).T))])
    foot = _foot(lane, np.array([r.initial.x, r.initial.y]))
    keep = np.nonzero((arc >= foot - behind) & (arc <= foot + ahead))[0]
    first, last = max(keep[0] - 1, 0), min(keep[-1] + 1, len(lane) - 1)
    lanes.append(lane[first : last + 1])
    starts.append(foot - arc[first])
    dynamic = np.any(tr.valid & (tr.speed != 0), axis=0) | ~np.all(tr.valid, axis=0)
    n_dynamic.append(int(np.sum(dynamic & (r.obstacle_ids >= 0))))
    n_static.append(int(np.sum(r.obstacle_ids >= 0)) - n_dynamic[-1])
  width = max(len(lane) for lane in lanes)
  padded = []
  for lane in lanes:
    step = lane[-1] - lane[-2]
    step = step / np.hypot(*step) * spacing
    padded.append(
      np.concatenate([lane, lane[-1] + step * np.arange(1, width - len(lane) + 1)[:, None]])
    )
  lane = np.stack(padded)
  seg = np.diff(lane, axis=1)
  arc = np.concatenate(
    [np.zeros((len(lane), 1)), np.cumsum(np.hypot(seg[..., 0], seg[..., 1]), 1)], 1
  )
  unit = seg / np.hypot(seg[..., 0], seg[..., 1])[..., None]
  left = np.stack([-unit[..., 1], unit[..., 0]], -1)
  mean = np.concatenate([left[:, :1], left[:, :-1] + left[:, 1:], left[:, -1:]], 1)
  normal = mean / np.hypot(mean[..., 0], mean[..., 1])[..., None]
  f = lambda x: jnp.asarray(np.asarray(x), dtype)
  traffic = Trajectory(
    boxes=f(np.stack(fields["boxes"])),
    speed=f(np.stack(fields["speed"])),
    yaw_rate=f(np.stack(fields["yaw_rate"])),
    valid=jnp.asarray(np.stack(fields["valid"])),
    t0=f([float(r.traffic.t0) for r in recordings]),
    dt=f([float(r.traffic.dt) for r in recordings]),
  )
  initial = State(
    **{
      name: f([float(getattr(r.initial, name)) for r in recordings])
      for name in ("x", "y", "theta", "delta", "v", "a")
    }
  )
  return RecordingStack(
    traffic=traffic,
    end_time=f([float(r.traffic.end_time) for r in recordings]),
    initial=initial,
    lane=f(lane),
    lane_arc=f(arc),
    lane_normal=f(normal),
    start_arc=f(starts),
    n_dynamic=jnp.asarray(n_dynamic, jnp.int32),
    n_static=jnp.asarray(n_static, jnp.int32),
  )


def lane_pose(lane, lane_arc, s):
  """(x, y, heading) [m, m, rad] of the point at arc length ``s`` [m] along the polyline
  ``lane`` (W, 2) whose vertices lie at arc lengths ``lane_arc`` (W,) (clamped to its ends);
  the heading is that of the segment holding it. Traceable."""
  s = jnp.clip(s, lane_arc[0], lane_arc[-1])
  x, y = jnp.interp(s, lane_arc, lane[:, 0]), jnp.interp(s, lane_arc, lane[:, 1])
  j = jnp.clip(jnp.searchsorted(lane_arc, s, side="right") - 1, 0, lane.shape[0] - 2)
  d = lane[j + 1] - lane[j]
  return x, y, jnp.arctan2(d[1], d[0])


def lane_start(initial: State, lane, lane_arc, start_arc, offset) -> State:
  """The planning problem's start ``initial`` moved ``offset`` [m] along the lane: by the lane's
  displacement from arc length ``start_arc`` (the start's foot point) to ``start_arc + offset``,
  turned by the lane's change of heading between them, so that the start keeps its lateral
  offset and heading error to the lane (on a straight lane: ``offset`` along it). ``offset =
  0`` is ``initial``. Traceable."""
  x0, y0, h0 = lane_pose(lane, lane_arc, start_arc)
  x1, y1, h1 = lane_pose(lane, lane_arc, start_arc + offset)
  turn = h1 - h0
  dx, dy = initial.x - x0, initial.y - y0  # the start relative to its foot point
  c, s = jnp.cos(turn), jnp.sin(turn)
  return initial.replace(x=x1 + c * dx - s * dy, y=y1 + s * dx + c * dy, theta=initial.theta + turn)
