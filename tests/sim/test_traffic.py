"""Moving road users in the closed loop: the scripted truth against a fine numpy integration,
the sampled truth's interpolation, what the filter is told, and closed loops among traffic."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_runs

import jax_acc
from jax_acc.core import prediction
from jax_acc.sim import loop, metrics, traffic
from jax_acc.sim.params import SimParams

VEH = jax_acc.VehicleParams.passenger()
PARAMS = jax_acc.ACCParams()


def _scripts():
  """Every behaviour of the module, and turning / braking / starting rows with several phases."""
  rows = [
    traffic.constant([10.0, 0.0, 0.3, 4.5, 1.8], 5.0),
    traffic.turning([0.0, 5.0, 0.0, 4.5, 1.8], 5.0, 0.2),
    traffic.braking([20.0, 0.0, 0.0, 4.5, 1.8], 8.0, 1.0, 4.0),
    traffic.crossing([30.0, -3.0, math.pi / 2, 0.5, 0.5], 2.0),
    traffic.oncoming(50.0, 0.0, 6.0),
    traffic.cutting_in([0.0, -3.5, 0.0, 4.5, 1.8], 10.0, 1.0, 3.5, 2.0),
    # starts at 1 m/s, speeds up while turning, turns back, brakes to a stop while turning
    traffic._row(
      [5.0, 5.0, -1.0, 4.0, 2.0],
      1.0,
      [(0.5, 6.0, 2.0, 0.3), (3.0, 6.0, 1.0, -0.4), (6.0, 0.0, 3.0, 0.5)],
    ),  # fmt: skip
  ]
  return rows, traffic.Script.stack(rows, capacity=8)


def _reference_render(script, duration, dt, h=1e-3):
  """(T, K, 3) poses and (T, K) speeds of the script's rules by the midpoint rule at step ``h``
  in float64 (straight chords, not the renderer's arcs)."""
  s = {k: np.asarray(v, np.float64) for k, v in vars(script).items()}
  x, y, yaw = s["boxes"][:, 0].copy(), s["boxes"][:, 1].copy(), s["boxes"][:, 2].copy()
  v = s["speed"].copy()
  every = round(dt / h)
  poses, speeds = [], []
  for step in range(round(duration / h) + 1):
    if step % every == 0:
      poses.append(np.stack([x, y, yaw], -1))
      speeds.append(v.copy())
    t = step * h
    started = s["phase_time"] <= t  # (K, P): the phase in force is the last one started
    p = np.maximum(started.sum(-1) - 1, 0)
    take = lambda name: np.take_along_axis(s[f"phase_{name}"], p[:, None], -1)[:, 0]
    before = ~started[:, 0]
    target = np.where(before, v, take("speed"))
    accel = np.where(before, 1.0, take("accel"))
    rate = np.where(before, 0.0, take("yaw_rate"))
    v_next = v + np.clip(target - v, -accel * h, accel * h)
    turn = np.where((v > 0) | (v_next > 0), rate, 0.0) * h
    v_mid, yaw_mid = 0.5 * (v + v_next), yaw + 0.5 * turn  # the midpoint rule
    x += v_mid * np.cos(yaw_mid) * h
    y += v_mid * np.sin(yaw_mid) * h
    yaw += turn
    v = v_next
  return np.array(poses), np.array(speeds)


@functools.cache
def _rendered():
  _, script = _scripts()
  return script, jax.jit(lambda s: traffic.render(s, 10.0))(script)


def test_render_matches_a_fine_integration_of_the_same_rules():
  """Over 10 s of every behaviour, the rendered float32 truth (5 arcs per 50 ms sample) is within
  3 mm, 0.1 mrad and 1e-4 m/s of the midpoint rule at 1 ms in float64 (measured: 1.0 mm, 0.02 mrad,
  1.4e-5 m/s); the behaviours do what they are named for."""
  script, traj = _rendered()
  poses, speeds = _reference_render(script, 10.0, 0.05)
  assert traj.boxes.shape == (201, 8, 5)
  k = 7  # the stacked rows
  np.testing.assert_allclose(np.asarray(traj.boxes[:, :k, :2]), poses[:, :k, :2], atol=3e-3)
  np.testing.assert_allclose(np.asarray(traj.boxes[:, :k, 2]), poses[:, :k, 2], atol=1e-4)
  np.testing.assert_allclose(np.asarray(traj.speed[:, :k]), speeds[:, :k], atol=1e-4)
  end = np.asarray(traj.boxes[-1])
  assert end[0, :2] == pytest.approx([10 + 50 * math.cos(0.3), 50 * math.sin(0.3)], abs=1e-3)
  # On its circle of radius v / w = 25 m about (0, 30), turned by w t = 2 rad.
  assert np.hypot(end[1, 0], end[1, 1] - 30.0) == pytest.approx(25.0, abs=1e-3)
  assert end[1, 2] == pytest.approx(2.0, abs=1e-4)  # float32 sums of 1000 turns
  assert end[2, 0] == pytest.approx(20.0 + 8.0 + 8.0**2 / 8.0, abs=1e-3)  # 1 s, then v^2 / 2a
  assert end[3, 1] == pytest.approx(-3.0 + 1.4 * (8.0 - 0.35), abs=1e-3)  # stands 2 s, 0.7 s ramp
  assert end[4, :3] == pytest.approx([50.0 - 60.0, 0.0, math.pi], abs=1e-3)
  assert end[5, 1] == pytest.approx(0.0, abs=0.05) and end[5, 2] == pytest.approx(0.0, abs=1e-5)
  assert float(traj.speed[-1, 6]) == 0.0  # stopped, and no longer turning
  assert not np.asarray(traj.valid[:, 7]).any()  # the padding slot


def test_interpolation_between_samples_and_validity():
  boxes = np.zeros((3, 2, 5))
  boxes[..., 3:] = 1.0
  boxes[:, 0, :3] = [[0.0, 0.0, math.pi - 0.1], [1.0, 2.0, -math.pi + 0.1], [3.0, 2.0, -math.pi]]
  valid = np.array([[True, True], [True, False], [True, True]])
  traj = traffic.Trajectory(
    boxes=jnp.asarray(boxes),
    speed=jnp.asarray([[1.0, 0.0], [3.0, 0.0], [5.0, 0.0]]),
    yaw_rate=jnp.zeros((3, 2)),
    valid=jnp.asarray(valid),
    t0=jnp.asarray(2.0),
    dt=jnp.asarray(0.5),
  )
  at = jax.jit(traj.at)(jnp.asarray([2.0, 2.25, 2.5, 2.875, 3.0, 1.9, 3.1]))
  b = np.asarray(at.boxes[:, 0])
  np.testing.assert_allclose(b[[0, 2, 4]], boxes[:, 0], atol=1e-12)  # the samples themselves
  np.testing.assert_allclose(b[1, :2], [0.5, 1.0])
  # The yaw goes the short way round, through pi, not back through 0.
  assert np.cos(b[1, 2]) == pytest.approx(-1.0, abs=1e-12)
  np.testing.assert_allclose(b[3, :2], [1.0 + 0.75 * 2.0, 2.0])
  np.testing.assert_allclose(np.asarray(at.speed[:, 0])[:5], [1.0, 2.0, 3.0, 4.5, 5.0])
  np.testing.assert_array_equal(np.asarray(at.valid[:, 0]), [1, 1, 1, 1, 1, 0, 0])
  np.testing.assert_array_equal(np.asarray(at.valid[:, 1]), [0, 0, 0, 0, 0, 0, 0])  # slot 1 is
  # missing at the middle sample, so at every time next to it
  assert float(traj.end_time) == 3.0


# One compiled program each (eager calls compile every operation on its own); times as arrays.
_at_jit = jax.jit(lambda traj, t: traj.at(t))
_at = lambda traj, t: _at_jit(traj, jnp.asarray(t, jnp.float32))
_observe_jit = jax.jit(traffic.observe, static_argnums=2)
_observe = lambda traj, t, p="ctrv": _observe_jit(traj, jnp.asarray(t, jnp.float32), p)
_predict = jax.jit(prediction.predict_boxes)


def test_what_the_filter_is_told():
  """With "ctrv" the filter is told the box now with its heading's velocity and its yaw rate: its prediction is the truth
  while a phase lasts (within the sampled truth's interpolation, 1e-3 m) and wrong after a
  change (a braking lead is predicted 4.5 m further on); "static": no motion."""
  script, traj = _rendered()
  told = _observe(traj, 3.0)
  truth = _at(traj, 3.0)
  np.testing.assert_array_equal(np.asarray(told.boxes), np.asarray(truth.boxes))
  yaw = np.asarray(truth.boxes[:, 2])
  velocity = np.asarray(truth.speed)[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
  np.testing.assert_allclose(np.asarray(told.motion.velocity), velocity, rtol=1e-6)
  for tau in (0.5, 1.7, 3.0):
    ahead = _predict(told.boxes, told.motion, jnp.asarray(tau))
    later = _at(traj, 3.0 + tau).boxes
    np.testing.assert_allclose(np.asarray(ahead[:2]), np.asarray(later[:2]), atol=1e-3)  # phases
  before = _observe(traj, 0.5)  # the lead still at 8 m/s, brakes at 1 s
  ahead = _predict(before.boxes, before.motion, jnp.asarray(3.5))
  assert float(ahead[2, 0] - _at(traj, 4.0).boxes[2, 0]) == pytest.approx(
    8.0 * 3.5 - (8.0 * 0.5 + 8.0), abs=1e-3
  )
  still = _observe(traj, 3.0, "static")
  assert still.motion is None
  np.testing.assert_array_equal(np.asarray(still.boxes), np.asarray(truth.boxes))
  with pytest.raises(ValueError, match="prediction must be one of"):
    traffic.observe(traj, 3.0, "psychic")
  with pytest.raises(ValueError, match="prediction must be one of"):
    SimParams(prediction="psychic")
  # A run longer than the truth would be told free road after it ends: refused.
  with pytest.raises(ValueError, match=r"trajectory ends at 10.00 s, before the run's 10.05 s"):
    loop.simulate(jax_acc.State(v=1.0), traj, VEH, PARAMS, SimParams(), "none", 10.01)


def test_the_oracle_is_told_the_truth():
  """ "oracle": the boxes now and the trajectory's own samples as explicit poses with their
  times; interpolated (numpy, yaw unwrapped) at t + tau they are the truth there, braking lead
  and cut-in included (to float32 round-off, 1e-4 m); a road user that leaves the trajectory is
  held where it was last seen, one that has not entered yet takes its first pose."""
  _, traj = _rendered()
  told = jax.jit(lambda tr: traffic.observe(tr, 3.0, "oracle"))(traj)
  np.testing.assert_array_equal(np.asarray(told.boxes), np.asarray(_at(traj, 3.0).boxes))
  times = np.asarray(told.motion.time - told.motion.now, np.float64)
  pose = np.asarray(told.motion.pose, np.float64)
  for tau in (0.0, 0.37, 1.7, 2.05, 4.0):
    truth = np.asarray(_at(traj, 3.0 + tau).boxes)
    for k in np.nonzero(np.asarray(told.valid))[0]:
      yaw = np.unwrap(pose[:, k, 2])
      got = [np.interp(tau, times, pose[:, k, 0]), np.interp(tau, times, pose[:, k, 1])]
      np.testing.assert_allclose(got, truth[k, :2], atol=1e-4, err_msg=(tau, k))
      turn = np.interp(tau, times, yaw) - truth[k, 2]
      assert abs(math.remainder(turn, 2 * math.pi)) < 1e-5, (tau, k)
  # Leaving and entering: slot 0 valid over samples 2..5 only.
  valid = np.zeros(np.asarray(traj.valid).shape, bool)
  valid[2:6, 0] = True
  short = dataclasses.replace(traj, valid=jnp.asarray(valid))
  held = np.asarray(traffic.oracle_poses(short, 0.0).pose[:, 0])
  boxes = np.asarray(traj.boxes[:, 0, :3])
  np.testing.assert_array_equal(held[6:], np.broadcast_to(boxes[5], held[6:].shape))
  np.testing.assert_array_equal(held[:2], np.broadcast_to(boxes[2], held[:2].shape))
  np.testing.assert_array_equal(held[2:6], boxes[2:6])


def test_script_rows_reject_bad_input():
  with pytest.raises(ValueError, match="sizes > 0"):
    traffic.constant([0.0, 0.0, 0.0, 0.0, 1.0], 1.0)
  with pytest.raises(ValueError, match="speed must be >= 0"):
    traffic.constant([0.0, 0.0, 0.0, 1.0, 1.0], -1.0)
  with pytest.raises(ValueError, match="must not decrease"):
    traffic._row([0.0, 0.0, 0.0, 1.0, 1.0], 1.0, [(2.0, 1.0, 1.0, 0.0), (1.0, 1.0, 1.0, 0.0)])
  with pytest.raises(ValueError, match="do not fit"):
    traffic.Script.stack([traffic.constant([0.0, 0.0, 0.0, 1.0, 1.0], 1.0)] * 3, capacity=2)


# Closed loops among traffic: the ego starts at the origin heading +x and the operator tracks
# y = 0 at the start speed, 8 s. Each scene one road user (capacity 2).
_SCENES = {
  # a car comes down the ego's lane at 5 m/s: the filter stops the ego, the car then runs into it
  "oncoming": (5.0, traffic.oncoming(40.0, 0.0, 5.0)),
  # a lead car 15 m ahead (centres) at the ego's 8 m/s brakes to a stop at 8 m/s^2 at t = 2 s
  "braking lead": (8.0, traffic.braking([15.0, 0.0, 0.0, 4.5, 1.8], 8.0, 2.0, 8.0)),
}


@functools.cache
def _traffic_runs(controller, prediction="ctrv"):
  """Records (stacked over ``_SCENES``) and metrics of the closed loops, one compiled vmap."""
  speeds = jnp.asarray([v for v, _ in _SCENES.values()], jnp.float32)
  scripts = [traffic.Script.stack([row], capacity=2, phases=1) for _, row in _SCENES.values()]
  script = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scripts)

  def run(v, script):
    truth = traffic.render(script, 8.0)
    sim = SimParams(operator_v_des=v, prediction=prediction)
    rec = loop.simulate(jax_acc.State(v=v), truth, VEH, PARAMS, sim, controller, 8.0)
    return rec, metrics.closed_loop_metrics(rec, truth, VEH, v)

  return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(run))(speeds, script))


