"""jax_acc.viz.app and jax_acc.viz.playback without a browser: controls, dragged obstacles,
parameter changes, timeline and play/pause, sweep playback's guard, update latency."""

import math
import socket
import time

import numpy as np
import pytest

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import scenarios
from jax_acc.viz import playback
from jax_acc.viz.app import Viewer, preset_name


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


def test_state_at_and_trail():
  rec = _straight_run(duration=1.0)
  state, v_des = playback.state_at(rec, 0.5)
  assert state.x == pytest.approx(2.5) and v_des == 5.0
  assert playback.index_at(rec, -1.0) == 0 and playback.index_at(rec, 9.0) == 99
  assert playback.trail(rec, 0.5).shape == (50, 2)


def test_closed_loop_passes_the_scenario_to_simulate(monkeypatch):
  """The glue of ``closed_loop`` (``simulate`` itself is tested in test_simulation.py)."""
  seen = {}

  def fake(initial, obs, veh, params, sim, controller, duration, mpc_params):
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
  ]

  class FakeSweep:
    load_results = staticmethod(lambda out_dir: rows)
    replay = staticmethod(lambda out_dir, sid, controller: None)

  monkeypatch.setattr(playback, "_sweep", lambda: FakeSweep)
  worst = playback.worst_cases(tmp_path, count=3)
  assert [r["scenario_id"] for r in worst] == [4, 2, 3]
  assert "collision" in playback.case_label(worst[0]) and "-0.90 m" in playback.case_label(worst[0])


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
