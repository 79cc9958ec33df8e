"""No filter: the operator's commands, as the link delivers them, pass through to the plant."""

from __future__ import annotations

import dataclasses
from typing import Any

from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.sim.controllers.base import Command, Controller, Observation

__all__ = ["PassThrough"]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class PassThrough(Controller):
  """Commands the held desired speed and steering; carries nothing."""

  def init(self, initial: State, v_des: Array, obstacles: Obstacles) -> tuple:
    return ()

  def step(self, memory: tuple, obs: Observation) -> tuple[Command, tuple]:
    return Command.plain(obs.v_des, obs.delta_op), memory
