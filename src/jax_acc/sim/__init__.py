"""The closed-loop simulator: the plant, the simulated operator, the link, faults, the MPC
baseline, the controllers, metrics, the paper's scenarios and the loop that ties them together.

``params`` (``SimParams``, ``MPCParams``), ``plant``, ``operator``, ``link``, ``faults`` (link,
sensor and perception faults), ``mpc``, ``controllers`` (the exact and relaxed ACC, the MPC,
pass-through), ``metrics``, ``scenarios`` and ``loop`` (``simulate``). Imports ``jax_acc.core``
and ``jax_acc.kernels`` only.
"""

from jax_acc.sim import (
  controllers,
  faults,
  link,
  loop,
  metrics,
  mpc,
  operator,
  params,
  plant,
  scenarios,
)
from jax_acc.sim.controllers import ACC, MPC, Controller, PassThrough, RelaxedACC
from jax_acc.sim.faults import Faults
from jax_acc.sim.loop import Record, simulate
from jax_acc.sim.operator import Operator
from jax_acc.sim.params import MPCParams, SimParams

__all__ = [
  "controllers",
  "faults",
  "link",
  "loop",
  "metrics",
  "mpc",
  "operator",
  "params",
  "plant",
  "scenarios",
  "ACC",
  "Controller",
  "Faults",
  "MPC",
  "MPCParams",
  "Operator",
  "PassThrough",
  "Record",
  "RelaxedACC",
  "SimParams",
  "simulate",
]
