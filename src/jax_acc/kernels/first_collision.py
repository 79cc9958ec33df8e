"""The trajectory tree and each branch's first colliding stage as one fused CPU kernel (XLA FFI).

``collision.collision_matrix`` tests every state of the tree against every obstacle slot: XLA
evaluates all M (N+1) K pairs, although safe progress only needs each branch's first colliding
stage, and it materialises the tree for it. ``first_collision.cc`` builds the tree of
``tree.build_tree`` itself (the same recursion in float32, 8 branches per SIMD lane group, a
polynomial sine and cosine, sums stage by stage), runs the test of ``collision.py`` on it,
formula for formula in float32, but stops each branch at its first collision and skips a box at
a state where the box's bounding circle cannot reach the ego ellipse's (with a margin of 1e-3
relative, so that no collision is dropped), and returns only the first stages and whether the
tree's states, mapped into the world frame, are all finite. The tree never leaves the kernel.

Moving obstacles (``Sweep``): the kernel checks each stage against the rectangle that holds the
box over the stage's window of times, ``jax_acc.core.prediction.swept_boxes`` formula for
formula in float32, swept in the vehicle frame (the JAX path sweeps in the world frame, then
maps the rectangles into the vehicle frame: the same rectangles up to round-off, measured
3.8e-6 m), the rectangles of moving boxes tested exactly, those of standing ones as
``collision_test`` says. The windows come from ``prediction.stage_windows``, so the safety
argument and its timing have one source. Sweeping inside the kernel spares writing and reading
(N+1) K rectangles per scene.

Used by ``jax_acc.core.filter.safety_envelope`` where ``ACCParams.collision_solver`` is ``"auto"``
(the default: the kernel for float32 on CPU when it builds, else the JAX search, with one
warning) or ``"kernel"``; ``"jax"`` never uses it. The result is an integer index, so no
derivative flows through it; safe progress stays differentiable through the progress values, as
with the JAX search.

Full outputs: a second handler of the same library (``FULL_TARGET``, ``tree_full``) runs the
same tree and boxes but tests every state (no early stop, the same culling) and also writes the
tree's states (M, N+1, 5) ``[x, y, theta, delta, v]`` (in the vehicle frame, or mapped into the
world frame and cleaned as ``FilterOutput.tree``) and every state's collision (M, N+1). The
filter calls it beside the first-collision call for its ``tree`` and ``collision`` outputs, so
that XLA no longer builds its own tree and matrix for them; where a caller does not use them
XLA drops the call. Its tree is this kernel's float32 tree (round-off close to XLA's, measured
below 1e-5 m), its hits ``collision_matrix`` on those states exactly and on XLA's tree but
within round-off of touching (tests/kernels/test_collision_kernel.py).

Accuracy (float32 against float64): the kernel's tree is a float32 evaluation of the same
recursion, as XLA's is (its sine and cosine: about 1 ulp for |angle| <= 8192 rad, std::sin and
std::cos beyond), and the two float32 trees differ by round-off. Where a tree state lies within
about 1e-5 m of touching a box the two may therefore disagree on whether it collides; that is
rare (docs/performance.md gives the measured rate). tests/kernels/test_collision_kernel.py checks
the tree against a float64 loop (tests/helpers/reference_tree.py), the disagreement rate on
fresh scenes, and that the collision search alone equals the JAX search on the same states
exactly.

Sharding: as for ``jax_acc.kernels.qp``, a batch sharded over devices stays sharded under
``jax.jit`` (``jax_acc.kernels.batched``).
"""

from __future__ import annotations

import pathlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jax_acc.kernels import batched
from jax_acc.kernels import build as kernel_build

__all__ = [
  "available",
  "unavailable_reason",
  "tree_first_collision",
  "tree_full",
  "Sweep",
  "KERNEL",
  "TARGET",
  "FULL_KERNEL",
  "FULL_TARGET",
  "MAX_BOXES",
  "PARAM_FIELDS",
]

TARGET = "jax_acc_tree_first_collision"
MAX_BOXES = 64  # obstacle slots the kernel takes (kMaxBoxes); more: the JAX search
PARAM_FIELDS = (
  "a",
  "b",
  "lr",
  "slip_ratio",
  "delta_max",
  "ddelta_max",
  "t_s",
  "v_tree_floor",
  "horizon",
)  # the kernel's per-scene parameters (enum Param)
SOURCE = pathlib.Path(__file__).parent / "first_collision.cc"


