"""Closed-loop simulation: plant, operator and link against hand-derived cases, the controller
variants of the one loop, the paper's result."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_runs

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics, operator, scenarios
from jax_acc.sim.params import SimParams
from jax_acc.sim.plant import plant_step

VEH = jax_acc.VehicleParams.passenger()
SIM = SimParams()
PARAMS = jax_acc.ACCParams()


def _run_plant(pose, v_cmd, delta_cmd, steps, veh=VEH):
  """(steps + 1, 5) plant states ``[x, y, theta, delta, v]`` from ``pose`` and the (steps,)
  realised accelerations."""
  step = jax.jit(lambda s: plant_step(s, v_cmd, delta_cmd, veh, SIM))
  state = jax_acc.State(**dict(zip(("x", "y", "theta", "delta", "v"), pose)))
  traj, accel = [pose], []
  for _ in range(steps):
    state = step(state)
    traj.append(
      [float(state.x), float(state.y), float(state.theta), float(state.delta), float(state.v)]
    )
    accel.append(float(state.a))
  return np.array(traj, float), np.array(accel)


def test_plant_straight_run():
  traj, _ = _run_plant((0.0, 0.0, 0.0, 0.0, 5.0), 5.0, 0.0, 300)
  np.testing.assert_allclose(traj[-1, 0], 5.0 * 3.0, atol=1e-3)
  np.testing.assert_allclose(traj[:, 1], 0.0, atol=1e-6)


def test_plant_constant_steer_circle_has_predicted_radius():
  delta = 0.3
  beta = math.atan(VEH.lr * math.tan(delta) / (VEH.lf + VEH.lr))
  radius = VEH.lr / math.sin(beta)  # CoM path radius of the kinematic bicycle
  traj, _ = _run_plant((0.0, 0.0, 0.0, delta, 3.0), 3.0, delta, 2000)
  # Centre of the circle: left of the initial course theta + beta.
  cx, cy = -radius * math.sin(beta), radius * math.cos(beta)
  dist = np.hypot(traj[:, 0] - cx, traj[:, 1] - cy)
  # Forward Euler at 10 ms drifts outward by O(dt) per revolution: 0.3% over ~1.6 turns here.
  np.testing.assert_allclose(dist, radius, rtol=3e-3)
  assert np.ptp(traj[:, 0]) > 1.9 * radius  # it went round


def test_plant_rate_limits():
  traj, accel = _run_plant((0.0, 0.0, 0.0, 0.0, 5.0), 0.0, 0.5, 100)
  # Steering moves at 90 deg/s until it reaches the command.
  rate = np.diff(traj[:, 3]) / simulation.PLANT_DT
  np.testing.assert_allclose(rate[:30], math.radians(90.0), rtol=1e-5)
  assert abs(traj[-1, 3] - 0.5) < 1e-6
  # Braking from 5 m/s to a command of 0 is clamped at -8 m/s^2: 0.625 s, then standstill.
  np.testing.assert_allclose(accel[:62], -8.0, rtol=1e-5)
  assert traj[-1, 4] == 0.0 and np.all(traj[:, 4] >= 0.0)
  _, accel_up = _run_plant((0.0, 0.0, 0.0, 0.0, 0.0), 5.0, 0.0, 50)
  np.testing.assert_allclose(accel_up[:50], 4.0, rtol=1e-5)


def _steer(plant, sim=SIM):
  """The paper's operator (tracks y = 0) after one 20 ms step from the command 0."""
  return float(operator.steering(0.0, plant, 0.0, operator.Operator.tracking(sim), VEH, sim))


def _with_latency(steps):
  """SIM with a latency of ``steps`` operator steps (a float32 leaf: one compiled program)."""
  return SIM.replace(latency=jnp.float32(steps * simulation.OPERATOR_DT))


_pass_through_jit = jax.jit(
  lambda i, sim: simulation.simulate(i, jax_acc.Obstacles.empty(1), VEH, PARAMS, sim, "none", 20.0)
)


def _pass_through(initial, sim):
  """The pass-through loop of the tests (20 s, no obstacles; one program for every latency)."""
  return jax.tree_util.tree_map(np.asarray, _pass_through_jit(initial, sim))


