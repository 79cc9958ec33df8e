"""jax_acc.viz.app and jax_acc.viz.playback without a browser: controls, dragged obstacles,
parameter changes, timeline and play/pause, sweep playback's guard, update latency."""

import dataclasses
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import recorded, scenarios, traffic
from jax_acc.sim.params import SimParams
from jax_acc.viz import playback
from jax_acc.viz.app import Viewer, _step, preset_name

DATA = Path(__file__).resolve().parents[2] / "data" / "commonroad"


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _wait(condition, timeout=60.0, what="condition"):
  end = time.monotonic() + timeout
  while time.monotonic() < end:
    if condition():
      return
    time.sleep(0.02)
  raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _straight_run(duration=2.0, v=5.0):
  """A recording of the paper's car driving y = 0 at constant speed (numpy, no simulation)."""
  t = simulation.PLANT_DT * np.arange(1, int(round(duration / simulation.PLANT_DT)) + 1)
  zeros = np.zeros_like(t)
  record = simulation.Record(
    t=t,
    x=v * t,
    y=zeros,
    theta=zeros,
    delta=zeros,
    v=np.full_like(t, v),
    a=zeros,
    v_cmd=np.full_like(t, v),
    delta_cmd=zeros,
    v_des=np.full_like(t, v),
    delta_op=zeros,
    v_des_link=np.full_like(t, v),
    fail_safe=np.zeros(t.shape, bool),
    fail_safe_cause=np.zeros(t.shape, np.int32),
    s_safe=zeros,
    gate=np.ones_like(t),
  )
  return playback.Recording(
    "straight test run",
    record,
    scenarios.PAPER_BOXES.copy(),
    jax_acc.VehicleParams.passenger(),
    jax_acc.ACCParams(),
    "none",
  )


@pytest.fixture(scope="module")
def viewer():
  v = Viewer(port=_free_port(), playback=False)
  yield v
  v.stop()


def _changed(viewer, change, done, what):
  """Applies ``change`` (as a GUI callback would), waits until the worker's recompute satisfies
  ``done(viewer)``."""
  change()
  _wait(lambda: done(viewer), what=what)


def test_initial_scene_is_the_paper_start(viewer):
  state, v_des, veh, params = viewer.inputs_used
  assert (state.x, state.v, v_des) == (
    0.0,
    scenarios.PAPER_START_SPEED,
    scenarios.PAPER_START_SPEED,
  )
  assert veh == jax_acc.VehicleParams.passenger() and params == jax_acc.ACCParams()
  assert {
    "/ego/body",
    "/ego/ellipse",
    "/tree/branches",
    "/tree/states",
    "/tree/safe_progress",
    "/reference",
  } <= set(viewer._shown)
  assert viewer.url.startswith("http://127.0.0.1:")
  assert len(viewer.gizmos) == len(scenarios.PAPER_BOXES)


def test_control_change_recomputes(viewer):
  _changed(
    viewer,
    lambda: setattr(viewer.controls["delta"], "value", 10.0),
    lambda v: v.inputs_used[0].delta == pytest.approx(math.radians(10.0)),
    "steering",
  )
  assert viewer.inputs_used[0].delta == pytest.approx(math.radians(10.0))
  assert viewer.output.tree[:, -1, 1].mean() > 0.1  # bends left
  _changed(
    viewer,
    lambda: setattr(viewer.controls["v"], "value", 2.0),
    lambda v: v.inputs_used[0].v == 2.0,
    "speed",
  )
  assert viewer.inputs_used[0].v == 2.0
  assert float(viewer.output.tree[0, 0, 4]) == pytest.approx(2.0)
  _changed(
    viewer,
    lambda: setattr(viewer.controls["a_min"], "value", -5.0),
    lambda v: v.inputs_used[3].a_min == -5.0,
    "a_min",
  )
  assert viewer.inputs_used[3].a_min == -5.0
  viewer._quietly(
    lambda: (
      setattr(viewer.controls["delta"], "value", 0.0),
      setattr(viewer.controls["v"], "value", 5.0),
      setattr(viewer.controls["a_min"], "value", jax_acc.ACCParams().a_min),
    )
  )
  viewer.refresh()