def test_the_acc_never_moves_into_traffic_and_no_filter_does():
  """With the constant speed and yaw rate prediction the ACC stops for the oncoming car, which
  then hits it standing (passive safety: counted apart), and stops behind the braking lead
  without contact; without a filter the ego drives into both while moving."""
  _, acc = _traffic_runs("acc")
  _, none = _traffic_runs("none")
  names = list(_SCENES)
  assert not acc["collision_moving"].any(), names
  assert acc["collision_standing"].tolist() == [True, False]
  assert acc["collision"].tolist() == [True, False]
  assert none["collision_moving"].all()
  assert not none["collision_standing"].any()
  # The ACC stood at the contact with the oncoming car, and came to rest behind the lead.
  assert acc["stopped"].all()
  assert acc["min_clearance"][1] > 0.2
  # Told the true future (explicit poses, "oracle"): the same outcome, no moving contact.
  _, oracle = _traffic_runs("acc", "oracle")
  assert not oracle["collision_moving"].any() and oracle["stopped"].all()
  assert oracle["collision_standing"].tolist() == [True, False]


def test_the_paper_scenario_as_standing_traffic_gives_the_paper_run():
  """The paper's boxes as standing road users (a Trajectory: the filter is told a zero motion)
  drive the paper's closed loop bit for bit, the reproduced result included. (The static run's
  collision search is the CPU kernel where it builds, this one's the JAX search: they agree at
  every step of this run.)"""
  static, hit = paper_runs.paper_run("acc")
  standing, _ = paper_runs.paper_run("acc", standing_traffic=True)
  for name in ("x", "y", "theta", "v", "v_cmd", "s_safe", "fail_safe", "fail_safe_cause"):
    np.testing.assert_array_equal(getattr(standing, name), getattr(static, name), err_msg=name)
  assert not hit.any() and static.v.min() < 1e-3  # the paper's run: no contact, a standstill
  truth = paper_runs.paper_world(standing_traffic=True)
  m = jax.jit(metrics.closed_loop_metrics)(standing, truth, VEH, 5.0)
  assert not bool(m["collision"]) and bool(m["stopped"])
