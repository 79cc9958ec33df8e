"""Pytree datatypes of the filter: the vehicle state, the obstacle set, the filter's output and
the named results of its stages (``prepare_inputs``, ``safety_envelope``, ``plan_velocity``).

Every datatype is a frozen dataclass registered by ``jax_acc.core.pytree.dataclass_pytree``, so
results are read by name (``env.s_safe``), never by position. Shapes are given for one scene; a
batch adds leading axes (use ``jax.vmap``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ArrayLike, DTypeLike

__all__ = [
  "State",
  "Obstacles",
  "ObstacleMotion",
  "PredictedPoses",
  "FilterOutput",
  "CarriedProgress",
  "QPSolution",
  "PreparedInputs",
  "Envelope",
  "SoftEnvelope",
  "Plan",
]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class State:
  """Vehicle state at the control instant, world frame, referenced at the centre of mass.

  Attributes (scalars, float):
    x, y: CoM position [m].
    theta: heading [rad].
    delta: road-wheel steering angle [rad].
    v: speed [m/s].
    a: longitudinal acceleration [m/s^2] (the QP's a_0; in closed loop the previous plan's a_1).
  """

  x: Array = 0.0
  y: Array = 0.0
  theta: Array = 0.0
  delta: Array = 0.0
  v: Array = 0.0
  a: Array = 0.0

  def replace(self, **changes) -> State:
    return dataclasses.replace(self, **changes)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class ObstacleMotion:
  """The prediction of moving boxes: each keeps its speed and turns at a constant rate.

  Box ``k`` at time ``t`` after now has yaw ``yaw_k + omega_k t``; its centre moves with the
  velocity ``velocity_k`` turned by ``omega_k t`` (constant speed and yaw rate, the box's
  velocity fixed in its own frame; ``jax_acc.core.prediction.predict_boxes``).

  Attributes:
    velocity: (K, 2) float, centre velocity now ``[vx, vy]`` [m/s], world frame.
    yaw_rate: (K,) float, ``omega`` [rad/s].
  """

  velocity: Array
  yaw_rate: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class PredictedPoses:
  """An explicit prediction of the boxes: where each one is at given times (recorded traffic,
  an external predictor).

  Between two samples a box moves linearly: its centre and its yaw (the shorter way round) are
  interpolated. Before the first sample it is where the first puts it, after the last where the
  last puts it: a prediction that ends before the tree's horizon says that the box then stands
  (``jax_acc.core.prediction.explicit_swept_boxes``). The boxes keep their size
  (``Obstacles.boxes``).

  Attributes:
    time: (P,) float, the sample times [s], increasing, on any clock.
    pose: (P, K, 3) float, ``[x, y, yaw]`` of every box at each sample [m, rad], world frame.
    now: () float, the control instant on the same clock [s]: only ``time - now`` matters.
  """

  time: Array
  pose: Array
  now: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Obstacles:
  """A fixed-capacity set of boxes with a validity mask, static or with a predicted motion.

  Attributes:
    boxes: (K, 5) float, rows ``[x, y, yaw, length, width]``: centre [m], yaw [rad], full length
      along the yaw direction and full width [m]; world frame, now.
    valid: (K,) bool; padding slots (``False``) never collide.
    motion: ``None`` (static boxes: the paper's world), an ObstacleMotion (constant speed and
      yaw rate) or PredictedPoses (explicit predicted poses with their times): the prediction
      the filter checks the tree against (``jax_acc.core.prediction``). A motion of zeros is
      the same world as ``None`` and gives the same command, as do poses that all equal the
      boxes now.
  """

  boxes: Array
  valid: Array
  motion: ObstacleMotion | PredictedPoses | None = None

  @property
  def capacity(self) -> int:
    return self.boxes.shape[-2]

  @classmethod
  def from_boxes(
    cls, boxes: ArrayLike, capacity: int | None = None, dtype: DTypeLike = jnp.float32
  ) -> Obstacles:
    """Pads ``boxes`` (K, 5) to ``capacity`` rows, marking the padding invalid (host side, numpy).

    Non-finite values are accepted: they are data, not programming errors, and
    ``compute_command`` turns a valid box with a non-finite value into the fail-safe stop.

    Args:
      boxes: (K, 5) real array-like ``[x, y, yaw, length, width]``; K may be 0.
      capacity: number of slots (static); defaults to K (at least 1).
      dtype: float dtype of the stored boxes.

    Raises:
      TypeError: ``boxes`` not real numbers, ``capacity`` not an int, ``dtype`` not a float type.
      ValueError: ``boxes`` not of shape (K, 5), K > capacity, capacity < 1, or a length or width
        (columns 3 and 4) that is <= 0.
    """
    try:
      raw = np.asarray(boxes)
    except ValueError as err:  # ragged nested lists
      raise ValueError(f"boxes must have shape (K, 5) [x, y, yaw, length, width]: {err}") from None
    if raw.size == 0:
      raw = raw.reshape(0, 5)
    if raw.dtype == np.bool_ or not (
      np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)
    ):
      raise TypeError(f"boxes must hold real numbers, got dtype {raw.dtype}")
    if raw.ndim != 2 or raw.shape[1] != 5:
      raise ValueError(f"boxes must have shape (K, 5) [x, y, yaw, length, width], got {raw.shape}")
    if not jnp.issubdtype(dtype, jnp.floating):
      raise TypeError(f"dtype must be a float dtype, got {dtype!r}")
    arr = raw.astype(np.float64)
    k = arr.shape[0]
    if capacity is None:
      capacity = max(k, 1)
    if not isinstance(capacity, (int, np.integer)) or isinstance(capacity, (bool, np.bool_)):
      raise TypeError(f"capacity must be an int, got {capacity!r}")
    if capacity < 1:
      raise ValueError(f"capacity must be >= 1, got {capacity!r}")
    if k > capacity:
      raise ValueError(f"boxes has {k} rows, more than capacity={capacity}")
    sizes = arr[:, 3:5]
    bad = np.nonzero(np.any(~(sizes > 0) & np.isfinite(sizes), axis=1))[0]
    if bad.size:
      raise ValueError(
        "boxes: every length and width (columns 3 and 4) must be > 0; rows "
        f"{bad.tolist()} have {sizes[bad].tolist()}"
      )
    padded = np.zeros((capacity, 5))
    padded[:k] = arr
    padded[k:, 3:5] = 1.0  # harmless finite size for padding slots
    valid = np.arange(capacity) < k
    return cls(boxes=jnp.asarray(padded, dtype=dtype), valid=jnp.asarray(valid))

  def moving(self, velocity: ArrayLike, yaw_rate: ArrayLike | None = None) -> Obstacles:
    """A copy with the prediction ``velocity`` (K', 2) [m/s] and ``yaw_rate`` (K',) [rad/s]
    (default 0) for the first K' <= K slots, zero motion for the rest (host side, numpy).

    Raises:
      ValueError: wrong shapes, or more rows than slots.
    """
    k = self.capacity
    vel = np.asarray(velocity, np.float64)
    vel = vel.reshape(0, 2) if vel.size == 0 else vel
    if vel.ndim != 2 or vel.shape[1] != 2 or vel.shape[0] > k:
      raise ValueError(f"velocity must have shape (K, 2) with K <= {k}, got {vel.shape}")
    rate = np.zeros(vel.shape[0]) if yaw_rate is None else np.asarray(yaw_rate, np.float64)
    if rate.shape != (vel.shape[0],):
      raise ValueError(f"yaw_rate must have shape ({vel.shape[0]},), got {rate.shape}")
    v_pad, r_pad = np.zeros((k, 2)), np.zeros(k)
    v_pad[: vel.shape[0]], r_pad[: vel.shape[0]] = vel, rate
    dtype = self.boxes.dtype
    motion = ObstacleMotion(velocity=jnp.asarray(v_pad, dtype), yaw_rate=jnp.asarray(r_pad, dtype))
    return dataclasses.replace(self, motion=motion)

  @classmethod
  def empty(cls, capacity: int = 1, dtype: DTypeLike = jnp.float32) -> Obstacles:
    return cls.from_boxes(np.zeros((0, 5)), capacity=capacity, dtype=dtype)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class QPSolution:
  """Primal and dual iterate of the velocity QP, for warm starts and diagnostics.

  Attributes:
    jerk: (N,) jerk profile j_0..j_{N-1} [m/s^3].
    duals: (11, N) interior-point duals of the inequality rows of ``jax_acc.core.velocity_qp``.
    mu: () final mean complementarity (sigma * y) of the interior-point solve.
  """

  jerk: Array
  duals: Array
  mu: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class CarriedProgress:
  """The safe progress a closed-loop ACC carries to its next step
  (``ACCParams.progress_memory = "travel"``; ``jax_acc.core.filter.carried_progress``).

  Attributes (scalars, float):
    s_plan: the last step's ``FilterOutput.s_plan`` [m] (``inf``: nothing carried).
    s_safe: the last step's ``s_safe`` [m]; a larger one now releases the carried value.
    x, y: where the car was at that step, world frame [m].
  """

  s_plan: Array
  s_safe: Array
  x: Array
  y: Array

  @classmethod
  def empty(cls, x: ArrayLike, y: ArrayLike) -> CarriedProgress:
    """Nothing carried (before the first step), at ``(x, y)``."""
    dtype = jnp.result_type(x, y, jnp.float32)
    inf = jnp.full((), jnp.inf, dtype)
    return cls(s_plan=inf, s_safe=inf, x=jnp.asarray(x, dtype), y=jnp.asarray(y, dtype))


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class FilterOutput:
  """Everything one filter step computes. N = n_steps, M = n_branches.

  Attributes:
    v_cmd: () speed command v_1 [m/s] (0 when ``fail_safe``).
    a_cmd: () acceleration a_1 of the plan [m/s^2] (0 when ``fail_safe``).
    s_safe: () global safe progress [m].
    s_plan: () the safe progress the plan's bound started from: ``s_safe``, or the carried
      one where lower (``jax_acc.core.filter.carried_progress``) [m].
    safe_progress: (M,) safe progress per branch [m].
    kappa_crit: (N+1,) critical curvature, stages 0..N [1/m].
    velocity, progress, acceleration: (N+1,) optimised profiles v_n, s_n, a_n, stages 0..N.
    jerk: (N,) optimised jerk j_0..j_{N-1}.
    tree: (M, N+1, 5) tree states ``[x, y, theta, delta, v]``, world frame.
    collision: (M, N+1) bool, state collides with a valid obstacle (a moving one: with the
      rectangle that holds it over the stage's window, ``jax_acc.core.prediction``). ``tree``
      and ``collision`` are XLA's (``tree.build_tree``, ``collision.collision_matrix``); with
      ``collision_solver`` "kernel" (or "auto" on CPU) ``safe_progress`` comes from the
      kernel's own float32 tree, which may disagree with ``collision`` on a state within about
      1e-5 m of touching a box (``jax_acc.kernels.first_collision``).
    fail_safe: () bool, the command is the fail-safe stop.
    fail_safe_cause: () int32, why (0 when not ``fail_safe``): the sum of the bits of
      ``jax_acc.core.filter.FAIL_SAFE_CAUSES`` that hold (``NO_ROOM`` 1: ``s_safe < s_safe_min``;
      ``QP`` 2: the QP ran and did not converge; ``NON_FINITE`` 4: an input, a parameter or the
      envelope was not finite; ``REVERSING`` 8: the car reversed faster than ``v_min``).
    qp_converged: () bool, the QP met its feasibility and duality-gap tolerances (False where
      ``s_safe < s_safe_min``: the QP is not run there and the plan fields hold its starting
      point).
    qp_violation: () max hard-constraint violation of the plan (progress [m] or speed [m/s]).
    objective: () QP objective of the plan (without the regularisation term).
    solution: QPSolution, for warm-starting the next step.
  """

  v_cmd: Array
  a_cmd: Array
  s_safe: Array
  s_plan: Array
  safe_progress: Array
  kappa_crit: Array
  velocity: Array
  progress: Array
  acceleration: Array
  jerk: Array
  tree: Array
  collision: Array
  fail_safe: Array
  fail_safe_cause: Array
  qp_converged: Array
  qp_violation: Array
  objective: Array
  solution: QPSolution


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class PreparedInputs:
  """The filter's inputs after ``jax_acc.core.filter.prepare_inputs``.

  Attributes:
    state: State with non-finite fields replaced by 0 and ``v`` raised to at least 0.
    v_des: () desired speed, 0 where it was not finite [m/s].
    obstacles: Obstacles with non-finite box values replaced by 0.
    warm_start: QPSolution or None; a non-finite warm start is replaced by the cold start.
    inputs_finite: () bool, every input (state, v_des, valid boxes) was finite.
    reversing: () bool, the speed was below ``ACCParams.v_min``.
  """

  state: State
  v_des: Array
  obstacles: Obstacles
  warm_start: QPSolution | None
  inputs_finite: Array
  reversing: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Envelope:
  """Steps 1-4 of the method (``jax_acc.core.filter.safety_envelope``). M branches, N stages.

  Attributes:
    states: (M, N+1, 5) tree states ``[x, y, theta, delta, v]``, vehicle frame.
    progress: (N+1,) progress along the branches at stages 0..N [m].
    collision: (M, N+1) bool, the state collides with a valid obstacle.
    safe_progress: (M,) safe progress per branch [m].
    s_safe: () global safe progress [m].
    kappa_crit: (N+1,) critical curvature, stages 0..N [1/m].
    tree_finite: () bool, every state of the tree, in the world frame, is finite.
  """

  states: Array
  progress: Array
  collision: Array
  safe_progress: Array
  s_safe: Array
  kappa_crit: Array
  tree_finite: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class SoftEnvelope:
  """The smooth steps 1-4 (``jax_acc.core.relaxed.soft_safety_envelope``). M branches, N stages.

  Attributes:
    states: (M, N+1, 5) tree states ``[x, y, theta, delta, v]``, vehicle frame.
    progress: (N+1,) progress along the branches at stages 0..N [m].
    clearance: (M, N+1) signed clearance of the tree states (< 0: collision).
    safe_progress: (M,) smooth safe progress per branch [m].
    s_safe: () soft minimum of ``safe_progress`` [m].
    kappa_crit: (N+1,) critical curvature, stages 0..N [1/m].
  """

  states: Array
  progress: Array
  clearance: Array
  safe_progress: Array
  s_safe: Array
  kappa_crit: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Plan:
  """Step 5 of the method (``jax_acc.core.filter.plan_velocity``). N = n_steps.

  Attributes:
    solution: QPSolution of the velocity QP.
    progress, velocity, acceleration: (N+1,) the plan's profiles s_n, v_n, a_n, stages 0..N.
    objective: () QP objective of the plan (without the regularisation term).
    violation_progress: () largest violation of ``s_n <= s_safe`` [m].
    violation_speed: () largest violation of the speed bounds [m/s].
    converged: () bool, the hard constraints hold within ``qp_tol_progress`` /
      ``qp_tol_speed``, the duality-gap bound is within ``qp_tol_gap`` and the plan is finite
      (False where the solve was skipped).
  """

  solution: QPSolution
  progress: Array
  velocity: Array
  acceleration: Array
  objective: Array
  violation_progress: Array
  violation_speed: Array
  converged: Array
