"""Closed-loop simulation: plant, simulated operator, link delay and a speed controller.

Schedule (fixed, static): the plant steps at 100 Hz, the operator at 50 Hz, the controller at
20 Hz. One ``lax.scan`` step covers 0.1 s, the common period, with the 10 plant steps unrolled:
at plant step k the operator acts when k is even and the controller when k is 0 or 5, each seeing
the plant state at that instant. ``jax.vmap`` over initial states, obstacle sets and parameter
pytrees batches whole runs.

Models (DESIGN.md section 2):

* Plant: kinematic bicycle at the CoM, forward Euler at 100 Hz; commanded speed tracked with
  ``a = clip((v_cmd - v)/dt, plant_a_min, plant_a_max)`` (near-instant within the clamp),
  road-wheel angle moved toward the command at at most ``plant_steer_rate``; speed clamped at 0
  (the plant does not reverse).
* Operator: a feedback-linearisation tracker of the straight reference ``y = 0`` at speed
  ``operator_v_des``. Its output is the look-ahead lateral error ``e = y + L sin(theta)``; it
  picks the slip angle that makes ``de/dt = -k_lat e - k_head v sin(theta)`` exactly (the
  bicycle's ``de/dt = v sin(theta + beta) + L cos(theta) v sin(beta)/lr``), converts it to a
  road-wheel angle and applies it with the steering-rate clamp. The paper names the tracker
  and its gains (0.5, 0.7, 2 m) but not the law; this is our reading.
* Link: operator commands reach the vehicle ``latency`` later (20 ms steps).
* Controllers: ``"acc"`` (the filter; steering passes through, speed ``v_cmd``; a_0 is the
  previous plan's a_1 or the measured acceleration, ``SimParams.accel_feedback``; the QP is
  warm-started from the previous plan), ``"mpc"`` (the MPC baseline of ``jax_acc.mpc``, which
  may override steering and speed; warm-started from its previous plan), ``"none"`` (the
  operator's commands pass through).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc import dynamics, mpc, velocity_qp
from jax_acc.datatypes import Obstacles, QPSolution, State
from jax_acc.filter import compute_command
from jax_acc.params import ACCParams, MPCParams, SimParams, VehicleParams

__all__ = ["PLANT_DT", "CONTROLLERS", "plant_step", "operator_steering", "simulate"]

PLANT_DT = 0.01
OPERATOR_DT = 0.02
CONTROLLER_DT = 0.05
_BLOCK = 10                    # plant steps per scan step (0.1 s)
_CONTROLLER_STEPS = (0, 5)
CONTROLLERS = ("acc", "mpc", "none")


def plant_step(pose, v_cmd, delta_cmd, veh: VehicleParams, sim: SimParams):
  """One 10 ms plant step.

  Args:
    pose: (x, y, theta, delta, v) scalars.
    v_cmd, delta_cmd: commanded speed [m/s] and road-wheel angle [rad].

  Returns:
    (new pose, realised acceleration [m/s^2]).
  """
  x, y, theta, delta, v = pose
  a = jnp.clip((v_cmd - v) / PLANT_DT, sim.plant_a_min, sim.plant_a_max)
  rate = jnp.clip((jnp.clip(delta_cmd, -veh.delta_max, veh.delta_max) - delta) / PLANT_DT,
                  -sim.plant_steer_rate, sim.plant_steer_rate)
  dx, dy, dtheta = dynamics.bicycle_derivative((theta, delta, v), veh)
  v_new = jnp.maximum(v + PLANT_DT * a, 0.0)
  new = (x + PLANT_DT * dx, y + PLANT_DT * dy, theta + PLANT_DT * dtheta,
         delta + PLANT_DT * rate, v_new)
  return new, (v_new - v) / PLANT_DT


def operator_steering(pose, delta_prev, veh: VehicleParams, sim: SimParams):
  """The simulated operator's road-wheel command after one 20 ms step (see module docstring)."""
  _, y, theta, _, v = pose
  v_eff = jnp.maximum(v, 0.5)
  look = sim.operator_lookahead
  err = y + look * jnp.sin(theta)
  rate_des = -sim.operator_gain_lateral * err - sim.operator_gain_heading * v_eff * jnp.sin(theta)
  amp_sin = v_eff * jnp.cos(theta) * (1.0 + look / veh.lr)
  amp_cos = v_eff * jnp.sin(theta)
  radius = jnp.sqrt(amp_sin**2 + amp_cos**2)
  beta = jnp.arcsin(jnp.clip(rate_des / radius, -1.0, 1.0)) - jnp.arctan2(amp_cos, amp_sin)
  beta = jnp.clip(beta, -1.2, 1.2)
  target = jnp.arctan((veh.lf + veh.lr) / veh.lr * jnp.tan(beta))
  target = jnp.clip(target, -veh.delta_max, veh.delta_max)
  step = sim.operator_steer_rate * OPERATOR_DT
  return delta_prev + jnp.clip(target - delta_prev, -step, step)


def _initial_solution(params: ACCParams, dtype):
  n = params.n_steps
  return QPSolution(jerk=jnp.zeros((n,), dtype), duals=jnp.ones((velocity_qp.N_ROWS, n), dtype),
                    mu=jnp.ones((), dtype))


