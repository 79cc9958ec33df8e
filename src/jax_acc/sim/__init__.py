"""The closed-loop simulator: the plant, the simulated operator, the link, faults, the MPC
baseline, metrics, the paper's scenarios and the loop that ties them to a controller.

``params`` (``SimParams``, ``MPCParams``), ``operator``, ``faults`` (link and perception faults),
``mpc``, ``metrics``, ``scenarios`` and ``loop`` (``simulate``). Imports ``jax_acc.core`` and
``jax_acc.kernels`` only.
"""

from jax_acc.sim import faults, loop, metrics, mpc, operator, params, scenarios
from jax_acc.sim.faults import Faults
from jax_acc.sim.loop import simulate
from jax_acc.sim.operator import Operator
from jax_acc.sim.params import MPCParams, SimParams

__all__ = [
  "faults",
  "loop",
  "metrics",
  "mpc",
  "operator",
  "params",
  "scenarios",
  "Faults",
  "MPCParams",
  "Operator",
  "SimParams",
  "simulate",
]