def test_dragged_obstacle_moves_into_the_tree(viewer):
  before = float(viewer.output.s_safe)
  assert not viewer.output.collision.any()
  k = 0
  old = viewer.boxes[k].copy()
  # What the gizmo's callback passes: its position and orientation.
  _changed(
    viewer,
    lambda: viewer.move_obstacle(k, (4.0, 0.5, 0.0), (math.cos(0.2), 0, 0, math.sin(0.2))),
    lambda v: v.output.collision.any(),
    "obstacle move",
  )
  assert viewer.boxes[k, :3] == pytest.approx([4.0, 0.5, 0.4])
  assert viewer.output.collision.any() and float(viewer.output.s_safe) < before
  assert "/tree/first_collision" in viewer._shown
  _changed(
    viewer,
    lambda: viewer.move_obstacle(k, old[:2], (math.cos(old[2] / 2), 0, 0, math.sin(old[2] / 2))),
    lambda v: not v.output.collision.any(),
    "obstacle back",
  )
  assert "/tree/first_collision" not in viewer._shown


def test_branch_count_collision_test_and_preset(viewer):
  # One compiled variant for both static changes (each new variant compiles, seconds here).
  viewer._quietly(lambda: setattr(viewer.controls["collision_test"], "value", "exact"))
  _changed(
    viewer,
    lambda: setattr(viewer.controls["n_branches"], "value", 9),
    lambda v: v.output.tree.shape[0] == 9,
    "M",
  )
  assert viewer.inputs_used[3].n_branches == 9 and viewer.inputs_used[3].collision_test == "exact"
  assert (9, "exact") in viewer.compile_seconds
  assert len(viewer._plots["steering"].series) == 1 + 9
  assert len(viewer._plots["steering"].data) == 1 + 9
  _changed(
    viewer,
    lambda: setattr(viewer.controls["vehicle"], "value", "rc_car"),
    lambda v: v.inputs_used[2] == jax_acc.VehicleParams.rc_car(),
    "preset",
  )
  assert viewer.inputs_used[2] == jax_acc.VehicleParams.rc_car()
  rc = jax_acc.VehicleParams.rc_car()
  assert viewer._shown["/ego/body"].dimensions[:2] == pytest.approx((rc.length, rc.width))
  viewer._quietly(
    lambda: (
      setattr(viewer.controls["n_branches"], "value", 17),
      setattr(viewer.controls["collision_test"], "value", "point"),
      setattr(viewer.controls["vehicle"], "value", "passenger"),
    )
  )
  viewer.refresh()
  car = jax_acc.VehicleParams.passenger()
  assert viewer._shown["/ego/body"].dimensions[:2] == pytest.approx((car.length, car.width))


def test_update_latency_after_warm_up(viewer):
  viewer.latencies.clear()
  for k in range(30):
    viewer.controls["v_des"].value = 3.0 + 0.05 * k
    viewer.refresh()
  total = np.array(viewer.latencies).sum(axis=1)
  print(
    f"update latency: median {1e3 * np.median(total):.1f} ms, p90 "
    f"{1e3 * np.percentile(total, 90):.1f} ms"
  )
  assert len(total) >= 30 and np.median(total) < 0.25  # target 50 ms, shared 2-core CI
  viewer._quietly(lambda: setattr(viewer.controls["v_des"], "value", scenarios.PAPER_START_SPEED))


def test_timeline_and_play_pause(viewer):
  rec = _straight_run()
  viewer.set_recording(rec)
  t = viewer.controls["time"]
  assert not t.disabled and t.max == pytest.approx(rec.duration)
  assert not viewer.play_button.disabled
  t.value = 1.0  # as when the slider is moved
  assert viewer.inputs_used[0].x == pytest.approx(5.0 * 1.0)
  assert viewer.controls["v"].value == 5.0
  assert "/trail" in viewer._shown
  np.testing.assert_allclose(viewer._shown["/trail"].points[-1, 1, :2], [5.0, 0.0], atol=1e-5)
  viewer.toggle_play()
  assert viewer.play_button.label == "pause"
  _wait(lambda: viewer.controls["time"].value >= 1.3, timeout=20.0, what="playback")
  viewer.toggle_play()
  assert viewer.play_button.label == "play"
  time.sleep(0.2)  # a step already under way may finish
  paused_at = viewer.controls["time"].value
  time.sleep(0.3)
  assert viewer.controls["time"].value == paused_at
  assert viewer.inputs_used[0].x == pytest.approx(5.0 * paused_at, abs=0.06)