def simulate(initial: State, obstacles: Obstacles, veh: VehicleParams, params: ACCParams,
             sim: SimParams, controller: str = "acc", duration: float = 30.0,
             mpc_params: MPCParams | None = None):
  """Runs one closed loop from ``initial`` (world frame) for ``duration`` seconds.

  Args:
    initial: plant state at t = 0 (``a`` is the ACC's first a_0).
    obstacles: static boxes.
    controller: ``"acc"``, ``"mpc"`` or ``"none"`` (static).
    duration: simulated time [s] (static; rounded up to 0.1 s).
    mpc_params: the MPC's parameters (default ``MPCParams()``, the passenger car's).

  Returns:
    dict of (T,) arrays at the plant rate, T = 10 * ceil(duration / 0.1): ``t``, ``x``, ``y``,
    ``theta``, ``delta``, ``v``, ``a`` (realised), ``v_cmd``, ``delta_cmd`` (what the plant was
    commanded), ``v_des``, ``delta_op`` (what the operator sent, before the delay),
    ``fail_safe`` and ``s_safe`` (of the last controller step; False / NaN-free zeros for
    ``"none"``).
  """
  if controller not in CONTROLLERS:
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
  blocks = int(-(-round(duration * 1000) // 100))
  dtype = jnp.result_type(initial.v, jnp.float32)
  f = lambda x: jnp.asarray(x, dtype)
  pose0 = tuple(f(getattr(initial, k)) for k in ("x", "y", "theta", "delta", "v"))
  depth = sim.max_latency_steps
  delay = jnp.clip(jnp.round(sim.latency / OPERATOR_DT), 0, depth).astype(jnp.int32)
  buffer0 = jnp.stack([jnp.full((depth + 1,), pose0[3]), jnp.full((depth + 1,), f(
      sim.operator_v_des))], axis=-1)
  carry0 = dict(pose=pose0, delta_op=pose0[3], buffer=buffer0,
                v_cmd=pose0[4], delta_cmd=pose0[3], a_fb=f(initial.a),
                a_hist=jnp.zeros((5,), dtype), solution=_initial_solution(params, dtype),
                fail_safe=jnp.bool_(False), s_safe=f(0.0))
  mpc_params = MPCParams() if mpc_params is None else mpc_params
  if controller == "mpc":
    first = mpc.mpc_command(State(x=pose0[0], y=pose0[1], theta=pose0[2], delta=pose0[3],
                                  v=pose0[4], a=f(initial.a)), f(sim.operator_v_des), pose0[3],
                            obstacles, veh, mpc_params)
    carry0["solution"] = first.solution

  def controller_step(c):
    delta_link, v_des_link = c["buffer"][delay, 0], c["buffer"][delay, 1]
    if controller == "none":
      return dict(c, v_cmd=v_des_link, delta_cmd=delta_link)
    x, y, theta, delta, v = c["pose"]
    if controller == "mpc":
      out = mpc.mpc_command(State(x=x, y=y, theta=theta, delta=delta, v=v, a=jnp.mean(
          c["a_hist"])), v_des_link, delta_link, obstacles, veh, mpc_params,
                            mpc.shift(c["solution"]))
      return dict(c, v_cmd=out.v_cmd, delta_cmd=out.delta_cmd, solution=out.solution)
    a0 = c["a_fb"] if sim.accel_feedback == "plan" else jnp.mean(c["a_hist"])
    out = compute_command(State(x=x, y=y, theta=theta, delta=delta, v=v, a=a0), v_des_link,
                          obstacles, veh, params, velocity_qp.shift(c["solution"]))
    a_fb = jnp.where(out.fail_safe, jnp.mean(c["a_hist"]), out.acceleration[1])
    return dict(c, v_cmd=out.v_cmd, delta_cmd=delta_link, a_fb=a_fb, solution=out.solution,
                fail_safe=out.fail_safe, s_safe=out.s_safe)

  def block(c, _):
    records = []
    for k in range(_BLOCK):
      if k % 2 == 0:
        delta_op = operator_steering(c["pose"], c["delta_op"], veh, sim)
        sent = jnp.stack([delta_op, f(sim.operator_v_des)])
        c = dict(c, delta_op=delta_op,
                 buffer=jnp.concatenate([sent[None], c["buffer"][:-1]], axis=0))
      if k in _CONTROLLER_STEPS:
        c = controller_step(c)
      pose, a = plant_step(c["pose"], c["v_cmd"], c["delta_cmd"], veh, sim)
      c = dict(c, pose=pose, a_hist=jnp.concatenate([c["a_hist"][1:], a[None]]))
      x, y, theta, delta, v = pose
      records.append(dict(x=x, y=y, theta=theta, delta=delta, v=v, a=a, v_cmd=c["v_cmd"],
                          delta_cmd=c["delta_cmd"], v_des=c["buffer"][0, 1],
                          delta_op=c["delta_op"], fail_safe=c["fail_safe"],
                          s_safe=c["s_safe"]))
    return c, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *records)

  _, rec = lax.scan(block, carry0, None, length=blocks)
  rec = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), rec)
  rec["t"] = PLANT_DT * jnp.arange(1, blocks * _BLOCK + 1, dtype=dtype)
  return rec
