"""What the viewer draws for one filter output: pure numpy, no viser, unit-tested without a browser.

The world is the filter's frame (x forward along the road, y left), z up; everything lies on the
ground plane z = 0, boxes stand on it. ``scene_nodes`` turns a ``FilterOutput`` into primitives
(boxes, point sets, line sets, markers) with names, positions and colours; ``obstacle_nodes``
does the same for the obstacles, which the viewer keeps under drag gizmos. ``speed_panel``,
``steering_panel`` and ``acceleration_panel`` return the three plots of the side panel (the
paper's Fig. 2). ``traffic_nodes`` draws moving road users at one instant of a run (a
``TrafficFrame``: their true boxes then and what the filter's prediction makes of them) and
``lane_nodes`` a recorded road's lane centre lines. ``jax_acc.viz.app`` sends all of it to viser.

Names are scene-tree paths; the viewer replaces a node by re-adding its name.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from jax_acc.core import collision
from jax_acc.core.datatypes import FilterOutput, State
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import ArrayLike, Bool, Float, ScalarLike, UInt8

__all__ = [
  "SAFE",
  "UNSAFE",
  "OBSTACLE",
  "EGO",
  "ELLIPSE",
  "FIRST_COLLISION",
  "SAFE_PROGRESS",
  "REFERENCE",
  "TRAIL",
  "ROAD_USER",
  "PREDICTED",
  "TRUTH_AHEAD",
  "SWEPT",
  "LANE",
  "PREDICTION_VIEWS",
  "SWEPT_STAGES",
  "Box",
  "Points",
  "Lines",
  "Marker",
  "Plot",
  "Series",
  "TrafficFrame",
  "yaw_to_wxyz",
  "wxyz_to_yaw",
  "body_box",
  "tree_progress",
  "critical_branch",
  "first_collision",
  "point_at_progress",
  "ellipse_segments",
  "polyline_segments",
  "dashed_segments",
  "reference_path",
  "reference_arc",
  "obstacle_nodes",
  "box_outline_segments",
  "traffic_nodes",
  "lane_nodes",
  "scene_nodes",
  "speed_panel",
  "steering_panel",
  "acceleration_panel",
]

#: A colour, RGB 0..255.
RGB = tuple[int, int, int]

# Colours, RGB uint8.
SAFE = (44, 160, 44)
UNSAFE = (214, 39, 40)
OBSTACLE = (140, 86, 75)
EGO = (31, 119, 180)
ELLIPSE = (20, 20, 20)
FIRST_COLLISION = (214, 39, 40)
SAFE_PROGRESS = (148, 103, 189)
REFERENCE = (120, 120, 120)
TRAIL = (31, 119, 180)
BRANCH = (170, 170, 170)
ROAD_USER = (140, 86, 75)  # a road user's true box now: the obstacles' colour
PREDICTED = (255, 127, 14)  # where the filter's prediction puts it (lighter: later)
TRUTH_AHEAD = (70, 70, 70)  # where it truly is then (dashed)
SWEPT = (23, 190, 207)  # the per-stage rectangles the tree is checked against
LANE = (105, 105, 105)

#: What ``traffic_nodes`` draws of the filter's prediction: the predicted boxes at a few future
#: times ("ghosts"), the rectangles the tree's stages are checked against ("swept"), both, or
#: nothing of it ("none"; the road users' true boxes are drawn always).
PREDICTION_VIEWS = ("ghosts", "swept", "both", "none")
#: How many of the tree's stages the swept rectangles are drawn for (evenly spaced from the
#: first to the last: the windows shrink along the tree, every stage's is drawn where a state
#: collides).
SWEPT_STAGES = 5

_ELLIPSE_SEGMENTS = 72
_BOX_HEIGHT = 0.5  # obstacle height as a fraction of its smaller side
_LIFT = 0.01  # height step of ground drawings, fraction of the vehicle length:
# the ego body is a translucent slab 2 steps high, the tree above it


@dataclasses.dataclass(frozen=True)
class Box:
  """A box standing on the ground: ``centre`` (3,) [m], ``yaw`` [rad], ``dimensions`` (3,)
  (length along yaw, width, height) [m], ``colour`` RGB, ``opacity`` (None: opaque)."""

  name: str
  centre: Float[np.ndarray, " 3"]
  yaw: float
  dimensions: Float[np.ndarray, " 3"]
  colour: RGB
  opacity: float | None = None


@dataclasses.dataclass(frozen=True)
class Points:
  """A point set: ``points`` (P, 3) [m], ``colours`` (P, 3) uint8, ``size`` [m]."""

  name: str
  points: Float[np.ndarray, "points 3"]
  colours: UInt8[np.ndarray, "points 3"]
  size: float


@dataclasses.dataclass(frozen=True)
class Lines:
  """Line segments: ``segments`` (S, 2, 3) [m], one ``colour``, ``thickness`` [m]."""

  name: str
  segments: Float[np.ndarray, "segments 2 3"]
  colour: RGB
  thickness: float


@dataclasses.dataclass(frozen=True)
class Marker:
  """A sphere of ``radius`` [m] at ``position`` (3,) with a text ``label`` above it."""

  name: str
  position: Float[np.ndarray, " 3"]
  radius: float
  colour: RGB
  label: str


@dataclasses.dataclass(frozen=True)
class Series:
  """One plotted series: ``values`` (L,) over the plot's x; NaN leaves a point out; ``points``
  draws markers at the values."""

  label: str
  values: Float[np.ndarray, " samples"]
  colour: RGB
  width: float = 1.5
  dash: tuple[float, float] | None = None
  points: bool = False


@dataclasses.dataclass(frozen=True)
class Plot:
  """A 2-D plot: ``x`` (L,) shared by every series, fixed ``y_range`` (NaN needs it) and
  ``x_range``."""

  title: str
  x_label: str
  y_label: str
  x: Float[np.ndarray, " samples"]
  series: tuple[Series, ...]
  y_range: tuple[float, float]
  x_range: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class TrafficFrame:
  """Moving road users at one instant ``t`` of a run, and the filter's prediction of them
  (numpy; ``jax_acc.viz.playback.traffic_frame`` computes it).

  Attributes:
    boxes: (K, 5) their true boxes at ``t`` ``[x, y, yaw, length, width]`` (what the filter is
      told they are now).
    valid: (K,) bool: the road user exists at ``t``.
    moving: (K,) bool: its told motion is not zero (a standing one's prediction is its box).
    times: (G,) how far ahead the ghosts are [s].
    predicted: (G, K, 5) the boxes at ``t + times`` under the filter's prediction.
    ahead: (G, K, 5) the true boxes at ``t + times``; ``ahead_valid`` (G, K) bool where the
      truth is known then (recordings end).
    swept: (N+1, K, 5) the rectangle of each tree stage and road user that the tree state is
      checked against (``jax_acc.core.prediction.tree_boxes``), or (K, 5) when the filter is
      told standing boxes.
  """

  boxes: np.ndarray
  valid: np.ndarray
  moving: np.ndarray
  times: np.ndarray
  predicted: np.ndarray
  ahead: np.ndarray
  ahead_valid: np.ndarray
  swept: np.ndarray


def yaw_to_wxyz(yaw: float) -> Float[np.ndarray, " 4"]:
  """(4,) quaternion ``[w, x, y, z]`` of a rotation by ``yaw`` about +z."""
  return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def wxyz_to_yaw(wxyz: Sequence[float] | Float[np.ndarray, " 4"]) -> float:
  """Yaw about +z of a quaternion ``[w, x, y, z]`` (its rotation projected on the ground)."""
  w, x, y, z = (float(c) for c in wxyz)
  return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def tree_progress(
  tree: Float[ArrayLike, "branches stages 5"], params: ACCParams
) -> Float[np.ndarray, " stages"]:
  """(N+1,) progress ``p_n = sum_{k<n} t_s v_k`` of the tree (the same on every branch) [m].

  Args:
    tree: (M, N+1, 5) tree states ``[x, y, theta, delta, v]``.
  """
  speed = np.asarray(tree, float)[0, :-1, 4]
  return np.concatenate([[0.0], np.cumsum(float(params.t_s) * speed)])


def critical_branch(delta: ScalarLike, params: ACCParams) -> int:
  """Index of the critical branch: ``+ddelta_max`` (the last) if ``delta > 0``, else the first."""
  return params.n_branches - 1 if float(delta) > 0 else 0


def first_collision(hits: Bool[ArrayLike, "branches stages"]) -> tuple[int, int] | None:
  """(branch, stage) of the earliest colliding state over all branches, or None.

  Args:
    hits: (M, N+1) bool. Ties in the stage go to the lowest branch index.
  """
  hits = np.asarray(hits, bool)
  rows = np.flatnonzero(hits.any(axis=1))
  if rows.size == 0:
    return None
  stages = np.argmax(hits[rows], axis=1)
  k = int(np.argmin(stages))
  return int(rows[k]), int(stages[k])


def point_at_progress(
  branch: Float[ArrayLike, "stages 5"], progress: Float[np.ndarray, " stages"], s: ScalarLike
) -> Float[np.ndarray, " 2"]:
  """(2,) position on a branch where its progress reaches ``s`` (linear between stages).

  Args:
    branch: (N+1, 5) states of one branch; progress: (N+1,) non-decreasing.
  """
  branch = np.asarray(branch)
  s = float(np.clip(s, progress[0], progress[-1]))
  return np.array([np.interp(s, progress, branch[:, 0]), np.interp(s, progress, branch[:, 1])])


def polyline_segments(
  xy: Float[ArrayLike, "points 2"], z: float = 0.0
) -> Float[np.ndarray, "points-1 2 3"]:
  """(P-1, 2, 3) segments joining consecutive points of ``xy`` (P, 2) at height ``z``."""
  xy = np.asarray(xy, float)
  pts = np.concatenate([xy, np.full((len(xy), 1), z)], axis=1)
  return np.stack([pts[:-1], pts[1:]], axis=1)


def dashed_segments(
  start: Float[ArrayLike, " 2"], end: Float[ArrayLike, " 2"], dash: float, z: float = 0.0
) -> Float[np.ndarray, "dashes 2 3"]:
  """(S, 2, 3) dashes of length ``dash`` with equal gaps along the segment ``start``-``end``."""
  start, end = np.asarray(start, float), np.asarray(end, float)
  length = float(np.hypot(*(end - start)))
  count = max(int(length // (2 * dash)), 1)
  t0 = np.arange(count) * 2 * dash / length
  t1 = np.minimum(t0 + dash / length, 1.0)
  a = start + t0[:, None] * (end - start)
  b = start + t1[:, None] * (end - start)
  zs = np.full((count, 1), z)
  return np.stack([np.concatenate([a, zs], 1), np.concatenate([b, zs], 1)], axis=1)


def ellipse_segments(
  x: float,
  y: float,
  theta: float,
  a: float,
  b: float,
  z: float = 0.0,
  count: int = _ELLIPSE_SEGMENTS,
) -> Float[np.ndarray, "count 2 3"]:
  """(count, 2, 3) closed outline of the ellipse with semi-axes (a, b) at pose (x, y, theta)."""
  phi = np.linspace(0.0, 2 * np.pi, count + 1)
  c, s = math.cos(theta), math.sin(theta)
  u, w = a * np.cos(phi), b * np.sin(phi)
  return polyline_segments(np.stack([x + c * u - s * w, y + s * u + c * w], axis=1), z)


def body_box(x: float, y: float, theta: float, veh: VehicleParams) -> Float[np.ndarray, " 5"]:
  """(5,) the body rectangle ``[x, y, yaw, length, width]`` at CoM pose (x, y, theta).

  ``jax_acc.sim.metrics.body_box`` in numpy (a jax dispatch per update costs milliseconds here).
  """
  shift = 0.5 * (float(veh.front_overhang) - float(veh.rear_overhang))
  return np.array(
    [
      x + shift * math.cos(theta),
      y + shift * math.sin(theta),
      theta,
      float(veh.length),
      float(veh.width),
    ]
  )


def reference_path(
  boxes: Float[ArrayLike, "boxes 5"], lateral: float = 0.0, margin: float = 10.0
) -> Float[np.ndarray, "2 2"]:
  """(2, 2) ends of the operator's straight reference ``y = lateral`` past every box.

  The scenarios' simulated operator follows ``y = 0`` from the origin (``jax_acc.sim.scenarios``).
  """
  boxes = np.asarray(boxes).reshape(-1, 5)
  far = float(np.max(boxes[:, 0] + 0.5 * boxes[:, 3])) if len(boxes) else 0.0
  return np.array([[-margin, lateral], [max(far, 0.0) + margin, lateral]])


def reference_arc(
  curvature: float, length: float, count: int = 200
) -> Float[np.ndarray, "count 2"]:
  """(count, 2) the reference arc of ``jax_acc.sim.operator``: from the origin along +x with
  constant ``curvature`` [1/m] (0: the line ``y = 0``), ``length`` [m] of arc."""
  s = np.linspace(0.0, float(length), count)
  k = float(curvature)
  if abs(k) < 1e-9:
    return np.stack([s, np.zeros_like(s)], axis=1)
  return np.stack([np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k], axis=1)


def obstacle_nodes(boxes: Float[ArrayLike, "boxes 5"]) -> tuple[Box, ...]:
  """One ``Box`` per obstacle row ``[x, y, yaw, length, width]``, named ``/obstacles/k/box``.

  The box sits at the origin of its parent ``/obstacles/k`` (the drag gizmo, placed at
  ``(x, y, 0)`` with the box's yaw), so ``centre`` is only its height offset.
  """
  nodes = []
  for k, (_, _, _, length, width) in enumerate(np.asarray(boxes).reshape(-1, 5)):
    height = _BOX_HEIGHT * min(length, width)
    nodes.append(
      Box(
        f"/obstacles/{k}/box",
        np.array([0.0, 0.0, height / 2]),
        0.0,
        np.array([length, width, height]),
        OBSTACLE,
        0.85,
      )
    )
  return tuple(nodes)


def box_outline_segments(
  boxes: Float[ArrayLike, "boxes 5"], z: float = 0.0
) -> Float[np.ndarray, "boxes*4 2 3"]:
  """(4B, 2, 3) the four edges of each rectangle ``[x, y, yaw, length, width]`` of ``boxes``
  (B, 5) at height ``z``, corners in the order front-left, rear-left, rear-right, front-right."""
  boxes = np.asarray(boxes, float).reshape(-1, 5)
  x, y, yaw, half_l, half_w = boxes.T * np.array([[1.0], [1.0], [1.0], [0.5], [0.5]])
  c, s = np.cos(yaw), np.sin(yaw)
  local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) of (l, w)
  u, w = local[:, 0][:, None] * half_l, local[:, 1][:, None] * half_w  # (4, B)
  corners = np.stack([x + c * u - s * w, y + s * u + c * w, np.full_like(u, z)], axis=-1)
  corners = corners.transpose(1, 0, 2)  # (B, 4, 3)
  return np.stack([corners, np.roll(corners, -1, axis=1)], axis=2).reshape(-1, 2, 3)


def _faded(colour: RGB, fraction: float) -> RGB:
  """``colour`` blended toward white by ``fraction`` (0: as is)."""
  return tuple(int(round(c + (255 - c) * fraction)) for c in colour)


def traffic_nodes(
  frame: TrafficFrame,
  veh: VehicleParams,
  view: str = "ghosts",
  truth_ahead: bool = False,
  first: tuple[int, int] | None = None,
) -> tuple[Box | Lines, ...]:
  """What is drawn of moving road users at one instant.

  Args:
    frame: the road users then and their prediction.
    veh: the ego (sizes the lines).
    view: one of ``PREDICTION_VIEWS``.
    truth_ahead: also draw the true boxes at the ghosts' times (where the prediction errs).
    first: (branch, stage) of the tree's first colliding state (``first_collision``), or None.

  Returns:
    ``/traffic/now/k`` (Box) for every valid road user k, standing on the ground at its true
    pose; with ghosts, ``/traffic/predicted/g`` (Lines: the outlines of the moving road users'
    predicted boxes ``times[g]`` ahead, lighter for later times); with ``truth_ahead``,
    ``/traffic/truth_ahead`` (Lines: their true outlines then, dashed, where known); with swept
    rectangles, ``/traffic/swept`` (Lines: the rectangles of ``SWEPT_STAGES`` stages, evenly
    spaced from the first to the last, of every moving road user, stage by stage) and, when a tree state collides, ``/traffic/swept_at_first_collision`` (Lines: every valid
    road user's rectangle at the first colliding state's stage, what that state hit).
  """
  if view not in PREDICTION_VIEWS:
    raise ValueError(f"view must be one of {PREDICTION_VIEWS}, got {view!r}")
  scale = float(veh.length)
  lift = _LIFT * scale
  valid = np.asarray(frame.valid, bool)
  shown = valid & np.asarray(frame.moving, bool)
  nodes: list[Box | Lines] = []
  for k in np.flatnonzero(valid):
    x, y, yaw, length, width = (float(v) for v in frame.boxes[k])
    height = _BOX_HEIGHT * min(length, width)
    nodes.append(
      Box(
        f"/traffic/now/{k}",
        np.array([x, y, height / 2]),
        yaw,
        np.array([length, width, height]),
        ROAD_USER,
        0.85,
      )
    )
  count = len(frame.times)
  if view in ("ghosts", "both") and shown.any():
    for g in range(count):
      nodes.append(
        Lines(
          f"/traffic/predicted/{g}",
          box_outline_segments(frame.predicted[g][shown], lift),
          _faded(PREDICTED, 0.6 * g / max(count - 1, 1)),
          0.006 * scale,
        )
      )
  if truth_ahead and shown.any():
    known = np.asarray(frame.ahead_valid, bool) & shown[None, :]
    if known.any():
      edges = box_outline_segments(np.asarray(frame.ahead)[known], 1.5 * lift)
      dashes = [dashed_segments(a[:2], b[:2], 0.06 * scale, 1.5 * lift) for a, b in edges]
      nodes.append(
        Lines("/traffic/truth_ahead", np.concatenate(dashes), TRUTH_AHEAD, 0.004 * scale)
      )
  if view in ("swept", "both"):
    swept = np.asarray(frame.swept, float)
    staged = swept if swept.ndim == 3 else swept[None]
    if shown.any():
      stages = np.unique(np.round(np.linspace(0, len(staged) - 1, SWEPT_STAGES)).astype(int))
      nodes.append(
        Lines(
          "/traffic/swept",
          box_outline_segments(staged[stages][:, shown].reshape(-1, 5), 0.5 * lift),
          SWEPT,
          0.003 * scale,
        )
      )
    if first is not None and valid.any():
      stage = min(first[1], len(staged) - 1)
      nodes.append(
        Lines(
          "/traffic/swept_at_first_collision",
          box_outline_segments(staged[stage][valid], 0.75 * lift),
          FIRST_COLLISION,
          0.008 * scale,
        )
      )
  return tuple(nodes)


def lane_nodes(
  lanes: Sequence[Float[ArrayLike, "points 2"]], veh: VehicleParams
) -> tuple[Lines, ...]:
  """``/lanes`` (Lines): the road's lane centre lines (each (L_i, 2), at least 2 points), thin
  and solid on the ground; nothing without lanes."""
  segments = [polyline_segments(lane, 0.0) for lane in lanes if len(lane) >= 2]
  if not segments:
    return ()
  return (Lines("/lanes", np.concatenate(segments), LANE, 0.005 * float(veh.length)),)


def scene_nodes(
  out: FilterOutput,
  state: State,
  veh: VehicleParams,
  params: ACCParams,
  reference: Float[ArrayLike, "points 2"] | None = None,
  trail: Float[np.ndarray, "samples 2"] | None = None,
) -> tuple[Box | Lines | Points | Marker, ...]:
  """Everything drawn for one filter output except the obstacles.

  Args:
    out: FilterOutput of one scene (numpy-convertible fields).
    state: the State it was computed for (world frame).
    reference: optional (P, 2) operator reference polyline, drawn dashed.
    trail: optional (T, 2) driven path up to now (closed-loop playback).

  Returns:
    tuple of nodes: ``/ego/body`` (Box), ``/ego/ellipse`` (Lines), ``/tree/branches``
    (Lines, every branch), ``/tree/states`` (Points, green safe, red unsafe),
    ``/tree/first_collision`` (Lines: the ellipse at the earliest colliding state, only when
    one collides), ``/tree/safe_progress`` (Marker on the critical branch at ``s_safe``),
    ``/reference`` (Lines) and ``/trail`` (Lines) when given.
  """
  tree = np.asarray(out.tree, float)
  hits = np.asarray(out.collision, bool)
  m_count, n_count = hits.shape
  scale = float(veh.length)
  lift = _LIFT * scale
  a, b = (float(v) for v in collision.ellipse_semi_axes(veh, params))
  x, y, theta = float(state.x), float(state.y), float(state.theta)

  body = body_box(x, y, theta, veh)
  height = 2 * lift
  nodes: list[Box | Lines | Points | Marker] = [
    Box(
      "/ego/body",
      np.array([body[0], body[1], height / 2]),
      theta,
      np.array([body[3], body[4], height]),
      EGO,
      0.45,
    ),
    Lines("/ego/ellipse", ellipse_segments(x, y, theta, a, b, 2.5 * lift), ELLIPSE, 0.008 * scale),
  ]
  branch_segments = np.concatenate(
    [polyline_segments(tree[m, :, :2], 3 * lift) for m in range(m_count)]
  )
  nodes.append(Lines("/tree/branches", branch_segments, BRANCH, 0.003 * scale))
  colours = np.where(hits.reshape(-1, 1), np.array(UNSAFE, np.uint8), np.array(SAFE, np.uint8))
  points = np.concatenate(
    [tree[..., :2].reshape(-1, 2), np.full((m_count * n_count, 1), 3.5 * lift)], axis=1
  )
  nodes.append(Points("/tree/states", points, colours.astype(np.uint8), 0.03 * scale))
  first = first_collision(hits)
  if first is not None:
    fx, fy, ftheta = tree[first[0], first[1], :3]
    nodes.append(
      Lines(
        "/tree/first_collision",
        ellipse_segments(fx, fy, ftheta, a, b, 3 * lift),
        FIRST_COLLISION,
        0.008 * scale,
      )
    )
  progress = tree_progress(tree, params)
  m_crit = critical_branch(state.delta, params)
  s_safe = float(out.s_safe)
  px, py = point_at_progress(tree[m_crit], progress, s_safe)
  nodes.append(
    Marker(
      "/tree/safe_progress",
      np.array([px, py, 4 * lift]),
      0.06 * scale,
      SAFE_PROGRESS,
      f"s_safe = {s_safe:.2f} m",
    )
  )
  if reference is not None:
    ref = np.asarray(reference, float)
    dashes = np.concatenate(
      [dashed_segments(ref[i], ref[i + 1], 0.2 * scale, lift / 2) for i in range(len(ref) - 1)]
    )
    nodes.append(Lines("/reference", dashes, REFERENCE, 0.004 * scale))
  if trail is not None and len(trail) >= 2:
    nodes.append(Lines("/trail", polyline_segments(trail, lift), TRAIL, 0.006 * scale))
  return tuple(nodes)


def _padded_range(lo, hi, step):
  """(lo, hi) widened to multiples of ``step`` with at least half a step of margin."""
  return (
    float(np.floor((lo - 0.5 * step) / step) * step),
    float(np.ceil((hi + 0.5 * step) / step) * step),
  )


def _right_edge(x_max):
  """Right end of a progress axis: 5 % past ``x_max``, at least 1 m."""
  return max(1.05 * x_max, 1.0)


def speed_panel(out: FilterOutput, v_des: ScalarLike, params: ACCParams) -> Plot:
  """The optimised speed profile over its progress, with ``v_des``, ``s_safe`` and the speed
  bound ``min(v_max, sqrt(a_lat_max/|kappa_n|))`` along the critical curvature.

  x: the plan's progress s_0..s_N (not always monotone: ``v_min < 0``), then ``s_safe`` twice
  (the vertical ``s_safe`` line is the series that is finite only there).
  """
  s = np.asarray(out.progress, float)
  v = np.asarray(out.velocity, float)
  kappa = np.abs(np.asarray(out.kappa_crit, float))
  with np.errstate(divide="ignore"):
    bound = np.minimum(float(params.v_max), np.sqrt(float(params.a_lat_max) / kappa))
  s_safe = float(out.s_safe)
  x = np.concatenate([s, [s_safe, s_safe]])
  at = lambda values: np.concatenate([values, [np.nan, np.nan]])
  top = max(float(np.max(v)), float(v_des), float(np.max(bound)))
  lo, hi = _padded_range(min(float(np.min(v)), 0.0), top, 1.0)
  line = np.full(x.shape, np.nan)
  line[-2:] = (lo, hi)
  return Plot(
    "speed over progress",
    "progress [m]",
    "speed [m/s]",
    x,
    (
      Series("optimised v", at(v), EGO, 2.0),
      Series("v_des", np.full(x.shape, float(v_des)), (0, 0, 0), 1.0, (4, 4)),
      Series("v bound (lateral)", at(bound), SAFE_PROGRESS, 1.0, (2, 3)),
      Series("s_safe", line, UNSAFE, 1.5, (6, 4)),
    ),
    (lo, hi),
    (min(0.0, float(np.min(s))), _right_edge(float(np.max(x)))),
  )


def steering_panel(out: FilterOutput, state: State, params: ACCParams) -> Plot:
  """Every branch's steering angle over the tree progress [deg], the critical one highlighted."""
  tree = np.asarray(out.tree, float)
  p = tree_progress(tree, params)
  m_crit = critical_branch(state.delta, params)
  deg = np.degrees(tree[..., 3])
  series = [Series(f"branch {m}", deg[m], BRANCH, 0.8) for m in range(deg.shape[0]) if m != m_crit]
  series.append(Series("critical", deg[m_crit], UNSAFE, 2.5))
  lo, hi = _padded_range(float(np.min(deg)), float(np.max(deg)), 5.0)
  return Plot(
    "steering over progress",
    "tree progress [m]",
    "steering [deg]",
    p,
    tuple(series),
    (lo, hi),
    (0.0, _right_edge(float(p[-1]))),
  )


def acceleration_panel(out: FilterOutput, params: ACCParams) -> Plot:
  """The plan's acceleration diagram: longitudinal ``a_n`` against lateral ``kappa_n v_n^2``,
  with the box of the limits ``[a_min, a_max]`` x ``[-a_lat_max, a_lat_max]``.

  x: the plan's lateral accelerations (stages 0..N), then the 5 corners of the limit box.
  """
  a_long = np.asarray(out.acceleration, float)
  a_lat = np.asarray(out.kappa_crit, float) * np.asarray(out.velocity, float) ** 2
  lat_max, a_min, a_max = float(params.a_lat_max), float(params.a_min), float(params.a_max)
  box_x = np.array([-lat_max, lat_max, lat_max, -lat_max, -lat_max])
  box_y = np.array([a_min, a_min, a_max, a_max, a_min])
  x = np.concatenate([a_lat, box_x])
  gap = np.full(5, np.nan)
  plan = np.concatenate([a_long, gap])
  now = np.full(x.shape, np.nan)
  now[0] = a_long[0]
  limits = np.concatenate([np.full(a_long.shape, np.nan), box_y])
  lo, hi = _padded_range(min(float(np.min(a_long)), a_min), max(float(np.max(a_long)), a_max), 1.0)
  return Plot(
    "acceleration diagram",
    "lateral [m/s^2]",
    "longitudinal [m/s^2]",
    x,
    (
      Series("plan", plan, EGO, 2.0),
      Series("now", now, (0, 0, 0), 0.0, None, True),
      Series("limits", limits, UNSAFE, 1.0, (5, 4)),
    ),
    (lo, hi),
    _padded_range(min(float(np.min(a_lat)), -lat_max), max(float(np.max(a_lat)), lat_max), 1.0),
  )
