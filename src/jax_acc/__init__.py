"""jax-acc: the steering action-aware ACC safety filter of teleoperated cars, in JAX.

The package is layered; each layer imports only the ones before it (``tests/test_layers.py``)::

    jax_acc.kernels   fused CPU kernels (XLA FFI), no other jax-acc import
    jax_acc.core      the filter: parameters, datatypes, tree, collision, QP, compute_command
    jax_acc.sim       the closed-loop simulator: plant, operator, link, faults, MPC, traffic,
                      metrics
    jax_acc.studies   families, sweeps, reports, tuning, figures
    jax_acc.viz       the browser viewer (``jax-acc view``)
    jax_acc.cli       the ``jax-acc`` command

This namespace re-exports the public API::

    veh = jax_acc.VehicleParams.passenger()      # or VehicleParams.rc_car()
    params = jax_acc.ACCParams()
    state = jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=0.0, v=5.0, a=0.0)
    obs = jax_acc.Obstacles.from_boxes(boxes, capacity=8)
    out = jax_acc.compute_command(state, v_des, obs, veh, params)
"""

from jax_acc import core, kernels, sim, studies
from jax_acc._version import __version__
from jax_acc.core import (
  ACCParams,
  FilterOutput,
  ObstacleMotion,
  Obstacles,
  PredictedPoses,
  QPSolution,
  RelaxParams,
  State,
  VehicleParams,
  compute_command,
  load_acc_params,
  relaxed_command,
  safety_envelope,
  save_acc_params,
)
from jax_acc.sim import (
  Faults,
  MPCParams,
  Operator,
  Record,
  SimParams,
  controllers,
  scenarios,
  simulate,
  traffic,
)
from jax_acc.studies import (
  Family,
  TuneConfig,
  TuneObjective,
  load_family,
  load_results,
  run_sweep,
  tuning,
)

__all__ = [
  "core",
  "kernels",
  "sim",
  "studies",
  "scenarios",
  "traffic",
  "tuning",
  "__version__",
  "ACCParams",
  "Faults",
  "Family",
  "FilterOutput",
  "MPCParams",
  "ObstacleMotion",
  "PredictedPoses",
  "Obstacles",
  "Operator",
  "QPSolution",
  "RelaxParams",
  "SimParams",
  "State",
  "TuneConfig",
  "TuneObjective",
  "VehicleParams",
  "compute_command",
  "load_acc_params",
  "load_family",
  "load_results",
  "relaxed_command",
  "run_sweep",
  "safety_envelope",
  "save_acc_params",
  "simulate",
  "Record",
  "controllers",
]
