"""Parameters of the closed-loop simulator and of the MPC baseline.

``SimParams``: plant, simulated operator and link constants (``jax_acc.sim.loop``);
``MPCParams``: the MPC baseline with steering and speed intervention (``jax_acc.sim.mpc``);
``LidarParams``, ``ClusterParams``, ``MemoryParams``: the simulated 2D lidar, the scan-to-boxes
step and the obstacle memory (``jax_acc.sim.lidar``, ``jax_acc.sim.perception``,
``jax_acc.sim.memory``; docs/perception.md). All are pytrees (``jax_acc.core.pytree``): float fields are leaves, sizes and switches static.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from jax_acc.core.params import _vehicle_preset
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ScalarLike

__all__ = [
  "SimParams",
  "MPCParams",
  "LidarParams",
  "ClusterParams",
  "MemoryParams",
  "PREDICTIONS",
  "BOX_FITS",
]

#: What the controller can be told of moving road users (``jax_acc.sim.traffic.observe``).
PREDICTIONS = ("ctrv", "static", "oracle")
#: How ``jax_acc.sim.perception`` picks a cluster's box orientation.
BOX_FITS = ("area", "closeness")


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


def _positive(obj, *names: str) -> None:
  for name in names:
    value = getattr(obj, name)
    if isinstance(value, (int, float)) and not value > 0:
      raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {value!r}")


def _non_negative(obj, *names: str) -> None:
  for name in names:
    value = getattr(obj, name)
    if isinstance(value, (int, float)) and not value >= 0:
      raise ValueError(f"{type(obj).__name__}.{name} must be >= 0, got {value!r}")


@dataclass_pytree(static=("n_beams",))
@dataclasses.dataclass(frozen=True)
class LidarParams:
  """A planar scanning lidar (``jax_acc.sim.lidar``; the model: docs/perception.md).

  ``n_beams`` beams at equal steps over ``[-fov/2, fov/2]`` around the heading, from a sensor
  ``mount_x`` ahead of the centre of mass on the car's axis. A beam returns the distance to the
  first true box it meets, plus ``N(0, range_noise^2)``, where that distance is within
  ``[range_min, range_max]`` and the beam is not dropped (probability ``dropout``, independent
  per beam and scan); otherwise no return.

  The default is the rc car's sensor: the 270-degree, 1,080-beam, 10 m class of the 1:10
  testbeds (Hokuyo UST-10LX: 0.25 deg steps, 0.06-10 m, +-40 mm accuracy, taken as a 20 mm
  standard deviation). ``passenger()``: a bumper-mounted automotive 2D scanner of the SICK
  LMS511 class (190 deg at 0.25 deg, 761 beams, 80 m, 25 mm).

  Attributes:
    fov: field of view [rad].
    range_min, range_max: shortest and longest return [m].
    range_noise: standard deviation of the range noise [m].
    dropout: probability that a beam returns nothing.
    mount_x: sensor position ahead of the centre of mass [m] (on the car's axis, looking along
      its heading).
    n_beams: beams per scan (static).
  """

  fov: float = math.radians(270.0)
  range_min: float = 0.06
  range_max: float = 10.0
  range_noise: float = 0.02
  dropout: float = 0.01
  mount_x: float = 0.2
  n_beams: int = 1080

  def __post_init__(self) -> None:
    if not (isinstance(self.n_beams, int) and self.n_beams >= 2):
      raise ValueError(f"LidarParams.n_beams must be an int >= 2, got {self.n_beams!r}")
    _positive(self, "fov", "range_max")
    _non_negative(self, "range_min", "range_noise", "dropout")
    if isinstance(self.fov, float) and self.fov > 2.0 * math.pi:
      raise ValueError(f"LidarParams.fov must be <= 2 pi, got {self.fov!r}")
    if isinstance(self.dropout, float) and self.dropout > 1.0:
      raise ValueError(f"LidarParams.dropout must be <= 1, got {self.dropout!r}")

  @property
  def increment(self) -> ScalarLike:
    """Angle between neighbouring beams [rad]."""
    return self.fov / (self.n_beams - 1)

  @classmethod
  def rc_car(cls) -> LidarParams:
    """The 1:10 testbed's 270-degree, 1,080-beam, 10 m lidar (the default)."""
    return cls()

  @classmethod
  def passenger(cls) -> LidarParams:
    """A bumper-mounted automotive 2D scanner: 190 deg, 761 beams, 80 m, 25 mm noise."""
    return cls(
      fov=math.radians(190.0),
      range_min=0.7,
      range_max=80.0,
      range_noise=0.025,
      dropout=0.01,
      mount_x=2.0,
      n_beams=761,
    )

  @classmethod
  def preset(cls, name: str) -> LidarParams:
    """The sensor for vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise)."""
    return _vehicle_preset(cls, name)

  def replace(self, **changes: Any) -> LidarParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


