"""One step of the steering action-aware ACC filter (Algorithm 1 of the paper).

``compute_command`` chains: tree (``jax_acc.core.tree``) -> collision check (``jax_acc.core.collision``)
-> safe progress (``jax_acc.core.safe_progress``) -> critical curvature -> velocity QP
(``jax_acc.core.velocity_qp``) -> fail-safe rules; each stage returns a named pytree (``jax_acc.core.datatypes``: ``PreparedInputs``,
``Envelope``, ``Plan``) so that callers read results by name. It is a pure function of pytrees: ``jax.jit`` it,
``jax.vmap`` it over states, desired speeds and obstacle sets with
``in_axes=(0, 0, 0, None, None)``, and differentiate ``v_cmd`` with respect to ``ACCParams``.

Fail-safe rules: the command is ``v_cmd = 0``, ``a_cmd = 0`` with ``fail_safe = True`` when
``s_safe < s_safe_min`` (the QP is then not run: the plan outputs are its starting point, the
warm start or the zero-jerk cold start, and ``qp_converged`` is False), when the QP did not meet
its feasibility and optimality tolerances within its iteration budget, when any input (state,
desired speed, a valid obstacle) is not finite, when a parameter (``veh`` or a float field of
``params``) is not finite, when the car reverses faster than ``v_min`` (below), or when anything
computed from the inputs is not finite
(absurd but finite magnitudes, e.g. a speed of 1e38). Non-finite inputs are replaced by 0 before
computing and every output is cleaned, so no output is ever non-finite, whatever the input.

Odd but finite state (documented behaviour, tested in tests/core/test_edge_cases.py):

* speed ``v < 0``: ``v_min <= v < 0`` is read as standstill noise (``v = 0``); ``v < v_min``
  (reversing) is outside the forward-only tree and gives the fail-safe stop;
* speed above ``v_max``: the plan's hard bound ``v_n <= v_max`` holds from stage 1, so the
  command is at most ``v_max`` (one step of braking beyond ``a_min``, paid as slack), or the
  fail-safe stop where the solve fails;
* steering beyond ``+-delta_max`` is read as ``+-delta_max`` (the tree and the critical profile
  clip it);
* the command is clipped to ``0 <= v_cmd <= v_max``: the QP allows ``v_n >= v_min = -0.1``
  and meets ``v_max`` within ``qp_tol_speed``, but a speed command is never negative nor above
  ``v_max``.

Wrong types, shapes and dtypes raise at trace time (``jax_acc.core.validation``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jax_acc.core import collision, prediction, safe_progress, tree, validation, velocity_qp
from jax_acc.core.datatypes import (
  CarriedProgress,
  Envelope,
  FilterOutput,
  ObstacleMotion,
  Obstacles,
  Plan,
  PredictedPoses,
  PreparedInputs,
  QPSolution,
  State,
)
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import Array, BoolScalar, Float, ScalarLike
from jax_acc.kernels import build as kernel_build
from jax_acc.kernels import first_collision as collision_kernel

__all__ = [
  "compute_command",
  "safety_envelope",
  "prepare_inputs",
  "plan_velocity",
  "progress_bound",
  "carried_progress",
  "fail_safe_cause",
  "FAIL_SAFE_CAUSES",
  "NO_ROOM",
  "QP_FAILED",
  "NON_FINITE",
  "REVERSING",
]

#: Bits of ``FilterOutput.fail_safe_cause``: the safe progress is below ``s_safe_min``.
NO_ROOM = 1
#: ... the QP ran and did not meet its tolerances within its budget (or its plan is not finite).
QP_FAILED = 2
#: ... an input (state, desired speed, a valid obstacle), a parameter or the envelope computed
#: from them was not finite.
NON_FINITE = 4
#: ... the car reverses faster than ``v_min``.
REVERSING = 8
#: Name of each cause bit, in bit order (the sweep's ``fail_safe_<name>`` columns).
FAIL_SAFE_CAUSES = {
  "no_room": NO_ROOM,
  "qp": QP_FAILED,
  "non_finite": NON_FINITE,
  "reversing": REVERSING,
}


def fail_safe_cause(
  no_room: BoolScalar, qp_converged: BoolScalar, non_finite: BoolScalar, reversing: BoolScalar
) -> Array:
  """() int32 ``FilterOutput.fail_safe_cause``: the bits of the fail-safe rules that hold. The
  QP's failure counts only where the QP runs (below ``s_safe_min`` it is skipped)."""
  bit = lambda flag, value: jnp.where(flag, jnp.int32(value), jnp.int32(0))
  return (
    bit(no_room, NO_ROOM)
    | bit(~qp_converged & ~no_room, QP_FAILED)
    | bit(non_finite, NON_FINITE)
    | bit(reversing, REVERSING)
  )


