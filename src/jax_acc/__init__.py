"""jax-acc: the steering action-aware ACC safety filter of teleoperated cars, in JAX.

Public API (DESIGN.md section 3)::

    veh = jax_acc.VehicleParams.passenger()      # or VehicleParams.rc_car()
    params = jax_acc.ACCParams()
    state = jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=0.0, v=5.0, a=0.0)
    obs = jax_acc.Obstacles.from_boxes(boxes, capacity=8)
    out = jax_acc.compute_command(state, v_des, obs, veh, params)
"""

from jax_acc.datatypes import FilterOutput, Obstacles, QPSolution, State
from jax_acc.filter import compute_command
from jax_acc.params import ACCParams, VehicleParams

__version__ = "0.1.0"

__all__ = ["ACCParams", "FilterOutput", "Obstacles", "QPSolution", "State", "VehicleParams",
           "compute_command"]
