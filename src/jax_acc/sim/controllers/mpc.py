"""The MPC baseline (``jax_acc.sim.mpc``) as a controller: it may override steering and speed.

Each step solves the MPC from the measured state for the operator's held command, warm-started
from the previous solution advanced one stage; before the first step it is solved once cold
from the initial state, so that the first step is warm-started too. The MPC, as the authors
formulated it, avoids static boxes: it reads ``Obstacles.boxes`` and ignores a predicted motion,
so among moving road users it treats each as standing where it is now.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.sim import mpc as baseline
from jax_acc.sim.controllers.base import Command, Controller, Observation
from jax_acc.sim.params import MPCParams

__all__ = ["MPC"]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class MPC(Controller):
  """The MPC baseline with steering and speed intervention.

  Attributes:
    veh: the vehicle.
    params: the MPC's parameters.
  """

  veh: VehicleParams
  params: MPCParams

  def init(self, initial: State, v_des: Array, obstacles: Obstacles) -> baseline.MPCSolution:
    first = baseline.mpc_command(initial, v_des, initial.delta, obstacles, self.veh, self.params)
    return first.solution

  def step(
    self, memory: baseline.MPCSolution, obs: Observation
  ) -> tuple[Command, baseline.MPCSolution]:
    out = baseline.mpc_command(
      obs.state,
      obs.v_des,
      obs.delta_op,
      obs.obstacles,
      self.veh,
      self.params,
      baseline.shift(memory),
    )
    return Command.plain(out.v_cmd, out.delta_cmd), out.solution