def _finite_or_zero(x, valid=None):
  """``x`` with non-finite entries replaced by 0, and whether all were finite; with ``valid``
  (K,) for an (K, ...) ``x``, only the rows of valid slots count."""
  finite = jnp.isfinite(x)
  counted = finite if valid is None else finite | ~valid.reshape(valid.shape + (1,) * (x.ndim - 1))
  return jnp.where(finite, x, 0.0), jnp.all(counted)


def _sanitise(state: State, v_des, obstacles: Obstacles):
  """Replaces non-finite inputs by 0 and reports whether all inputs were finite."""
  fields = {}
  ok = jnp.bool_(True)
  for name in ("x", "y", "theta", "delta", "v", "a"):
    value, finite = _finite_or_zero(jnp.asarray(getattr(state, name)))
    fields[name] = value
    ok &= finite
  v_des, finite = _finite_or_zero(jnp.asarray(v_des, fields["v"].dtype))
  ok &= finite
  boxes, finite = _finite_or_zero(obstacles.boxes, obstacles.valid)
  ok &= finite
  motion = obstacles.motion
  if isinstance(motion, PredictedPoses):
    # A non-finite time corrupts every box's prediction; a non-finite pose only its own.
    times, times_finite = _finite_or_zero(jnp.concatenate([motion.time, motion.now[None]]))
    pose, pose_finite = _finite_or_zero(jnp.swapaxes(motion.pose, 0, 1), obstacles.valid)
    ok &= times_finite & pose_finite
    motion = PredictedPoses(time=times[:-1], pose=jnp.swapaxes(pose, 0, 1), now=times[-1])
  elif motion is not None:
    velocity, velocity_finite = _finite_or_zero(motion.velocity, obstacles.valid)
    yaw_rate, rate_finite = _finite_or_zero(motion.yaw_rate, obstacles.valid)
    ok &= velocity_finite & rate_finite
    motion = ObstacleMotion(velocity=velocity, yaw_rate=yaw_rate)
  return State(**fields), v_des, Obstacles(boxes=boxes, valid=obstacles.valid, motion=motion), ok


def _sanitise_warm_start(warm_start: QPSolution | None):
  """A warm start with a non-finite entry is replaced by the cold start (zero jerk, unit duals).

  A warm start is a hint to the solver, not an input of the safety decision: no fail-safe.
  """
  if warm_start is None:
    return None
  ok = jnp.all(jnp.isfinite(warm_start.jerk)) & jnp.all(jnp.isfinite(warm_start.duals))
  return QPSolution(
    jerk=jnp.where(ok, warm_start.jerk, 0.0),
    duals=jnp.where(ok, warm_start.duals, 1.0),
    mu=jnp.where(jnp.isfinite(warm_start.mu), warm_start.mu, 0.0),
  )


def _all_finite(*arrays):
  return functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(x)) for x in arrays])


def _clean(x):
  return jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def safety_envelope(
  state: State, obstacles: Obstacles, veh: VehicleParams, params: ACCParams
) -> Envelope:
  """Steps 1-4 of the method: tree, collision check, safe progress, critical curvature.

  Inputs are used as given (``compute_command`` sanitises them first). The safe progress comes
  from each branch's first collision, found by the CPU kernel of ``jax_acc.kernels.first_collision``
  (which builds its own float32 tree) or by the JAX search over the collision matrix of the tree
  returned here (``params.collision_solver``; the two agree but where a state lies within about
  1e-5 m of touching a box, see ``jax_acc.kernels.first_collision``). With the kernel the
  returned ``collision`` is the kernel's matrix on its own tree (the same but within round-off
  of touching); ``states`` is always ``tree.build_tree``'s.

  Returns:
    Envelope (shapes in its docstring).
  """
  return _envelope(state, obstacles, veh, params)[0]


