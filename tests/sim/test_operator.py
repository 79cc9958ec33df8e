"""Simulated operators (jax_acc.sim.operator) and link/sensor/perception faults (jax_acc.sim.faults)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jax_acc
from jax_acc.sim import faults, metrics, operator
from jax_acc.sim import loop as simulation
from jax_acc.sim.faults import Faults
from jax_acc.sim.operator import Operator
from jax_acc.sim.params import SimParams

VEH = jax_acc.VehicleParams.passenger()
SIM = SimParams()
PARAMS = jax_acc.ACCParams()
NO_OBS = jax_acc.Obstacles.from_boxes(np.zeros((0, 5)), capacity=1)


def test_path_frame_straight_is_world_frame():
  s, d, psi = operator.path_frame(3.0, -1.5, 0.4, 0.0)
  np.testing.assert_allclose([s, d, psi], [3.0, -1.5, 0.4], atol=1e-6)


@pytest.mark.parametrize("kappa", [0.05, -0.05])
def test_path_frame_on_and_beside_an_arc(kappa):
  radius = 1.0 / kappa
  for s_true, d_true in [(5.0, 0.0), (20.0, 1.5), (40.0, -2.0)]:
    phi = s_true * kappa
    # Point on the circle of centre (0, R) at arc length s, then d along the left normal.
    x = radius * math.sin(phi) - d_true * math.sin(phi)
    y = radius * (1 - math.cos(phi)) + d_true * math.cos(phi)
    s, d, psi = operator.path_frame(x, y, phi + 0.1, kappa)
    np.testing.assert_allclose([s, d, psi], [s_true, d_true, 0.1], atol=2e-4)


def test_path_frame_tiny_curvature_tends_to_straight():
  s, d, psi = operator.path_frame(30.0, 2.0, 0.0, 1e-9)
  np.testing.assert_allclose([s, d, psi], [30.0, 2.0, 0.0], atol=1e-4)


def _steer_series(op, seconds=30.0):
  plant = jax_acc.State(v=5.0)
  step = jax.jit(lambda t, d: operator.steering(t, plant, d, op, VEH, SIM))
  out, delta = [], 0.0
  for k in range(int(seconds / operator.OPERATOR_DT)):
    delta = step(k * operator.OPERATOR_DT, delta)
    out.append(float(delta))
  return np.array(out)


def test_random_steering_stays_within_rate_and_amplitude():
  rate = 0.6 * PARAMS.ddelta_max
  op = Operator(
    kind=operator.RANDOM,
    v_des=5.0,
    rate_limit=rate,
    random_amplitude=0.4,
    random_weights=jnp.array([0.5, 0.3, 0.2]),
    random_freqs=jnp.array([0.3, 0.7, 1.0]),
    random_phases=jnp.array([0.0, 1.0, 2.0]),
  )
  deltas = _steer_series(op)
  rates = np.abs(np.diff(deltas)) / operator.OPERATOR_DT
  assert rates.max() <= rate * (1 + 1e-5)
  assert rates.max() >= 0.5 * rate  # it does use the envelope
  assert np.abs(deltas).max() <= 0.4 + 1e-6


def test_swerve_turns_toward_its_target_after_swerve_time():
  op = Operator(
    kind=operator.SWERVE,
    v_des=5.0,
    rate_limit=PARAMS.ddelta_max,
    swerve_time=1.0,
    swerve_target=jnp.array([20.0, 6.0]),
  )
  deltas = _steer_series(op, seconds=2.0)
  k = int(1.0 / operator.OPERATOR_DT)
  np.testing.assert_allclose(deltas[: k - 1], 0.0, atol=1e-6)  # tracking y = 0 from y = 0
  assert deltas[k + 10] > 0.05  # target is to the left
  rates = np.abs(np.diff(deltas)) / operator.OPERATOR_DT
  assert rates.max() <= PARAMS.ddelta_max * (1 + 1e-5)


def _run(op=None, fl=None, controller="none", duration=12.0, obstacles=NO_OBS, sim=SIM, v0=5.0):
  rec = jax.jit(
    lambda: simulation.simulate(
      jax_acc.State(v=v0), obstacles, VEH, PARAMS, sim, controller, duration, None, op, fl
    )
  )()
  return jax.tree_util.tree_map(np.asarray, rec)


def test_tracker_follows_a_curved_reference():
  kappa = 0.02
  rec = _run(Operator.tracking(SIM, path_curvature=kappa), duration=20.0)
  s, d, psi = operator.path_frame(rec.x, rec.y, rec.theta, kappa)
  late = rec.t > 5.0
  # Steady offset L kappa lr = 0.062 m (module docstring of jax_acc.sim.operator).
  assert np.abs(np.asarray(d)[late]).max() < 0.08
  assert np.asarray(s)[-1] > 90.0  # 20 s at 5 m/s along the arc


def test_lane_point_hand_cases():
  """The point a distance further along a polyline than the nearest one: on a segment, round a
  corner (arc length counted along both legs), and beyond the last vertex (straight on)."""
  lane = jnp.asarray([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
  point = jax.jit(operator.lane_point)
  np.testing.assert_allclose(point(lane, 3.0, 1.0, 2.0), [5.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(point(lane, 8.0, -0.5, 5.0), [10.0, 3.0], atol=1e-6)
  np.testing.assert_allclose(point(lane, 10.5, 9.0, 4.0), [10.0, 13.0], atol=1e-6)
  np.testing.assert_allclose(point(lane, -3.0, 0.0, 1.0), [1.0, 0.0], atol=1e-6)


def test_lane_operator_follows_a_curved_polyline():
  """``LANE`` on a circle of radius 50 m given as a 5-degree polyline (the way a recorded lane
  comes): after 5 s the car keeps within 0.3 m of the circle (measured 0.19 m: pure pursuit
  cuts the corner a little) and has gone round about 90 m at 5 m/s."""
  radius, angles = 50.0, np.radians(np.arange(0.0, 181.0, 5.0))
  lane = np.stack([radius * np.sin(angles), radius * (1.0 - np.cos(angles))], -1)
  op = Operator(kind=jnp.int32(operator.LANE), v_des=5.0, rate_limit=SIM.operator_steer_rate)
  rec = _run(op.replace(lane=jnp.asarray(lane, jnp.float32)), duration=20.0)
  off = np.hypot(rec.x, rec.y - radius) - radius
  assert np.abs(off[rec.t > 5.0]).max() < 0.3, np.abs(off[rec.t > 5.0]).max()  # measured 0.19
  assert radius * np.arctan2(rec.x[-1], radius - rec.y[-1]) > 90.0


def test_default_operator_is_the_paper_tracker():
  a = _run(duration=3.0)
  b = _run(Operator.tracking(SIM), Faults(), duration=3.0)
  for field in dataclasses.fields(a):
    np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name), field.name)


def test_dropout_holds_last_command_then_times_out_to_a_stop():
  fl = Faults(drop_time=2.0, drop_duration=3.0)
  rec = _run(None, fl, duration=8.0)
  t, link = rec.t, rec.v_des_link
  # Commands sent in [2, 5) are lost: the 2.0 s command was the last received (zero latency);
  # after 0.5 s more without one (link_timeout) the vehicle takes v_des = 0.
  np.testing.assert_allclose(link[t < 2.5], 5.0)
  assert np.all(link[(t > 2.56) & (t < 4.98)] == 0.0)
  np.testing.assert_allclose(link[t > 5.05], 5.0)
  moving = rec.v > 0.01
  assert not moving[(t > 3.4) & (t < 5.0)].any()  # the plant stopped, then restarts
  assert moving[-1]


def test_latency_spike_freezes_commands_then_catches_up():
  op = Operator(
    kind=operator.RANDOM,
    v_des=5.0,
    rate_limit=PARAMS.ddelta_max,
    random_amplitude=0.3,
    random_freqs=jnp.array([1.0, 1.0, 1.0]),
  )
  fl = Faults(spike_time=1.0, spike_duration=1.0, spike_latency=0.3)
  base = _run(op, None, duration=3.0)
  spiked = _run(op, fl, duration=3.0)
  t = base.t
  # Before the spike identical; commands sent from 1.0 s arrive 0.3 s late, so the vehicle
  # holds the 0.98 s command until ~1.3 s; after 2.3 s it is again identical.
  before, after = t < 1.0, t > 2.35
  np.testing.assert_array_equal(spiked.delta_cmd[before], base.delta_cmd[before])
  np.testing.assert_allclose(spiked.delta_cmd[after], base.delta_cmd[after], atol=1e-6)
  held = (t > 1.06) & (t < 1.28)
  assert np.ptp(spiked.delta_cmd[held]) == 0.0
  assert np.ptp(base.delta_cmd[held]) > 0.01


def test_measurement_noise_statistics_and_batching_invariance():
  fl = Faults(speed_noise=0.2, accel_noise=0.5, key=jax.random.PRNGKey(3))
  steps = jnp.arange(4000)
  v, a = jax.vmap(lambda k: faults.measure(5.0, 0.0, k, fl))(steps)
  assert abs(float(jnp.mean(v)) - 5.0) < 0.02 and abs(float(jnp.std(v)) - 0.2) < 0.01
  assert abs(float(jnp.std(a)) - 0.5) < 0.03
  single = faults.measure(5.0, 0.0, 17, fl)
  assert float(single[0]) == float(v[17]) and float(single[1]) == float(a[17])
  np.testing.assert_array_equal(faults.measure(0.0, 0.0, 5, Faults(speed_noise=0.0))[0], 0.0)


def test_perception_misses():
  obs = jax_acc.Obstacles.from_boxes(np.tile([[10.0, 0.0, 0.0, 1.0, 1.0]], (4, 1)), capacity=6)
  fl = Faults(miss_prob=0.3, miss_time=5.0, miss_duration=1.0, key=jax.random.PRNGKey(1))
  seen = jax.vmap(lambda k: faults.perceive(obs, 0.1 * k, k, fl).valid)(jnp.arange(40))
  seen = np.asarray(seen)  # t = 0 .. 3.9 s: before the window
  assert not seen[:, 4:].any()  # padding stays padding
  miss_rate = 1.0 - seen[:, :4].mean()  # 160 draws, std 0.036
  assert 0.15 < miss_rate < 0.45
  late = jax.vmap(lambda k: faults.perceive(obs, 5.0 + 0.01 * k, k, fl).valid)(jnp.arange(50))
  assert not np.asarray(late).any()  # every obstacle missed in [5, 6)


def test_acc_brakes_for_an_obstacle_it_starts_seeing_late():
  """A box on the path, 16 m ahead, invisible for the first 2 s: the ACC sees nothing during the
  miss (its speed is the unfiltered run's), brakes later than with the box in sight, and still
  stops short of it."""
  obs = jax_acc.Obstacles.from_boxes(np.array([[16.0, 0.0, 0.0, 2.0, 2.0]]), capacity=2)
  run = jax.jit(
    lambda fl: simulation.simulate(
      jax_acc.State(v=5.0), obs, VEH, PARAMS, SIM, "acc", 8.0, None, None, fl
    )
  )
  missed, seen = (
    jax.tree_util.tree_map(np.asarray, run(fl))
    for fl in (Faults(miss_time=0.0, miss_duration=2.0), Faults())
  )
  free = _run(None, None, "none", 8.0, obs)
  during = missed.t < 2.0
  # In sight, the ACC brakes within the first 2 s (measured: below 4.9 m/s at 1.51 s) ...
  assert seen.v[during].min() < 4.5
  # ... missed, it drives as if there were no filter until the box appears,
  # (the ACC's free-road command is within 1e-4 m/s of v_des: measured 8.6e-6)
  np.testing.assert_allclose(missed.v[during], free.v[during], atol=1e-4)
  # (s_safe stays at its free-road reach while missed; in sight it falls to under 2 m)
  np.testing.assert_allclose(missed.s_safe[during], missed.s_safe[0], atol=1e-4)
  assert seen.s_safe[during].min() < missed.s_safe[0] - 3.0
  # ... and stops later (measured 11.69 m against 11.13 m in sight), short of the box.
  assert missed.x[-1] > seen.x[-1] + 0.3
  for rec in (missed, seen):
    hit = np.asarray(metrics.body_collisions(rec.x, rec.y, rec.theta, obs.boxes, obs.valid, VEH))
    assert not hit.any() and rec.v[-1] < 0.01
