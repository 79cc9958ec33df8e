"""The trajectory tree: M constant-steering-rate futures that all brake to a stop.

Branch ``m`` (m = 0..M-1) applies the steering rate ``ddelta_m = -ddmax + 2*ddmax*m/(M-1)`` and
the deceleration ``a_stop = -v0/T_H`` with ``v0 = max(v, v_tree_floor)``, N forward-Euler steps of
``t_s = T_H/N`` of the kinematic bicycle (``jax_acc.core.dynamics``)::

    x_{n+1}     = x_n + t_s v_n cos(theta_n + beta_n)      (pose first, from delta_n and v_n)
    y_{n+1}     = y_n + t_s v_n sin(theta_n + beta_n)
    theta_{n+1} = theta_n + t_s v_n sin(beta_n) / lr
    delta_{n+1} = clip(delta_n + t_s ddelta_m, -delta_max, delta_max)
    v_{n+1}     = max(v_n + t_s a_stop, 0)

``delta_0`` is the measured steering angle clipped to ``+-delta_max``. With a constant rate the
clipped recursion has the closed form ``delta_n = clip(delta_0 + n t_s ddelta_m)`` and the speed
``v_n = max(v0 + n t_s a_stop, 0)``, so the whole tree is two cumulative sums over time: no loop.
Progress is the accumulated step length ``p_n = sum_{k<n} t_s v_k``; it is the same on every
branch, because the speed profile does not depend on steering.

The tree is built in the vehicle frame at the control instant (CoM at the origin, heading 0);
``to_world`` maps it into the world frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jax_acc.core import dynamics
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import Array, DTypeLike, Float, ScalarLike

__all__ = ["steering_rates", "tree_speed", "build_tree", "critical_curvature", "to_world"]


def steering_rates(params: ACCParams, dtype: DTypeLike = jnp.float32) -> Float[Array, " branches"]:
  """(M,) steering rates of the branches, from ``-ddelta_max`` to ``+ddelta_max`` [rad/s]."""
  m = jnp.arange(params.n_branches, dtype=dtype)
  return -params.ddelta_max + 2.0 * params.ddelta_max * m / (params.n_branches - 1)


def tree_speed(v: ScalarLike, params: ACCParams) -> Float[Array, " stages"]:
  """(N+1,) speed profile of every branch, ``max(v0 + n t_s a_stop, 0)`` with the floor on v0."""
  v0 = jnp.maximum(v, params.v_tree_floor)
  n = jnp.arange(params.n_steps + 1, dtype=jnp.result_type(v0))
  a_stop = -v0 / params.horizon
  return jnp.maximum(v0 + n * params.t_s * a_stop, 0.0)


def _steering_profile(delta, rate, veh: VehicleParams, params: ACCParams):
  """Steering angles ``clip(clip(delta) + n t_s rate)`` for rates of any shape -> (..., N+1)."""
  d0 = jnp.clip(delta, -veh.delta_max, veh.delta_max)
  n = jnp.arange(params.n_steps + 1, dtype=jnp.result_type(d0, rate))
  return jnp.clip(d0 + n * params.t_s * rate[..., None], -veh.delta_max, veh.delta_max)


@jax.named_scope("jax_acc.build_tree")
def build_tree(
  delta: ScalarLike, v: ScalarLike, veh: VehicleParams, params: ACCParams
) -> tuple[Float[Array, "branches stages 5"], Float[Array, " stages"]]:
  """The tree in the vehicle frame.

  Args:
    delta: () measured road-wheel angle [rad].
    v: () measured speed [m/s].

  Returns:
    states: (M, N+1, 5) ``[x, y, theta, delta, v]`` in the vehicle frame at the control instant.
    progress: (N+1,) progress p_n along every branch [m].
  """
  dtype = jnp.result_type(delta, v, jnp.float32)
  rates = steering_rates(params, dtype)  # (M,)
  steer = _steering_profile(delta, rates, veh, params)  # (M, N+1)
  speed = tree_speed(v, params)  # (N+1,)
  step = params.t_s * speed[:-1]  # (N,)  step lengths
  steer_cs = dynamics.cos_sin(steer[:, :-1])  # (M, N, 2), materialised
  cos_beta, sin_beta = dynamics.slip_trig(steer_cs[..., 0], steer_cs[..., 1], veh)
  theta = _prefix_sums(step * sin_beta / veh.lr)  # (M, N+1)
  # cos and sin of the course theta + beta by the angle sums, from cos/sin(theta) of every
  # state, which the collision check needs too (the same expression: XLA computes it once).
  heading = dynamics.cos_sin(theta)  # (M, N+1, 2)
  cos_th, sin_th = heading[:, :-1, 0], heading[:, :-1, 1]
  x = _prefix_sums(step * (cos_th * cos_beta - sin_th * sin_beta))
  y = _prefix_sums(step * (sin_th * cos_beta + cos_th * sin_beta))
  speed_m = jnp.broadcast_to(speed, steer.shape)
  states = jnp.stack([x, y, theta, steer, speed_m], axis=-1)
  return states, _prefix_sums(step)


def _prefix_sums(increments):
  """``[0, d_0, d_0 + d_1, ...]``: (..., N) -> (..., N+1), as one product with a triangular
  matrix of ones (XLA's CPU backend lowers ``cumsum`` to a padded window reduction that costs
  O(N^2) and several kernels; the product sums each prefix in float32 at full precision)."""
  n = increments.shape[-1]
  lower = (jnp.arange(n)[:, None] < jnp.arange(n + 1)[None, :]).astype(increments.dtype)
  return jnp.matmul(increments, lower, precision=jax.lax.Precision.HIGHEST)


def critical_curvature(
  delta: ScalarLike, veh: VehicleParams, params: ACCParams
) -> Float[Array, " stages"]:
  """(N+1,) curvature ``sin(beta_n)/lr`` of the critical branch, stages 0..N [1/m].

  The critical branch steers at ``+ddelta_max`` if ``delta > 0``, else at ``-ddelta_max``: the
  profile that reaches the steering limit earliest.
  """
  rate = jnp.where(delta > 0, params.ddelta_max, -params.ddelta_max)
  return dynamics.curvature(_steering_profile(delta, rate, veh, params), veh)


def to_world(
  states: Float[Array, "*batch 5"], x0: ScalarLike, y0: ScalarLike, theta0: ScalarLike
) -> Float[Array, "*batch 5"]:
  """Maps vehicle-frame tree states (..., 5) into the world frame of pose ``(x0, y0, theta0)``."""
  c, s = jnp.cos(theta0), jnp.sin(theta0)
  x, y = states[..., 0], states[..., 1]
  return jnp.stack(
    [
      x0 + c * x - s * y,
      y0 + s * x + c * y,
      theta0 + states[..., 2],
      states[..., 3],
      states[..., 4],
    ],
    axis=-1,
  )