@jax.named_scope("jax_acc.safety_envelope")
def _envelope(state, obstacles, veh, params):
  """``safety_envelope``, and ``FilterOutput.tree``: the tree in the world frame, non-finite
  values as 0. With the kernel (where its second handler is registered) that tree and the
  collision matrix are the kernel's (``collision_kernel.tree_full``: its own float32 tree,
  every state tested), else XLA's (``tree.build_tree``, ``collision.collision_matrix``);
  ``Envelope.states`` is XLA's tree in the vehicle frame either way (XLA drops it where unused).
  Derivatives of the kernel's tree: XLA's tree's (``_kernel_tree_and_hits``, a custom JVP)."""
  states, progress = tree.build_tree(state.delta, state.v, veh, params)
  world = None
  x, y, theta = states[..., 0], states[..., 1], states[..., 2]
  # Moving boxes: one rectangle per stage holding the box over the stage's window
  # (jax_acc.core.prediction), tested exactly (prediction.moving); static ones as chosen.
  world_boxes = prediction.tree_boxes(obstacles, progress, state.v, params)
  local_boxes = collision.boxes_to_frame(world_boxes, state.x, state.y, state.theta)
  moving = prediction.moving(obstacles)
  hits = collision.collision_matrix(x, y, theta, local_boxes, obstacles.valid, veh, params, moving)

  def jax_search(*_):
    world = tree.to_world(states, state.x, state.y, state.theta)
    return safe_progress.first_collision(hits), jnp.all(jnp.isfinite(world))

  if _use_collision_kernel(params, x.dtype, obstacles):
    pose = jnp.stack([state.x, state.y, state.theta])
    # Constant speed and yaw rate: the kernel sweeps the boxes itself (in the vehicle frame:
    # the same rectangles up to round-off), from the boxes now and their motion turned into
    # that frame. Explicit poses: the rectangles swept here, one set per stage.
    sweep, here = None, local_boxes
    if isinstance(obstacles.motion, ObstacleMotion):
      here = collision.boxes_to_frame(obstacles.boxes, state.x, state.y, state.theta)
      velocity = obstacles.motion.velocity
      t_lo, t_hi = prediction.stage_windows(progress, state.v, params)
      sweep = collision_kernel.Sweep(
        velocity=jnp.stack(
          collision.vectors_to_frame(velocity[..., 0], velocity[..., 1], state.theta), axis=-1
        ),
        yaw_rate=obstacles.motion.yaw_rate,
        t_lo=t_lo,
        t_hi=t_hi,
        exact=moving,
      )
    exact_boxes = moving if sweep is None else None
    operands = (state.delta, state.v, pose, here, obstacles.valid, sweep, exact_boxes)
    first, tree_finite = lax.platform_dependent(
      *operands,
      cpu=lambda d, v, pose, bx, ok, sw, ex: collision_kernel.tree_first_collision(
        d, v, pose, bx, ok, collision.ellipse_semi_axes(veh, params), veh, params, sw, ex
      ),
      default=jax_search,
    )
    # The outputs' world-frame tree and matrix: the kernel's second handler writes them (a
    # separate call, which XLA drops where a caller does not use them, as it drops its own).
    if collision_kernel.FULL_KERNEL.available():
      world, hits = lax.platform_dependent(
        *operands,
        veh,
        params,
        cpu=_kernel_tree_and_hits,
        default=lambda *_: (_clean(tree.to_world(states, *pose)), hits),
      )
  else:
    first, tree_finite = jax_search()
  per_branch = safe_progress.safe_progress_from_first(first, progress)
  s_safe = safe_progress.global_safe_progress(per_branch)
  kappa = tree.critical_curvature(state.delta, veh, params)
  if world is None:
    world = _clean(tree.to_world(states, state.x, state.y, state.theta))
  env = Envelope(
    states=states,
    progress=progress,
    collision=hits,
    safe_progress=per_branch,
    s_safe=s_safe,
    kappa_crit=kappa,
    tree_finite=tree_finite,
  )
  return env, world


