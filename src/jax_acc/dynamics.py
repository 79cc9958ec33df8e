"""Kinematic bicycle model referenced at the centre of mass.

State ``[x, y, theta, delta, v]``, input ``[ddelta, a]``::

    beta   = atan(lr * tan(delta) / (lf + lr))      slip angle at the CoM
    x'     = v * cos(theta + beta)
    y'     = v * sin(theta + beta)
    theta' = v * sin(beta) / lr
    delta' = ddelta
    v'     = a

The path curvature at the CoM is ``kappa = sin(beta) / lr``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jax_acc.params import VehicleParams

__all__ = ["slip_angle", "curvature", "bicycle_derivative"]


def slip_angle(delta, veh: VehicleParams):
  """Slip angle beta at the CoM for road-wheel angle ``delta`` (any shape) [rad]."""
  return jnp.arctan(veh.lr * jnp.tan(delta) / (veh.lf + veh.lr))


def curvature(delta, veh: VehicleParams):
  """Path curvature ``sin(beta)/lr`` of the CoM for road-wheel angle ``delta`` [1/m]."""
  return jnp.sin(slip_angle(delta, veh)) / veh.lr


def bicycle_derivative(state, veh: VehicleParams):
  """Time derivative of ``[x, y, theta]`` for ``state = (theta, delta, v)`` arrays of one shape.

  Returns:
    ``(x', y', theta')``, each of the inputs' shape.
  """
  theta, delta, v = state
  beta = slip_angle(delta, veh)
  return v * jnp.cos(theta + beta), v * jnp.sin(theta + beta), v * jnp.sin(beta) / veh.lr
