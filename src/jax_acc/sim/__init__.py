"""The closed-loop simulator: the plant, the simulated operator, the link, faults, the MPC
baseline, the controllers, moving road users, metrics, the paper's scenarios and the loop that
ties them together.

``params`` (``SimParams``, ``MPCParams``), ``plant``, ``operator``, ``link``, ``faults`` (link,
sensor and perception faults), ``mpc``, ``controllers`` (the exact and relaxed ACC, the MPC,
pass-through), ``traffic`` (moving road users: their true trajectories, scripted behaviours,
what the filter is told), ``recorded`` (CommonRoad scenarios as that truth), ``lidar``, ``perception``, ``memory`` and ``pipeline`` (a
simulated 2D lidar, scan to boxes, the obstacle memory, the chain that feeds the loop from them;
docs/perception.md), ``metrics``, ``scenarios`` and ``loop`` (``simulate``). Imports ``jax_acc.core``
and ``jax_acc.kernels`` only.
"""

from jax_acc.sim import (
  controllers,
  faults,
  lidar,
  link,
  loop,
  memory,
  metrics,
  mpc,
  operator,
  params,
  perception,
  pipeline,
  plant,
  recorded,
  scenarios,
  traffic,
)
from jax_acc.sim.controllers import ACC, MPC, Controller, PassThrough, RelaxedACC
from jax_acc.sim.faults import Faults
from jax_acc.sim.loop import Record, simulate
from jax_acc.sim.operator import Operator
from jax_acc.sim.params import MPCParams, SimParams
from jax_acc.sim.traffic import Script, Trajectory

__all__ = [
  "controllers",
  "faults",
  "lidar",
  "link",
  "loop",
  "memory",
  "metrics",
  "mpc",
  "operator",
  "params",
  "perception",
  "pipeline",
  "plant",
  "recorded",
  "scenarios",
  "traffic",
  "ACC",
  "Controller",
  "Faults",
  "MPC",
  "MPCParams",
  "Operator",
  "PassThrough",
  "Record",
  "RelaxedACC",
  "Script",
  "SimParams",
  "Trajectory",
  "simulate",
]