@jax.custom_jvp
def _kernel_tree_and_hits(delta, v, pose, boxes, valid, sweep, exact_boxes, veh, params):
  """The kernel's tree (M, N+1, 5) in the world frame of ``pose``, non-finite values as 0, and
  every state's collision (M, N+1) (``collision_kernel.tree_full``); derivatives: those of
  XLA's tree (below)."""
  axes = collision.ellipse_semi_axes(veh, params)
  out = collision_kernel.tree_full(
    delta, v, pose, boxes, valid, axes, veh, params, sweep, exact_boxes, world=True
  )
  return out[2], out[3]


@_kernel_tree_and_hits.defjvp
def _kernel_tree_and_hits_jvp(primals, tangents):
  """The tree's tangent is XLA's (that of ``tree.build_tree`` mapped by ``tree.to_world`` and
  cleaned, evaluated only under differentiation); the hits are booleans (no tangent)."""
  states, hits = _kernel_tree_and_hits(*primals)
  delta, v, pose, *_, veh, params = primals
  d_delta, d_v, d_pose, *_, d_veh, d_params = tangents

  def xla_tree(d, u, p, ve, pa):
    return _clean(tree.to_world(tree.build_tree(d, u, ve, pa)[0], p[0], p[1], p[2]))

  _, d_states = jax.jvp(
    xla_tree, (delta, v, pose, veh, params), (d_delta, d_v, d_pose, d_veh, d_params)
  )
  return (states, hits), (d_states, np.zeros(hits.shape, jax.dtypes.float0))


def _use_collision_kernel(params: ACCParams, dtype, obstacles: Obstacles) -> bool:
  """Whether ``params.collision_solver`` asks for (and the dtype and the obstacle capacity
  allow) the CPU first-collision kernel."""
  unsupported = ""
  capacity = obstacles.capacity
  if jnp.dtype(dtype) != jnp.float32 or capacity > collision_kernel.MAX_BOXES:
    unsupported = (
      f"runs in float32 with at most {collision_kernel.MAX_BOXES} obstacle slots; "
      f"this tree is {jnp.dtype(dtype)} with {capacity}"
    )
  return kernel_build.select(
    "collision_solver", params.collision_solver, collision_kernel.KERNEL, unsupported
  )


def prepare_inputs(
  state: State,
  v_des: ScalarLike,
  obstacles: Obstacles,
  params: ACCParams,
  warm_start: QPSolution | None = None,
) -> PreparedInputs:
  """``compute_command``'s front end (after validation): sanitised inputs and two input rules.

  Returns:
    PreparedInputs: non-finite inputs replaced by 0, ``v`` raised to at least 0, a non-finite
    warm start replaced by the cold start; ``inputs_finite`` and ``reversing`` (``v < v_min``).
  """
  state, v_des, obstacles, inputs_finite = _sanitise(state, v_des, obstacles)
  reversing = state.v < params.v_min
  return PreparedInputs(
    state=state.replace(v=jnp.maximum(state.v, 0.0)),
    v_des=v_des,
    obstacles=obstacles,
    warm_start=_sanitise_warm_start(warm_start),
    inputs_finite=inputs_finite,
    reversing=reversing,
  )


def progress_bound(
  s_safe: ScalarLike, reach: ScalarLike, v0: ScalarLike, params: ACCParams
) -> Array:
  """() the velocity QP's hard progress bound [m]: ``s_safe`` less the stop margin.

  ``b = max(s_safe - min(m, reach - s_safe), min(s_safe, t_s v0))`` with
  ``m = params.stop_margin`` and ``reach`` the tree's full progress ``p_N``. Why each piece:

  * ``min(m, reach - s_safe)``: the margin grows from 0, where no branch collides before the
    tree's end (``s_safe = reach``: the tree itself stops there, nothing to keep off), to ``m``
    as a collision moves closer; on a free road the plan is the paper's.
  * ``max(..., min(s_safe, t_s v0))``: a moving car can always keep to one stage of travel at
    its speed (braking harder than ``a_min`` if it must, paying slack), not to less: where the
    margin would ask less, the bound stays there instead of making the QP infeasible (a
    fail-safe stop the paper's plan would not make). At rest the floor is 0, so a car standing
    within the margin stays there.
  * ``b <= s_safe`` always: the plan never goes beyond the safe progress.

  ``stop_margin = 0`` gives ``b = s_safe``, the paper's bound.
  """
  margin = jnp.minimum(params.stop_margin, jnp.maximum(reach - s_safe, 0.0))
  one_stage = params.t_s * jnp.maximum(v0, 0.0)
  return jnp.maximum(s_safe - margin, jnp.minimum(s_safe, one_stage))


