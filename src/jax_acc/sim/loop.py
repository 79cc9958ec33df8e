"""Closed-loop simulation: plant, simulated operator, link delay and a speed controller.

Schedule (fixed, static): the plant steps at 100 Hz, the operator at 50 Hz, the controller at
20 Hz. One ``lax.scan`` step covers one controller period (0.05 s) with its 5 plant steps
unrolled: at global plant step p the operator acts when p is even and the controller when p is a
multiple of 5, each seeing the plant state at that instant (the filter appears once in the
compiled loop body). ``jax.vmap`` over initial states, obstacle sets, operators, faults and
parameter pytrees batches whole runs.

Models (DESIGN.md section 2):

* Plant: kinematic bicycle at the CoM, forward Euler at 100 Hz; commanded speed tracked with
  ``a = clip((v_cmd - v)/dt, plant_a_min, plant_a_max)`` (near-instant within the clamp),
  road-wheel angle moved toward the command at at most ``plant_steer_rate``; speed clamped at 0
  (the plant does not reverse).
* Operator (``jax_acc.sim.operator``): by default the paper's, a feedback-linearisation tracker of
  the straight reference ``y = 0`` at speed ``operator_v_des``. Its output is the look-ahead
  lateral error ``e = y + L sin(theta)``; it picks the slip angle that makes
  ``de/dt = -k_lat e - k_head v sin(theta)`` exactly (the bicycle's
  ``de/dt = v sin(theta + beta) + L cos(theta) v sin(beta)/lr``), converts it to a road-wheel
  angle and applies it with the steering-rate clamp. The paper names the tracker and its gains
  (0.5, 0.7, 2 m) but not the law; this is our reading. ``operator_model`` selects others
  (curved references, random steering, swerves toward obstacles).
* Link: operator commands reach the vehicle ``latency`` later (20 ms steps); the vehicle keeps
  the newest command received and stops (desired speed 0) after ``link_timeout`` without one.
  ``fault_model`` (``jax_acc.sim.faults``) adds latency spikes, dropouts, sensor noise and
  perception misses.
* Controllers: ``"acc"`` (the filter; steering passes through, speed ``v_cmd``; a_0 is the
  previous plan's a_1 or the measured acceleration, ``SimParams.accel_feedback``; the QP is
  warm-started from the previous plan), ``"mpc"`` (the MPC baseline of ``jax_acc.sim.mpc``, which
  may override steering and speed; warm-started from its previous plan), ``"none"`` (the
  operator's commands pass through).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc.core import dynamics, velocity_qp
from jax_acc.core.datatypes import Obstacles, QPSolution, State
from jax_acc.core.filter import compute_command
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.sim import faults, mpc, operator
from jax_acc.sim.faults import Faults
from jax_acc.sim.operator import Operator
from jax_acc.sim.params import MPCParams, SimParams

__all__ = ["PLANT_DT", "CONTROLLERS", "plant_step", "operator_steering", "simulate"]

PLANT_DT = 0.01
OPERATOR_DT = operator.OPERATOR_DT
CONTROLLER_DT = 0.05
_PERIOD = 5  # plant steps per controller step, one scan step (0.05 s)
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
  rate = jnp.clip(
    (jnp.clip(delta_cmd, -veh.delta_max, veh.delta_max) - delta) / PLANT_DT,
    -sim.plant_steer_rate,
    sim.plant_steer_rate,
  )
  dx, dy, dtheta = dynamics.bicycle_derivative((theta, delta, v), veh)
  v_new = jnp.maximum(v + PLANT_DT * a, 0.0)
  new = (
    x + PLANT_DT * dx,
    y + PLANT_DT * dy,
    theta + PLANT_DT * dtheta,
    delta + PLANT_DT * rate,
    v_new,
  )
  return new, (v_new - v) / PLANT_DT


def operator_steering(pose, delta_prev, veh: VehicleParams, sim: SimParams):
  """The paper's operator (tracks ``y = 0``) after one 20 ms step; see ``jax_acc.sim.operator``."""
  return operator.steering(0.0, pose, delta_prev, operator.Operator.tracking(sim), veh, sim)


