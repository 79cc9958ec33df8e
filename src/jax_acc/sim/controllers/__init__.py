"""Controllers of the closed loop, one module per variant of ``base.Controller``.

``acc.ACC`` (the exact filter), ``relaxed_acc.RelaxedACC`` (the relaxed filter, for gradients),
``mpc.MPC`` (the MPC baseline) and ``pass_through.PassThrough`` (no filter). ``from_name`` builds
the controllers that ``jax_acc.sim.loop.simulate`` accepts by name (``NAMES``).
"""

from __future__ import annotations

from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.sim.controllers.acc import ACC, ACCMemory
from jax_acc.sim.controllers.base import Command, Controller, Observation
from jax_acc.sim.controllers.mpc import MPC
from jax_acc.sim.controllers.pass_through import PassThrough
from jax_acc.sim.controllers.relaxed_acc import RelaxedACC
from jax_acc.sim.params import MPCParams, SimParams

__all__ = [
  "Controller",
  "Observation",
  "Command",
  "ACC",
  "ACCMemory",
  "RelaxedACC",
  "MPC",
  "PassThrough",
  "NAMES",
  "from_name",
]

#: The controllers ``simulate`` accepts by name: the exact ACC, the MPC baseline, no filter.
NAMES = ("acc", "mpc", "none")


def from_name(
  name: str,
  veh: VehicleParams,
  params: ACCParams,
  sim: SimParams,
  mpc_params: MPCParams | None = None,
) -> Controller:
  """The controller ``name`` (one of ``NAMES``): ``ACC(veh, params, sim.accel_feedback)``,
  ``MPC(veh, mpc_params or MPCParams())`` or ``PassThrough()``."""
  if name == "acc":
    return ACC(veh, params, sim.accel_feedback)
  if name == "mpc":
    return MPC(veh, MPCParams() if mpc_params is None else mpc_params)
  if name == "none":
    return PassThrough()
  raise ValueError(f"controller must be one of {NAMES} or a Controller, got {name!r}")