@dataclass_pytree(static=("max_clusters", "n_angles", "fit"))
@dataclasses.dataclass(frozen=True)
class ClusterParams:
  """Scan to boxes (``jax_acc.sim.perception``; the rules: docs/perception.md).

  Breakpoints along the scan order (the adaptive breakpoint detector of Borges and Aldon,
  2004): two consecutive returns, ``dphi`` apart in angle, the first at range ``r``, belong to
  different clusters when they are farther apart than
  ``r sin(dphi) / sin(breakpoint_angle - dphi) + breakpoint_sigmas * range_noise`` (always
  when ``dphi >= breakpoint_angle``, or when more than ``skip_beams`` beams between them returned
  nothing: a beam that passes between two returns is seen free space). Each cluster gets the rectangle that contains its points,
  oriented at one of ``n_angles`` yaws over a quarter turn, the one of least area (``fit =
  "area"``) or of the points closest to its sides (``"closeness"``, Zhang et al. 2017); then
  every side shorter than ``min_extent`` is extended to it away from the sensor (the hidden
  depth of a partial view), and every side moved out by ``margin``.

  Attributes:
    breakpoint_angle: ``lambda`` of the breakpoint rule [rad].
    breakpoint_sigmas: multiple of ``LidarParams.range_noise`` added to the threshold.
    skip_beams: beams without a return (dropouts) that may lie inside one cluster.
    min_extent: shortest side of a fitted box [m] (the smallest object expected).
    margin: added to every side of a fitted box [m] (the range noise the points carry).
    closeness_floor: distance below which a point counts as on a side (``"closeness"``) [m].
    max_clusters: box slots (static); the nearest clusters are kept.
    n_angles: yaws tried per cluster (static).
    fit: ``"area"`` or ``"closeness"`` (static).
  """

  breakpoint_angle: float = math.radians(5.0)
  breakpoint_sigmas: float = 3.0
  skip_beams: float = 2.0
  min_extent: float = 0.08
  margin: float = 0.02
  closeness_floor: float = 0.01
  max_clusters: int = 32
  n_angles: int = 90
  fit: str = "closeness"

  def __post_init__(self) -> None:
    for name in ("max_clusters", "n_angles"):
      value = getattr(self, name)
      if not (isinstance(value, int) and value >= 1):
        raise ValueError(f"ClusterParams.{name} must be an int >= 1, got {value!r}")
    if self.fit not in BOX_FITS:
      raise ValueError(f"ClusterParams.fit must be one of {BOX_FITS}, got {self.fit!r}")
    _positive(self, "breakpoint_angle", "min_extent", "closeness_floor")
    _non_negative(self, "breakpoint_sigmas", "skip_beams", "margin")

  @classmethod
  def rc_car(cls) -> ClusterParams:
    """The rc car's (the default): 8 cm objects (the sweeps' 1 m scaled to 1:10 size)."""
    return cls()

  @classmethod
  def passenger(cls) -> ClusterParams:
    """The passenger car's: objects of at least 1 m, 5 cm margin."""
    return cls(min_extent=1.0, margin=0.05, closeness_floor=0.1)

  @classmethod
  def preset(cls, name: str) -> ClusterParams:
    """The rules for vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise)."""
    return _vehicle_preset(cls, name)

  def replace(self, **changes: Any) -> ClusterParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


@dataclass_pytree(static=("capacity",))
@dataclasses.dataclass(frozen=True)
class MemoryParams:
  """The obstacle memory (``jax_acc.sim.memory``; the rules: docs/perception.md).

  A detection is held in the world frame for ``hold_time`` after it was last seen, each side
  grown by ``odom_drift`` times the distance the car travelled since, plus ``shape_growth``
  times the time since; a held box that a new detection overlaps (within ``gate``) is fused
  with it (the rectangle holding both); one that no detection overlaps is released when at
  least ``free_beams`` returns of the scan passed through it (at least ``free_depth`` inside)
  and came back from beyond it. ``hold_time = 0`` is the paper's behaviour: each frame's
  detections only (``none()``).

  Attributes:
    hold_time: how long a box is held after it was last seen [s].
    odom_drift: pose uncertainty per metre travelled (odometry drift) [m/m].
    shape_growth: growth of each side per second unseen [m/s].
    gate: association distance between a held box and a detection [m].
    free_beams: returns through a held box that release it.
    free_depth: how far inside a held box a return's beam must pass to count [m].
    capacity: held boxes (static); the nearest are kept.
  """

  hold_time: float = 2.0
  odom_drift: float = 0.02
  shape_growth: float = 0.02
  gate: float = 0.05
  free_beams: float = 3.0
  free_depth: float = 0.02
  capacity: int = 16

  def __post_init__(self) -> None:
    if not (isinstance(self.capacity, int) and self.capacity >= 1):
      raise ValueError(f"MemoryParams.capacity must be an int >= 1, got {self.capacity!r}")
    _non_negative(
      self, "hold_time", "odom_drift", "shape_growth", "gate", "free_beams", "free_depth"
    )

  @classmethod
  def rc_car(cls) -> MemoryParams:
    """The rc car's (the default): held 2 s, 2 % drift, 2 cm/s growth, 5 cm gate."""
    return cls()

  @classmethod
  def passenger(cls) -> MemoryParams:
    """The passenger car's: held 2 s, 2 % drift, 0.2 m/s growth, 0.5 m gate."""
    return cls(shape_growth=0.2, gate=0.5, free_depth=0.2)

  @classmethod
  def none(cls, capacity: int = 16) -> MemoryParams:
    """No memory, the paper's behaviour: the filter is told each frame's detections only."""
    return cls(hold_time=0.0, capacity=capacity)

  @classmethod
  def preset(cls, name: str) -> MemoryParams:
    """The memory for vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise)."""
    return _vehicle_preset(cls, name)

  def replace(self, **changes: Any) -> MemoryParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)
