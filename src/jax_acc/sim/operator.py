"""Simulated operators: what the remote driver steers and which speed they ask for.

An ``Operator`` is a pytree whose every field is a leaf, so a batch of different behaviours
runs in one ``vmap``-ed closed loop (no recompilation per behaviour). ``kind`` selects the
steering law:

* ``TRACK`` (0): a feedback-linearisation tracker of a reference path that starts at the origin
  heading along +x with constant curvature ``path_curvature`` (0: the straight line ``y = 0``,
  the paper's operator). On the straight line its output is the look-ahead lateral error
  ``e = y + L sin(theta)``; it picks the slip angle that makes
  ``de/dt = -k_lat e - k_head v sin(theta)`` exactly (the bicycle's
  ``de/dt = v sin(theta + beta) + L cos(theta) v sin(beta)/lr``) and converts it to a road-wheel
  angle. The paper names the tracker and its gains (0.5, 0.7, 2 m) but not the law; this is our
  reading. On an arc the tracker sees the Frenet
  lateral offset ``d`` and heading error ``psi`` in place of ``y`` and ``theta``, and the
  look-ahead error's rate gets the arc's turning ``-L kappa v cos(psi)^2 / (1 - kappa d)``
  and the heading term damps the course error ``psi + asin(kappa lr)`` (our extension of the
  straight-line law; on ``kappa = 0`` it is that law exactly). On an arc
  it settles at the offset ``d = L kappa lr`` (6 cm for the passenger car at kappa = 0.02).
* ``RANDOM`` (1): open-loop random steering, a sum of three sinusoids
  ``delta(t) = A sum_j c_j sin(w_j t + phi_j)`` with ``sum_j c_j = 1``. The frequencies are
  scaled so that the rate bound ``A sum_j c_j w_j`` equals ``rate_limit``: the steering rate
  never exceeds ``rate_limit`` and the angle never exceeds ``A``.
* ``SWERVE`` (2): tracks the reference until ``swerve_time``, then steers toward the point
  ``swerve_target`` (an obstacle) by pure pursuit, the command moving at at most
  ``rate_limit``.
* ``LANE`` (3): follows the polyline ``lane`` (a lane's centre line, e.g. of a recorded
  CommonRoad scenario) by pure pursuit of the point ``max(operator_lookahead, 1 s * v)``
  further along the polyline than the point nearest the car (beyond its last vertex the
  polyline runs on straight).
* ``RATES`` (4): open-loop piecewise-constant steering rates, the falsification search's
  operator (``jax_acc.studies.falsify``): over segment ``k`` (``k * segment_time <= t <
  (k + 1) * segment_time``, the last segment held to the end) the command moves at
  ``steer_rates[k]`` [rad/s], then the rate clamp below. Not in ``KINDS`` (families do not draw
  it: it has no random parameters of its own).

Every law ends with the same rate clamp: the command changes by at most
``rate_limit * OPERATOR_DT`` per 20 ms step and stays within ``+-delta_max``. An operator whose
``rate_limit`` is at most the tree's ``ACCParams.ddelta_max`` steers inside the filter's
steering envelope; a larger one steers faster than the tree assumes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from jax_acc.core.datatypes import State
from jax_acc.core.params import VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import Array, ArrayLike, Float, Int, Scalar, ScalarLike
from jax_acc.sim.params import SimParams

__all__ = [
  "TRACK",
  "RANDOM",
  "SWERVE",
  "LANE",
  "RATES",
  "KINDS",
  "Operator",
  "path_frame",
  "lane_point",
  "steering",
]

TRACK, RANDOM, SWERVE, LANE, RATES = 0, 1, 2, 3, 4
#: The kinds a sweep family draws by name (``RATES`` is the falsification search's own).
KINDS = {"track": TRACK, "random": RANDOM, "swerve": SWERVE, "lane": LANE}

OPERATOR_DT = 0.02


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Operator:
  """One simulated operator (all fields scalars unless stated; batch them with a leading axis).

  Attributes:
    kind: ``TRACK``, ``RANDOM`` or ``SWERVE`` (int32).
    v_des: the desired speed the operator sends [m/s].
    rate_limit: the operator's steering-rate clamp [rad/s].
    path_curvature: curvature of the reference path [1/m] (0: straight).
    random_amplitude: ``A`` of the random steering [rad].
    random_weights: (3,) ``c_j >= 0`` (normalised to sum 1 here).
    random_freqs: (3,) relative frequencies (scaled so that the rate bound is ``rate_limit``).
    random_phases: (3,) phases [rad].
    swerve_time: when the swerve starts [s].
    swerve_target: (2,) world point the swerve aims at [m].
    lane: (W, 2) the polyline ``LANE`` follows [m], W >= 2 (default: the line ``y = 0``).
    steer_rates: (S,) the steering rate of each segment of ``RATES`` [rad/s], S >= 1.
    segment_time: () length of a ``RATES`` segment [s].
  """

  kind: int | Int[Array, ""] = TRACK
  v_des: ScalarLike = 5.0
  rate_limit: ScalarLike = 0.0
  path_curvature: ScalarLike = 0.0
  random_amplitude: ScalarLike = 0.0
  random_weights: tuple[float, float, float] | Float[Array, " 3"] = (1.0, 0.0, 0.0)
  random_freqs: tuple[float, float, float] | Float[Array, " 3"] = (1.0, 1.0, 1.0)
  random_phases: tuple[float, float, float] | Float[Array, " 3"] = (0.0, 0.0, 0.0)
  swerve_time: ScalarLike = 1e9
  swerve_target: tuple[float, float] | Float[Array, " 2"] = (0.0, 0.0)
  lane: tuple[tuple[float, float], tuple[float, float]] | Float[Array, "W 2"] = (
    (0.0, 0.0),
    (1.0, 0.0),
  )
  steer_rates: tuple[float, ...] | Float[Array, " S"] = (0.0,)
  segment_time: ScalarLike = 1.0

  @classmethod
  def tracking(cls, sim: SimParams, path_curvature: ScalarLike = 0.0) -> Operator:
    """The paper's operator: tracks the reference at ``sim.operator_v_des``."""
    return cls(
      kind=jnp.int32(TRACK),
      v_des=sim.operator_v_des,
      rate_limit=sim.operator_steer_rate,
      path_curvature=path_curvature,
    )

  def replace(self, **changes: Any) -> Operator:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