KERNEL = kernel_build.Kernel(
  SOURCE,
  TARGET,
  "JaxAccTreeFirstCollision",
  "the CPU first-collision kernel",
  "the filter uses the JAX search (the same safe progress up to float32 round-off, slower)",
  "collision_solver",
)
#: The same library's second handler: ``tree_full`` (the tree and every state's collision too).
FULL_TARGET = "jax_acc_tree_full"
FULL_KERNEL = kernel_build.Kernel(
  SOURCE,
  FULL_TARGET,
  "JaxAccTreeFull",
  "the CPU first-collision kernel (full outputs)",
  "the filter's tree and collision outputs come from tree.build_tree and collision_matrix",
  "collision_solver",
)
available = KERNEL.available
unavailable_reason = KERNEL.unavailable_reason
warn_unavailable = KERNEL.warn_unavailable

#: ``jax_acc.core.params.VehicleParams`` and ``ACCParams``: this layer sits below the core and
#: reads their fields by name (array shapes: ``jax_acc.core.typing``).
VehicleParamsLike = Any
ACCParamsLike = Any


def _param_vector(semi_axes, veh, params):
  """(9,) float32 in PARAM_FIELDS order."""
  a, b = semi_axes
  values = {
    "a": a,
    "b": b,
    "lr": veh.lr,
    "slip_ratio": veh.lr / (veh.lf + veh.lr),
    "delta_max": veh.delta_max,
    "ddelta_max": params.ddelta_max,
    "t_s": params.t_s,
    "v_tree_floor": params.v_tree_floor,
    "horizon": params.horizon,
  }
  return jnp.stack([jnp.asarray(values[name], jnp.float32) for name in PARAM_FIELDS])


class Sweep(NamedTuple):
  """Moving boxes for ``tree_first_collision``: each stage is checked against the rectangle that
  holds the box over the stage's window of times (``jax_acc.core.prediction.swept_boxes``).

  Attributes:
    velocity: (K, 2) [m/s] and yaw_rate: (K,) [rad/s], the boxes' prediction in the frame of
      ``boxes`` (the vehicle frame).
    t_lo, t_hi: (N+1,) each stage's window [s] (``prediction.stage_windows``).
    exact: (K,) bool, the slots tested exactly whatever ``params.collision_test`` says
      (``prediction.moving``).
  """

  velocity: Float[Array, "boxes 2"]
  yaw_rate: Float[Array, " boxes"]
  t_lo: Float[Array, " stages"]
  t_hi: Float[Array, " stages"]
  exact: Bool[Array, " boxes"]


def tree_first_collision(
  delta: float | Float[Array, ""],
  v: float | Float[Array, ""],
  pose: Float[Array, " 3"],
  boxes: Float[Array, "boxes 5"],
  valid: Bool[Array, " boxes"],
  semi_axes: tuple[float | Float[Array, ""], float | Float[Array, ""]],
  veh: VehicleParamsLike,
  params: ACCParamsLike,
  sweep: Sweep | None = None,
  exact_boxes: Bool[Array, " boxes"] | None = None,
) -> tuple[Int[Array, " branches"], Bool[Array, ""]]:
  """The first colliding stage of each branch of one scene's tree (``vmap`` it for batches).

  Args:
    delta, v: () measured steering angle [rad] and speed [m/s], finite, ``v >= 0``.
    pose: (3,) ``[x0, y0, theta0]``, the scene's pose in the world frame (only for the
      finiteness of the world-frame tree).
    boxes: (K, 5) ``[x, y, yaw, length, width]`` in the vehicle frame at the control instant
      (``collision.boxes_to_frame``), or (N+1, K, 5), one set per stage (rectangles swept by
      the caller); valid: (K,) bool.
    semi_axes: ``(a, b)``, the ego ellipse's semi-axes [m] (``collision.ellipse_semi_axes``).
    veh, params: the tree's and the ellipse's parameters (``params.collision_test`` selects the
      test; ``n_branches`` and ``n_steps`` the tree's size).
    sweep: with (K, 5) boxes, their motion and the stages' windows: the kernel sweeps them
      (moving obstacles); None: the boxes as given.
    exact_boxes: with per-stage boxes, (K,) bool, the slots tested exactly whatever
      ``params.collision_test`` says (None: none).

  Returns:
    first: (M,) int32, the first stage whose state collides with a valid box, N+1 where none
      does; finite: () bool, whether every state of the world-frame tree is finite.
  """
  if not available():
    raise RuntimeError(f"the CPU first-collision kernel is not available: {unavailable_reason()}")
  first, finite = _call(
    TARGET, (), delta, v, pose, boxes, valid, semi_axes, veh, params, sweep, exact_boxes
  )
  return first, finite != 0