def carried_progress(
  s_safe: ScalarLike,
  progress: Float[Array, " stages"],
  state: State,
  carried: CarriedProgress | None,
) -> Array:
  """() the safe progress the plan's bound starts from, ``FilterOutput.s_plan`` [m].

  ``s_safe`` itself, or, where a collision limits it (``s_safe < p_N``, the tree's full
  progress; ``progress`` is the tree's (N+1,) ``p_n``) and it has not grown since the last step
  (``s_safe <= carried.s_safe``), the lower of ``s_safe`` and ``carried.s_plan - d``, with ``d``
  the distance from ``(carried.x, carried.y)`` to the car, but never more than one stage below
  ``s_safe`` (the stage that holds the collision, ``p_f - s_safe``). ``carried = None`` (or a
  non-finite one) gives ``s_safe``.

  Why: ``s_safe`` is the progress of the last collision-free tree stage, so while the car
  approaches an obstacle it stays constant and then falls by a whole stage at once (up to
  ``t_s v_tree_floor`` = 5 cm at creeping speeds). A plan that stops within it finds that room
  gone in one step, below its braking distance, and its QP then fails (docs/method.md). The
  carried value falls with the distance travelled instead; taking the lower of the two never
  gives the plan more room than ``s_safe``. The first collision lies within the stage after
  ``s_safe``, so the staircase misleads by less than that stage, and the carried value may not
  take more (where the limiting obstacle changes, in a passage between boxes, it would
  otherwise keep falling while the room does not). A growing ``s_safe`` (the obstacle leaves
  the tree, the steering opens the way) and a free tree release it.
  """
  if carried is None:
    return jnp.asarray(s_safe)
  # The distance travelled, with a finite derivative at rest (hypot's is 0/0 there).
  square = (state.x - carried.x) ** 2 + (state.y - carried.y) ** 2
  moved = square > 0.0
  travelled = jnp.where(moved, jnp.sqrt(jnp.where(moved, square, 1.0)), 0.0)
  reach = progress[-1]
  stage = jnp.min(jnp.where(progress > s_safe, progress, reach)) - s_safe  # p_f - s_safe
  lowered = jnp.maximum(carried.s_plan - travelled, s_safe - stage)
  keep = (s_safe < reach) & (s_safe <= carried.s_safe) & jnp.isfinite(lowered)
  return jnp.where(keep, jnp.minimum(s_safe, lowered), s_safe)


def plan_velocity(
  state: State,
  v_des: ScalarLike,
  s_safe: ScalarLike,
  kappa: Float[Array, " stages"],
  params: ACCParams,
  warm_start: QPSolution | None = None,
  solve: Callable[..., QPSolution] = velocity_qp.solve,
  skip: BoolScalar | None = None,
) -> Plan:
  """Step 5 of the method: the velocity QP for ``s_safe`` and ``kappa``, with its convergence check.

  ``solve`` is ``velocity_qp.solve`` (derivatives by unrolling) or ``velocity_qp.solve_onestep``
  (same value, one-step derivative). ``skip`` (optional () bool) leaves the QP at its starting
  point, unsolved (``converged`` is False there).

  Returns:
    Plan (fields in its docstring).
  """
  problem = velocity_qp.make_problem(state.v, state.a, v_des, s_safe, kappa, params)
  solution = solve(problem, params, warm_start, skip=skip)
  s, v, a = velocity_qp.rollout(solution.jerk, state.v, state.a, params)
  cost, viol_progress, viol_speed = velocity_qp.objective(s, v, a, solution.jerk, problem, params)
  plan_finite = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(a))
  gap = velocity_qp.N_ROWS * params.n_steps * solution.mu
  converged = (
    (viol_progress <= params.qp_tol_progress)
    & (viol_speed <= params.qp_tol_speed)
    & (gap <= params.qp_tol_gap * (1.0 + jnp.abs(cost)))
    & plan_finite
  )
  if skip is not None:
    converged &= ~skip
  return Plan(
    solution=solution,
    progress=s,
    velocity=v,
    acceleration=a,
    objective=cost,
    violation_progress=viol_progress,
    violation_speed=viol_speed,
    converged=converged,
  )


