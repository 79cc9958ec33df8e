"""The closed loop: plant, simulated operator, link and a controller, in one ``lax.scan``.

Schedule (fixed, static): the plant (``jax_acc.sim.plant``) steps at 100 Hz, the operator
(``jax_acc.sim.operator``) at 50 Hz, the controller at 20 Hz. One scan step covers one controller
period (0.05 s), its 5 plant steps an inner ``lax.scan``: at global plant step p the operator
acts when p is even, sending its command through the link (``jax_acc.sim.link``), and the
controller when p is a multiple of 5, each seeing the plant at that instant. The controller, the
plant and the operator each appear once in the compiled loop body (unrolling the plant steps
instead made the reverse-mode program of the tuning loop twice as slow to compile, for no
measurable forward speed). ``jax.vmap`` over initial states, obstacle sets, operators, faults and
parameter pytrees batches whole runs.

The controller is an argument (``jax_acc.sim.controllers``): by name ``"acc"`` (the exact
filter), ``"mpc"`` (the MPC baseline), ``"none"`` (pass-through), or any ``Controller``, e.g.
``RelaxedACC`` for gradients of closed-loop objectives (``jax_acc.studies.tuning``). It sees an
``Observation``: the plant's pose and road-wheel angle, the measured speed and acceleration
(the plant's over the last 50 ms), the operator's command as the link holds it and the
obstacles perception reports; ``fault_model`` (``jax_acc.sim.faults``) adds latency spikes,
dropouts, sensor noise and perception misses. ``perception_model`` (``jax_acc.sim.pipeline``)
tells the controller what a simulated lidar, clustering and an obstacle memory make of the true
boxes instead of the boxes themselves.

With zero latency the operator's first command, sent at t = 0, acts at t = 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc.core import relaxed
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ArrayLike
from jax_acc.sim import controllers, faults, link, operator, pipeline, traffic
from jax_acc.sim.controllers import Command, Controller, Observation
from jax_acc.sim.faults import Faults
from jax_acc.sim.link import Link
from jax_acc.sim.operator import OPERATOR_DT, Operator
from jax_acc.sim.params import MPCParams, SimParams
from jax_acc.sim.pipeline import Pipeline
from jax_acc.sim.plant import PLANT_DT, plant_step
from jax_acc.sim.traffic import Trajectory

__all__ = [
  "PLANT_DT",
  "OPERATOR_DT",
  "CONTROLLER_DT",
  "CONTROLLER_STEPS",
  "CONTROLLERS",
  "Carry",
  "Record",
  "simulate",
]

#: Controller period [s] (20 Hz).
CONTROLLER_DT = 0.05
#: Plant steps per controller step (one scan step).
CONTROLLER_STEPS = 5
#: The controllers ``simulate`` accepts by name.
CONTROLLERS = controllers.NAMES

Array = Any

_PLANT_FIELDS = tuple(field.name for field in dataclasses.fields(State))  # x, y, ..., v, a


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Carry:
  """What the loop carries from one plant step to the next.

  Attributes:
    plant: the plant (``a``: the acceleration realised over its last step).
    delta_op: () the operator's latest road-wheel command [rad] (its rate clamp starts there).
    link: the commands in flight and the one the vehicle holds.
    a_hist: (5,) the plant's realised accelerations over the last 5 steps (50 ms) [m/s^2].
    command: the controller's latest command, held between control instants.
    memory: the controller's memory (``Controller.init``'s pytree).
    period: () int32, controller steps done.
    perceived: the perception pipeline's obstacle memory (``jax_acc.sim.memory.ObstacleMemory``;
      None without a ``perception_model``: no leaves).
  """

  plant: State
  delta_op: Array
  link: Link
  a_hist: Array
  command: Command
  memory: Any
  period: Array
  perceived: Any = None


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Record:
  """A closed-loop run at the plant rate: each field (T,), T = 5 * ceil(duration / 0.05).

  Sample k is the plant after step k (at ``t[k] = (k + 1) * 10 ms``) with the commands it was
  driven by over that step.

  Attributes:
    t: time [s].
    x, y, theta, delta, v: the plant (CoM position [m], heading [rad], road-wheel angle [rad],
      speed [m/s]).
    a: the acceleration realised over the step [m/s^2].
    v_cmd, delta_cmd: what the plant was commanded [m/s, rad].
    v_des, delta_op: what the operator sent last, before the link [m/s, rad].
    v_des_link: the desired speed the vehicle holds: the newest received, 0 after a link
      timeout [m/s].
    fail_safe, fail_safe_cause, s_safe, gate: the controller's diagnostics of its last step
      (``Command``).
  """

  t: Array
  x: Array
  y: Array
  theta: Array
  delta: Array
  v: Array
  a: Array
  v_cmd: Array
  delta_cmd: Array
  v_des: Array
  delta_op: Array
  v_des_link: Array
  fail_safe: Array
  fail_safe_cause: Array
  s_safe: Array
  gate: Array

  def state(self, index: int | ArrayLike) -> State:
    """The plant at samples ``index`` (an int or an index array) as a ``State``."""
    return State(**{name: getattr(self, name)[index] for name in _PLANT_FIELDS})


def _check_recording_covers_the_run(world, duration: float) -> None:
  """Refuses a run longer than its road users' truth (where that truth's times are known
  before tracing): after ``end_time`` every road user is invalid, so the filter would be told
  free road and the metrics would count nothing, a recording presented as ending traffic."""
  if not isinstance(world, Trajectory):
    return
  try:
    end = float(world.end_time)
  except (TypeError, jax.errors.ConcretizationTypeError):  # traced: the caller sized it
    return
  if end < duration - 1e-6:
    raise ValueError(
      f"the road users' trajectory ends at {end:.2f} s, before the run's {duration:.2f} s: "
      "run for at most the recording (or render the script over the whole run)"
    )


def simulate(
  initial: State,
  obstacles: Obstacles | Trajectory,
  veh: VehicleParams,
  params: ACCParams,
  sim: SimParams,
  controller: str | Controller = "acc",
  duration: float = 30.0,
  mpc_params: MPCParams | None = None,
  operator_model: Operator | None = None,
  fault_model: Faults | None = None,
  perception_model: Pipeline | None = None,
  *,
  checkpoint: bool = False,
  finite_grads: bool = False,
) -> Record:
  """Runs one closed loop from ``initial`` (world frame) for ``duration`` seconds.

  Args:
    initial: plant state at t = 0 (``a`` is the ACC's first a_0).
    obstacles: the truth: static boxes (``Obstacles``, the paper's world), or moving road users
      (a ``jax_acc.sim.traffic.Trajectory``, recorded or rendered from a ``Script``), of which
      the controller is told ``traffic.observe(obstacles, t, sim.prediction)`` at each control
      instant. The controller sees ``faults.perceive`` of what it is told. A Trajectory must
      cover the run (``ValueError`` where its times are concrete and it ends earlier).
    veh: the vehicle (the plant's, the operator's and the named controllers').
    params: the filter's parameters (used by ``"acc"``).
    sim: plant, operator and link constants.
    controller: ``"acc"``, ``"mpc"``, ``"none"`` (``controllers.from_name``) or a
      ``Controller`` (static).
    duration: simulated time [s] (static; rounded up to 0.05 s).
    mpc_params: the MPC's parameters (used by ``"mpc"``; default ``MPCParams()``).
    operator_model: the simulated operator (default ``Operator.tracking(sim)``, the paper's:
      tracks ``y = 0`` at ``sim.operator_v_des``).
    fault_model: link, sensor and perception faults (default None: none, and no fault code is
      traced).
    perception_model: a ``jax_acc.sim.pipeline.Pipeline``: at each control instant the
      controller is told what its lidar, clustering and obstacle memory make of the true boxes
      (``pipeline.step``; the perception misses of ``fault_model`` apply to its detections),
      ``MemoryParams.capacity`` slots. Static ``Obstacles`` only (``ValueError`` for a
      Trajectory). Default None: the true boxes, and no pipeline code is traced.
    checkpoint: rematerialise each controller step in the backward pass (less memory for
      reverse-mode derivatives, one more forward pass of the controller).
    finite_grads: zero the non-finite reverse-mode cotangents of the operator's steering law
      (``relaxed.finite_grads``: its degenerate points give ``0 * inf``); values unchanged.

  Returns:
    Record of the run.
  """
  if not isinstance(controller, Controller):
    controller = controllers.from_name(controller, veh, params, sim, mpc_params)
  periods = int(-(-round(duration * 1000) // round(CONTROLLER_DT * 1000)))
  _check_recording_covers_the_run(obstacles, periods * CONTROLLER_DT)
  if perception_model is not None and isinstance(obstacles, Trajectory):
    raise ValueError("perception_model scans static Obstacles only, not moving road users")
  dtype = jnp.result_type(initial.v, jnp.float32)
  f = lambda x: jnp.asarray(x, dtype)
  op = operator.Operator.tracking(sim) if operator_model is None else operator_model
  start = State(**{name: f(getattr(initial, name)) for name in _PLANT_FIELDS})
  v_des = f(op.v_des)
  steer = relaxed.finite_grads(operator.steering) if finite_grads else operator.steering
  control = jax.checkpoint(controller.step) if checkpoint else controller.step

  def told(t) -> Obstacles:
    """What the controller is told of the obstacles at time ``t``, before perception faults."""
    return traffic.told(obstacles, t, sim.prediction)

  def operate(c: Carry, t, step) -> Carry:
    """The operator's 50 Hz step at plant step ``step``: steer, send through the link."""
    delta_op = steer(t, c.plant, c.delta_op, op, veh, sim)
    moved = link.send(c.link, t, delta_op, v_des, sim, fault_model)
    even = step % 2 == 0
    keep = lambda new, old: jnp.where(even, new, old)
    return dataclasses.replace(
      c, delta_op=keep(delta_op, c.delta_op), link=jax.tree_util.tree_map(keep, moved, c.link)
    )

  def observe(c: Carry, t) -> tuple[Observation, Any]:
    """What the controller sees at time ``t``, and the perception memory after it."""
    delta_link, v_des_link = link.held(c.link, sim)
    v, a, seen, perceived = c.plant.v, jnp.mean(c.a_hist), told(t), c.perceived
    if perception_model is not None:
      seen, perceived = pipeline.step(
        perception_model, perceived, seen, c.plant, t, c.period, fault_model
      )
    if fault_model is not None:
      v, a = faults.measure(v, a, c.period, fault_model)
      if perception_model is None:  # (the pipeline applied the misses to its detections)
        seen = faults.perceive(seen, t, c.period, fault_model)
    observation = Observation(
      t=t,
      step=c.period,
      state=c.plant.replace(v=v, a=a),
      v_des=v_des_link,
      delta_op=delta_link,
      obstacles=seen,
    )
    return observation, perceived

  def plant_substep(c: Carry, k):
    """Plant step ``k`` of the period (0..4), its record, then the operator's next step."""
    step = c.period * CONTROLLER_STEPS + k  # global plant step
    t_next = f((step + 1) * PLANT_DT)
    plant = plant_step(c.plant, c.command.v_cmd, c.command.delta_cmd, veh, sim)
    c = dataclasses.replace(c, plant=plant, a_hist=jnp.concatenate([c.a_hist[1:], plant.a[None]]))
    record = Record(
      t=t_next,
      **{name: getattr(plant, name) for name in _PLANT_FIELDS},
      v_cmd=c.command.v_cmd,
      delta_cmd=c.command.delta_cmd,
      v_des=c.link.buffer[0, 1],
      delta_op=c.delta_op,
      v_des_link=link.held(c.link, sim)[1],
      fail_safe=c.command.fail_safe,
      fail_safe_cause=c.command.fail_safe_cause,
      s_safe=c.command.s_safe,
      gate=c.command.gate,
    )
    return operate(c, t_next, step + 1), record

  def period(c: Carry, _):
    """One controller period: the controller acts, then 5 plant steps (an inner scan, so that
    the plant and the operator appear once in the compiled loop, not five times)."""
    t = f(c.period * CONTROLLER_STEPS * PLANT_DT)
    seen, perceived = observe(c, t)
    command, memory = control(c.memory, seen)
    # The memories stay out of the inner scan's carry (nothing there reads them).
    inner = dataclasses.replace(c, command=command, memory=None, perceived=None)
    inner, records = lax.scan(plant_substep, inner, jnp.arange(CONTROLLER_STEPS, dtype=jnp.int32))
    done = dataclasses.replace(inner, memory=memory, period=c.period + 1, perceived=perceived)
    return done, records

  carry0 = Carry(
    plant=start,
    delta_op=start.delta,
    link=link.start(start.delta, v_des, sim, fault_model),
    a_hist=jnp.zeros((CONTROLLER_STEPS,), dtype),
    command=Command(
      v_cmd=start.v,
      delta_cmd=start.delta,
      fail_safe=jnp.bool_(False),
      fail_safe_cause=jnp.int32(0),
      s_safe=f(0.0),
      gate=f(1.0),
    ),
    memory=controller.init(start, v_des, told(f(0.0))),
    period=jnp.int32(0),
    perceived=None if perception_model is None else pipeline.start(perception_model, start, dtype),
  )
  # The operator's first step, at t = 0, comes before the controller's.
  carry0 = operate(carry0, f(0.0), jnp.int32(0))
  _, rec = lax.scan(period, carry0, None, length=periods)
  return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), rec)
