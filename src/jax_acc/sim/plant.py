"""The plant: the vehicle the closed loop drives, stepped at 100 Hz.

Kinematic bicycle at the centre of mass (``jax_acc.core.dynamics``), forward Euler over
``PLANT_DT``. The commanded speed is tracked near-instantly within an acceleration clamp,
``a = clip((v_cmd - v)/dt, plant_a_min, plant_a_max)``; the road-wheel angle moves toward its
command at at most ``plant_steer_rate``; the speed is clamped at 0 (the plant does not reverse).
"""

from __future__ import annotations

import jax.numpy as jnp

from jax_acc.core import dynamics
from jax_acc.core.datatypes import State
from jax_acc.core.params import VehicleParams
from jax_acc.core.typing import ScalarLike
from jax_acc.sim.params import SimParams

__all__ = ["PLANT_DT", "plant_step"]

#: Plant step [s] (100 Hz).
PLANT_DT = 0.01


def plant_step(
  state: State, v_cmd: ScalarLike, delta_cmd: ScalarLike, veh: VehicleParams, sim: SimParams
) -> State:
  """One 10 ms plant step.

  Args:
    state: the plant now (scalar fields; ``a`` is not read).
    v_cmd, delta_cmd: () commanded speed [m/s] and road-wheel angle [rad].

  Returns:
    The plant 10 ms later; its ``a`` is the acceleration realised over the step [m/s^2].
  """
  a = jnp.clip((v_cmd - state.v) / PLANT_DT, sim.plant_a_min, sim.plant_a_max)
  rate = jnp.clip(
    (jnp.clip(delta_cmd, -veh.delta_max, veh.delta_max) - state.delta) / PLANT_DT,
    -sim.plant_steer_rate,
    sim.plant_steer_rate,
  )
  dx, dy, dtheta = dynamics.bicycle_derivative((state.theta, state.delta, state.v), veh)
  v_new = jnp.maximum(state.v + PLANT_DT * a, 0.0)
  return State(
    x=state.x + PLANT_DT * dx,
    y=state.y + PLANT_DT * dy,
    theta=state.theta + PLANT_DT * dtheta,
    delta=state.delta + PLANT_DT * rate,
    v=v_new,
    a=(v_new - state.v) / PLANT_DT,
  )