def path_frame(
  x: Float[ArrayLike, "#*batch"],
  y: Float[ArrayLike, "#*batch"],
  theta: Float[ArrayLike, "#*batch"],
  kappa: Float[ArrayLike, "#*batch"],
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"], Float[Array, "*batch"]]:
  """Frenet coordinates relative to the reference arc from the origin along +x, curvature kappa.

  The arc's centre is ``(0, 1/kappa)``; the formulas are written so that ``kappa -> 0`` gives
  the straight line exactly (no ``1/kappa``).

  Returns:
    ``(s, d, psi)``: arc length of the nearest point [m], signed lateral offset (left positive)
    [m], heading error wrapped to (-pi, pi] [rad]. Arrays of the inputs' broadcast shape.
  """
  q = kappa * (kappa * (x * x + y * y) - 2.0 * y)  # |kappa (p - c)|^2 - 1
  d = -(kappa * (x * x + y * y) - 2.0 * y) / (jnp.sqrt(jnp.maximum(1.0 + q, 0.0)) + 1.0)
  phi = jnp.arctan2(kappa * x, 1.0 - kappa * y)  # path heading at the nearest point
  small = jnp.abs(kappa) < 1e-6
  s = jnp.where(small, x, phi / jnp.where(small, 1.0, kappa))
  psi = jnp.angle(jnp.exp(1j * (theta - phi)))
  return s, d, psi


def _tracking_target(x, y, theta, v, kappa, veh: VehicleParams, sim: SimParams):
  """Road-wheel angle of the feedback-linearisation tracker of the reference arc."""
  _, d, psi = path_frame(x, y, theta, kappa)
  v_eff = jnp.maximum(v, 0.5)
  look = sim.operator_lookahead
  err = d + look * jnp.sin(psi)
  # The heading term damps the course error psi + beta_arc, beta_arc = asin(kappa lr) the slip
  # angle of steady driving on the arc (0 on a straight line).
  beta_arc = jnp.arcsin(jnp.clip(kappa * veh.lr, -1.0, 1.0))
  rate_des = -sim.operator_gain_lateral * err - sim.operator_gain_heading * v_eff * jnp.sin(
    psi + beta_arc
  )
  # On an arc the heading error also turns at -kappa v cos(psi + beta) / (1 - kappa d): the
  # look-ahead term of de/dt gets -L kappa v cos(psi)^2 / (1 - kappa d) (beta ~ -psi dropped),
  # which the slip angle must make up.
  rate_des = rate_des + look * kappa * v_eff * jnp.cos(psi) ** 2 / (1.0 - kappa * d)
  amp_sin = v_eff * jnp.cos(psi) * (1.0 + look / veh.lr)
  amp_cos = v_eff * jnp.sin(psi)
  radius = jnp.sqrt(amp_sin**2 + amp_cos**2)
  beta = jnp.arcsin(jnp.clip(rate_des / radius, -1.0, 1.0)) - jnp.arctan2(amp_cos, amp_sin)
  beta = jnp.clip(beta, -1.2, 1.2)
  return jnp.arctan((veh.lf + veh.lr) / veh.lr * jnp.tan(beta))


def _random_target(t, op: Operator):
  weights = jnp.abs(jnp.asarray(op.random_weights))
  weights = weights / jnp.maximum(jnp.sum(weights), 1e-9)
  freqs = jnp.abs(jnp.asarray(op.random_freqs)) + 1e-3
  # Scale so that A * sum_j c_j w_j = rate_limit.
  scale = op.rate_limit / jnp.maximum(op.random_amplitude * jnp.sum(weights * freqs), 1e-9)
  phases = jnp.asarray(op.random_phases)
  return op.random_amplitude * jnp.sum(weights * jnp.sin(freqs * scale * t + phases))


def lane_point(
  lane: Float[ArrayLike, "W 2"], x: ScalarLike, y: ScalarLike, ahead: ScalarLike
) -> Float[Array, " 2"]:
  """(2,) the point ``ahead`` [m] further along the polyline ``lane`` than the point nearest
  ``(x, y)``; beyond the last vertex the polyline runs on along its last segment."""
  lane = jnp.asarray(lane)
  a, b = lane[:-1], lane[1:]
  seg = b - a
  seg_len = jnp.maximum(jnp.hypot(seg[:, 0], seg[:, 1]), 1e-9)
  u = jnp.clip(((x - a[:, 0]) * seg[:, 0] + (y - a[:, 1]) * seg[:, 1]) / seg_len**2, 0.0, 1.0)
  dist2 = (a[:, 0] + u * seg[:, 0] - x) ** 2 + (a[:, 1] + u * seg[:, 1] - y) ** 2
  i = jnp.argmin(dist2)
  start = jnp.concatenate([jnp.zeros(1, lane.dtype), jnp.cumsum(seg_len)])  # (W,) arc lengths
  goal = start[i] + u[i] * seg_len[i] + ahead
  j = jnp.clip(jnp.searchsorted(start, goal, side="right") - 1, 0, seg.shape[0] - 1)
  return a[j] + (goal - start[j]) / seg_len[j] * seg[j]


def _pursuit_target(x, y, theta, target, veh: VehicleParams):
  """Pure-pursuit road-wheel angle toward a world point."""
  dx, dy = target[0] - x, target[1] - y
  dist = jnp.maximum(jnp.hypot(dx, dy), 1e-3)
  alpha = jnp.arctan2(dy, dx) - theta
  kappa = 2.0 * jnp.sin(alpha) / dist
  return jnp.arctan(veh.wheelbase * kappa)


def steering(
  t: ScalarLike,
  plant: State,
  delta_prev: ScalarLike,
  op: Operator,
  veh: VehicleParams,
  sim: SimParams,
) -> Scalar:
  """The operator's road-wheel command after one 20 ms step at time ``t``.

  Args:
    t: () time [s].
    plant: what the operator sees, the plant now (``x, y, theta, v`` are read).
    delta_prev: () the operator's previous command [rad].

  Returns:
    () the new command [rad], within ``rate_limit * OPERATOR_DT`` of ``delta_prev``.
  """
  x, y, theta, v = plant.x, plant.y, plant.theta, plant.v
  track = _tracking_target(x, y, theta, v, op.path_curvature, veh, sim)
  rand = _random_target(t, op)
  pursue = _pursuit_target(x, y, theta, jnp.asarray(op.swerve_target), veh)
  swerve = jnp.where(t >= op.swerve_time, pursue, track)
  ahead = jnp.maximum(sim.operator_lookahead, 1.0 * v)
  follow = _pursuit_target(x, y, theta, lane_point(op.lane, x, y, ahead), veh)
  target = jnp.where(op.kind == RANDOM, rand, jnp.where(op.kind == SWERVE, swerve, track))
  target = jnp.where(op.kind == LANE, follow, target)
  rates = jnp.asarray(op.steer_rates)
  segment = jnp.clip(jnp.floor(t / op.segment_time), 0, rates.shape[-1] - 1).astype(jnp.int32)
  target = jnp.where(op.kind == RATES, delta_prev + rates[segment] * OPERATOR_DT, target)
  target = jnp.clip(target, -veh.delta_max, veh.delta_max)
  step = op.rate_limit * OPERATOR_DT
  return delta_prev + jnp.clip(target - delta_prev, -step, step)