def tree_full(
  delta: float | Float[Array, ""],
  v: float | Float[Array, ""],
  pose: Float[Array, " 3"],
  boxes: Float[Array, "boxes 5"],
  valid: Bool[Array, " boxes"],
  semi_axes: tuple[float | Float[Array, ""], float | Float[Array, ""]],
  veh: VehicleParamsLike,
  params: ACCParamsLike,
  sweep: Sweep | None = None,
  exact_boxes: Bool[Array, " boxes"] | None = None,
  world: bool = False,
) -> tuple[
  Int[Array, " branches"],
  Bool[Array, ""],
  Float[Array, "branches stages 5"],
  Bool[Array, "branches stages"],
]:
  """``tree_first_collision`` that also writes the tree and every state's collision.

  The same arguments, and ``world``. Returns ``first`` and ``finite`` as
  ``tree_first_collision`` (the same values), and states: (M, N+1, 5) float32
  ``[x, y, theta, delta, v]`` in the vehicle frame, the kernel's tree as ``tree.build_tree``
  returns it (float32 round-off close); ``world``: mapped into the world frame of ``pose`` as
  ``tree.to_world`` does, non-finite values as 0 (``FilterOutput.tree``); hits: (M, N+1)
  bool, which states collide with a valid box (``collision.collision_matrix`` on these states:
  every state tested, no early stop, the same culling). No derivatives (the caller gives them:
  ``jax_acc.core.filter.safety_envelope``).
  """
  if not (available() and FULL_KERNEL.available()):
    raise RuntimeError(f"the CPU first-collision kernel is not available: {unavailable_reason()}")
  m, n1 = params.n_branches, params.n_steps + 1
  extra = (
    jax.ShapeDtypeStruct((m, n1, 5), jnp.float32),
    jax.ShapeDtypeStruct((m, n1), jnp.bool_),
  )
  first, finite, states, hits = _call(
    FULL_TARGET,
    extra,
    delta,
    v,
    pose,
    boxes,
    valid,
    semi_axes,
    veh,
    params,
    sweep,
    exact_boxes,
    world=np.int32(world),
  )
  return first, finite != 0, states, hits


def _call(
  target, extra, delta, v, pose, boxes, valid, semi_axes, veh, params, sweep, exact_boxes, **attrs
):
  """The FFI call of ``target`` (results first, finite, then ``extra``; more attributes)."""
  f32 = jnp.float32
  const = jax.lax.stop_gradient  # indices, flags and the tree: derivatives come from the caller
  boxes = jnp.asarray(boxes, f32)
  k, n1 = valid.shape[-1], params.n_steps + 1
  per_stage = boxes.ndim == 3
  if per_stage and (boxes.shape[0] != n1 or sweep is not None):
    raise ValueError(f"per-stage boxes must have shape ({n1}, K, 5), without a sweep")
  motion, windows = jnp.zeros((k, 3), f32), jnp.zeros((2, n1), f32)
  exact = jnp.zeros((k,), bool) if exact_boxes is None else exact_boxes
  if sweep is not None:
    motion = jnp.concatenate([sweep.velocity, sweep.yaw_rate[..., None]], axis=-1)
    windows = jnp.stack([sweep.t_lo, sweep.t_hi])
    exact = sweep.exact
  call = batched.ffi_call(
    target,
    (
      jax.ShapeDtypeStruct((params.n_branches,), jnp.int32),
      jax.ShapeDtypeStruct((), jnp.int32),
      *extra,
    ),
  )
  return call(
    const(jnp.asarray(delta, f32)),
    const(jnp.asarray(v, f32)),
    const(jnp.asarray(pose, f32)),
    const(boxes),
    jnp.asarray(valid, jnp.int32),
    jnp.asarray(exact, jnp.int32),
    const(jnp.asarray(motion, f32)),
    const(jnp.asarray(windows, f32)),
    const(_param_vector(semi_axes, veh, params)),
    exact=np.int32(params.collision_test == "exact"),
    n_steps=np.int32(params.n_steps),
    boxes_mode=np.int32(2 if per_stage else 1 if sweep is not None else 0),
    **attrs,
  )
