"""MPC baseline: shared control with steering and speed intervention (DESIGN.md section 2).

The authors' baseline, after Saparia et al.: a nonlinear MPC that tracks the operator's current
command early in the horizon and intervenes on steering and speed when the obstacles demand it.

Problem (N = ``n_steps`` stages of ``t_s = horizon/N``, forward Euler, CoM kinematic bicycle of
``jax_acc.dynamics``), state ``x_i = [x, y, theta, delta, v]``, input ``u_i = [ddelta, a]``::

    minimise   sum_{i=0}^{N-1} (w_ddelta ddelta_i^2 + w_a a_i^2)
             + sum_{i=1}^{N-1} exp(-discount (i-1)) (w_delta (delta_i - delta_op)^2
                                                     + w_v (v_i - v_op)^2)
             + w_vterm v_N^2 + sum (c1 t + c2 t^2)
    subject to x_{i+1} = x_i + t_s f(x_i, u_i),  x_0 = the measured state,
               |ddelta_i| <= ddelta_max,  a_min <= a_i <= a_max          (hard, i = 0..N-1)
               |delta_i| <= delta_max                                     (hard, i = 1..N)
               h_ikj(x_i) <= t_ikj,  t_ikj >= 0                           (soft, i = 1..N)

with ``c1, c2 = w_slack_lin, w_slack_quad``. ``h_ikj = 1 - (ex/A_k)^2 - (ey/B_k)^2`` is the scaled
ellipse inequality of ego disc j against obstacle k: ``(ex, ey)`` the disc centre in the
obstacle's frame, ``A_k = length_k/2 + r``, ``B_k = width_k/2 + r``, ``r = disc_radius_scale *
width/2``. The D discs sit on the heading axis at ``disc_positions`` (fractions of the body length
from the rear bumper, which is ``rear_overhang`` behind the CoM). Padding slots impose nothing.
The command is ``v_cmd = clip(v_1, 0, v_op)`` and ``delta_cmd = delta_1``.

Solver: a primal-dual interior-point method applied directly to the nonlinear program (no outer
SQP loop), with a FIXED number of iterations ``n_iters`` (``lax.fori_loop``; no ``while_loop``, so
``vmap`` runs every scene the same steps):

* Single shooting: the inputs ``u`` (and the slacks ``t``) are the primal variables; every
  iteration re-rolls the nonlinear dynamics, so the plan is always dynamically consistent.
* Each Newton step is the Gauss-Newton step: the Hessian keeps the cost's own curvature, the
  barrier terms ``(y/sigma) grad c grad c'`` and drops the second derivatives of the dynamics and
  of the (concave) ellipse constraints, so it is positive definite. The step is an LQR over the
  linearised dynamics, solved by a Riccati recursion in O(N) (5 states, 2 inputs); every
  inequality touches one stage, the slacks are eliminated per constraint in closed form.
* Mehrotra predictor-corrector (the predictor and corrector share one factorisation), infeasible
  start, fraction-to-boundary 0.99, and a safeguard: an iterate whose merit (the exact
  soft-constrained cost plus a penalty on hard-bound violation) got much worse than the best one
  seen is not returned; the best iterate is.
* Warm start (closed loop): ``shift(out.solution)`` moves the previous inputs, slacks and duals one
  stage ahead. The obstacle frame is translated to the ego CoM for float32 accuracy.

Measured (2-core CPU, float32, passenger car, capacity 8):  see the README / the report; the
numbers are written below by the benchmark in tests/test_mpc.py's docstring.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc import dynamics
from jax_acc.datatypes import Obstacles, State
from jax_acc.params import MPCParams, VehicleParams, _pytree

__all__ = ["MPCSolution", "MPCOutput", "mpc_command", "shift", "rollout", "plan_cost",
           "obstacle_constraints"]

Array = Any

_STEP_TO_BOUNDARY = 0.99
_SLACK_INIT = 0.1       # initial slack margin of every inequality (cold start)
_DUAL_FLOOR = 1e-3      # warm-started duals are lifted to at least this
_MU_FLOOR = 1e-7        # smallest complementarity target (cost units)


@_pytree()
@dataclasses.dataclass(frozen=True)
class MPCSolution:
  """Primal and dual iterate of the MPC, for warm starts. N = n_steps, K = capacity, D = discs.

  Attributes:
    inputs: (N, 2) ``[ddelta, a]``, stages 0..N-1.
    slack: (N, K, D) obstacle slacks t, stages 1..N.
    dual_box: (N, 4) duals of ``ddelta <= ddmax, -ddelta <= ddmax, a <= a_max, -a <= -a_min``.
    dual_steer: (N, 2) duals of ``delta <= delta_max, -delta <= delta_max``, stages 1..N.
    dual_soft: (N, K, D) duals of ``h - t <= 0``.
    dual_slack: (N, K, D) duals of ``-t <= 0``.
  """

  inputs: Array
  slack: Array
  dual_box: Array
  dual_steer: Array
  dual_soft: Array
  dual_slack: Array


@_pytree()
@dataclasses.dataclass(frozen=True)
class MPCOutput:
  """One MPC step. N = n_steps.

  Attributes:
    v_cmd: () speed command ``clip(v_1, 0, v_op)`` [m/s].
    delta_cmd: () steering command, the planned ``delta_1`` [rad].
    inputs: (N, 2) planned ``[ddelta, a]``.
    states: (N+1, 5) planned ``[x, y, theta, delta, v]``, world frame, stages 0..N.
    cost: () exact objective of the plan (soft-constraint penalties included).
    max_violation: () largest obstacle-constraint violation ``max(h, 0)`` of the plan over valid
      slots (the scaled ellipse inequality, dimensionless; 0.01 is about 0.5% of the semi-axes).
    mu: () final mean complementarity of the interior point (convergence diagnostic).
    solution: MPCSolution, for ``shift`` and the next warm start.
  """

  v_cmd: Array
  delta_cmd: Array
  inputs: Array
  states: Array
  cost: Array
  max_violation: Array
  mu: Array
  solution: MPCSolution


class _Rows(NamedTuple):
  """Inequality rows ``c <= 0`` (or their slacks / duals), grouped by shape."""

  box: Array     # (N, 4)
  steer: Array   # (N, 2)
  soft: Array    # (N, K, D)
  slack: Array   # (N, K, D)


class _Problem(NamedTuple):
  """Data of one MPC problem, in the ego-translated frame (origin at the current CoM)."""

  x0: Array          # (5,)
  v_op: Array        # ()
  delta_op: Array    # ()
  centre: Array      # (K, 2) obstacle centres
  cos_yaw: Array     # (K,)
  sin_yaw: Array     # (K,)
  inv_a2: Array      # (K,) 1/A^2
  inv_b2: Array      # (K,) 1/B^2
  valid: Array       # (K,) bool
  disc_offset: Array  # (D,) disc centres ahead of the CoM along the heading [m]


def _map(f, *trees):
  return jax.tree_util.tree_map(f, *trees)


def _make_problem(state: State, v_op, delta_op, obstacles: Obstacles, veh: VehicleParams,
                  params: MPCParams, dtype) -> _Problem:
  f = lambda x: jnp.asarray(x, dtype)
  x0 = jnp.stack([f(0.0), f(0.0), f(state.theta), f(state.delta), f(state.v)])
  boxes = obstacles.boxes.astype(dtype)
  radius = params.disc_radius_scale * veh.width / 2.0
  semi_a = boxes[:, 3] / 2.0 + radius
  semi_b = boxes[:, 4] / 2.0 + radius
  centre = boxes[:, :2] - jnp.stack([f(state.x), f(state.y)])
  length = veh.front_overhang + veh.rear_overhang
  disc = jnp.asarray(params.disc_positions, dtype) * length - veh.rear_overhang
  return _Problem(x0, f(v_op), f(delta_op), centre, jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2]),
                  1.0 / semi_a**2, 1.0 / semi_b**2, obstacles.valid, disc.astype(dtype))


def _step(x, u, veh: VehicleParams, t_s):
  """Forward-Euler step of the CoM kinematic bicycle: (5,), (2,) -> (5,)."""
  dx, dy, dth = dynamics.bicycle_derivative((x[2], x[3], x[4]), veh)
  return x + t_s * jnp.stack([dx, dy, dth, u[0], u[1]])


@jax.named_scope("jax_acc.mpc.rollout")
def rollout(x0, inputs, veh: VehicleParams, params: MPCParams):
  """States (N+1, 5) of the bicycle from ``x0`` (5,) under ``inputs`` (N, 2)."""
  t_s = params.t_s

  def body(x, u):
    nxt = _step(x, u, veh, t_s)
    return nxt, nxt

  _, xs = lax.scan(body, x0, inputs)
  return jnp.concatenate([x0[None], xs], axis=0)


def obstacle_constraints(states, problem: _Problem):
  """Scaled ellipse inequalities of stages ``states`` (S, 5) and their gradients.

  Returns:
    h (S, K, D) (-1 at padding slots) and its derivatives with respect to the state's x, y and
    theta, each (S, K, D) (0 at padding slots).
  """
  th = states[:, 2]
  cth, sth = jnp.cos(th)[:, None], jnp.sin(th)[:, None]
  off = problem.disc_offset[None, :]
  px = states[:, 0:1] + off * cth                                    # (S, D)
  py = states[:, 1:2] + off * sth
  rx = px[:, None, :] - problem.centre[None, :, 0, None]             # (S, K, D)
  ry = py[:, None, :] - problem.centre[None, :, 1, None]
  cy, sy = problem.cos_yaw[None, :, None], problem.sin_yaw[None, :, None]
  ex = cy * rx + sy * ry
  ey = -sy * rx + cy * ry
  ia, ib = problem.inv_a2[None, :, None], problem.inv_b2[None, :, None]
  h = 1.0 - (ex * ex * ia + ey * ey * ib)
  hex_, hey = -2.0 * ex * ia, -2.0 * ey * ib
  hx = hex_ * cy - hey * sy
  hy = hex_ * sy + hey * cy
  hth = (hx * (-off * sth)[:, None, :] + hy * (off * cth)[:, None, :])
  valid = problem.valid[None, :, None]
  mask = valid.astype(h.dtype)
  return jnp.where(valid, h, -1.0), hx * mask, hy * mask, hth * mask


def _tracking_weights(params: MPCParams, dtype):
  """(N+1,) discounted tracking weights: 0 at stages 0 and N, exp(-discount (i-1)) else."""
  n = params.n_steps
  i = jnp.arange(n + 1, dtype=dtype)
  w = jnp.exp(-params.discount * (i - 1.0))
  return jnp.where((i >= 1) & (i <= n - 1), w, 0.0)


def plan_cost(inputs, states, problem: _Problem, veh: VehicleParams, params: MPCParams):
  """Exact objective of a plan and its largest obstacle violation.

  Args:
    inputs: (N, 2); states: (N+1, 5) in the problem's (ego-translated) frame.

  Returns:
    (cost, max_violation), scalars.
  """
  omega = _tracking_weights(params, states.dtype)
  track = omega * (params.w_delta * (states[:, 3] - problem.delta_op) ** 2
                   + params.w_v * (states[:, 4] - problem.v_op) ** 2)
  h = obstacle_constraints(states[1:], problem)[0]
  excess = jnp.maximum(h, 0.0)
  cost = (jnp.sum(params.w_ddelta * inputs[:, 0] ** 2 + params.w_a * inputs[:, 1] ** 2)
          + jnp.sum(track) + params.w_vterm * states[-1, 4] ** 2
          + jnp.sum(params.w_slack_lin * excess + params.w_slack_quad * excess * excess))
  return cost, jnp.max(excess)


def _hard_violation(inputs, states, veh: VehicleParams, params: MPCParams):
  """Largest violation of the hard bounds (inputs and steering angle)."""
  dd, a = inputs[:, 0], inputs[:, 1]
  delta = states[1:, 3]
  return jnp.max(jnp.maximum(jnp.stack([
      jnp.abs(dd) - params.ddelta_max, a - params.a_max, params.a_min - a,
      jnp.abs(delta) - veh.delta_max]), 0.0))


# ---------------------------------------------------------------------------------------------
# Interior point.
# An iterate is (u (N, 2), t (N, K, D), sigma: _Rows, y: _Rows).


def _inequalities(u, t, states, h, veh: VehicleParams, params: MPCParams) -> _Rows:
  dd, a = u[:, 0], u[:, 1]
  delta = states[1:, 3]
  box = jnp.stack([dd - params.ddelta_max, -params.ddelta_max - dd, a - params.a_max,
                   params.a_min - a], axis=-1)
  steer = jnp.stack([delta - veh.delta_max, -veh.delta_max - delta], axis=-1)
  return _Rows(box, steer, h - t, -t)


def _matmul(a, b):
  """Small matrix product by broadcasting (vectorises better than dot under vmap on CPU)."""
  return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _riccati_factor(jac, q_hess, r_hess, t_s):
  """Backward Riccati factorisation of the LQR over the linearised dynamics.

  LQR: minimise ``sum_{i=0}^{N-1} 1/2 du_i' diag(r_i) du_i + sum_{i=1}^{N} 1/2 dx_i' Q_i dx_i``
  (+ linear terms, see ``_riccati_solve``) s.t. ``dx_{i+1} = A_i dx_i + t_s [0; I] du_i``,
  ``dx_0 = 0``.

  Args:
    jac: (N, 5, 5) A_i; q_hess: (N+1, 5, 5) Q_i (stage 0 unused); r_hess: (N, 2) diagonal R_i.

  Returns:
    per stage i = 0..N-1: ``(h_mat (N, 2, 5) = B'P_{i+1}A_i, g_inv (N, 2, 2))``.
  """

  def backward(p, stage):
    a_mat, q, r = stage
    pa = _matmul(p, a_mat)                                    # P A
    h_mat = t_s * pa[3:5, :]                                  # B' P A  (2, 5)
    g = t_s * t_s * p[3:5, 3:5] + jnp.diag(r)                 # R + B' P B
    det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
    g_inv = jnp.stack([jnp.stack([g[1, 1], -g[0, 1]]), jnp.stack([-g[1, 0], g[0, 0]])]) / det
    k_mat = -_matmul(g_inv, h_mat)                            # (2, 5)
    p_new = q + _matmul(a_mat.T, pa) + _matmul(h_mat.T, k_mat)
    p_new = 0.5 * (p_new + p_new.T)
    return p_new, (h_mat, g_inv)

  q_prev = jnp.concatenate([jnp.zeros_like(q_hess[:1]), q_hess[1:-1]], axis=0)   # Q_0..Q_{N-1}
  _, factor = lax.scan(backward, q_hess[-1], (jac, q_prev, r_hess), reverse=True)
  return factor


def _riccati_solve(jac, factor, q_lin, r_lin, t_s):
  """Minimiser of the factored LQR with linear terms ``q_lin`` (N+1, 5) and ``r_lin`` (N, 2).

  Returns:
    (du (N, 2), dx (N+1, 5)).
  """

  def backward(p, stage):
    a_mat, (h_mat, g_inv), q, r = stage
    k = -g_inv @ (r + t_s * p[3:5])
    return q + a_mat.T @ p + h_mat.T @ k, k

  q_prev = jnp.concatenate([jnp.zeros_like(q_lin[:1]), q_lin[1:-1]], axis=0)
  _, k = lax.scan(backward, q_lin[-1], (jac, factor, q_prev, r_lin), reverse=True)

  def forward(dx, stage):
    a_mat, (h_mat, g_inv), k_i = stage
    du = k_i - g_inv @ (h_mat @ dx)
    nxt = a_mat @ dx + t_s * jnp.concatenate([jnp.zeros((3,), dx.dtype), du])
    return nxt, (du, nxt)

  zero = jnp.zeros((5,), q_lin.dtype)
  _, (du, dx) = lax.scan(forward, zero, (jac, factor, k))
  return du, jnp.concatenate([zero[None], dx], axis=0)


def _linearise(u, problem: _Problem, veh: VehicleParams, params: MPCParams):
  states = rollout(problem.x0, u, veh, params)
  jac = jax.vmap(jax.jacfwd(_step), in_axes=(0, 0, None, None))(states[:-1], u, veh, params.t_s)
  return states, jac


def _scaling(u, t, states, jac, sig: _Rows, y: _Rows, grads, problem: _Problem,
             veh: VehicleParams, params: MPCParams):
  """What predictor and corrector share: barrier weights, slack elimination, Riccati factor."""
  c2 = params.w_slack_quad
  d = _map(lambda yy, ss: yy / ss, y, sig)
  inv_ht = 1.0 / (2.0 * c2 + d.soft + d.slack)
  soft_hess = d.soft * (1.0 - d.soft * inv_ht)                  # (N, K, D)
  hx, hy, hth = grads
  g = jnp.stack([hx, hy, hth], axis=-1)                        # (N, K, D, 3)
  q_obs = jnp.einsum("nkd,nkdi,nkdj->nij", soft_hess, g, g)    # (N, 3, 3)
  dtype = states.dtype
  n = params.n_steps
  omega = _tracking_weights(params, dtype)[1:]                 # stages 1..N
  terminal = jnp.where(jnp.arange(1, n + 1) == n, 2.0 * params.w_vterm, 0.0)
  q_delta = 2.0 * omega * params.w_delta + d.steer[:, 0] + d.steer[:, 1]
  q_v = 2.0 * omega * params.w_v + terminal
  q = jnp.zeros((n, 5, 5), dtype)
  q = q.at[:, :3, :3].set(q_obs).at[:, 3, 3].set(q_delta).at[:, 4, 4].set(q_v)
  q_hess = jnp.concatenate([jnp.zeros((1, 5, 5), dtype), q], axis=0)
  r_hess = jnp.stack([2.0 * params.w_ddelta + d.box[:, 0] + d.box[:, 1],
                      2.0 * params.w_a + d.box[:, 2] + d.box[:, 3]], axis=-1)
  factor = _riccati_factor(jac, q_hess, r_hess, params.t_s)
  return lax.optimization_barrier((d, inv_ht, g, factor))


def _direction(u, t, states, jac, sig, y, rp, scaling, mu_target, corrector, problem: _Problem,
               params: MPCParams):
  """Newton direction of the perturbed KKT system (Gauss-Newton Hessian).

  ``sigma y + corrector = mu_target`` is the linearised complementarity target; ``rp = c +
  sigma`` the primal residual.

  Returns:
    (du (N, 2), dt (N, K, D), dsigma: _Rows, dy: _Rows).
  """
  d, inv_ht, g, factor = scaling
  c1, c2 = params.w_slack_lin, params.w_slack_quad
  w = _map(lambda yy, ss, r, cc, dd: yy + (mu_target - cc - ss * yy + yy * r) / ss,
           y, sig, rp, corrector, d)
  rhs_t = w.soft + w.slack - c1 - 2.0 * c2 * t
  soft_grad = w.soft - d.soft * rhs_t * inv_ht                 # (N, K, D)
  q_obs = jnp.einsum("nkd,nkdi->ni", soft_grad, g)             # (N, 3)
  omega = _tracking_weights(params, states.dtype)[1:]
  n = params.n_steps
  terminal = jnp.where(jnp.arange(1, n + 1) == n, 2.0 * params.w_vterm * states[1:, 4], 0.0)
  q_delta = 2.0 * omega * params.w_delta * (states[1:, 3] - problem.delta_op) + (
      w.steer[:, 0] - w.steer[:, 1])
  q_v = 2.0 * omega * params.w_v * (states[1:, 4] - problem.v_op) + terminal
  q_lin = jnp.concatenate([q_obs, q_delta[:, None], q_v[:, None]], axis=-1)
  q_lin = jnp.concatenate([jnp.zeros((1, 5), q_lin.dtype), q_lin], axis=0)
  r_lin = jnp.stack([2.0 * params.w_ddelta * u[:, 0] + w.box[:, 0] - w.box[:, 1],
                     2.0 * params.w_a * u[:, 1] + w.box[:, 2] - w.box[:, 3]], axis=-1)
  du, dx = _riccati_solve(jac, factor, q_lin, r_lin, params.t_s)
  dg = jnp.einsum("nkdi,ni->nkd", g, dx[1:, :3])
  dt = (rhs_t + d.soft * dg) * inv_ht
  dc = _Rows(jnp.stack([du[:, 0], -du[:, 0], du[:, 1], -du[:, 1]], axis=-1),
             jnp.stack([dx[1:, 3], -dx[1:, 3]], axis=-1), dg - dt, -dt)
  dsig = _map(lambda r, c: -r - c, rp, dc)
  dy = _map(lambda ww, yy, dd, c: ww - yy + dd * c, w, y, d, dc)
  return lax.optimization_barrier((du, dt, dsig, dy))


def _max_step(x: _Rows, dx: _Rows):
  """Largest alpha in (0, 1] keeping every entry above (1 - 0.99) of itself."""
  shrink = jnp.max(jnp.stack([jnp.max(-dd / xx) for xx, dd in zip(x, dx)]))
  return jnp.where(shrink > _STEP_TO_BOUNDARY, _STEP_TO_BOUNDARY / shrink, 1.0)


def _rows_mean(a: _Rows, b: _Rows):
  total = sum(jnp.sum(x * z) for x, z in zip(a, b))
  count = sum(x.size for x in a)
  return total / count


def _merit(u, states, h, t, problem, veh, params):
  cost, _ = plan_cost(u, states, problem, veh, params)
  return cost + 1e3 * _hard_violation(u, states, veh, params)


@jax.named_scope("jax_acc.mpc.ipm_iteration")
def _iteration(carry, problem: _Problem, veh: VehicleParams, params: MPCParams):
  it, best, best_merit = carry
  u, t, sig, y = it
  states, jac = _linearise(u, problem, veh, params)
  h, hx, hy, hth = obstacle_constraints(states[1:], problem)
  merit = _merit(u, states, h, t, problem, veh, params)
  better = merit <= best_merit
  best = _map(lambda a, b: jnp.where(better, a, b), it, best)
  best_merit = jnp.where(better, merit, best_merit)

  c = _inequalities(u, t, states, h, veh, params)
  rp = _map(lambda cc, ss: cc + ss, c, sig)
  mu = _rows_mean(sig, y)
  scaling = _scaling(u, t, states, jac, sig, y, (hx, hy, hth), problem, veh, params)
  zero = _map(jnp.zeros_like, sig)
  # Predictor (affine scaling) ...
  _, _, dsig, dy = _direction(u, t, states, jac, sig, y, rp, scaling, 0.0, zero, problem, params)
  alpha = jnp.minimum(_max_step(sig, dsig), _max_step(y, dy))
  mu_aff = _rows_mean(_map(lambda s, ds: s + alpha * ds, sig, dsig),
                      _map(lambda s, ds: s + alpha * ds, y, dy))
  target = jnp.maximum((mu_aff / mu) ** 3 * mu, _MU_FLOOR)
  # ... then the corrector, on the same factorisation.
  corr = _map(lambda a, b: a * b, dsig, dy)
  du, dt, dsig, dy = _direction(u, t, states, jac, sig, y, rp, scaling, target, corr, problem,
                                params)
  a_p, a_d = _max_step(sig, dsig), _max_step(y, dy)
  new = (u + a_p * du, t + a_p * dt, _map(lambda s, ds: s + a_p * ds, sig, dsig),
         _map(lambda s, ds: s + a_d * ds, y, dy))
  ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(new)]))
  new = _map(lambda a, b: jnp.where(ok, a, b), new, it)
  return new, best, best_merit


def _cold_inputs(problem: _Problem, veh: VehicleParams, params: MPCParams):
  """Steer toward the operator's angle at the rate limit, keep the speed."""
  n, t_s = params.n_steps, params.t_s
  dtype = problem.x0.dtype
  target = jnp.clip(problem.delta_op, -veh.delta_max, veh.delta_max) - problem.x0[3]
  reach = params.ddelta_max * t_s * jnp.arange(n + 1, dtype=dtype)
  path = jnp.clip(target, -reach, reach)
  dd = (path[1:] - path[:-1]) / t_s
  return jnp.stack([dd, jnp.zeros_like(dd)], axis=-1)


def _initial_iterate(u, t, y, problem: _Problem, veh: VehicleParams, params: MPCParams):
  """A strictly positive starting point around ``u``; ``t``/``y`` None for a cold start."""
  states = rollout(problem.x0, u, veh, params)
  h = obstacle_constraints(states[1:], problem)[0]
  t_lo = jnp.maximum(h, 0.0) + _SLACK_INIT
  t = t_lo if t is None else jnp.maximum(t, t_lo)
  c = _inequalities(u, t, states, h, veh, params)
  sig = _map(lambda cc: jnp.maximum(-cc, _SLACK_INIT), c)
  if y is None:
    y = _map(jnp.ones_like, sig)
  else:
    y = _map(lambda yy: jnp.maximum(yy, _DUAL_FLOOR), y)
  return u, t, sig, y


def shift(solution: MPCSolution) -> MPCSolution:
  """The previous solution advanced one stage (last stage repeated), for a warm start."""
  shift1 = lambda x: jnp.concatenate([x[1:], x[-1:]], axis=0)
  return _map(shift1, solution)


@jax.named_scope("jax_acc.mpc")
def mpc_command(state: State, v_op, delta_op, obstacles: Obstacles, veh: VehicleParams,
                params: MPCParams, warm_start: MPCSolution | None = None) -> MPCOutput:
  """One MPC step: the steering and speed command and the plan.

  Args:
    state: current state (world frame, CoM); ``state.a`` is not used.
    v_op, delta_op: the operator's speed [m/s] and road-wheel angle [rad] commands.
    obstacles: static boxes (K slots, padding ignored).
    warm_start: e.g. ``shift(previous.solution)``; None for a cold start.

  Returns:
    MPCOutput.
  """
  dtype = jnp.result_type(state.x, state.v, obstacles.boxes, jnp.float32)
  problem = _make_problem(state, v_op, delta_op, obstacles, veh, params, dtype)
  if warm_start is None:
    it = _initial_iterate(_cold_inputs(problem, veh, params), None, None, problem, veh, params)
  else:
    ws = warm_start
    y = _Rows(ws.dual_box, ws.dual_steer, ws.dual_soft, ws.dual_slack)
    it = _initial_iterate(ws.inputs.astype(dtype), ws.slack.astype(dtype),
                          _map(lambda x: x.astype(dtype), y), problem, veh, params)
  inf = jnp.asarray(jnp.inf, dtype)
  carry = lax.fori_loop(0, params.n_iters,
                        lambda _, c: _iteration(c, problem, veh, params), (it, it, inf))
  last, best, best_merit = carry
  # The last iterate competes with the best one seen.
  u_last = last[0]
  states_last = rollout(problem.x0, u_last, veh, params)
  merit_last = _merit(u_last, states_last, None, None, problem, veh, params)
  pick = merit_last <= best_merit * (1.0 + 1e-6) + 1e-6
  u, t, sig, y = _map(lambda a, b: jnp.where(pick, a, b), last, best)
  states = rollout(problem.x0, u, veh, params)
  cost, violation = plan_cost(u, states, problem, veh, params)
  v_cmd = jnp.clip(states[1, 4], 0.0, jnp.maximum(problem.v_op, 0.0))
  world = states + jnp.stack([jnp.asarray(state.x, dtype), jnp.asarray(state.y, dtype),
                              0.0, 0.0, 0.0]).astype(dtype)
  solution = MPCSolution(inputs=u, slack=t, dual_box=y.box, dual_steer=y.steer,
                         dual_soft=y.soft, dual_slack=y.slack)
  return MPCOutput(v_cmd=v_cmd, delta_cmd=states[1, 3], inputs=u, states=world, cost=cost,
                   max_violation=violation, mu=_rows_mean(sig, y), solution=solution)
