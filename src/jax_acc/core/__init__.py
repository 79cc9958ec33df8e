"""The safety filter: parameters, datatypes and the chain that computes one command.

``params`` (filter, vehicle and relaxation parameters; ACCParams files), ``pytree`` (the one way
pytrees are defined), ``datatypes``, ``dynamics`` (kinematic bicycle), ``tree`` (trajectory
tree, critical curvature), ``collision`` (ellipse tests), ``prediction`` (moving obstacles in the
collision check), ``safe_progress``, ``velocity_qp``
(the comfortable profile), ``validation`` (trace-time input checks), ``filter``
(``compute_command``: the chain and its fail-safe rules) and ``relaxed`` (the smooth filter for
gradients). Imports only ``jax_acc.kernels`` from the rest of the package.
"""

from jax_acc.core import (
  collision,
  datatypes,
  dynamics,
  filter,
  params,
  prediction,
  pytree,
  relaxed,
  safe_progress,
  tree,
  validation,
  velocity_qp,
)
from jax_acc.core.datatypes import (
  FilterOutput,
  ObstacleMotion,
  Obstacles,
  PredictedPoses,
  QPSolution,
  State,
)
from jax_acc.core.filter import compute_command, safety_envelope
from jax_acc.core.params import (
  ACCParams,
  RelaxParams,
  VehicleParams,
  load_acc_params,
  save_acc_params,
)
from jax_acc.core.relaxed import relaxed_command

__all__ = [
  "collision",
  "datatypes",
  "dynamics",
  "filter",
  "params",
  "prediction",
  "pytree",
  "relaxed",
  "safe_progress",
  "tree",
  "validation",
  "velocity_qp",
  "ACCParams",
  "FilterOutput",
  "ObstacleMotion",
  "PredictedPoses",
  "Obstacles",
  "QPSolution",
  "RelaxParams",
  "State",
  "VehicleParams",
  "compute_command",
  "load_acc_params",
  "relaxed_command",
  "safety_envelope",
  "save_acc_params",
]
