"""Moving road users in the closed loop: what they do (the truth) and what the filter is told.

The truth is a ``Trajectory``: every road user's box, speed and yaw rate sampled at times
``t0 + i dt``. Between samples it is interpolated linearly (position, speed, yaw rate; the yaw
along the shorter way round), and that interpolation *is* the truth the plant's metrics and the
perception read. Recorded traffic gives a Trajectory directly; scripted behaviours
(``Script``) are integrated into one by ``render``.

What the filter is told (``observe``) is made from the state perception sees at the control
instant, so it can differ from what the road user then does:

* ``"ctrv"``: the box now, with the prediction "constant speed along its heading, constant yaw
  rate" (``jax_acc.core.datatypes.ObstacleMotion``). Exact while a script phase lasts; wrong
  after the road user brakes, starts, turns or changes lanes.
* ``"static"``: the box now, as a standing obstacle (the paper's filter among moving traffic).
* ``"oracle"``: the box now with its true future, the trajectory's own samples as explicit
  predicted poses (``jax_acc.core.datatypes.PredictedPoses``): no prediction error, the
  reference against which the other predictions' errors are measured. A road user that leaves
  the trajectory is predicted to stand where it was last seen.

A ``Script`` drives each road user through up to P phases. Phase ``p`` starts at
``phase_time[p]`` and lasts until the next one starts; during it the road user turns at
``phase_yaw_rate[p]`` and its speed moves toward ``phase_speed[p]`` at ``phase_accel[p]``
(clamped there: it reaches the target speed and keeps it). Before its first phase a road user
keeps its initial speed and heading. A road user that stands does not turn. The six
behaviours of the issue's list (``constant``, ``turning``, ``braking``, ``crossing``,
``oncoming``, ``cutting_in``) are one-row scripts; ``Script.stack`` pads rows to a capacity.

``render`` integrates a script at ``substeps`` steps per sample: the speed changes by at most
``accel * h`` per step of length ``h`` and the centre moves along the exact arc of the step's
mean speed and yaw rate, which is exact for constant speed and yaw rate and second-order
accurate while the speed changes (tests/sim/test_traffic.py measures it against a float64
midpoint-rule integration at 1 ms in numpy).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jax_acc.core import prediction
from jax_acc.core.datatypes import ObstacleMotion, Obstacles, PredictedPoses
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import Array, ArrayLike, Float, ScalarLike
from jax_acc.sim.params import PREDICTIONS

__all__ = [
  "PREDICTIONS",
  "NEVER",
  "WALK_ACCEL",
  "Script",
  "Trajectory",
  "render",
  "observe",
  "told",
  "truth_at",
  "ctrv_motion",
  "oracle_poses",
  "lane_change_rate",
  "constant",
  "turning",
  "braking",
  "crossing",
  "oncoming",
  "cutting_in",
]

#: The start time of a phase that never starts [s] (padding of scripts with fewer phases).
NEVER = 1e9
#: How fast a pedestrian who starts to walk reaches their speed [m/s^2].
WALK_ACCEL = 2.0


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Trajectory:
  """The true motion of K road users, sampled at ``t0 + i dt`` for ``i = 0 .. T-1``.

  Attributes:
    boxes: (T, K, 5) ``[x, y, yaw, length, width]`` at each sample [m, rad], world frame.
    speed: (T, K) speed along the heading [m/s].
    yaw_rate: (T, K) [rad/s].
    valid: (T, K) bool: the road user exists at that sample (recorded traffic enters and
      leaves; padding slots are never valid).
    t0: () time of the first sample [s].
    dt: () sample interval [s].
  """

  boxes: Array
  speed: Array
  yaw_rate: Array
  valid: Array
  t0: Array
  dt: Array

  @property
  def capacity(self) -> int:
    return self.boxes.shape[-2]

  @property
  def end_time(self) -> Array:
    """() time of the last sample [s]: the truth is not known after it."""
    return self.t0 + (self.boxes.shape[-3] - 1) * self.dt

  def at(self, t: Float[ArrayLike, "*times"]) -> Trajectory:
    """The road users at times ``t`` (...): boxes (..., K, 5), speed, yaw_rate, valid (..., K).

    Linear between samples (the yaw the shorter way round); a road user is valid at ``t`` when
    it is valid at both neighbouring samples and ``t0 <= t <= end_time``. Returns a Trajectory
    whose leading axes are those of ``t`` (``t0`` and ``dt`` unchanged).
    """
    t = jnp.asarray(t, self.boxes.dtype)
    n = self.boxes.shape[-3]
    u = (t - self.t0) / self.dt
    i = jnp.clip(jnp.floor(u), 0, max(n - 2, 0)).astype(jnp.int32)
    j = jnp.minimum(i + 1, n - 1)
    w = jnp.clip(u - i, 0.0, 1.0)[..., None]
    lerp = lambda x: x[i] + w * (x[j] - x[i])
    b0, b1 = self.boxes[i], self.boxes[j]
    turn = jnp.remainder(b1[..., 2] - b0[..., 2] + math.pi, 2.0 * math.pi) - math.pi
    boxes = jnp.concatenate(
      [b0[..., :2] + w[..., None] * (b1[..., :2] - b0[..., :2]), (b0[..., 2] + w * turn)[..., None],
       b0[..., 3:]],
      axis=-1,
    )  # fmt: skip
    inside = (t >= self.t0) & (t <= self.end_time + 1e-6 * self.dt)
    return Trajectory(
      boxes=boxes,
      speed=lerp(self.speed),
      yaw_rate=lerp(self.yaw_rate),
      valid=self.valid[i] & self.valid[j] & inside[..., None],
      t0=self.t0,
      dt=self.dt,
    )


def observe(traffic: Trajectory, t: ScalarLike, prediction: str = "ctrv") -> Obstacles:
  """What the filter is told at time ``t``: the boxes now and a prediction (module docstring).

  Args:
    traffic: the truth.
    t: () the control instant [s].
    prediction: one of ``PREDICTIONS`` (static).

  Returns:
    Obstacles (K,): boxes and validity at ``t``; with ``"ctrv"`` the motion ``speed * (cos yaw,
    sin yaw)`` and the yaw rate seen at ``t``, with ``"static"`` no motion, with ``"oracle"``
    the true future (``oracle_poses``).
  """
  if prediction not in PREDICTIONS:
    raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
  now = traffic.at(t)
  if prediction == "static":
    return Obstacles(boxes=now.boxes, valid=now.valid)
  if prediction == "oracle":
    return Obstacles(now.boxes, now.valid, oracle_poses(traffic, t))
  return Obstacles(now.boxes, now.valid, ctrv_motion(now.boxes, now.speed, now.yaw_rate))


def oracle_poses(traffic: Trajectory, t: ScalarLike) -> PredictedPoses:
  """The road users' true future as explicit predicted poses: every sample of the trajectory
  (T, K) with its time, told at ``t``. Samples where a road user is not valid (before it enters,
  after it leaves) take its nearest valid pose, the last one seen where there is one."""
  n, k = traffic.valid.shape[-2:]
  index = jnp.arange(n)[:, None]
  last_seen = lax.cummax(jnp.where(traffic.valid, index, -1), axis=0)
  next_seen = lax.cummin(jnp.where(traffic.valid, index, n), axis=0, reverse=True)
  fill = jnp.clip(jnp.where(last_seen >= 0, last_seen, next_seen), 0, n - 1)  # (T, K)
  pose = traffic.boxes[fill, jnp.arange(k)[None, :], :3]
  time = traffic.t0 + jnp.arange(n, dtype=traffic.boxes.dtype) * traffic.dt
  return PredictedPoses(time=time, pose=pose, now=jnp.asarray(t, traffic.boxes.dtype))


def ctrv_motion(
  boxes: Float[Array, "*batch 5"], speed: Float[Array, "*batch"], yaw_rate: Float[Array, "*batch"]
) -> ObstacleMotion:
  """The constant speed and yaw rate prediction of boxes seen with ``speed`` along their
  heading [m/s] and ``yaw_rate`` [rad/s]: velocity ``speed * (cos yaw, sin yaw)``."""
  yaw = boxes[..., 2]
  velocity = speed[..., None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], axis=-1)
  return ObstacleMotion(velocity=velocity, yaw_rate=yaw_rate)


def told(world: Obstacles | Trajectory, t: ScalarLike, prediction: str = "ctrv") -> Obstacles:
  """What the filter is told at time ``t`` of a world: static ``Obstacles`` as they are, moving
  road users through ``observe``."""
  if isinstance(world, Trajectory):
    return observe(world, t, prediction)
  return world


def truth_at(
  world: Obstacles | Trajectory, t: Float[ArrayLike, " times"]
) -> tuple[Float[Array, "times boxes 5"], Float[Array, "times boxes"]]:
  """The true boxes (T, K, 5) and validity (T, K) of a world at times ``t`` (T,); static boxes
  broadcast over the times."""
  if isinstance(world, Trajectory):
    now = world.at(t)
    return now.boxes, now.valid
  t = jnp.asarray(t)
  return (
    jnp.broadcast_to(world.boxes, t.shape + world.boxes.shape),
    jnp.broadcast_to(world.valid, t.shape + world.valid.shape),
  )


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Script:
  """Scripted road users: K rows of up to P phases each (module docstring).

  Attributes:
    boxes: (K, 5) ``[x, y, yaw, length, width]`` at t = 0 [m, rad].
    valid: (K,) bool.
    speed: (K,) speed along the heading at t = 0 [m/s], >= 0.
    phase_time: (K, P) start of each phase [s], non-decreasing along P (padding: 1e9).
    phase_speed: (K, P) the speed the phase moves toward [m/s], >= 0.
    phase_accel: (K, P) how fast it gets there [m/s^2], > 0.
    phase_yaw_rate: (K, P) [rad/s].
  """

  boxes: Array
  valid: Array
  speed: Array
  phase_time: Array
  phase_speed: Array
  phase_accel: Array
  phase_yaw_rate: Array

  @classmethod
  def stack(
    cls,
    rows: Sequence[Script],
    capacity: int | None = None,
    phases: int | None = None,
    dtype: Any = jnp.float32,
  ) -> Script:
    """Rows (one-row scripts, e.g. from ``braking``) as one script of ``capacity`` rows (default:
    as many as given) and ``phases`` phases (default: the longest row's, at least 1); host side,
    numpy. Scripts of equal capacity and phases stack into a batch for ``vmap``.

    Raises:
      ValueError: more rows than ``capacity`` or a row with more phases than ``phases``.
    """
    capacity = len(rows) if capacity is None else capacity
    if len(rows) > capacity:
      raise ValueError(f"{len(rows)} road users do not fit capacity={capacity}")
    longest = max([np.shape(r.phase_time)[-1] for r in rows] + [1])
    phases = longest if phases is None else phases
    if longest > phases:
      raise ValueError(f"a row has {longest} phases, more than phases={phases}")
    out = dict(
      boxes=np.tile([[0.0, 0.0, 0.0, 1.0, 1.0]], (capacity, 1)),
      valid=np.zeros(capacity, bool),
      speed=np.zeros(capacity),
      phase_time=np.full((capacity, phases), NEVER),
      phase_speed=np.zeros((capacity, phases)),
      phase_accel=np.ones((capacity, phases)),
      phase_yaw_rate=np.zeros((capacity, phases)),
    )
    for k, row in enumerate(rows):
      for name, table in out.items():
        value = np.asarray(getattr(row, name))[0]
        if table.ndim == 2 and name != "boxes":
          table[k, : value.shape[-1]] = value
        else:
          table[k] = value
    return cls(
      **{n: jnp.asarray(v) if n == "valid" else jnp.asarray(v, dtype) for n, v in out.items()}
    )


def _row(box, speed, phases) -> Script:
  """A one-row script: ``phases`` a list of (time, speed, accel, yaw_rate)."""
  box = np.asarray(box, float)
  if box.shape != (5,) or not np.all(box[3:] > 0):
    raise ValueError(f"box must be [x, y, yaw, length, width] with sizes > 0, got {box.tolist()}")
  if speed < 0:
    raise ValueError(f"speed must be >= 0, got {speed}")
  columns = np.array(phases, float).reshape(-1, 4).T if phases else np.zeros((4, 0))
  if np.any(np.diff(columns[0]) < 0):
    raise ValueError(f"phase times must not decrease, got {columns[0].tolist()}")
  if np.any(columns[1] < 0) or np.any(columns[2] <= 0):
    raise ValueError("a phase's speed must be >= 0 and its acceleration > 0")
  return Script(
    boxes=box[None],
    valid=np.ones(1, bool),
    speed=np.array([float(speed)]),
    phase_time=columns[0][None],
    phase_speed=columns[1][None],
    phase_accel=columns[2][None],
    phase_yaw_rate=columns[3][None],
  )


def constant(box: ArrayLike, speed: float) -> Script:
  """A road user that keeps its speed [m/s] and heading (``box``'s yaw) forever."""
  return _row(box, speed, [])


def turning(box: ArrayLike, speed: float, yaw_rate: float) -> Script:
  """A road user on a circle: constant speed [m/s] and yaw rate [rad/s] from t = 0."""
  return _row(box, speed, [(0.0, speed, 1.0, yaw_rate)])


def braking(box: ArrayLike, speed: float, at: float, decel: float) -> Script:
  """A lead vehicle: constant ``speed`` until ``at`` [s], then brakes at ``decel`` [m/s^2] to a
  stop and stands."""
  return _row(box, speed, [(at, 0.0, decel, 0.0)])


def crossing(box: ArrayLike, at: float, speed: float = 1.4, accel: float = WALK_ACCEL) -> Script:
  """A pedestrian who stands until ``at`` [s], then walks along ``box``'s yaw, reaching
  ``speed`` [m/s] at ``accel`` [m/s^2]."""
  return _row(box, 0.0, [(at, speed, accel, 0.0)])


def oncoming(x: float, y: float, speed: float, length: float = 4.5, width: float = 1.8) -> Script:
  """A car at ``(x, y)`` driving toward -x at ``speed`` [m/s] (against the ego's +x)."""
  return constant([x, y, math.pi, length, width], speed)


def lane_change_rate(lateral, speed, duration):
  """The yaw rate [rad/s] of a lane change of ``lateral`` [m] at ``speed`` [m/s] over
  ``duration`` [s] (turning one way for half of it and back for the other half):
  ``4 lateral / (v duration^2)``, exact for small heading changes. Numbers or arrays."""
  return 4.0 * lateral / (speed * duration**2)


def cutting_in(
  box: ArrayLike, speed: float, at: float, lateral: float, duration: float = 2.0
) -> Script:
  """A car at constant ``speed`` that changes lanes at ``at`` [s]: it turns one way for half of
  ``duration`` [s] and back for the other half, moving about ``lateral`` [m] sideways (left
  for positive values; exactly so for small heading changes: ``lateral = v w duration^2 / 4``).
  """
  if speed <= 0 or duration <= 0:
    raise ValueError(f"a lane change needs speed > 0 and duration > 0, got {speed}, {duration}")
  rate = lane_change_rate(lateral, speed, duration)
  half = 0.5 * duration
  return _row(
    box, speed, [(at, speed, 1.0, rate), (at + half, speed, 1.0, -rate), (at + duration, speed,
                                                                            1.0, 0.0)]
  )  # fmt: skip


def _arc(x, y, yaw, speed, rate, h):
  """The pose after ``h`` seconds at constant ``speed`` and yaw ``rate`` (exact arc)."""
  dx, dy = prediction.arc_displacement(speed * jnp.cos(yaw), speed * jnp.sin(yaw), rate, h)
  return x + dx, y + dy, yaw + rate * h


@jax.named_scope("jax_acc.traffic.render")
def render(
  script: Script, duration: float, dt: float = 0.05, substeps: int = 5, t0: float = 0.0
) -> Trajectory:
  """The script's truth as a Trajectory of ``ceil(duration / dt) + 1`` samples from ``t0``.

  Args:
    script: K road users (their state at ``t0``; phase times are absolute).
    duration: [s] covered (static).
    dt: sample interval [s] (static).
    substeps: integration steps per sample (static).
    t0: time of the first sample [s] (static).

  Returns:
    Trajectory (T, K).
  """
  n = int(math.ceil(round(duration / dt, 9))) + 1
  h = dt / substeps
  dtype = script.boxes.dtype

  def phase_of(t):
    """The phase's target speed, acceleration and yaw rate at time t, (K,) each; before the
    first phase, the initial speed and no turn."""
    started = script.phase_time <= t  # (K, P)
    index = jnp.sum(started, axis=-1) - 1
    pick = lambda x: jnp.take_along_axis(x, jnp.maximum(index, 0)[:, None], axis=-1)[:, 0]
    before = index < 0
    return (
      jnp.where(before, script.speed, pick(script.phase_speed)),
      jnp.where(before, 1.0, pick(script.phase_accel)),
      jnp.where(before, 0.0, pick(script.phase_yaw_rate)),
    )

  def step(state, k):
    x, y, yaw, v = state
    t = t0 + k * h
    target, accel, rate = phase_of(t)
    v_next = v + jnp.clip(target - v, -accel * h, accel * h)
    rate = jnp.where((v > 0) | (v_next > 0), rate, 0.0)
    x, y, yaw = _arc(x, y, yaw, 0.5 * (v + v_next), rate, h)
    return (x, y, yaw, v_next), rate

  def sample(state, i):
    target, _, rate = phase_of(t0 + i * dt)
    out = (state, jnp.where(state[3] > 0, rate, 0.0))
    state, _ = lax.scan(step, state, i * substeps + jnp.arange(substeps))
    return state, out

  start = (script.boxes[:, 0], script.boxes[:, 1], script.boxes[:, 2], script.speed)
  _, ((x, y, yaw, v), rate) = lax.scan(sample, start, jnp.arange(n))
  size = jnp.broadcast_to(script.boxes[:, 3:], (n,) + script.boxes[:, 3:].shape)
  return Trajectory(
    boxes=jnp.concatenate([jnp.stack([x, y, yaw], axis=-1), size], axis=-1),
    speed=v,
    yaw_rate=rate,
    valid=jnp.broadcast_to(script.valid, (n,) + script.valid.shape),
    t0=jnp.asarray(t0, dtype),
    dt=jnp.asarray(dt, dtype),
  )