@jax.named_scope("jax_acc.compute_command")
def compute_command(
  state: State,
  v_des: ScalarLike,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: ACCParams,
  warm_start: QPSolution | None = None,
  carried: CarriedProgress | None = None,
) -> FilterOutput:
  """The safe speed command for one scene.

  Args:
    state: vehicle state (real scalar fields), world frame.
    v_des: () the operator's desired speed [m/s].
    obstacles: boxes (K, 5) float with validity mask (K,) bool, world frame.
    veh: vehicle geometry.
    params: filter parameters.
    warm_start: optional QPSolution to start the QP from (e.g. ``velocity_qp.shift`` of the
      previous step's ``out.solution``); ``None`` starts cold. A non-finite warm start is
      replaced by the cold start.
    carried: optional CarriedProgress of the previous step (``carried_progress``: what a
      closed-loop ACC with ``progress_memory = "travel"`` passes); ``None``: the paper's bound.

  Returns:
    FilterOutput (shapes in its docstring), every leaf finite.

  Raises:
    TypeError, ValueError: wrong argument types, shapes or dtypes, or invalid concrete parameter
      values (``jax_acc.core.validation.check_inputs``), at trace time.
  """
  validation.check_inputs(state, v_des, obstacles, veh, params, warm_start)
  inputs = prepare_inputs(state, v_des, obstacles, params, warm_start)
  state = inputs.state
  env, world = _envelope(state, inputs.obstacles, veh, params)
  # Below s_safe_min the command is the fail-safe stop whatever the plan: the QP is skipped
  # (27 % of the benchmark's random scenes, each of which would run the whole budget).
  no_room = env.s_safe < params.s_safe_min
  s_plan = carried_progress(env.s_safe, env.progress, state, carried)
  bound = progress_bound(s_plan, env.progress[-1], state.v, params)
  plan = plan_velocity(
    state, inputs.v_des, bound, env.kappa_crit, params, inputs.warm_start, skip=no_room
  )
  envelope_finite = env.tree_finite & _all_finite(env.safe_progress, env.kappa_crit)
  params_finite = _all_finite(*jax.tree_util.tree_leaves((veh, params)))
  non_finite = ~inputs.inputs_finite | ~envelope_finite | ~params_finite
  cause = fail_safe_cause(no_room, plan.converged, non_finite, inputs.reversing)
  fail_safe = cause != 0
  v, a = plan.velocity, plan.acceleration

  clean = lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
  zero = jnp.zeros_like(v[1])
  return FilterOutput(
    v_cmd=jnp.where(fail_safe, zero, jnp.clip(clean(v[1]), 0.0, params.v_max)),
    a_cmd=jnp.where(fail_safe, zero, clean(a[1])),
    s_safe=clean(env.s_safe),
    s_plan=clean(s_plan),
    safe_progress=clean(env.safe_progress),
    kappa_crit=clean(env.kappa_crit),
    velocity=clean(v),
    progress=clean(plan.progress),
    acceleration=clean(a),
    jerk=clean(plan.solution.jerk),
    tree=world,
    collision=env.collision,
    fail_safe=fail_safe,
    fail_safe_cause=cause,
    qp_converged=plan.converged,
    qp_violation=clean(jnp.maximum(plan.violation_progress, plan.violation_speed)),
    objective=clean(plan.objective),
    solution=jax.tree_util.tree_map(clean, plan.solution),
  )