def _moving_world():
  """Two road users over 2 s (dt = 0.5 s): one overtaking at 7 m/s in the lane left of y = 0,
  one standing 40 m ahead in the ego's lane."""
  t = 0.5 * np.arange(5)
  boxes = np.zeros((5, 2, 5), np.float32)
  boxes[:, 0] = np.stack([5 + 7 * t, 3.5 + 0 * t, 0 * t, 4.5 + 0 * t, 1.8 + 0 * t], 1)
  boxes[:, 1] = [40.0, 0.0, 0.0, 4.5, 1.8]
  speed = np.zeros((5, 2), np.float32)
  speed[:, 0] = 7.0
  f = np.float32
  return traffic.Trajectory(boxes, speed, np.zeros((5, 2), f), np.ones((5, 2), bool), f(0), f(0.5))


def test_moving_road_users_on_the_timeline(viewer):
  """A run among moving road users: no drag gizmos; at each instant the filter is told the road
  users as the closed loop told it (their boxes then, with the constant-speed prediction) and
  the scene draws them there; back on a static run the obstacles and gizmos return."""
  world = _moving_world()
  rec = dataclasses.replace(_straight_run(), boxes=np.zeros((0, 5)), traffic=world)
  viewer.set_recording(rec)
  assert viewer.gizmos == [] and viewer.traffic is world
  viewer.controls["time"].value = 1.0  # as when the slider is moved
  assert viewer.world_time == pytest.approx(1.0)
  told = viewer.obstacles()
  np.testing.assert_allclose(np.asarray(told.boxes)[0, :2], [5 + 7 * 1.0, 3.5], atol=1e-5)
  np.testing.assert_allclose(np.asarray(told.motion.velocity), [[7.0, 0.0], [0.0, 0.0]])
  state, v_des, veh, params = viewer.inputs_used
  expected = _step(state, v_des, told, veh, params)
  assert float(viewer.output.s_safe) == pytest.approx(float(expected.s_safe), abs=1e-6)
  np.testing.assert_array_equal(viewer.output.collision, np.asarray(expected.collision))
  np.testing.assert_allclose(viewer._shown["/traffic/now/0"].position[:2], [12.0, 3.5], atol=1e-5)
  assert "/traffic/predicted/3" in viewer._shown and "/traffic/swept" not in viewer._shown
  viewer.controls["prediction_view"].value = "swept"
  _wait(lambda: "/traffic/swept" in viewer._shown, what="the swept rectangles")
  assert "/traffic/predicted/0" not in viewer._shown
  viewer._quietly(lambda: setattr(viewer.controls["prediction_view"], "value", "ghosts"))
  viewer.set_recording(_straight_run())
  assert viewer.traffic is None and len(viewer.gizmos) == len(scenarios.PAPER_BOXES)
  assert not any(name.startswith("/traffic") for name in viewer._shown)
  np.testing.assert_allclose(np.asarray(viewer.obstacles().boxes)[:5], scenarios.PAPER_BOXES)


def test_recorded_loop_runs_the_lane_run_setup(monkeypatch):
  """The glue of ``recorded_loop``: ``simulate`` gets ``recorded.lane_run``'s start, world,
  operator and duration (the run on a recording is tested in tests/sim/test_recorded.py)."""
  seen = {}

  def fake(initial, obs, veh, params, sim, controller, duration, mpc_params, operator_model):
    seen.update(initial=initial, obs=obs, sim=sim, duration=duration, op=operator_model)
    return _straight_run(duration=1.0).record

  monkeypatch.setattr(simulation, "simulate", fake)
  monkeypatch.setattr(playback, "_RUNS", {})
  monkeypatch.setattr(playback.jax, "jit", lambda f: f)
  rec_sc = recorded.read_scenario(DATA / "ZAM_Tutorial-1_2_T-1.xml")
  rec = playback.recorded_loop(rec_sc, "acc")
  setup = recorded.lane_run(rec_sc, jax_acc.ACCParams().v_max, SimParams().operator_steer_rate)
  assert seen["duration"] == setup.duration and seen["obs"] is rec_sc.traffic
  assert float(seen["initial"].v) == float(setup.initial.v) == 10.0  # 22 m/s capped at v_max
  assert seen["sim"].operator_v_des == setup.v_des
  np.testing.assert_array_equal(np.asarray(seen["op"].lane), np.asarray(setup.operator_model.lane))
  assert rec.traffic is rec_sc.traffic and rec.boxes.shape == (0, 5)
  np.testing.assert_array_equal(rec.reference, rec_sc.lane)
  assert len(rec.lanes) == 3 and "ZAM_Tutorial-1_2_T-1" in rec.label