def test_operator_steering_rate_clamp_and_convergence():
  start = jax_acc.State(y=1.5, v=5.0)
  step = SIM.operator_steer_rate * simulation.OPERATOR_DT
  assert _steer(start) == pytest.approx(-step, rel=1e-5)  # steers right, clamped at 60 deg/s
  # Closed loop with the plant: the offset decays and the car settles on y = 0.
  out = _pass_through(start, _with_latency(0))
  assert abs(out.y[-1]) < 0.02 and abs(out.theta[-1]) < 0.01
  assert np.max(np.abs(np.diff(out.delta_op))) <= step + 1e-6


def test_pass_through_commands_what_the_link_delivers_and_the_first_at_t0():
  """The pass-through controller commands the operator's steering as the link delivers it, held
  between control instants: the command sent at operator step j (record sample 2j) reaches the
  vehicle ``latency`` later. With zero latency the operator's first command, sent at t = 0,
  drives the plant from t = 0 (hand-checked: the operator's first step is its 60 deg/s clamp,
  the plant's steering moves toward it at its own 90 deg/s)."""
  start = jax_acc.State(y=1.5, v=5.0)
  for latency_steps in (0, 5):
    rec = _pass_through(start, _with_latency(latency_steps))
    p = np.arange(0, len(rec.t), 5)  # controller instants (plant steps)
    sent = 2 * (p // 2 - latency_steps)  # sample of the operator step that reaches the vehicle
    ok = sent >= 0
    np.testing.assert_array_equal(rec.delta_cmd[p[ok]], rec.delta_op[sent[ok]])
    np.testing.assert_array_equal(rec.delta_cmd[p[~ok]], 0.0)  # the steering held before t = 0
    held = np.repeat(rec.delta_cmd[p], 5)  # held over each controller period
    np.testing.assert_array_equal(rec.delta_cmd, held)
    np.testing.assert_array_equal(rec.v_cmd, np.float32(SIM.operator_v_des))
  rec = _pass_through(start, _with_latency(0))
  first = -SIM.operator_steer_rate * simulation.OPERATOR_DT
  assert rec.delta_op[0] == pytest.approx(first, rel=1e-6)
  assert rec.delta_cmd[0] == rec.delta_op[0]  # received at t = 0
  # The plant's first step moves its steering at 90 deg/s toward it (it was 0).
  assert rec.delta[0] == pytest.approx(-SIM.plant_steer_rate * simulation.PLANT_DT, rel=1e-6)


def test_operator_feedback_linearisation_law():
  # The chosen slip angle makes the look-ahead error decay at the commanded rate exactly.
  plant = jax_acc.State(y=0.7, theta=0.1, v=4.0)
  sim = SIM.replace(operator_steer_rate=100.0)  # no rate clamp: see the raw law
  delta = _steer(plant, sim)
  beta = math.atan(VEH.lr * math.tan(delta) / (VEH.lf + VEH.lr))
  y, th, v = plant.y, plant.theta, plant.v
  look = SIM.operator_lookahead
  e_dot = v * math.sin(th + beta) + look * math.cos(th) * v * math.sin(beta) / VEH.lr
  target = -SIM.operator_gain_lateral * (y + look * math.sin(th)) - (
    SIM.operator_gain_heading * v * math.sin(th)
  )
  assert e_dot == pytest.approx(target, rel=1e-4)


def _paper_run(controller):
  return paper_runs.paper_run(controller)


def _min_speed_near(rec, x_obstacle):
  m = (rec.x > x_obstacle - 8.0) & (rec.x < x_obstacle + 2.0)
  return rec.v[m].min()


def test_paper_acc_result():
  """The paper's figure: about 5, 4 and 2 m/s near obstacles 1-3, then a standstill before
  obstacle 4. Measured here: 5.00 / 3.81 / 2.22 m/s and x = 65.35 m (the operator starts on
  y = 0 with the initial steering, so the t = 0 link fix left it unchanged); the bounds hold
  these to 0.05 m/s and 0.1 m (float32 closed loop; a change of the method that moves them is a
  change of the reproduced result, to be stated in docs/method.md)."""
  rec, hit = _paper_run("acc")
  assert not hit.any()
  assert _min_speed_near(rec, 17.5) >= 4.95  # keeps 5 m/s past obstacle 1
  assert _min_speed_near(rec, 35.0) == pytest.approx(3.81, abs=0.05)  # near 2 (paper: about 4)
  assert _min_speed_near(rec, 52.5) == pytest.approx(2.22, abs=0.05)  # near 3 (paper: about 2)
  stopped = rec.v < 1e-3
  assert stopped.any()
  x_stop = rec.x[np.argmax(stopped)]
  assert x_stop == pytest.approx(65.35, abs=0.1)  # standstill before obstacle 4
  assert rec.x[-1] == pytest.approx(x_stop, abs=0.05)  # and it stays there
  # Steering is never touched by the ACC: at each controller instant (every 5th plant step) the
  # plant is commanded exactly the operator's latest steering.
  np.testing.assert_array_equal(rec.delta_cmd[::5], rec.delta_op[::5])


def test_paper_mpc_result():
  rec, hit = _paper_run("mpc")
  assert not hit.any()
  for x_obstacle in (17.5, 35.0, 52.5):  # keeps 5 m/s past obstacles 1-3
    assert _min_speed_near(rec, x_obstacle) >= 4.8
  # Obstacle 4 is passed with a steering intervention: the plant is commanded away from the
  # operator's steering, and the car leaves the reference line to pass the box.
  near4 = (rec.x > 60.0) & (rec.x < 72.0)
  assert np.max(np.abs(rec.delta_cmd[near4] - rec.delta_op[near4])) > 0.02
  assert rec.x.max() > 75.0
  stopped = rec.v < 1e-3
  assert stopped.any()
  x_stop = rec.x[np.argmax(stopped)]
  assert 94.0 <= x_stop <= 106.0  # standstill before obstacle 5


def test_paper_no_filter_collides():
  rec, hit = _paper_run("none")
  assert hit.any()
  assert rec.v.min() > 4.99


def test_rc_course_acc_runs_without_collision():
  sc = scenarios.rc_course()
  obs = jax_acc.Obstacles.from_boxes(sc.boxes, capacity=sc.capacity)
  out = {}
  for controller in ("acc", "none"):
    rec = jax.jit(
      lambda i, c=controller: simulation.simulate(
        i, obs, sc.vehicle, PARAMS, sc.sim, c, sc.duration
      )
    )(jax_acc.State(v=sc.v0))
    out[controller] = bool(
      metrics.body_collisions(rec.x, rec.y, rec.theta, obs.boxes, obs.valid, sc.vehicle).any()
    )
  assert out == {"acc": False, "none": True}


def test_vmap_over_scenarios_equals_one_by_one_runs():
  sc = scenarios.paper()
  rng = np.random.default_rng(0)
  count = 3
  boxes = np.stack(
    [
      sc.boxes + np.array([rng.uniform(-3, 3), rng.uniform(-0.5, 0.5), 0, 0, 0])
      for _ in range(count)
    ]
  )
  obs = jax_acc.Obstacles.from_boxes(sc.boxes, capacity=8)
  obs_b = jax_acc.Obstacles(
    boxes=jnp.asarray(
      np.concatenate([boxes, np.tile(np.asarray(obs.boxes)[5:], (count, 1, 1))], axis=1),
      jnp.float32,
    ),
    valid=jnp.tile(obs.valid, (count, 1)),
  )
  batch = lambda tree: jax.tree_util.tree_map(
    lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (count,)), tree
  )
  init = batch(
    jax_acc.State(
      v=jnp.asarray(rng.uniform(3, 6, count)), y=jnp.asarray(rng.uniform(-0.5, 0.5, count))
    )
  )
  sims = batch(SimParams(latency=jnp.asarray([0.0, 0.1, 0.3])))

  def run(i, o, s):
    return simulation.simulate(i, o, sc.vehicle, PARAMS, s, "acc", 12.0)

  batched = jax.jit(jax.vmap(run))(init, obs_b, sims)
  single = jax.jit(run)
  for k in range(count):
    take = lambda t: jax.tree_util.tree_map(lambda x: x[k], t)
    one = single(take(init), take(obs_b), take(sims))
    for name in ("x", "y", "v", "v_cmd"):
      np.testing.assert_allclose(
        np.asarray(getattr(one, name)),
        np.asarray(getattr(batched, name)[k]),
        atol=2e-3,
        err_msg=name,
      )


def test_link_state_is_an_immutable_pytree():
  """The link is a frozen dataclass pytree: a step returns a new one, nothing is changed in
  place (a JAX carry must not be mutated), and it flattens to its three arrays."""
  from jax_acc.sim import link

  state = link.start(0.1, 5.0, SIM)
  with pytest.raises(dataclasses.FrozenInstanceError):
    state.age = 1.0
  after = link.send(state, 0.02, 0.2, 6.0, SIM)
  assert after is not state and float(state.received[1]) == 5.0
  assert len(jax.tree_util.tree_leaves(state)) == 3
