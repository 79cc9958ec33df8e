"""The relaxed ACC (``jax_acc.core.relaxed.relaxed_command``) as a controller: the gradient path.

The same controller as ``jax_acc.sim.controllers.acc.ACC`` with the filter's non-smooth pieces
replaced by smooth ones: the speed command is ``gate * v_1`` and the fed-back a_0 blends the plan's
a_1 and the measured acceleration by the gate. Its record's ``gate`` is the smooth fail-safe gate.
Use it for gradients of closed-loop objectives (``jax_acc.studies.tuning``); evaluate with the
exact ACC.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jax_acc.core import relaxed, velocity_qp
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, RelaxParams, VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.sim.controllers.acc import (
  ACCMemory,
  carried_input,
  carry,
  check_accel_feedback,
  initial_memory,
)
from jax_acc.sim.controllers.base import Command, Controller, Observation

__all__ = ["RelaxedACC"]

Array = Any


@dataclass_pytree(static=("accel_feedback", "qp_derivative"))
@dataclasses.dataclass(frozen=True)
class RelaxedACC(Controller):
  """The relaxed filter.

  Attributes:
    veh, params: the vehicle and the filter's parameters.
    relax: the temperatures of the smooth pieces.
    accel_feedback: ``"plan"`` or ``"measured"`` (static), the choice of a_0.
    qp_derivative: ``"onestep"`` or ``"unroll"`` (static), the QP's derivative
      (``relaxed.QP_DERIVATIVES``).
  """

  veh: VehicleParams
  params: ACCParams
  relax: RelaxParams
  accel_feedback: str = "plan"
  qp_derivative: str = "onestep"

  def __post_init__(self):
    check_accel_feedback(self.accel_feedback)
    if self.qp_derivative not in relaxed.QP_DERIVATIVES:
      raise ValueError(
        f"qp_derivative must be one of {sorted(relaxed.QP_DERIVATIVES)}, got {self.qp_derivative!r}"
      )

  def init(self, initial: State, v_des: Array, obstacles: Obstacles) -> ACCMemory:
    return initial_memory(initial, self.params)

  def step(self, memory: ACCMemory, obs: Observation) -> tuple[Command, ACCMemory]:
    a_meas = obs.state.a
    a0 = memory.a_fb if self.accel_feedback == "plan" else a_meas
    r = relaxed.relaxed_command(
      obs.state.replace(a=a0),
      obs.v_des,
      obs.obstacles,
      self.veh,
      self.params,
      self.relax,
      velocity_qp.shift(memory.solution),
      self.qp_derivative,
      carried_input(memory, self.params),
    )
    command = Command(
      v_cmd=r.out.v_cmd,
      delta_cmd=obs.delta_op,
      fail_safe=r.out.fail_safe,
      fail_safe_cause=r.out.fail_safe_cause,
      s_safe=r.out.s_safe,
      gate=r.gate,
    )
    a_fb = r.gate * r.out.acceleration[1] + (1.0 - r.gate) * a_meas
    return command, ACCMemory(a_fb=a_fb, solution=r.out.solution, carried=carry(r.out, obs))