def test_state_at_and_trail():
  rec = _straight_run(duration=1.0)
  state, v_des = playback.state_at(rec, 0.5)
  assert state.x == pytest.approx(2.5) and v_des == 5.0
  assert playback.index_at(rec, -1.0) == 0 and playback.index_at(rec, 9.0) == 99
  assert playback.trail(rec, 0.5).shape == (50, 2)


def test_closed_loop_passes_the_scenario_to_simulate(monkeypatch):
  """The glue of ``closed_loop`` (``simulate`` itself is tested in test_simulation.py)."""
  seen = {}

  def fake(initial, obs, veh, params, sim, controller, duration, mpc_params, operator_model):
    seen.update(
      initial=initial,
      obs=obs,
      veh=veh,
      params=params,
      sim=sim,
      controller=controller,
      duration=duration,
      mpc=mpc_params,
    )
    return _straight_run(duration=1.0).record

  monkeypatch.setattr(simulation, "simulate", fake)
  monkeypatch.setattr(playback, "_RUNS", {})
  monkeypatch.setattr(playback.jax, "jit", lambda f: f)
  params = jax_acc.ACCParams(j_max=9.0)
  rec = playback.closed_loop("rc", "mpc", params=params, duration=3.0)
  sc = scenarios.rc_course()
  assert seen["controller"] == "mpc" and seen["duration"] == 3.0
  assert seen["veh"] == sc.vehicle and seen["params"] == params and seen["sim"] == sc.sim
  assert seen["mpc"] == jax_acc.sim.params.MPCParams.rc_car()
  assert seen["initial"].v == sc.v0
  np.testing.assert_allclose(np.asarray(seen["obs"].boxes)[: len(sc.boxes)], sc.boxes, atol=1e-6)
  assert rec.controller == "mpc" and rec.vehicle == sc.vehicle
  np.testing.assert_array_equal(rec.boxes, sc.boxes)


def test_results_playback_without_sweep_module_says_what_is_missing(monkeypatch, tmp_path):
  def missing(name):
    raise ImportError(f"No module named {name!r}")

  monkeypatch.setattr(playback.importlib, "import_module", missing)
  with pytest.raises(playback.SweepUnavailable, match="needs jax_acc.studies.sweep"):
    playback.worst_cases(tmp_path)


def test_worst_cases_order(monkeypatch, tmp_path):
  rows = [
    dict(scenario_id=1, controller="acc", collision=False, min_clearance=0.5),
    dict(scenario_id=2, controller="none", collision=True, min_clearance=-0.2),
    dict(scenario_id=3, controller="acc", collision=False, min_clearance=0.1),
    dict(scenario_id=4, controller="mpc", collision=True, min_clearance=-0.9),
    # a recorded-traffic run from a start that was not clear: left out, as in the summary
    dict(scenario_id=5, controller="acc", collision=True, min_clearance=-1.5, start_clear=False),
  ]

  class FakeSweep:
    load_results = staticmethod(lambda out_dir: rows)
    replay = staticmethod(lambda out_dir, sid, controller: None)

  monkeypatch.setattr(playback, "_sweep", lambda: FakeSweep)
  worst = playback.worst_cases(tmp_path, count=3)
  assert [r["scenario_id"] for r in worst] == [4, 2, 3]
  assert "collision" in playback.case_label(worst[0]) and "-0.90 m" in playback.case_label(worst[0])


