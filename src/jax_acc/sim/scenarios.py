"""Scenarios: obstacle layouts, start states and operator settings.

``paper`` is the scenario of the paper's simulations (five boxes along a straight reference, the
passenger car at 5 m/s); ``rc_course`` a 1:10-scale course for the rc car. docs/method.md
describes the paper's scenario and what the closed loop gives on it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jax_acc.core.params import VehicleParams
from jax_acc.core.typing import Float
from jax_acc.sim.params import MPCParams, SimParams

__all__ = ["Scenario", "PAPER_BOXES", "PAPER_START_SPEED", "paper", "rc_course", "get"]

#: The paper's five obstacles, rows ``[x, y, yaw, length, width]`` (yaw 0, centres, sizes).
PAPER_BOXES = np.array(
  [
    [17.5, 6.0, 0.0, 2.5, 2.5],
    [35.0, -4.0, 0.0, 2.5, 2.5],
    [52.5, 3.0, 0.0, 2.5, 2.5],
    [70.0, -2.0, 0.0, 2.5, 2.5],
    [105.0, 0.0, 0.0, 5.0, 5.0],
  ]
)

#: The simulated operator's desired speed in the paper scenario [m/s].
PAPER_START_SPEED = 5.0


@dataclasses.dataclass(frozen=True)
class Scenario:
  """A closed-loop scenario: the operator follows ``y = 0`` from the origin at ``v0``."""

  name: str
  boxes: Float[np.ndarray, "boxes 5"]
  vehicle: VehicleParams
  sim: SimParams
  v0: float
  duration: float
  capacity: int = 8
  mpc: MPCParams = MPCParams()


def paper() -> Scenario:
  """The paper's five-obstacle scenario with the passenger car at 5 m/s."""
  return Scenario(
    "paper",
    PAPER_BOXES,
    VehicleParams.passenger(),
    SimParams(operator_v_des=PAPER_START_SPEED),
    PAPER_START_SPEED,
    30.0,
  )


def rc_course() -> Scenario:
  """A 1:10 rc-car course: the paper's layout scaled by 1/10 plus two boxes, at 1 m/s.

  The tracker's look-ahead is scaled with the car (0.5 m).
  """
  boxes = PAPER_BOXES * np.array([0.1, 0.1, 1.0, 0.1, 0.1])
  extra = np.array([[2.6, 0.45, 0.5, 0.3, 0.2], [8.6, -0.35, -0.3, 0.3, 0.3]])
  return Scenario(
    "rc",
    np.concatenate([boxes, extra]),
    VehicleParams.rc_car(),
    SimParams(operator_v_des=1.0, operator_lookahead=0.5),
    1.0,
    20.0,
    mpc=MPCParams.rc_car(),
  )


def get(name: str) -> Scenario:
  """``"paper"`` or ``"rc"``; any other name raises ``ValueError``."""
  table = {"paper": paper, "rc": rc_course}
  if name not in table:
    raise ValueError(f"unknown scenario {name!r}; choose one of {sorted(table)}")
  return table[name]()
