"""One step of the steering action-aware ACC filter (DESIGN.md section 1, Algorithm 1 of the paper).

``compute_command`` chains: tree (``jax_acc.tree``) -> collision check (``jax_acc.collision``)
-> safe progress (``jax_acc.safe_progress``) -> critical curvature -> velocity QP
(``jax_acc.velocity_qp``) -> fail-safe rules. It is a pure function of pytrees: ``jax.jit`` it,
``jax.vmap`` it over states, desired speeds and obstacle sets with
``in_axes=(0, 0, 0, None, None)``, and differentiate ``v_cmd`` with respect to ``ACCParams``.

Fail-safe rules: the command is ``v_cmd = 0``, ``a_cmd = 0`` with ``fail_safe = True`` when
``s_safe < s_safe_min``, when the QP did not meet its feasibility and optimality tolerances
within its iteration budget, or when any input (state, desired speed, a valid obstacle) is not finite. Every output is
finite, whatever the input.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jax_acc import collision, safe_progress, tree, velocity_qp
from jax_acc.datatypes import FilterOutput, Obstacles, QPSolution, State
from jax_acc.params import ACCParams, VehicleParams

__all__ = ["compute_command", "safety_envelope"]


def _finite_or_zero(x):
  finite = jnp.isfinite(x)
  return jnp.where(finite, x, 0.0), jnp.all(finite)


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
  boxes_finite = jnp.isfinite(obstacles.boxes)
  ok &= jnp.all(boxes_finite | ~obstacles.valid[:, None])
  boxes = jnp.where(boxes_finite, obstacles.boxes, 0.0)
  return State(**fields), v_des, Obstacles(boxes=boxes, valid=obstacles.valid), ok


@jax.named_scope("jax_acc.safety_envelope")
def safety_envelope(state: State, obstacles: Obstacles, veh: VehicleParams, params: ACCParams):
  """Steps 1-4 of the method: tree, collision check, safe progress, critical curvature.

  Inputs are used as given (``compute_command`` sanitises them first).

  Returns:
    states (M, N+1, 5) vehicle-frame tree, progress (N+1,), collision (M, N+1) bool,
    safe_progress (M,), s_safe (), kappa_crit (N+1,).
  """
  local_boxes = collision.boxes_to_frame(obstacles.boxes, state.x, state.y, state.theta)
  states, progress = tree.build_tree(state.delta, state.v, veh, params)
  hits = collision.collision_matrix(states[..., 0], states[..., 1], states[..., 2], local_boxes,
                                    obstacles.valid, veh, params)
  per_branch = safe_progress.branch_safe_progress(hits, progress)
  s_safe = safe_progress.global_safe_progress(per_branch)
  kappa = tree.critical_curvature(state.delta, veh, params)
  return states, progress, hits, per_branch, s_safe, kappa


@jax.named_scope("jax_acc.compute_command")
def compute_command(state: State, v_des, obstacles: Obstacles, veh: VehicleParams,
                    params: ACCParams, warm_start: QPSolution | None = None) -> FilterOutput:
  """The safe speed command for one scene.

  Args:
    state: vehicle state (scalar fields), world frame.
    v_des: () the operator's desired speed [m/s].
    obstacles: (K,) boxes with validity mask, world frame.
    veh: vehicle geometry.
    params: filter parameters (defaults: DESIGN.md section 2).
    warm_start: optional QPSolution to start the QP from (e.g. ``velocity_qp.shift`` of the
      previous step's ``out.solution``); ``None`` starts cold.

  Returns:
    FilterOutput (shapes in its docstring).
  """
  state, v_des, obstacles, inputs_finite = _sanitise(state, v_des, obstacles)
  states, _, hits, per_branch, s_safe, kappa = safety_envelope(state, obstacles, veh, params)

  problem = velocity_qp.make_problem(state.v, state.a, v_des, s_safe, kappa, params)
  solution = velocity_qp.solve(problem, params, warm_start)
  s, v, a = velocity_qp.rollout(solution.jerk, state.v, state.a, params)
  cost, viol_progress, viol_speed = velocity_qp.objective(s, v, a, solution.jerk, problem, params)
  plan_finite = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(a))
  gap = velocity_qp.N_ROWS * params.n_steps * solution.mu
  converged = ((viol_progress <= params.qp_tol_progress) & (viol_speed <= params.qp_tol_speed)
               & (gap <= params.qp_tol_gap * (1.0 + jnp.abs(cost))) & plan_finite)
  fail_safe = (s_safe < params.s_safe_min) | ~converged | ~inputs_finite

  clean = lambda x: jnp.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
  zero = jnp.zeros_like(v[1])
  world = tree.to_world(states, state.x, state.y, state.theta)
  return FilterOutput(
      v_cmd=jnp.where(fail_safe, zero, clean(v[1])),
      a_cmd=jnp.where(fail_safe, zero, clean(a[1])),
      s_safe=s_safe,
      safe_progress=per_branch,
      kappa_crit=kappa,
      velocity=clean(v),
      progress=clean(s),
      acceleration=clean(a),
      jerk=clean(solution.jerk),
      tree=world,
      collision=hits,
      fail_safe=fail_safe,
      qp_converged=converged,
      qp_violation=clean(jnp.maximum(viol_progress, viol_speed)),
      objective=clean(cost),
      solution=jax.tree_util.tree_map(clean, solution),
  )
