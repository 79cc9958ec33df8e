"""Kinematic bicycle model referenced at the centre of mass.

State ``[x, y, theta, delta, v]``, input ``[ddelta, a]``::

    beta   = atan(lr * tan(delta) / (lf + lr))      slip angle at the CoM
    x'     = v * cos(theta + beta)
    y'     = v * sin(theta + beta)
    theta' = v * sin(beta) / lr
    delta' = ddelta
    v'     = a

The path curvature at the CoM is ``kappa = sin(beta) / lr``. Since ``tan(beta) = k tan(delta)``
with ``k = lr / (lf + lr)``::

    (cos(beta), sin(beta)) = (cos(delta), k sin(delta)) / sqrt(cos^2(delta) + k^2 sin^2(delta))

for ``|delta| < pi/2`` (``slip_trig``: no tangent, no arctangent).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jax_acc.core.params import VehicleParams
from jax_acc.core.typing import Array, Float

__all__ = ["slip_angle", "slip_trig", "cos_sin", "curvature", "bicycle_derivative"]


def slip_angle(delta: Float[Array, "*batch"], veh: VehicleParams) -> Float[Array, "*batch"]:
  """Slip angle beta at the CoM for road-wheel angle ``delta`` (any shape) [rad]."""
  return jnp.arctan(veh.lr * jnp.tan(delta) / (veh.lf + veh.lr))


def slip_trig(
  cos_delta: Float[Array, "*batch"], sin_delta: Float[Array, "*batch"], veh: VehicleParams
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"]]:
  """``(cos(beta), sin(beta))`` of the slip angle from ``cos(delta), sin(delta)`` of road-wheel
  angles ``|delta| < pi/2`` (any shape), in closed form: one reciprocal square root (XLA's CPU
  ``tan`` and ``arctan`` cost several times a sine each)."""
  ks = veh.lr / (veh.lf + veh.lr) * sin_delta
  inv_norm = jax.lax.rsqrt(cos_delta * cos_delta + ks * ks)
  return cos_delta * inv_norm, ks * inv_norm


def cos_sin(angle: Float[Array, "*batch"]) -> Float[Array, "*batch 2"]:
  """``stack([cos(angle), sin(angle)], -1)``, (..., 2), materialised: stacked and behind an
  optimization barrier (neither alone does it), since XLA:CPU otherwise fuses the sine and
  cosine into every consumer and evaluates them there again, e.g. once per state and obstacle
  in the collision check. Only the two functions go into the stack: XLA computes each entry of
  a stacked array from its own operand's expression, so shared work above the stack would be
  done twice. The tree and the collision check call it on the same headings, and XLA computes
  it once for both."""
  return jax.lax.optimization_barrier(jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1))


def curvature(delta: Float[Array, "*batch"], veh: VehicleParams) -> Float[Array, "*batch"]:
  """Path curvature ``sin(beta)/lr`` of the CoM for road-wheel angle ``delta`` [1/m]."""
  return jnp.sin(slip_angle(delta, veh)) / veh.lr


def bicycle_derivative(
  state: tuple[Float[Array, "*batch"], Float[Array, "*batch"], Float[Array, "*batch"]],
  veh: VehicleParams,
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"], Float[Array, "*batch"]]:
  """Time derivative of ``[x, y, theta]`` for ``state = (theta, delta, v)`` arrays of one shape.

  Returns:
    ``(x', y', theta')``, each of the inputs' shape.
  """
  theta, delta, v = state
  beta = slip_angle(delta, veh)
  return v * jnp.cos(theta + beta), v * jnp.sin(theta + beta), v * jnp.sin(beta) / veh.lr
