"""Smooth relaxations of the filter's non-smooth pieces, for gradients of closed-loop objectives.

The exact filter (``jax_acc.core.filter.compute_command``) has three pieces whose derivative is zero
almost everywhere or undefined: the first collision along a branch (a boolean test on each
state, then an ``argmax``), the minimum over branches, and the fail-safe switch at
``s_safe_min``. ``relaxed_command`` is the same chain with each replaced by a smooth
counterpart with a temperature (``jax_acc.core.params.RelaxParams``); tree, critical curvature and
the velocity QP are the exact ones (``jax_acc.core.tree``, ``jax_acc.core.filter.plan_velocity``, whose
non-finite cotangents, from diverged solves whose plan is discarded, are zeroed):

* Collision indicator: ``p_n = sigmoid(-c_n/tau_hit)`` on the signed clearance ``c_n`` of
  ``jax_acc.core.collision.clearance`` (the exact test is ``c_n < 0``).
* First collision: branch safe progress ``sum_k step_k S_{k+1}`` with the survival
  ``S_n = prod_{i<=n} (1 - p_i)`` (a cumulative sum of ``log_sigmoid(c_i/tau_hit)``). With 0/1
  indicators it is exactly ``jax_acc.core.safe_progress.branch_safe_progress``: ``p_{f-1}`` for a
  first collision at state ``f >= 1``, 0 at ``f = 0``, ``p_N`` without collision.
* Minimum over branches: ``-tau_min log sum_m exp(-s_m/tau_min)`` (never above the minimum, at
  most ``tau_min log M`` below it).
* Fail-safe gate: the command is ``g clip(v_1, 0, v_max)`` (and ``g a_1``) with
  ``g = sigmoid((s_safe - s_safe_min)/tau_gate)``. The other fail-safe rules (QP not converged,
  non-finite input, reversing) stay exact (0/1): they are not functions of a margin, and their
  derivative is zero anyway. Inputs are validated and sanitised as in ``compute_command``
  (``jax_acc.core.filter.prepare_inputs``); its rules for non-finite parameters and intermediates are
  not repeated (the gradient path never meets them).

As every temperature goes to 0 the output tends to ``compute_command``'s, away from the
measure-zero set where a clearance is exactly 0 or ``s_safe`` exactly ``s_safe_min``
(tests/core/test_relaxed.py). At the default temperatures it is not conservative: on 500 random
scenes the relaxed ``s_safe`` differs from the exact one by 0.14 m (median) and exceeds it by up
to 0.18 m in 9 % of them (a shallow collision only partly ends the soft survival), at
temperatures x 0.001 by 1.4e-4 m (median). Use it for gradients only; evaluate and report with
the exact filter (``jax_acc.studies.tuning`` does).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jax_acc.core import collision, prediction, tree, validation, velocity_qp
from jax_acc.core import filter as filter_lib
from jax_acc.core.datatypes import (
  CarriedProgress,
  FilterOutput,
  Obstacles,
  QPSolution,
  SoftEnvelope,
  State,
)
from jax_acc.core.params import ACCParams, RelaxParams, VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import Float, ScalarLike

__all__ = [
  "QP_DERIVATIVES",
  "RelaxedOutput",
  "finite_grads",
  "soft_branch_safe_progress",
  "softmin",
  "soft_safety_envelope",
  "relaxed_command",
]

Array = Any


def finite_grads(fn: Callable[..., Any]) -> Callable[..., Any]:
  """``fn`` whose reverse-mode input cotangents have non-finite entries replaced by 0.

  Where an output is discarded (zero cotangent), the backward pass of a diverged computation
  can still produce ``0 * inf = nan`` (e.g. the QP of an infeasible problem, whose plan the
  fail-safe rule throws away; ``jax.grad`` of ``compute_command`` gives nan there too). Values
  are unchanged.
  """

  @jax.custom_vjp
  def wrapped(*args):
    return fn(*args)

  def fwd(*args):
    return jax.vjp(fn, *args)

  def bwd(vjp, cotangent):
    clean = lambda g: (
      jnp.where(jnp.isfinite(g), g, 0.0) if jnp.issubdtype(g.dtype, jnp.inexact) else g
    )
    return jax.tree_util.tree_map(clean, vjp(cotangent))

  wrapped.defvjp(fwd, bwd)
  return wrapped


#: Derivative of the velocity QP: unrolled iterations, or one Newton step at the result.
QP_DERIVATIVES = {"unroll": velocity_qp.solve, "onestep": velocity_qp.solve_onestep}
_PLAN = {
  name: finite_grads(functools.partial(filter_lib.plan_velocity, solve=solve))
  for name, solve in QP_DERIVATIVES.items()
}


def soft_branch_safe_progress(
  clear: Float[Array, "branches stages"], progress: Float[Array, " stages"], tau_hit: ScalarLike
) -> Float[Array, " branches"]:
  """Smooth per-branch safe progress.

  Args:
    clear: (M, N+1) signed clearance of the tree states (< 0: collision).
    progress: (N+1,) progress along the branches [m].
    tau_hit: temperature of the collision indicator (clearance units).

  Returns:
    (M,) safe progress [m].
  """
  log_free = jax.nn.log_sigmoid(clear / tau_hit)  # log(1 - p_n)
  survival = jnp.exp(jnp.cumsum(log_free, axis=-1))  # S_n, (M, N+1)
  step = jnp.diff(progress)  # (N,)
  return jnp.sum(step * survival[:, 1:], axis=-1)


def softmin(x: Float[Array, "*batch values"], tau: ScalarLike) -> Float[Array, "*batch"]:
  """Soft minimum ``-tau log sum exp(-x/tau)`` over the last axis (<= min(x))."""
  return -tau * jax.nn.logsumexp(-x / tau, axis=-1)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class RelaxedOutput:
  """What ``relaxed_command`` computes.

  Attributes:
    out: FilterOutput with the relaxed ``v_cmd = gate v_1``, ``a_cmd = gate a_1``, ``s_safe``
      and ``safe_progress``; ``collision`` is the exact test (``clearance < 0``) and
      ``fail_safe`` is ``gate < 1/2`` or an exact QP / input rule.
    gate: () the smooth fail-safe gate in [0, 1] (0 where an exact rule applies).
    clearance: (M, N+1) signed clearance of the tree states.
  """

  out: FilterOutput
  gate: Array
  clearance: Array


@jax.named_scope("jax_acc.soft_safety_envelope")
def soft_safety_envelope(
  state: State, obstacles: Obstacles, veh: VehicleParams, params: ACCParams, relax: RelaxParams
) -> SoftEnvelope:
  """``filter.safety_envelope`` with the smooth first collision and minimum over branches.

  Returns:
    SoftEnvelope (shapes in its docstring).
  """
  states, progress = tree.build_tree(state.delta, state.v, veh, params)
  world_boxes = prediction.tree_boxes(obstacles, progress, state.v, params)
  local_boxes = collision.boxes_to_frame(world_boxes, state.x, state.y, state.theta)
  clear = collision.clearance(
    states[..., 0],
    states[..., 1],
    states[..., 2],
    local_boxes,
    obstacles.valid,
    veh,
    params,
    exact=prediction.moving(obstacles),
  )
  per_branch = soft_branch_safe_progress(clear, progress, relax.tau_hit)
  s_safe = softmin(per_branch, relax.tau_min)
  kappa = tree.critical_curvature(state.delta, veh, params)
  return SoftEnvelope(
    states=states,
    progress=progress,
    clearance=clear,
    safe_progress=per_branch,
    s_safe=s_safe,
    kappa_crit=kappa,
  )


@jax.named_scope("jax_acc.relaxed_command")
def relaxed_command(
  state: State,
  v_des: ScalarLike,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: ACCParams,
  relax: RelaxParams,
  warm_start: QPSolution | None = None,
  qp_derivative: str = "unroll",
  carried: CarriedProgress | None = None,
) -> RelaxedOutput:
  """``compute_command`` with smooth first collision, minimum over branches and fail-safe gate.

  Same arguments as ``compute_command`` plus the temperatures ``relax``; differentiable almost
  everywhere in ``params`` (every float field, including ``ellipse_margin`` and
  ``ddelta_max`` through the tree's geometry, and ``s_safe_min``), the state and the obstacles.
  ``carried`` as in ``compute_command``. ``qp_derivative`` (static): ``"unroll"``
  differentiates the QP's iterations (``velocity_qp.solve``), ``"onestep"`` one Newton step at
  its result (``velocity_qp.solve_onestep``: same values, far cheaper derivative).
  """
  if qp_derivative not in QP_DERIVATIVES:
    raise ValueError(
      f"qp_derivative must be one of {sorted(QP_DERIVATIVES)}, got {qp_derivative!r}"
    )
  validation.check_inputs(state, v_des, obstacles, veh, params, warm_start)
  inputs = filter_lib.prepare_inputs(state, v_des, obstacles, params, warm_start)
  state = inputs.state
  env = soft_safety_envelope(state, inputs.obstacles, veh, params, relax)
  s_plan = filter_lib.carried_progress(env.s_safe, env.progress, state, carried)
  bound = filter_lib.progress_bound(s_plan, env.progress[-1], state.v, params)
  plan = _PLAN[qp_derivative](state, inputs.v_des, bound, env.kappa_crit, params, inputs.warm_start)
  gate = jax.nn.sigmoid((env.s_safe - params.s_safe_min) / relax.tau_gate)
  gate = jnp.where(plan.converged & inputs.inputs_finite & ~inputs.reversing, gate, 0.0)
  clean = lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
  v, a = plan.velocity, plan.acceleration
  out = FilterOutput(
    v_cmd=gate * jnp.clip(clean(v[1]), 0.0, params.v_max),
    a_cmd=gate * clean(a[1]),
    s_safe=env.s_safe,
    s_plan=s_plan,
    safe_progress=env.safe_progress,
    kappa_crit=env.kappa_crit,
    velocity=clean(v),
    progress=clean(plan.progress),
    acceleration=clean(a),
    jerk=clean(plan.solution.jerk),
    tree=tree.to_world(env.states, state.x, state.y, state.theta),
    collision=env.clearance < 0.0,
    fail_safe=gate < 0.5,
    fail_safe_cause=filter_lib.fail_safe_cause(
      env.s_safe < params.s_safe_min, plan.converged, ~inputs.inputs_finite, inputs.reversing
    ),
    qp_converged=plan.converged,
    qp_violation=clean(jnp.maximum(plan.violation_progress, plan.violation_speed)),
    objective=clean(plan.objective),
    solution=jax.tree_util.tree_map(clean, plan.solution),
  )
  return RelaxedOutput(out=out, gate=gate, clearance=env.clearance)
