"""Closed-loop metrics: box distance against brute force, per-run metrics on a hand-made record."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from helpers.reference_geometry import sampled_gap

import jax_acc
from jax_acc.sim import metrics, traffic
from jax_acc.sim.loop import Record


def test_box_distance_hand_cases():
  a = jnp.array([0.0, 0.0, 0.0, 2.0, 1.0])
  np.testing.assert_allclose(
    metrics.box_distance(a, jnp.array([3.0, 0.0, 0.0, 2.0, 1.0])), 1.0, atol=1e-6
  )
  # Corner to corner: (1, 0.5) to (2, 2).
  np.testing.assert_allclose(
    metrics.box_distance(a, jnp.array([3.0, 3.0, 0.0, 2.0, 2.0])), np.hypot(1.0, 1.5), atol=1e-6
  )
  assert float(metrics.box_distance(a, jnp.array([0.5, 0.2, 0.7, 1.0, 1.0]))) == 0.0


def test_box_distance_and_overlap_against_brute_force():
  """Distance against the closest pair of densely sampled boundary points; overlap against an
  independent test: two rectangles overlap iff their boundaries come within the sample spacing
  or one holds a point of the other (its centre). Pairs whose sampled boundaries pass within
  0.05 m are ambiguous at this spacing and only checked for distance."""
  rng = np.random.default_rng(0)
  count = 400
  a = np.column_stack(
    [rng.uniform(-5, 5, (count, 2)), rng.uniform(-3, 3, count), rng.uniform(0.2, 4, (count, 2))]
  )
  b = np.column_stack(
    [rng.uniform(-5, 5, (count, 2)), rng.uniform(-3, 3, count), rng.uniform(0.2, 4, (count, 2))]
  )
  distance = np.asarray(
    jax.jit(jax.vmap(metrics.box_distance))(
      jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    )
  )
  overlap = np.asarray(jax.jit(jax.vmap(metrics.boxes_overlap))(jnp.asarray(a), jnp.asarray(b)))
  checked = {True: 0, False: 0}
  for i in range(count):
    brute, expected = sampled_gap(a[i], b[i])
    if expected or brute > 0.05:
      assert bool(overlap[i]) == expected, (i, a[i], b[i], brute)
      checked[expected] += 1
    if bool(overlap[i]):
      assert distance[i] == 0.0
    else:
      # Samples are at most 0.04 m apart on each boundary: the closest sampled pair overestimates
      # the distance by at most 0.04 m.
      assert brute - 0.04 <= distance[i] <= brute + 1e-4
  # Both answers are checked on many pairs (measured: 66 overlapping, 329 apart, 5 ambiguous).
  assert checked[True] >= 60 and checked[False] >= 300, checked


# One compiled program per record length (eager calls compile every operation on its own).
_metrics = jax.jit(metrics.closed_loop_metrics)


def test_closed_loop_metrics_on_a_hand_made_run():
  veh = jax_acc.VehicleParams.passenger()
  dt, steps = 0.01, 400
  t = dt * np.arange(1, steps + 1)
  # 5 m/s for 1 s, then -2.5 m/s^2 to a stop at 3 s, then standing.
  v = np.where(t <= 1.0, 5.0, np.maximum(5.0 - 2.5 * (t - 1.0), 0.0))
  a = np.concatenate([[0.0], np.diff(v) / dt])
  x = np.cumsum(v) * dt
  fields = {f.name: np.zeros(steps) for f in dataclasses.fields(Record)}  # the rest unread
  fields.update(
    t=t,
    x=x,
    v=v,
    a=a,
    v_cmd=np.where(t < 1.0, 5.0, 0.0),
    v_des_link=np.full(steps, 5.0),
    fail_safe=t >= 2.0,
  )
  rec = Record(
    **{
      k: jnp.asarray(val, dict(fail_safe=jnp.bool_, fail_safe_cause=jnp.int32).get(k, jnp.float32))
      for k, val in fields.items()
    }
  )
  box = np.array([[x[-1] + veh.front_overhang + 2.0, 0.0, 0.0, 1.0, 1.0]])
  obs = jax_acc.Obstacles.from_boxes(box, capacity=2)
  m = {k: float(val) for k, val in _metrics(rec, obs, veh, 5.0).items()}
  assert m["collision"] == 0.0 and np.isnan(m["collision_time"])
  np.testing.assert_allclose(m["min_clearance"], 2.0 - 0.5, atol=1e-3)  # front to box face
  np.testing.assert_allclose(m["stop_time"], 3.0, atol=0.011)
  np.testing.assert_allclose(m["stop_distance"], 5.0 + 5.0, atol=0.05)  # 5 m + 5^2/(2*2.5)
  np.testing.assert_allclose(m["peak_decel"], 2.5, atol=1e-3)
  np.testing.assert_allclose(m["override_share"], 0.75, atol=0.01)
  np.testing.assert_allclose(m["mean_speed_ratio"], np.mean(v) / 5.0, rtol=1e-5)
  assert m["fail_safe_count"] == 40  # 2 s at 20 Hz
  np.testing.assert_allclose(m["distance"], 10.0, atol=0.05)  # 5 m, then 5 m braking
  # Still moving at the end: the distance is the whole path, to the last step (4 s at 5 m/s).
  # A command 0.5 m/s below the desired speed for the first second is an override (0.1 m/s
  # tolerance); 0.05 m/s below for the next second is not.
  v_cmd = np.where(t <= 1.0, 4.5, np.where(t <= 2.0, 4.95, 5.0))
  cruise = dataclasses.replace(
    rec, v=jnp.full(steps, 5.0), a=jnp.zeros(steps), v_cmd=jnp.asarray(v_cmd, jnp.float32)
  )
  m = _metrics(cruise, obs, veh, 5.0)
  np.testing.assert_allclose(float(m["distance"]), 20.0, atol=1e-3)
  assert not bool(m["stopped"]) and np.isnan(float(m["stop_time"]))
  np.testing.assert_allclose(float(m["override_share"]), 0.25, atol=0.003)
  hit = jax_acc.Obstacles.from_boxes(np.array([[x[200], 0.0, 0.0, 1.0, 1.0]]), capacity=2)
  m = _metrics(rec, hit, veh, 5.0)
  assert bool(m["collision"]) and float(m["min_clearance"]) == 0.0
  assert bool(m["collision_moving"]) and not bool(m["collision_standing"])  # static boxes
  # A road user (a Trajectory, sampled at 0, T and 2T) that drives from 10 m ahead into the
  # car, arriving at T, and stays: at T = 3.5 s the car stands (since 3 s): hit while standing
  # only; at T = 2.5 s the car still brakes (1.25 m/s) and then drives 0.3 m further into it:
  # a contact while moving, and not one begun standing.
  for arrive, moving, standing in ((3.5, False, True), (2.5, True, False)):
    k = min(int(round(arrive / dt)) - 1, steps - 1)
    face = x[k] + veh.front_overhang + 0.4  # the box's centre there: 0.1 m into the front
    centre = np.array([face + 10.0, face, face])
    boxes = np.stack([centre, 0 * centre, 0 * centre + np.pi, 0 * centre + 1.0,
                      0 * centre + 1.0], -1)[:, None]  # fmt: skip
    road_user = traffic.Trajectory(
      boxes=jnp.asarray(boxes, jnp.float32),
      speed=jnp.zeros((3, 1)),
      yaw_rate=jnp.zeros((3, 1)),
      valid=jnp.ones((3, 1), bool),
      t0=jnp.asarray(0.0),
      dt=jnp.asarray(arrive),
    )
    m = _metrics(rec, road_user, veh, 5.0)
    assert bool(m["collision_moving"]) == moving and bool(m["collision_standing"]) == standing


def test_comfort_by_phase_and_fail_safe_steps_by_cause():
  """A hand-made run: cruise 1 s at 5 m/s, the plan brakes at -2.5 m/s^2 for 1 s, then a
  fail-safe stop at -5 m/s^2 (0.5 s to rest). The peaks split by phase (the 50 ms means:
  plan 2.5 m/s^2 and 0 -> -2.5 in one period, 50 m/s^3; fail-safe 5 m/s^2 and -5 -> 0 at the
  stop, 100 m/s^3) and the fail-safe steps by their cause bits."""
  from jax_acc.core import filter as filter_lib

  veh = jax_acc.VehicleParams.passenger()
  dt, steps = 0.01, 300
  t = dt * np.arange(1, steps + 1)
  v = np.where(t <= 1.0, 5.0, 5.0 - 2.5 * np.clip(t - 1.0, 0.0, 1.0))
  v = np.where(t <= 2.0, v, np.maximum(2.5 - 5.0 * (t - 2.0), 0.0))
  a = np.concatenate([[0.0], np.diff(v) / dt])
  fail_safe = t > 2.0 + 1e-9
  # Causes: "no room" for the first 0.2 s of the stop, "no room" and "qp" together for 0.1 s
  # (bits add), then "non-finite" to the end.
  cause = np.where(t <= 2.2 + 1e-9, filter_lib.NO_ROOM, filter_lib.NON_FINITE)
  cause = np.where((t > 2.2 + 1e-9) & (t <= 2.3 + 1e-9), filter_lib.NO_ROOM | 2, cause)
  cause = np.where(fail_safe, cause, 0)
  fields = {f.name: np.zeros(steps) for f in dataclasses.fields(Record)}
  fields.update(t=t, x=np.cumsum(v) * dt, v=v, a=a, fail_safe=fail_safe, fail_safe_cause=cause)
  dtypes = dict(fail_safe=jnp.bool_, fail_safe_cause=jnp.int32)
  rec = Record(**{k: jnp.asarray(val, dtypes.get(k, jnp.float32)) for k, val in fields.items()})
  obs = jax_acc.Obstacles.from_boxes(np.array([[50.0, 0.0, 0.0, 1.0, 1.0]]), capacity=2)
  m = {k: float(val) for k, val in _metrics(rec, obs, veh, 5.0).items()}
  np.testing.assert_allclose(m["plan_peak_decel"], 2.5, atol=1e-3)
  np.testing.assert_allclose(m["plan_peak_jerk"], 50.0, atol=0.1)
  np.testing.assert_allclose(m["fail_safe_peak_decel"], 5.0, atol=1e-3)
  np.testing.assert_allclose(m["fail_safe_peak_jerk"], 100.0, atol=0.1)
  np.testing.assert_allclose([m["peak_decel"], m["peak_jerk"]], [5.0, 100.0], atol=0.1)
  assert m["fail_safe_count"] == 20  # 1 s at 20 Hz
  got = {k: m[f"fail_safe_{k}"] for k in filter_lib.FAIL_SAFE_CAUSES}
  assert got == dict(no_room=6, qp=2, non_finite=14, reversing=0), got
  # A run without a fail-safe step: the fail-safe phase's peaks are 0.
  calm = dataclasses.replace(
    rec, fail_safe=jnp.zeros(steps, bool), fail_safe_cause=jnp.zeros(steps, jnp.int32)
  )
  m = _metrics(calm, obs, veh, 5.0)
  assert float(m["fail_safe_peak_decel"]) == 0.0 and float(m["fail_safe_peak_jerk"]) == 0.0
  np.testing.assert_allclose(float(m["plan_peak_jerk"]), 100.0, atol=0.1)


def test_body_collisions_counts_only_valid_boxes():
  """``body_collisions``: per pose, whether the body overlaps a valid box; a padding slot on
  top of the car never counts (hand-placed boxes)."""
  veh = jax_acc.VehicleParams.passenger()
  x = jnp.array([0.0, 20.0, 40.0])
  zeros = jnp.zeros(3)
  boxes = jnp.array([[0.0, 0.0, 0.0, 1.0, 1.0], [40.0, 0.0, 0.0, 1.0, 1.0]])
  for valid, want in [([True, True], [True, False, True]), ([False, True], [False, False, True])]:
    hit = metrics.body_collisions(x, zeros, zeros, boxes, jnp.array(valid), veh)
    np.testing.assert_array_equal(np.asarray(hit), want)


_metrics_until = jax.jit(metrics.closed_loop_metrics, static_argnames="controller_steps")


def test_metrics_until_cover_only_the_run_and_front_contacts_only_ahead():
  """``until`` (the end of a run on a recording): a car that cruises at 4 m/s for 2 s with a
  fail-safe step at 1 s, then speeds to 9 m/s into a box (after the run's end). Up to ``until``
  = 2 s the metrics are numpy's over the first 200 samples: no contact, the distance and mean
  speed of the cruise, one fail-safe period, no braking; the whole record has the contact,
  driven into from behind the box (ahead of the car: ``collision_front``). A road user that
  runs into the car's back while it moves is a moving contact, not a front one."""
  veh = jax_acc.VehicleParams.passenger()
  dt, steps = 0.01, 400
  t = dt * np.arange(1, steps + 1)
  v = np.where(t <= 2.0, 4.0, 9.0)
  a = np.concatenate([[0.0], np.diff(v) / dt])
  x = np.cumsum(v) * dt
  fields = {f.name: np.zeros(steps) for f in dataclasses.fields(Record)}
  fail = (t > 1.0) & (t <= 1.05)  # the controller period from 1.0 s
  fields.update(t=t, x=x, v=v, a=a, v_cmd=v, v_des_link=np.full(steps, 9.0), fail_safe=fail)
  rec = Record(
    **{
      k: jnp.asarray(val, dict(fail_safe=jnp.bool_, fail_safe_cause=jnp.int32).get(k, jnp.float32))
      for k, val in fields.items()
    }
  )
  box = np.array([[x[-60] + veh.front_overhang, 0.0, 0.0, 1.0, 1.0]])  # reached at ~3.4 s
  obs = jax_acc.Obstacles.from_boxes(box, capacity=2)
  whole = {k: float(val) for k, val in _metrics_until(rec, obs, veh, 9.0).items()}
  run = {k: float(val) for k, val in _metrics_until(rec, obs, veh, 9.0, until=2.0).items()}
  assert whole["collision"] and whole["collision_moving"] and whole["collision_front"]
  assert not (run["collision"] or run["collision_moving"] or run["collision_front"])
  first = t <= 2.0 + 1e-9  # numpy: the run's 200 samples
  assert first.sum() == 200
  np.testing.assert_allclose(run["distance"], np.sum(v[first]) * dt, rtol=1e-6)
  np.testing.assert_allclose(run["mean_speed_ratio"], np.mean(v[first]) / 9.0, rtol=1e-6)
  np.testing.assert_allclose(run["override_share"], np.mean(v[first] < 9.0 - 0.1), rtol=1e-6)
  assert run["fail_safe_count"] == 1 and whole["fail_safe_count"] == 1
  assert run["peak_decel"] == 0.0 and run["peak_jerk"] == 0.0  # cruise: a = 0 throughout
  assert whole["peak_jerk"] > 100.0  # the step to 9 m/s after the run
  gap = box[0, 0] - 0.5 - (x[first] + veh.front_overhang)
  np.testing.assert_allclose(run["min_clearance"], gap.min(), atol=2e-3)
  # A road user 0.2 m into the car's back, all along: moving, not front.
  behind = np.stack([x - veh.rear_overhang - 0.3, 0 * x, 0 * x, 0 * x + 1.0, 0 * x + 1.0], -1)
  road_user = traffic.Trajectory(
    boxes=jnp.asarray(behind[::5][:, None], jnp.float32),
    speed=jnp.zeros((80, 1)),
    yaw_rate=jnp.zeros((80, 1)),
    valid=jnp.ones((80, 1), bool),
    t0=jnp.asarray(0.01),
    dt=jnp.asarray(0.05),
  )
  m = _metrics_until(rec, road_user, veh, 9.0, until=2.0)
  assert bool(m["collision_moving"]) and not bool(m["collision_front"])