def test_a_recorded_traffic_case_plays_its_road_users_until_its_recording_ends(monkeypatch):
  """A sweep row on recorded traffic: the replay's Trajectory and prediction go to the
  timeline (no static boxes), the operator's lane is the reference, and the record ends at the
  row's run_duration (1.2 s of a 2 s loop)."""
  from jax_acc.sim import operator

  run = _straight_run(duration=2.0)
  world = traffic.render(
    traffic.Script.stack([traffic.constant([20.0, 3.0, 0.0, 4.5, 1.8], 4.0)], capacity=2), 2.0
  )
  lane = np.array([[0.0, 0.0], [50.0, 0.0], [80.0, 10.0]])

  class FakeSweep:
    @staticmethod
    def replay(out_dir, scenario_id, controller):
      return dict(
        record=run.record,
        boxes=np.array([[20.0, 3.0, 0.0, 4.5, 1.8]]),
        valid=np.ones(1, bool),
        traffic=world,
        vehicle=run.vehicle,
        params=run.params,
        sim=SimParams(prediction="oracle"),
        operator=operator.Operator(kind=operator.LANE, lane=lane),
        faults=None,
        v_des=5.0,
        family=None,
      )

  monkeypatch.setattr(playback, "_sweep", lambda: FakeSweep)
  row = dict(scenario_id=9, controller="acc", collision=False, min_clearance=2.0, run_duration=1.2)
  rec = playback.sweep_recording("unused", row)
  assert rec.record.t[-1] == pytest.approx(1.2) and rec.record.t.shape == (120,)
  assert rec.traffic is world and rec.prediction == "oracle" and rec.boxes.shape == (0, 5)
  np.testing.assert_array_equal(rec.reference, lane)


def test_results_playback_shows_the_worst_case(monkeypatch, tmp_path):
  """``--results``: the worst cases in the dropdown, the worst one replayed on the timeline with
  its own vehicle, parameters and the operator's reference arc. ``jax_acc.studies.sweep``'s replay is
  faked with the shape of its answer (a real replay compiles the family for a minute here)."""
  from jax_acc.sim import operator
  from jax_acc.sim.params import SimParams

  rows = [
    dict(scenario_id=7, controller="acc", collision=False, min_clearance=0.4),
    dict(scenario_id=3, controller="none", collision=True, min_clearance=-0.3),
  ]
  vehicle = jax_acc.VehicleParams(
    lf=1.3, lr=1.4, width=1.9, front_overhang=2.2, rear_overhang=2.4, delta_max=0.55
  )
  params = jax_acc.ACCParams(j_max=9.0, horizon=2.5)
  asked = []

  class FakeSweep:
    load_results = staticmethod(lambda out_dir: rows)

    @staticmethod
    def replay(out_dir, scenario_id, controller):
      asked.append((scenario_id, controller))
      run = _straight_run(duration=1.0)
      return dict(
        record=run.record,
        boxes=run.boxes,
        valid=np.ones(len(run.boxes), bool),
        vehicle=vehicle,
        params=params,
        sim=SimParams(),
        operator=operator.Operator.tracking(SimParams(), 0.02),
        faults=None,
        v_des=5.0,
        family=None,
      )

  monkeypatch.setattr(playback, "_sweep", lambda: FakeSweep)
  v = Viewer(port=_free_port(), results=tmp_path)
  try:
    _wait(
      lambda: v.recording is not None and v.inputs_used[2] == vehicle,
      what="the worst case's replay, at its first instant",
    )
    assert asked == [(3, "none")]
    assert v.controls["case"].options == tuple(playback.case_label(r) for r in (rows[1], rows[0]))
    assert v.vehicle() == vehicle and v.params().horizon == 2.5
    assert v.controls["j_max"].value == 9.0
    ref = v._shown["/reference"].points
    assert ref[:, :, 1].max() > 0.5  # the arc curves left (kappa = 0.02)
    v.controls["vehicle"].value = "rc_car"  # a preset replaces the case's vehicle
    assert v.vehicle() == jax_acc.VehicleParams.rc_car()
  finally:
    v.stop()


def test_results_playback_error_is_shown(monkeypatch, tmp_path):
  def unavailable():
    raise playback.SweepUnavailable("--results playback needs jax_acc.studies.sweep (test)")

  monkeypatch.setattr(playback, "_sweep", unavailable)
  v = Viewer(port=_free_port(), results=tmp_path)
  try:
    _wait(lambda: "needs jax_acc.studies.sweep" in v.playback_status.content, what="the error")
    assert v.recording is None and v.play_button.disabled
  finally:
    v.stop()


