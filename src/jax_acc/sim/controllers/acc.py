"""The exact ACC (``jax_acc.core.filter.compute_command``) as a controller of the closed loop.

The steering passes through; the speed command is the filter's ``v_cmd``. Its a_0 is, per
``accel_feedback``, the previous plan's a_1 (``"plan"``, as the authors did; the measured
acceleration after a fail-safe stop) or the measured acceleration (``"measured"``). The QP is
warm-started from the previous plan advanced one stage (``velocity_qp.shift``). With
``ACCParams.progress_memory = "travel"`` it carries the plan's safe progress to the next step
(``jax_acc.core.filter.carried_progress``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from jax_acc.core import velocity_qp
from jax_acc.core.datatypes import CarriedProgress, Obstacles, QPSolution, State
from jax_acc.core.filter import compute_command
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.sim.controllers.base import Command, Controller, Observation

__all__ = ["ACC", "ACCMemory", "ACCEL_FEEDBACK"]

Array = Any

#: Choices of the ACC's a_0 (``SimParams.accel_feedback``).
ACCEL_FEEDBACK = ("plan", "measured")


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class ACCMemory:
  """What the ACC carries between control instants.

  Attributes:
    a_fb: () the a_0 of the next step under ``accel_feedback = "plan"`` [m/s^2].
    solution: the previous QP solution (the next warm start, after ``velocity_qp.shift``).
    carried: the previous step's safe progress (read where ``progress_memory = "travel"``).
  """

  a_fb: Array
  solution: QPSolution
  carried: CarriedProgress


def carried_input(memory: ACCMemory, params: ACCParams) -> CarriedProgress | None:
  """What the filter gets of ``memory.carried``: all of it under ``progress_memory =
  "travel"``, nothing (the paper's bound) under ``"none"``."""
  return memory.carried if params.progress_memory == "travel" else None


def carry(out, obs: Observation) -> CarriedProgress:
  """The CarriedProgress of this step's filter output, at the observed position."""
  return CarriedProgress(s_plan=out.s_plan, s_safe=out.s_safe, x=obs.state.x, y=obs.state.y)


def initial_memory(initial: State, params: ACCParams) -> ACCMemory:
  """Before the first step: a_0 is ``initial.a``; the warm start is the cold start."""
  n, dtype = params.n_steps, jnp.result_type(initial.v)
  cold = QPSolution(
    jerk=jnp.zeros((n,), dtype),
    duals=jnp.ones((velocity_qp.N_ROWS, n), dtype),
    mu=jnp.ones((), dtype),
  )
  carried = CarriedProgress.empty(jnp.asarray(initial.x, dtype), jnp.asarray(initial.y, dtype))
  return ACCMemory(a_fb=initial.a, solution=cold, carried=carried)


def check_accel_feedback(value: str) -> None:
  if value not in ACCEL_FEEDBACK:
    raise ValueError(f"accel_feedback must be one of {ACCEL_FEEDBACK}, got {value!r}")


@dataclass_pytree(static=("accel_feedback",))
@dataclasses.dataclass(frozen=True)
class ACC(Controller):
  """The exact filter.

  Attributes:
    veh, params: the vehicle and the filter's parameters.
    accel_feedback: ``"plan"`` or ``"measured"`` (static), the choice of a_0.
  """

  veh: VehicleParams
  params: ACCParams
  accel_feedback: str = "plan"

  def __post_init__(self):
    check_accel_feedback(self.accel_feedback)

  def init(self, initial: State, v_des: Array, obstacles: Obstacles) -> ACCMemory:
    return initial_memory(initial, self.params)

  def step(self, memory: ACCMemory, obs: Observation) -> tuple[Command, ACCMemory]:
    a_meas = obs.state.a
    a0 = memory.a_fb if self.accel_feedback == "plan" else a_meas
    out = compute_command(
      obs.state.replace(a=a0),
      obs.v_des,
      obs.obstacles,
      self.veh,
      self.params,
      velocity_qp.shift(memory.solution),
      carried_input(memory, self.params),
    )
    command = Command(
      v_cmd=out.v_cmd,
      delta_cmd=obs.delta_op,
      fail_safe=out.fail_safe,
      fail_safe_cause=out.fail_safe_cause,
      s_safe=out.s_safe,
      gate=jnp.where(out.fail_safe, 0.0, 1.0).astype(out.v_cmd.dtype),
    )
    a_fb = jnp.where(out.fail_safe, a_meas, out.acceleration[1])
    return command, ACCMemory(a_fb=a_fb, solution=out.solution, carried=carry(out, obs))