def _initial_solution(params: ACCParams, dtype):
  n = params.n_steps
  return QPSolution(
    jerk=jnp.zeros((n,), dtype),
    duals=jnp.ones((velocity_qp.N_ROWS, n), dtype),
    mu=jnp.ones((), dtype),
  )


def simulate(
  initial: State,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: ACCParams,
  sim: SimParams,
  controller: str = "acc",
  duration: float = 30.0,
  mpc_params: MPCParams | None = None,
  operator_model: Operator | None = None,
  fault_model: Faults | None = None,
):
  """Runs one closed loop from ``initial`` (world frame) for ``duration`` seconds.

  Args:
    initial: plant state at t = 0 (``a`` is the ACC's first a_0).
    obstacles: static boxes (the truth; the controller sees ``faults.perceive`` of them).
    controller: ``"acc"``, ``"mpc"`` or ``"none"`` (static).
    duration: simulated time [s] (static; rounded up to 0.05 s).
    mpc_params: the MPC's parameters (default ``MPCParams()``, the passenger car's).
    operator_model: the simulated operator (default ``Operator.tracking(sim)``, the paper's:
      tracks ``y = 0`` at ``sim.operator_v_des``).
    fault_model: link, sensor and perception faults (default ``Faults()``: none).

  Returns:
    dict of (T,) arrays at the plant rate, T = 5 * ceil(duration / 0.05): ``t``, ``x``, ``y``,
    ``theta``, ``delta``, ``v``, ``a`` (realised), ``v_cmd``, ``delta_cmd`` (what the plant was
    commanded), ``v_des``, ``delta_op`` (what the operator sent, before the link),
    ``v_des_link`` (the desired speed the vehicle holds: the newest received, 0 after a link
    timeout), ``fail_safe`` and ``s_safe`` (of the last controller step; False / zeros for
    ``"none"``).
  """
  if controller not in CONTROLLERS:
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
  periods = int(-(-round(duration * 1000) // 50))
  dtype = jnp.result_type(initial.v, jnp.float32)
  f = lambda x: jnp.asarray(x, dtype)
  op = operator.Operator.tracking(sim) if operator_model is None else operator_model
  fl = Faults() if fault_model is None else fault_model
  pose0 = tuple(f(getattr(initial, k)) for k in ("x", "y", "theta", "delta", "v"))
  depth = sim.max_latency_steps
  # Link buffer rows: (steering, desired speed, send stamp in operator steps; -1e9 = lost).
  # Before t = 0 the operator held the initial steering and its desired speed.
  buffer0 = jnp.stack(
    [
      jnp.full((depth + 1,), pose0[3]),
      jnp.full((depth + 1,), f(op.v_des)),
      -jnp.arange(depth + 1, dtype=dtype),
    ],
    axis=-1,
  )
  delay0 = _delay_steps(f(0.0), sim, fl, depth)
  carry0 = dict(
    pose=pose0,
    delta_op=pose0[3],
    buffer=buffer0,
    received=buffer0[delay0],
    age=f(0.0),
    v_cmd=pose0[4],
    delta_cmd=pose0[3],
    a_fb=f(initial.a),
    a_hist=jnp.zeros((5,), dtype),
    solution=_initial_solution(params, dtype),
    fail_safe=jnp.bool_(False),
    s_safe=f(0.0),
    period=jnp.int32(0),
  )
  mpc_params = MPCParams() if mpc_params is None else mpc_params
  if controller == "mpc":
    first = mpc.mpc_command(
      State(x=pose0[0], y=pose0[1], theta=pose0[2], delta=pose0[3], v=pose0[4], a=f(initial.a)),
      f(op.v_des),
      pose0[3],
      obstacles,
      veh,
      mpc_params,
    )
    carry0["solution"] = first.solution

  def link_command(c):
    """(steering, desired speed) the vehicle acts on."""
    # Ages are multiples of 20 ms summed in floating point: compare half a step past the limit.
    timed_out = c["age"] > sim.link_timeout + 0.5 * OPERATOR_DT
    return c["received"][0], jnp.where(timed_out, 0.0, c["received"][1])

  def operator_step(c, t):
    delta_op = operator.steering(t, c["pose"], c["delta_op"], op, veh, sim)
    stamp = jnp.where(faults.command_lost(t, fl), -1e9, t / OPERATOR_DT)
    sent = jnp.stack([delta_op, f(op.v_des), f(stamp)])
    buffer = jnp.concatenate([sent[None], c["buffer"][:-1]], axis=0)
    item = buffer[_delay_steps(t, sim, fl, depth)]
    newer = item[2] > c["received"][2]
    return dict(
      c,
      delta_op=delta_op,
      buffer=buffer,
      received=jnp.where(newer, item, c["received"]),
      age=jnp.where(newer, 0.0, c["age"] + OPERATOR_DT),
    )

  def controller_step(c, t, index):
    delta_link, v_des_link = link_command(c)
    if controller == "none":
      return dict(c, v_cmd=v_des_link, delta_cmd=delta_link)
    x, y, theta, delta, v = c["pose"]
    seen = faults.perceive(obstacles, t, index, fl)
    v_meas, a_meas = faults.measure(v, jnp.mean(c["a_hist"]), index, fl)
    if controller == "mpc":
      out = mpc.mpc_command(
        State(x=x, y=y, theta=theta, delta=delta, v=v_meas, a=a_meas),
        v_des_link,
        delta_link,
        seen,
        veh,
        mpc_params,
        mpc.shift(c["solution"]),
      )
      return dict(c, v_cmd=out.v_cmd, delta_cmd=out.delta_cmd, solution=out.solution)
    a0 = c["a_fb"] if sim.accel_feedback == "plan" else a_meas
    out = compute_command(
      State(x=x, y=y, theta=theta, delta=delta, v=v_meas, a=a0),
      v_des_link,
      seen,
      veh,
      params,
      velocity_qp.shift(c["solution"]),
    )
    a_fb = jnp.where(out.fail_safe, a_meas, out.acceleration[1])
    return dict(
      c,
      v_cmd=out.v_cmd,
      delta_cmd=delta_link,
      a_fb=a_fb,
      solution=out.solution,
      fail_safe=out.fail_safe,
      s_safe=out.s_safe,
    )

  def period(c, _):
    records = []
    for k in range(_PERIOD):
      step = c["period"] * _PERIOD + k  # global plant step
      t = f(step * PLANT_DT)
      moved = operator_step(c, t)
      even = step % 2 == 0  # the operator runs at 50 Hz
      c = jax.tree_util.tree_map(lambda new, old: jnp.where(even, new, old), moved, c)
      if k == 0:
        c = controller_step(c, t, c["period"])
      pose, a = plant_step(c["pose"], c["v_cmd"], c["delta_cmd"], veh, sim)
      c = dict(c, pose=pose, a_hist=jnp.concatenate([c["a_hist"][1:], a[None]]))
      x, y, theta, delta, v = pose
      records.append(
        dict(
          x=x,
          y=y,
          theta=theta,
          delta=delta,
          v=v,
          a=a,
          v_cmd=c["v_cmd"],
          delta_cmd=c["delta_cmd"],
          v_des=c["buffer"][0, 1],
          delta_op=c["delta_op"],
          v_des_link=link_command(c)[1],
          fail_safe=c["fail_safe"],
          s_safe=c["s_safe"],
        )
      )
    c = dict(c, period=c["period"] + 1)
    return c, jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *records)

  _, rec = lax.scan(period, carry0, None, length=periods)
  rec = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), rec)
  rec["t"] = PLANT_DT * jnp.arange(1, periods * _PERIOD + 1, dtype=dtype)
  return rec


def _delay_steps(t, sim: SimParams, fl: Faults, depth: int):
  """Buffer index of the command that reaches the vehicle at time ``t``."""
  delay = (sim.latency + faults.extra_latency(t, fl)) / OPERATOR_DT
  return jnp.clip(jnp.round(delay), 0, depth).astype(jnp.int32)