def test_falsify_results_play_the_confirmed_counterexamples(monkeypatch, tmp_path):
  """``--results`` on a ``jax-acc falsify`` folder: the dropdown lists the confirmed collisions,
  deepest first, each once (not the candidate that did not collide), and the first is replayed with the
  space's own filter parameters (M = 3, envelope 0.3 rad/s) and its box.
  ``jax_acc.studies.falsify``'s replay is faked with the shape of its answer; the CLI accepts
  the folder."""
  from jax_acc import cli, viz
  from jax_acc.studies import falsify

  space = falsify.load_space(Path(__file__).resolve().parents[2] / "falsify" /
                             "planted_narrow_tree.toml")  # fmt: skip

  def row(rank, hit, obj, same_as=None):
    inputs = {name: float(same_as if same_as is not None else rank) for name in space.names}
    return dict(rank=rank, source="cem", confirmed_collision=hit, confirmed_objective=obj,
                collision_time=1.5 if hit else np.nan, **inputs)  # fmt: skip

  # rank 3 repeats rank 2's inputs (the CEM's carried best): listed once.
  rows = [row(0, True, -0.1), row(1, False, 0.05), row(2, True, -0.24), row(3, True, -0.24, 2)]
  box = np.array([[18.0, 1.0, 0.3, 0.8, 0.6]])
  asked = []

  class FakeFalsify:
    load_candidates = staticmethod(lambda out_dir: (space, rows))

    @staticmethod
    def replay(out_dir, rank):
      asked.append(rank)
      run = _straight_run(duration=1.0)
      obstacles = jax_acc.Obstacles(boxes=box, valid=np.ones(1, bool))
      return falsify.Confirmation(-0.24, True, 1.5, run.record, dict(obstacles=obstacles), None)

  monkeypatch.setattr(playback, "_falsify", lambda: FakeFalsify)
  for name in ("candidates.parquet", "falsify.toml"):
    (tmp_path / name).write_bytes(b"")
  assert playback.results_kind(tmp_path) == "falsify"
  v = Viewer(port=_free_port(), results=tmp_path)
  try:
    _wait(lambda: v.recording is not None and asked, what="the deepest counterexample's replay")
    assert asked == [2]
    labels = v.controls["case"].options
    assert len(labels) == 2 and "rank 2" in labels[0] and "-0.240 m" in labels[0]
    assert "rank 0" in labels[1] and "collision at 1.50 s" in labels[1]
    assert v.controls["n_branches"].value == 3
    assert v.controls["ddelta_max"].value == pytest.approx(math.degrees(0.3), abs=1e-3)
    np.testing.assert_array_equal(v.recording.boxes, box)
    assert v.recording.reference is None and "planted_narrow_tree" in v.recording.label
  finally:
    v.stop()
  # No confirmed collision (an in-envelope search): its closest calls, least clearance first.
  rows[:] = [row(0, False, 0.3), row(1, False, 0.12)]
  assert [r["rank"] for r in playback.counterexamples(tmp_path)] == [1, 0]
  seen = {}
  monkeypatch.setattr(viz, "main", lambda **kwargs: seen.update(kwargs) or 0)
  assert cli.main(["view", "--results", str(tmp_path)]) == 0 and seen["results"] == str(tmp_path)


def test_cli_view_starts_the_viewer_with_its_flags(monkeypatch, tmp_path):
  from jax_acc import cli, viz

  seen = {}
  monkeypatch.setattr(viz, "main", lambda **kwargs: seen.update(kwargs) or 0)
  (tmp_path / "results.parquet").write_bytes(b"")  # a finished sweep's folder, as the CLI checks
  assert (
    cli.main(
      [
        "view",
        "--port",
        "9123",
        "--scenario",
        "rc",
        "--controller",
        "mpc",
        "--results",
        str(tmp_path),
      ]
    )
    == 0
  )
  assert seen == dict(
    port=9123, host="127.0.0.1", scenario="rc", controller="mpc", results=str(tmp_path)
  )
  path = str(DATA / "USA_US101-3_3_T-1.xml")  # a CommonRoad file: read once, then passed on
  assert cli.main(["view", "--scenario", path]) == 0 and seen["scenario"] == path


def test_preset_name_tolerates_float32_values():
  rc = jax_acc.VehicleParams.rc_car()
  as_float32 = jax_acc.VehicleParams(
    **{
      k: float(np.float32(getattr(rc, k)))
      for k in ("lf", "lr", "width", "front_overhang", "rear_overhang", "delta_max")
    }
  )
  assert as_float32 != rc and preset_name(as_float32) == "rc_car"
  assert preset_name(jax_acc.VehicleParams.passenger()) == "passenger"
  assert preset_name(jax_acc.VehicleParams(width=1.0)) is None
