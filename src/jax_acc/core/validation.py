"""Checks at the API boundary of ``compute_command``: types, shapes, dtypes and parameter values.

Everything here is plain Python on shapes and dtypes, so it runs once per trace under ``jax.jit``
(shapes are static) and sees the per-scene shapes under ``jax.vmap``; it costs nothing in the
compiled program. A wrong call raises ``TypeError`` (wrong type or dtype) or ``ValueError``
(wrong shape or value) naming the argument, e.g. ``state.v`` or ``obstacles.boxes``.

Values are checked only where they are concrete (Python numbers or concrete arrays: eager calls,
parameters closed over by a jitted function); traced values are known only at run time, where
``compute_command`` handles non-finite inputs with the fail-safe stop instead of an error: a
safety filter must not raise in its control loop over bad data.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core.datatypes import ObstacleMotion, Obstacles, PredictedPoses, QPSolution, State
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import ScalarLike
from jax_acc.core.velocity_qp import N_ROWS

__all__ = ["check_inputs", "check_vehicle", "check_params"]

STATE_FIELDS = ("x", "y", "theta", "delta", "v", "a")


def _is_real(dtype):
  return dtype != np.bool_ and (
    jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating)
  )


_KINDS = {
  "real": ("real numbers (int or float)", _is_real),
  "float": ("floats", lambda d: jnp.issubdtype(d, jnp.floating)),
  "bool": ("bools", lambda d: d == np.bool_),
}


def _check_array(name, x, shape, kind):
  """Raises unless ``x`` has ``shape`` (None: any size) and a dtype of ``kind`` (see _KINDS)."""
  dtype = getattr(x, "dtype", None)
  if dtype is None:
    try:
      dtype = np.asarray(x).dtype
    except (TypeError, ValueError):
      dtype = np.dtype(object)
  words, ok = _KINDS[kind]
  if not ok(dtype):
    raise TypeError(f"{name} must hold {words}, got dtype {dtype}")
  got = np.shape(x)
  if len(got) != len(shape) or any(s is not None and g != s for g, s in zip(got, shape)):
    want = (
      "("
      + ", ".join("K" if s is None else str(s) for s in shape)
      + ("," if len(shape) == 1 else "")
      + ")"
    )
    hint = "; batch scenes with jax.vmap" if len(got) > len(shape) else ""
    raise ValueError(f"{name} must have shape {want}, got {tuple(got)}{hint}")


_HINTS = {Obstacles: " (build one with jax_acc.Obstacles.from_boxes)"}


def _require_type(name, x, cls):
  if not isinstance(x, cls):
    got = f"an array of shape {tuple(np.shape(x))}" if hasattr(x, "shape") else type(x).__name__
    raise TypeError(f"{name} must be a jax_acc.{cls.__name__}{_HINTS.get(cls, '')}, got {got}")


def _concrete(x):
  """``x`` as a float64 numpy array, or None where it is traced (known only at run time)."""
  if isinstance(x, jax.core.Tracer):
    return None
  try:
    return np.asarray(x, dtype=np.float64)
  except (TypeError, ValueError):
    return None


def _check_values(owner, obj, rules):
  """``rules``: (field, lower, strict): field > lower (strict) or >= lower; all finite."""
  for name, lower, strict in rules:
    value = _concrete(getattr(obj, name))
    if value is None:
      continue
    ok = np.isfinite(value) & ((value > lower) if strict else (value >= lower))
    if not np.all(ok):
      rel = ">" if strict else ">="
      raise ValueError(f"{owner}.{name} must be finite and {rel} {lower}, got {value}")


def _check_order(owner, obj, low, high):
  lo, hi = _concrete(getattr(obj, low)), _concrete(getattr(obj, high))
  if lo is not None and hi is not None and not np.all(lo < hi):
    raise ValueError(f"{owner}.{low} must be below {owner}.{high}, got {lo} and {hi}")


_VEHICLE_RULES = (
  ("lf", 0.0, True),
  ("lr", 0.0, True),
  ("width", 0.0, True),
  ("front_overhang", 0.0, False),
  ("rear_overhang", 0.0, False),
  ("delta_max", 0.0, True),
)

_PARAM_RULES = (
  ("horizon", 0.0, True),
  ("ddelta_max", 0.0, False),
  ("v_tree_floor", 0.0, False),
  ("j_max", 0.0, True),
  ("a_lat_max", 0.0, True),
  ("w_vdes", 0.0, False),
  ("w_vterm", 0.0, False),
  ("w_slack_lin", 0.0, False),
  ("w_slack_quad", 0.0, False),
  ("s_safe_min", 0.0, False),
  ("stop_margin", 0.0, False),
  ("qp_tol_progress", 0.0, True),
  ("qp_tol_speed", 0.0, True),
  ("qp_tol_gap", 0.0, True),
)


def check_vehicle(veh: VehicleParams, name: str = "veh") -> None:
  """Type and concrete values of the vehicle geometry: lengths > 0 (overhangs >= 0, not both 0),
  ``0 < delta_max < pi/2``."""
  _require_type(name, veh, VehicleParams)
  _check_values(name, veh, _VEHICLE_RULES)
  delta_max = _concrete(veh.delta_max)
  if delta_max is not None and not np.all(delta_max < math.pi / 2):
    raise ValueError(f"{name}.delta_max must be below pi/2, got {delta_max}")
  front, rear = _concrete(veh.front_overhang), _concrete(veh.rear_overhang)
  if front is not None and rear is not None and not np.all(np.maximum(front, rear) > 0):
    raise ValueError(f"{name}.front_overhang or {name}.rear_overhang must be > 0")


def check_params(params: ACCParams, name: str = "params") -> None:
  """Type and concrete values of the filter parameters: finite, positive where a scale, and
  ``v_min < v_max``, ``a_min < a_max``. (Static fields are checked by ``ACCParams`` itself.)"""
  _require_type(name, params, ACCParams)
  _check_values(name, params, _PARAM_RULES)
  for low, high in (("v_min", "v_max"), ("a_min", "a_max")):
    _check_order(name, params, low, high)
  margin = _concrete(params.ellipse_margin)
  if margin is not None and not np.all(np.isfinite(margin)):
    raise ValueError(f"{name}.ellipse_margin must be finite, got {margin}")


def check_inputs(
  state: State,
  v_des: ScalarLike,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: ACCParams,
  warm_start: QPSolution | None = None,
) -> None:
  """All arguments of ``compute_command`` for one scene; raises TypeError / ValueError.

  Expected: ``state`` a State of real scalars, ``v_des`` a real scalar, ``obstacles`` an
  Obstacles with ``boxes`` (K, 5) float and ``valid`` (K,) bool, ``veh`` a VehicleParams,
  ``params`` an ACCParams, ``warm_start`` None or a QPSolution with ``jerk`` (N,), ``duals``
  (11, N) and ``mu`` () float, N = ``params.n_steps``.
  """
  _require_type("state", state, State)
  for field in STATE_FIELDS:
    _check_array(f"state.{field}", getattr(state, field), (), "real")
  _check_array("v_des", v_des, (), "real")
  _require_type("obstacles", obstacles, Obstacles)
  _check_array("obstacles.boxes", obstacles.boxes, (None, 5), "float")
  _check_array("obstacles.valid", obstacles.valid, (np.shape(obstacles.boxes)[0],), "bool")
  k = np.shape(obstacles.boxes)[0]
  motion = obstacles.motion
  if motion is not None and not isinstance(motion, (ObstacleMotion, PredictedPoses)):
    raise TypeError(
      "obstacles.motion must be None, a jax_acc.ObstacleMotion or a jax_acc.PredictedPoses, "
      f"got {type(motion).__name__}"
    )
  if isinstance(motion, PredictedPoses):
    shape = tuple(np.shape(motion.time))
    if len(shape) != 1 or shape[0] < 1:
      raise ValueError(f"obstacles.motion.time must have shape (P,) with P >= 1, got {shape}")
    _check_array("obstacles.motion.time", motion.time, shape, "float")
    _check_array("obstacles.motion.pose", motion.pose, (shape[0], k, 3), "float")
    _check_array("obstacles.motion.now", motion.now, (), "float")
  elif motion is not None:
    _check_array("obstacles.motion.velocity", obstacles.motion.velocity, (k, 2), "float")
    _check_array("obstacles.motion.yaw_rate", obstacles.motion.yaw_rate, (k,), "float")
  check_vehicle(veh)
  check_params(params)
  if warm_start is not None:
    _require_type("warm_start", warm_start, QPSolution)
    n = params.n_steps
    _check_array("warm_start.jerk", warm_start.jerk, (n,), "float")
    _check_array("warm_start.duals", warm_start.duals, (N_ROWS, n), "float")
    _check_array("warm_start.mu", warm_start.mu, (), "float")
