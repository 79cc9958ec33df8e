"""Parameters of the closed-loop simulator and of the MPC baseline.

``SimParams``: plant, simulated operator and link constants (``jax_acc.sim.loop``);
``MPCParams``: the MPC baseline with steering and speed intervention (``jax_acc.sim.mpc``).
Both are pytrees (``jax_acc.core.pytree``): float fields are leaves, sizes and switches static.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from jax_acc.core.params import _vehicle_preset
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ScalarLike

__all__ = ["SimParams", "MPCParams", "PREDICTIONS"]

#: What the controller can be told of moving road users (``jax_acc.sim.traffic.observe``).
PREDICTIONS = ("ctrv", "static", "oracle")


@dataclass_pytree(static=("max_latency_steps", "accel_feedback", "prediction"))
@dataclasses.dataclass(frozen=True)
class SimParams:
  """Closed-loop simulation: plant, simulated operator, link (the authors' set-up; docs/method.md).

  Rates are fixed by the schedule of ``jax_acc.sim.loop`` (plant 100 Hz, operator 50 Hz,
  controller 20 Hz); the fields below are the models' constants.

  Attributes:
    plant_a_min, plant_a_max: the plant's acceleration clamp while tracking the commanded speed
      [m/s^2].
    plant_steer_rate: road-wheel rate limit of the plant [rad/s] (90 deg/s).
    operator_gain_lateral, operator_gain_heading: gains of the feedback-linearisation path
      tracker (0.5, 0.7).
    operator_lookahead: look-ahead distance of the tracker [m].
    operator_steer_rate: the operator's steering-rate clamp [rad/s] (60 deg/s).
    operator_v_des: the operator's desired speed [m/s].
    latency: operator-to-vehicle command delay [s], rounded to the operator's 20 ms steps and
      capped at ``max_latency_steps``.
    link_timeout: when no new operator command has arrived for longer than this, the vehicle
      takes the desired speed as 0 (a stop) and keeps the last steering [s].
    max_latency_steps: static length of the delay buffer, in 20 ms operator steps.
    accel_feedback: the ACC's a_0: ``"plan"`` (the previous plan's a_1, as the authors did) or
      ``"measured"`` (the plant's acceleration averaged over the last 50 ms).
    prediction: what the controller is told of moving road users (``jax_acc.sim.traffic``):
      ``"ctrv"`` (their boxes now with a constant speed and yaw rate prediction from the state
      seen now), ``"static"`` (their boxes now as standing obstacles) or ``"oracle"`` (their
      true future: the trajectory's own samples as explicit predicted poses, no prediction
      error). Static worlds ignore it.
  """

  plant_a_min: float = -8.0
  plant_a_max: float = 4.0
  plant_steer_rate: float = math.radians(90.0)
  operator_gain_lateral: float = 0.5
  operator_gain_heading: float = 0.7
  operator_lookahead: float = 2.0
  operator_steer_rate: float = math.radians(60.0)
  operator_v_des: float = 5.0
  latency: float = 0.0
  link_timeout: float = 0.5
  max_latency_steps: int = 25
  accel_feedback: str = "plan"
  prediction: str = "ctrv"

  def __post_init__(self) -> None:
    if self.accel_feedback not in ("plan", "measured"):
      raise ValueError(f"accel_feedback must be 'plan' or 'measured', got {self.accel_feedback!r}")
    if self.prediction not in PREDICTIONS:
      raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
    if not (isinstance(self.max_latency_steps, int) and self.max_latency_steps >= 0):
      raise ValueError(f"max_latency_steps must be an int >= 0, got {self.max_latency_steps!r}")

  def replace(self, **changes: Any) -> SimParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


_MPC_STATIC = ("n_steps", "n_iters", "disc_positions")


@dataclass_pytree(static=_MPC_STATIC)
@dataclasses.dataclass(frozen=True)
class MPCParams:
  """Parameters of the MPC baseline with steering and speed intervention (``jax_acc.sim.mpc``).

  The authors' formulation (docs/method.md, "The MPC baseline"): kinematic bicycle
  ``[x, y, theta, delta, v]``, input ``[ddelta, a]``, forward Euler over ``t_s = horizon/n_steps``.

  Attributes (float fields are differentiable leaves):
    horizon: prediction horizon [s].
    w_ddelta, w_a: weights of ``ddelta_i^2`` and ``a_i^2``, every stage i = 0..N-1.
    w_delta, w_v: weights of ``(delta_i - delta_op)^2`` and ``(v_i - v_op)^2``, stages 1..N-1,
      each discounted by ``exp(-discount*(i-1))``.
    discount: decay rate of the tracking weights per stage.
    w_vterm: weight of the terminal ``v_N^2``.
    ddelta_max: hard steering-rate bound |ddelta| <= ddelta_max [rad/s] (60 deg/s).
    a_min, a_max: hard acceleration bounds [m/s^2].
    disc_radius_scale: ego disc radius = ``disc_radius_scale * width / 2``.
    w_slack_lin, w_slack_quad: cost ``w_slack_lin*t + w_slack_quad*t^2`` of each obstacle
      constraint's violation ``t >= 0``.

  Static fields (shape arrays; changing them recompiles):
    n_steps: N (40).
    n_iters: interior-point iterations (fixed budget, no ``while_loop``).
    disc_positions: centres of the ego discs, as fractions of the body length measured from the
      rear bumper along the heading.
  """

  horizon: float = 2.0
  w_ddelta: float = 0.01
  w_a: float = 0.01
  w_delta: float = 350.0
  w_v: float = 1.0
  discount: float = 0.05
  w_vterm: float = 1000.0
  ddelta_max: float = math.radians(60.0)
  a_min: float = -3.5
  a_max: float = 2.0
  disc_radius_scale: float = 1.2
  w_slack_lin: float = 50.0
  w_slack_quad: float = 0.25
  n_steps: int = 40
  n_iters: int = 30
  disc_positions: tuple[float, ...] = (0.15, 0.383, 0.617, 0.85)

  def __post_init__(self) -> None:
    if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
      raise ValueError(f"n_steps must be an int >= 2, got {self.n_steps!r}")
    if not (isinstance(self.n_iters, int) and self.n_iters >= 1):
      raise ValueError(f"n_iters must be an int >= 1, got {self.n_iters!r}")
    if not (isinstance(self.disc_positions, tuple) and len(self.disc_positions) >= 1):
      raise ValueError(f"disc_positions must be a non-empty tuple, got {self.disc_positions!r}")

  @property
  def t_s(self) -> ScalarLike:
    """Step length [s]."""
    return self.horizon / self.n_steps

  @classmethod
  def passenger(cls) -> MPCParams:
    """Weights of the authors' passenger-car MPC (the default)."""
    return cls()

  @classmethod
  def rc_car(cls) -> MPCParams:
    """Weights of the authors' 1:10-scale rc-car MPC."""
    return cls(w_ddelta=0.25, w_a=0.005, w_delta=350.0, w_v=4.5)

  @classmethod
  def preset(cls, name: str) -> MPCParams:
    """The weights for vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise)."""
    return _vehicle_preset(cls, name)

  def replace(self, **changes: Any) -> MPCParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)
