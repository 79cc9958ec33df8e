"""The viser server of ``jax-acc view``: controls, scene and panels wired to the jitted filter.

``Viewer`` owns a ``viser.ViserServer``. Every change of a control (or a dragged obstacle, or
the timeline) asks a worker thread to recompute: the worker reads the controls, calls the jitted
``compute_command`` and sends the scene (``jax_acc.viz.scene``) and the three panels. Bursts of
changes coalesce into one update. ``latencies`` keeps (filter, scene push) seconds of every update
after the first one of each compiled variant (M, collision test change the compiled code).

Playback: a closed loop (``jax_acc.viz.playback.closed_loop``, computed in a background thread at
start), the closed loop on a recorded CommonRoad scenario (``scenario`` a file:
``playback.recorded_loop``) or a sweep's worst cases (``results``; a falsification folder: its confirmed
counterexamples, ``playback.counterexamples``), with a timeline slider and
play/pause; the timeline sets the state controls to the recorded instant, and the filter output
(tree, profiles) is recomputed there with the current parameters. Among moving road users the
filter is told what the closed loop told it at that instant (``playback.told_at``), and the
scene draws their true boxes then and the prediction (``scene.traffic_nodes``, a dropdown picks
ghosts or swept rectangles).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

import jax
import numpy as np
import viser

from jax_acc.core.datatypes import FilterOutput, Obstacles, State
from jax_acc.core.filter import compute_command
from jax_acc.core.params import COLLISION_TESTS, ACCParams, VehicleParams
from jax_acc.core.typing import Float, PathLike
from jax_acc.sim import recorded, scenarios
from jax_acc.sim.loop import CONTROLLER_DT, CONTROLLERS
from jax_acc.sim.params import SimParams
from jax_acc.sim.traffic import Trajectory
from jax_acc.viz import playback, scene

__all__ = ["Viewer", "PRESETS", "SCENARIOS", "preset_name"]

#: The built-in scenes (``jax_acc.sim.scenarios``); any other ``scenario`` is a CommonRoad file.
SCENARIOS = ("paper", "rc")

PRESETS = ("passenger", "rc_car")

_step = jax.jit(compute_command)


def preset_name(veh: VehicleParams) -> str | None:
  """The preset ``veh`` is (to float32 rounding: sweep replays carry float32 values), or None."""
  values = lambda v: np.array([float(x) for x in jax.tree_util.tree_leaves(v)])
  return next(
    (n for n in PRESETS if np.allclose(values(VehicleParams.preset(n)), values(veh), rtol=1e-6)),
    None,
  )


def _results_api(results):
  """--results: (rows, label, replay) of a sweep's worst cases or a falsification's
  counterexamples."""
  if results is not None and playback.results_kind(results) == "falsify":
    return playback.counterexamples, playback.counterexample_label, playback.falsify_recording
  return playback.worst_cases, playback.case_label, playback.sweep_recording


def _rgb(colour) -> str:
  return "rgb({},{},{})".format(*colour)


def _uplot_args(plot: scene.Plot) -> dict:
  """Keyword arguments of ``gui.add_uplot`` for a ``scene.Plot``."""
  series = [{"label": plot.x_label}]
  for s in plot.series:
    entry = {
      "label": s.label,
      "stroke": _rgb(s.colour),
      "width": s.width,
      "points": {"show": s.points, "size": 7, "fill": _rgb(s.colour)},
    }
    if s.dash is not None:
      entry["dash"] = list(s.dash)
    series.append(entry)
  return dict(
    data=(plot.x, *(s.values for s in plot.series)),
    series=tuple(series),
    title=plot.title,
    scales={"x": {"time": False, "range": list(plot.x_range)}, "y": {"range": list(plot.y_range)}},
    axes=({"label": plot.x_label}, {"label": plot.y_label}),
    legend={"show": len(plot.series) <= 5},
    cursor={"show": False},
    aspect=1.6,
  )


class Viewer:
  """The interactive viewer.

  Args:
    scenario: start scene (``jax_acc.sim.scenarios``: ``"paper"`` or ``"rc"``), or a CommonRoad
      scenario file (``jax_acc.sim.recorded.read_scenario``: the ego at its start among the
      recorded road users; the closed loop on it, ``playback.recorded_loop``).
    controller: controller of the closed-loop playback.
    results: a sweep's output directory: play its worst cases instead of the scenario's run.
    host, port: where to serve (port 0 picks a free one).
    duration: simulated seconds of the closed loop (default: the scenario's).
    playback: run the closed loop at start (False: interactive only, until "re-run").
    verbose: viser's start-up banner.
  """

  def __init__(
    self,
    scenario: str = "paper",
    controller: str = "acc",
    results=None,
    host: str = "127.0.0.1",
    port: int = 8080,
    duration: float | None = None,
    playback: bool = True,
    verbose: bool = False,
  ):
    if controller not in CONTROLLERS:
      raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    # A recorded scene keeps the paper scene's control ranges and starting controls.
    self.recorded = None if scenario in SCENARIOS else recorded.read_scenario(scenario)
    sc = scenarios.get("paper" if self.recorded is not None else scenario)
    self.scenario = sc
    self.results = results
    self._results_api = _results_api(results)
    self.duration = duration
    self.boxes = np.array(sc.boxes if self.recorded is None else np.zeros((0, 5)), float)
    self.boxes = self.boxes.reshape(-1, 5)
    self.capacity = max(sc.capacity, len(self.boxes))
    self.pose = (0.0, 0.0, 0.0)
    # Moving road users (a Trajectory) and the instant [s] shown of them; None: static boxes.
    self.traffic: Trajectory | None = None
    self.prediction = SimParams().prediction
    self.world_time = 0.0
    self._lanes = None  # the handle of the drawn lane centre lines
    self._base_params = ACCParams()  # the fields without a control come from here
    self._custom_vehicle = None  # a recording's vehicle that is no preset
    self.recording: playback.Recording | None = None
    # The last update: (FilterOutput as numpy, (State, v_des, VehicleParams, ACCParams)).
    self._last = (None, None)
    self.updates = 0
    self.latencies: list[tuple[float, float]] = []
    self.compile_seconds: dict[tuple, float] = {}
    self._lock = threading.RLock()
    self._dirty = threading.Event()
    self._stopped = threading.Event()
    self._quiet = 0
    self._playing = False
    self._cases: list[dict] = []
    self._shown = {}  # name -> handle of the nodes scene_nodes gave last
    self._kinds = {}  # name -> its jax_acc.viz.scene node type
    self._labels = {}  # marker name -> its label's handle
    self.controller = controller

    self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
    self.server.gui.configure_theme(control_width="large", show_share_button=False)
    self.server.scene.set_up_direction("+z")
    self.server.scene.add_grid(
      "/ground",
      width=200.0,
      height=40.0,
      cell_size=1.0,
      section_size=5.0,
      position=(50.0, 0.0, -0.01),
      plane="xy",
    )
    self._build_controls(sc)
    self._build_panels()
    self._add_obstacles()
    if self.recorded is not None:
      rec_sc = self.recorded
      self.traffic = rec_sc.traffic
      self._show_road(rec_sc.lanelets or (rec_sc.lane,), (rec_sc.initial.x, rec_sc.initial.y))
      self.set_state(rec_sc.initial, min(float(rec_sc.initial.v), self.controls["v_des"].max))
    else:
      self.refresh()
    self._worker = threading.Thread(target=self._work, name="viewer-updates", daemon=True)
    self._worker.start()
    self._player = threading.Thread(target=self._play, name="viewer-playback", daemon=True)
    self._player.start()
    if results is not None:
      self._load_cases_async()
    elif playback:
      self.rerun_async()

  # -- inputs ---------------------------------------------------------------------------------

  @property
  def url(self) -> str:
    host = self.server.get_host()
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

  @property
  def output(self) -> FilterOutput | None:
    """The last FilterOutput (numpy fields)."""
    return self._last[0]

  @property
  def inputs_used(self) -> tuple[State, float, VehicleParams, ACCParams] | None:
    """(State, v_des, VehicleParams, ACCParams) of ``output``."""
    return self._last[1]

  def vehicle(self) -> VehicleParams:
    """The preset chosen, or the shown recording's vehicle where it is no preset."""
    if self._custom_vehicle is not None:
      return self._custom_vehicle
    return VehicleParams.preset(self.controls["vehicle"].value)

  def params(self) -> ACCParams:
    c = self.controls
    return self._base_params.replace(
      n_branches=int(c["n_branches"].value),
      ddelta_max=math.radians(c["ddelta_max"].value),
      a_min=c["a_min"].value,
      j_max=c["j_max"].value,
      w_vdes=c["w_vdes"].value,
      w_vterm=c["w_vterm"].value,
      collision_test=c["collision_test"].value,
    )

  def _show_params(self, params: ACCParams):
    """Sets the parameter controls (quietly) to ``params``; it becomes the base of the rest."""
    c = self.controls
    self._base_params = params

    def assign():
      c["n_branches"].value = int(params.n_branches)
      c["ddelta_max"].value = round(math.degrees(float(params.ddelta_max)), 3)
      for name in ("a_min", "j_max", "w_vdes", "w_vterm"):
        c[name].value = float(np.clip(float(getattr(params, name)), c[name].min, c[name].max))
      c["collision_test"].value = params.collision_test

    self._quietly(assign)

  def state(self) -> State:
    c = self.controls
    x, y, theta = self.pose
    return State(
      x=x, y=y, theta=theta, delta=math.radians(c["delta"].value), v=c["v"].value, a=c["a"].value
    )

  def v_des(self) -> float:
    return float(self.controls["v_des"].value)

  def obstacles(self) -> Obstacles:
    """What the filter is told: the static boxes, or the road users at ``world_time``."""
    if self.traffic is not None:
      return playback.told_at(self.traffic, self.world_time, self.prediction)
    return Obstacles.from_boxes(self.boxes, capacity=self.capacity)

  # -- controls -------------------------------------------------------------------------------

  def _build_controls(self, sc):
    gui = self.server.gui
    p0, veh0 = ACCParams(), sc.vehicle
    preset0 = preset_name(veh0)
    c = {}
    self.status = gui.add_markdown("computing …")
    with gui.add_folder("State and operator"):
      c["v"] = gui.add_slider("speed [m/s]", 0.0, p0.v_max, 0.05, sc.v0)
      c["v_des"] = gui.add_slider("desired speed [m/s]", 0.0, p0.v_max, 0.05, sc.sim.operator_v_des)
      deg_max = round(math.degrees(max(VehicleParams.preset(n).delta_max for n in PRESETS)), 1)
      c["delta"] = gui.add_slider("steering angle [deg]", -deg_max, deg_max, 0.5, 0.0)
      c["a"] = gui.add_slider(
        "acceleration a_0 [m/s^2]", sc.sim.plant_a_min, sc.sim.plant_a_max, 0.1, 0.0
      )
    with gui.add_folder("Tree and QP"):
      c["n_branches"] = gui.add_slider("branches M", 3, 41, 2, p0.n_branches)
      c["ddelta_max"] = gui.add_slider(
        "steering-rate envelope [deg/s]", 0.0, 180.0, 1.0, round(math.degrees(p0.ddelta_max), 3)
      )
      c["a_min"] = gui.add_slider("a_min [m/s^2]", -10.0, -0.5, 0.1, p0.a_min)
      c["j_max"] = gui.add_slider("j_max [m/s^3]", 1.0, 50.0, 0.5, p0.j_max)
      c["w_vdes"] = gui.add_slider("w_vdes", 0.0, 10 * p0.w_vdes, 0.5, p0.w_vdes)
      c["w_vterm"] = gui.add_slider("w_vterm", 0.0, 4 * p0.w_vterm, 50.0, p0.w_vterm)
      c["collision_test"] = gui.add_dropdown(
        "collision test", COLLISION_TESTS, initial_value=p0.collision_test
      )
      c["vehicle"] = gui.add_dropdown("vehicle preset", PRESETS, initial_value=preset0)
      c["follow"] = gui.add_checkbox("camera follows the ego", True)
      gui.add_button("frame the ego").on_click(lambda _: self.frame_camera())
    with gui.add_folder("Road users"):
      c["prediction_view"] = gui.add_dropdown(
        "prediction drawn", scene.PREDICTION_VIEWS, initial_value="ghosts"
      )
      c["truth_ahead"] = gui.add_checkbox("true boxes at the ghosts' times", True)
    # Choosing a preset drops a recording's own vehicle (before the update it asks for).
    c["vehicle"].on_update(
      lambda _: None if self._quiet else setattr(self, "_custom_vehicle", None)
    )
    for name, handle in c.items():
      if name not in ("follow", "prediction_view", "truth_ahead"):
        handle.on_update(self._on_control)
    for name in ("prediction_view", "truth_ahead"):  # drawing only: no new filter output needed
      c[name].on_update(lambda _: None if self._quiet else self.request_update())
    with gui.add_folder("Playback"):
      self.playback_status = gui.add_markdown("no recording yet")
      if self.results is not None:
        what = "counterexample" if self._results_api[0] is playback.counterexamples else None
        c["case"] = gui.add_dropdown(what or "worst case", ("(loading …)",))
        c["case"].on_update(lambda _: None if self._quiet else self._load_case_async())
      else:
        c["controller"] = gui.add_dropdown("controller", CONTROLLERS, initial_value=self.controller)
        rerun = gui.add_button("re-run closed loop with these settings")
        rerun.on_click(lambda _: self.rerun_async())
      c["time"] = gui.add_slider("time [s]", 0.0, 1.0, CONTROLLER_DT, 0.0, disabled=True)
      c["time"].on_update(self._on_time)
      self.play_button = gui.add_button("play", disabled=True)
      self.play_button.on_click(lambda _: self.toggle_play())
    self.controls = c

  def _build_panels(self):
    panel = self.server.gui.add_panel()
    with panel.add_tab("Profiles"):
      self._plots = {}
      for name, plot in self._panel_plots().items():
        self._plots[name] = self.server.gui.add_uplot(**_uplot_args(plot))
    panel.dock_left()
    panel.set_width(400)
    self.panel = panel
    main = self.server.gui.main_panel  # docked too: the 3-D view is the space between
    main.dock_right()
    main.set_width(360)

  def _panel_plots(self, out=None, state=None, v_des=None, params=None) -> dict:
    if out is None:
      state, v_des, params = self.state(), self.v_des(), self.params()
      out = jax.tree.map(np.asarray, _step(state, v_des, self.obstacles(), self.vehicle(), params))
    return {
      "speed": scene.speed_panel(out, v_des, params),
      "steering": scene.steering_panel(out, state, params),
      "acceleration": scene.acceleration_panel(out, params),
    }

  def _add_obstacles(self):
    self.gizmos = []
    scale = 0.6 * float(self.vehicle().length)
    for k, ((x, y, yaw, _, _), box) in enumerate(zip(self.boxes, scene.obstacle_nodes(self.boxes))):
      gizmo = self.server.scene.add_transform_controls(
        f"/obstacles/{k}",
        scale=scale,
        active_axes=(True, True, False),
        position=(x, y, 0.0),
        wxyz=scene.yaw_to_wxyz(yaw),
        depth_test=False,
      )
      gizmo.on_update(
        lambda event, k=k: self.move_obstacle(k, event.target.position, event.target.wxyz)
      )
      self._add_node(box)
      self.gizmos.append(gizmo)

  def move_obstacle(
    self,
    k: int,
    position: Sequence[float] | Float[np.ndarray, " 3"],
    wxyz: Sequence[float] | Float[np.ndarray, " 4"],
  ) -> None:
    """Obstacle ``k`` now stands at ``position`` (x, y, ...) with orientation ``wxyz``."""
    with self._lock:
      self.boxes[k, 0:2] = np.asarray(position, float)[:2]
      self.boxes[k, 2] = scene.wxyz_to_yaw(wxyz)
    self.request_update()

  def set_state(self, state: State, v_des: float | None = None) -> None:
    """Puts the ego at ``state`` (pose; v, delta, a into the controls) and recomputes."""
    c = self.controls
    with self._lock:
      self.pose = (float(state.x), float(state.y), float(state.theta))

      def assign():
        c["v"].value = float(np.clip(state.v, c["v"].min, c["v"].max))
        c["delta"].value = float(np.clip(math.degrees(state.delta), c["delta"].min, c["delta"].max))
        c["a"].value = float(np.clip(state.a, c["a"].min, c["a"].max))
        if v_des is not None:
          c["v_des"].value = float(np.clip(v_des, c["v_des"].min, c["v_des"].max))

      self._quietly(assign)
    self.refresh()

  def _on_control(self, _event):
    if not self._quiet:
      self.request_update()

  def _on_time(self, _event):
    if not self._quiet and self.recording is not None:
      self.show_instant(self.controls["time"].value)

  # -- updates --------------------------------------------------------------------------------

  def request_update(self) -> None:
    """Asks the worker to recompute (coalesces with pending requests)."""
    self._dirty.set()

  def _work(self):
    while not self._stopped.is_set():
      if self._dirty.wait(0.1):
        self._dirty.clear()
        try:
          self.refresh()
        except Exception as err:  # keep serving; show what went wrong
          self.status.content = f"**update failed:** `{err!r}`"

  def refresh(self) -> tuple[float, float]:
    """Recomputes the filter for the current controls and sends scene and panels.

    Returns:
      (filter seconds, scene push seconds) of this update.
    """
    with self._lock:
      state, v_des, veh, params = self.state(), self.v_des(), self.vehicle(), self.params()
      obs = self.obstacles()
      variant = (params.n_branches, params.collision_test)
      t0 = time.perf_counter()
      out = jax.tree.map(np.asarray, jax.block_until_ready(_step(state, v_des, obs, veh, params)))
      t1 = time.perf_counter()
      reference = (
        self.recording.reference
        if self.recording is not None
        else self.recorded.lane
        if self.recorded is not None
        else scene.reference_path(self.boxes)
      )
      trail = (
        playback.trail(self.recording, self.controls["time"].value)
        if self.recording is not None
        else None
      )
      moved = self.output is not None and self.inputs_used is not None
      previous_pose = (
        (float(self.inputs_used[0].x), float(self.inputs_used[0].y)) if moved else None
      )
      with self.server.atomic():
        nodes = scene.scene_nodes(out, state, veh, params, reference, trail)
        if self.traffic is not None:
          nodes += scene.traffic_nodes(
            playback.traffic_frame(
              self.traffic,
              self.world_time,
              scene.tree_progress(out.tree, params),
              float(state.v),
              params,
              self.prediction,
            ),
            veh,
            self.controls["prediction_view"].value,
            bool(self.controls["truth_ahead"].value),
            scene.first_collision(out.collision),
          )
        for node in nodes:
          self._show_node(node)
        for name in set(self._shown) - {node.name for node in nodes}:
          self._hide_node(name)
        self._update_panels(out, state, v_des, params)
        self._update_status(out, state, veh)
      if previous_pose != (float(state.x), float(state.y)):
        # New clients (and "reset view") look at the ego where it is now.
        position, look = self.camera_pose(out)
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look)
        if moved and self.controls["follow"].value:
          self._follow((state.x - previous_pose[0], state.y - previous_pose[1]))
      self.server.flush()
      t2 = time.perf_counter()
      if variant in self.compile_seconds:
        self.latencies.append((t1 - t0, t2 - t1))
      else:
        self.compile_seconds[variant] = t1 - t0
      self._last = (out, (state, v_des, veh, params))  # one assignment: readers see a pair
      self.updates += 1
      return t1 - t0, t2 - t1

  def _add_node(self, node):
    """Adds (or replaces) a ``jax_acc.viz.scene`` node; returns its handle."""
    s = self.server.scene
    if isinstance(node, scene.Box):
      return s.add_box(
        node.name,
        color=node.colour,
        dimensions=tuple(node.dimensions),
        opacity=node.opacity,
        position=tuple(node.centre),
        wxyz=scene.yaw_to_wxyz(node.yaw),
        cast_shadow=False,
        receive_shadow=False,
      )
    if isinstance(node, scene.Points):
      return s.add_point_cloud(
        node.name,
        points=node.points.astype(np.float32),
        colors=node.colours,
        point_size=node.size,
        point_shape="circle",
        precision="float32",
        point_shading="flat",
      )
    if isinstance(node, scene.Lines):
      return s.add_line_segments(
        node.name, points=node.segments, colors=node.colour, thickness=node.thickness
      )
    if isinstance(node, scene.Marker):
      sphere = s.add_icosphere(
        node.name,
        radius=node.radius,
        color=node.colour,
        position=tuple(node.position),
        cast_shadow=False,
        receive_shadow=False,
      )
      self._labels[node.name] = s.add_label(
        node.name + "/label",
        node.label,
        position=(0.0, 0.0, 2 * node.radius),
        anchor="bottom-center",
      )
      return sphere
    raise TypeError(f"unknown scene node {node!r}")

  def _show_node(self, node):
    """Shows a dynamic node: updates the props of the handle shown under its name (cheaper than
    re-adding: viser builds each new handle's type table), adds it where there is none."""
    handle, shown = self._shown.get(node.name), self._kinds.get(node.name)
    if handle is None or shown is not type(node):
      self._shown[node.name], self._kinds[node.name] = self._add_node(node), type(node)
    elif isinstance(node, scene.Box):
      handle.position, handle.wxyz = tuple(node.centre), scene.yaw_to_wxyz(node.yaw)
      handle.dimensions = tuple(node.dimensions)
    elif isinstance(node, scene.Points):
      handle.points, handle.colors = node.points.astype(np.float32), node.colours
    elif isinstance(node, scene.Lines):
      handle.points = node.segments.astype(np.float32)
    elif isinstance(node, scene.Marker):
      handle.position = tuple(node.position)
      self._labels[node.name].text = node.label

  def _hide_node(self, name):
    self._shown.pop(name).remove()
    self._kinds.pop(name)
    self._labels.pop(name, None)

  def _update_panels(self, out, state, v_des, params):
    for name, plot in self._panel_plots(out, state, v_des, params).items():
      handle = self._plots[name]
      args = _uplot_args(plot)
      if len(handle.series) != len(args["series"]):
        handle.series = args["series"]
        handle.legend = args["legend"]
      handle.data = args["data"]
      if handle.scales != args["scales"]:
        handle.scales = args["scales"]

  def _update_status(self, out, state, veh):
    hits = np.asarray(out.collision)
    lines = [
      f"**v_cmd {float(out.v_cmd):.2f} m/s** · a_cmd {float(out.a_cmd):+.2f} m/s² · "
      f"s_safe {float(out.s_safe):.2f} m",
      f"colliding branches {int(hits.any(axis=1).sum())}/{hits.shape[0]} · "
      + ("**FAIL-SAFE STOP**" if bool(out.fail_safe) else "no fail-safe")
      + (
        ""
        if bool(out.qp_converged)
        else " (s_safe < s_safe_min: QP skipped)"
        if float(out.s_safe) < float(self.params().s_safe_min)
        else " (QP not converged)"
      ),
    ]
    if self.latencies:
      recent = np.array(self.latencies[-50:]).sum(axis=1)
      lines.append(
        f"update {1e3 * float(np.median(recent)):.1f} ms (median of last "
        f"{len(recent)}: filter + scene push)"
      )
    self.status.content = "  \n".join(lines)

  # -- camera ---------------------------------------------------------------------------------

  def camera_pose(
    self, out: FilterOutput | None = None
  ) -> tuple[Float[np.ndarray, " 3"], Float[np.ndarray, " 3"]]:
    """(position, look_at) (3,) of a camera above and behind the ego, looking at its tree
    (``out``, default the last output); among moving road users at least 25 m wide, so that
    the road users around and their predictions are in view."""
    x, y, theta = self.pose
    tree = (self.output if out is None else out).tree
    span = max(
      2.0 * float(self.vehicle().length),
      25.0 if self.traffic is not None else 0.0,
      float(np.ptp(tree[..., 0])),
      float(np.ptp(tree[..., 1])),
    )
    heading = np.array([math.cos(theta), math.sin(theta), 0.0])
    left = np.array([-heading[1], heading[0], 0.0])
    look = np.array([x, y, 0.0]) + 0.5 * span * heading
    position = look + span * (-0.6 * heading - 0.8 * left + np.array([0.0, 0.0, 1.1]))
    return position, look

  def frame_camera(self, client: viser.ClientHandle | None = None) -> None:
    """Points the camera of ``client`` (default: every client) at the ego and its tree."""
    position, look = self.camera_pose()
    clients = [client] if client is not None else list(self.server.get_clients().values())
    for c in clients:
      with c.atomic():
        c.camera.up_direction = (0.0, 0.0, 1.0)
        c.camera.position = tuple(position)  # position first: setting look_at turns it
        c.camera.look_at = tuple(look)

  def _follow(self, shift):
    dx, dy = float(shift[0]), float(shift[1])
    if abs(dx) + abs(dy) < 1e-9:
      return
    move = np.array([dx, dy, 0.0])
    for client in self.server.get_clients().values():
      client.camera.position = client.camera.position + move  # translates look_at with it

  # -- playback -------------------------------------------------------------------------------

  def rerun_async(self) -> None:
    """Runs the closed loop with the current settings in a background thread."""
    controller = self.controls["controller"].value if "controller" in self.controls else "acc"
    self.playback_status.content = f"running the closed loop ({controller}) …"

    def job():
      try:
        if self.recorded is not None:
          rec = playback.recorded_loop(
            self.recorded, controller, params=self.params(), vehicle=self.vehicle()
          )
        else:
          rec = playback.closed_loop(
            self.scenario.name,
            controller,
            params=self.params(),
            vehicle=self.vehicle(),
            boxes=self.boxes.copy(),
            duration=self.duration,
          )
      except Exception as err:
        self.playback_status.content = f"**closed loop failed:** `{err!r}`"
        return
      self.set_recording(rec)

    threading.Thread(target=job, name="viewer-closed-loop", daemon=True).start()

  def set_recording(self, rec: playback.Recording) -> None:
    """Shows ``rec`` on the timeline, at its start."""
    with self._lock:
      if self._stopped.is_set():
        return
      self.recording = rec
      new_world = rec.traffic is not self.traffic
      self.traffic, self.prediction = rec.traffic, rec.prediction
      if not np.array_equal(rec.boxes, self.boxes):
        self._replace_obstacles(rec.boxes)
      if new_world:
        self._show_road(rec.lanes, (rec.record.x[0], rec.record.y[0]))
      preset = preset_name(rec.vehicle)
      self._custom_vehicle = None if preset is not None else rec.vehicle
      if preset is not None and preset != self.controls["vehicle"].value:
        self._quietly(lambda: setattr(self.controls["vehicle"], "value", preset))
      self._show_params(rec.params)
      for name, key in (("v", "v"), ("v_des", "v_des")):  # the slider must hold the run
        top = float(np.ceil(np.max(getattr(rec.record, key))))
        if top > self.controls[name].max:
          self.controls[name].max = top
      t = self.controls["time"]
      t.max = round(rec.duration, 2)
      t.disabled = False
      self.play_button.disabled = False
      self.playback_status.content = f"{rec.label}"
    self.show_instant(0.0)
    if new_world:
      self.frame_camera()

  def _show_road(self, lanes, centre) -> None:
    """Draws ``lanes`` (each (L_i, 2), or none) and moves the ground grid under ``centre``
    (x, y) [m]: recorded scenes lie in world coordinates far from the origin."""
    if self._lanes is not None:
      self._lanes.remove()
      self._lanes = None
    nodes = scene.lane_nodes(lanes, self.vehicle())
    if nodes:
      self._lanes = self._add_node(nodes[0])
    x, y = (round(float(v), -1) for v in centre)
    self.server.scene.add_grid(
      "/ground",
      width=200.0,
      height=200.0 if lanes else 40.0,
      cell_size=1.0,
      section_size=5.0,
      position=(x + 50.0, y, -0.01) if not lanes else (x, y, -0.01),
      plane="xy",
    )

  def _replace_obstacles(self, boxes):
    for gizmo in self.gizmos:
      gizmo.remove()
    self.boxes = np.array(boxes, float).reshape(-1, 5)
    self.capacity = max(self.capacity, len(self.boxes))
    self._add_obstacles()

  def show_instant(self, t: float) -> None:
    """Sets the state controls to the recording at time ``t`` [s] and recomputes."""
    with self._lock:
      state, v_des = playback.state_at(self.recording, t)
      self.world_time = playback.time_at(self.recording, t)
      self._quietly(lambda: setattr(self.controls["time"], "value", round(float(t), 2)))
      self.set_state(state, v_des)

  def _quietly(self, change):
    self._quiet += 1
    try:
      change()
    finally:
      self._quiet -= 1

  def toggle_play(self) -> None:
    """Starts or pauses the timeline (real time, one controller period per step)."""
    self._playing = not self._playing and self.recording is not None
    self.play_button.label = "pause" if self._playing else "play"

  def _play(self):
    while not self._stopped.is_set():
      start = time.perf_counter()
      if self._playing and self.recording is not None:
        t = self.controls["time"].value + CONTROLLER_DT
        if t > self.recording.duration:
          self.toggle_play()
        else:
          self.show_instant(t)
      time.sleep(max(CONTROLLER_DT - (time.perf_counter() - start), 0.005))

  def _load_cases_async(self):
    def job():
      try:
        self._cases = self._results_api[0](self.results)
      except Exception as err:
        self.playback_status.content = f"**cannot play the results:** `{err}`"
        return
      if not self._cases:
        self.playback_status.content = f"no rows in {self.results}"
        return
      labels = tuple(self._results_api[1](r) for r in self._cases)
      self._quietly(
        lambda: (
          setattr(self.controls["case"], "options", labels),
          setattr(self.controls["case"], "value", labels[0]),
        )
      )
      self._load_case_async()

    threading.Thread(target=job, name="viewer-sweep", daemon=True).start()

  def _load_case_async(self):
    labels = [self._results_api[1](r) for r in self._cases]
    choice = self.controls["case"].value
    if choice not in labels:
      return
    row = self._cases[labels.index(choice)]
    self.playback_status.content = f"replaying {choice} …"

    def job():
      try:
        rec = self._results_api[2](self.results, row)
      except Exception as err:
        self.playback_status.content = f"**replay failed:** `{err!r}`"
        return
      self.set_recording(rec)

    threading.Thread(target=job, name="viewer-replay", daemon=True).start()

  def stop(self) -> None:
    """Stops playback and the update worker, then the server."""
    self._stopped.set()
    self._playing = False
    for thread in (self._worker, self._player):
      thread.join(timeout=10.0)
    with self._lock:  # lets a background job's update finish first
      self.server.stop()


def main(
  port: int = 8080,
  host: str = "127.0.0.1",
  scenario: str = "paper",
  controller: str = "acc",
  results: PathLike | None = None,
) -> int:
  """Starts the viewer, prints its URL and serves until interrupted."""
  print("jax-acc view: starting (compiling the filter) …", flush=True)
  viewer = Viewer(
    scenario=scenario, controller=controller, results=results, host=host, port=port, verbose=False
  )
  print(f"jax-acc view: open {viewer.url}  (Ctrl-C stops)", flush=True)
  try:
    while True:
      time.sleep(1.0)
  except KeyboardInterrupt:
    pass
  finally:
    viewer.stop()
  return 0
