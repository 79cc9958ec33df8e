"""MPC baseline: shared control with steering and speed intervention.

The authors' baseline (after Saparia et al.): a nonlinear MPC that tracks the operator's current
command early in the horizon and intervenes on steering and speed when obstacles demand it.

Problem. N = ``n_steps`` stages of ``t_s = horizon/N``, forward Euler on the CoM kinematic
bicycle of ``jax_acc.core.dynamics``; state ``x_i = [x, y, theta, delta, v]``, input ``u_i = [ddelta,
a]``::

    minimise   sum_{i=0}^{N-1} (w_ddelta ddelta_i^2 + w_a a_i^2)
             + sum_{i=1}^{N-1} exp(-discount (i-1)) (w_delta (delta_i - delta_op)^2
                                                     + w_v (v_i - v_op)^2)
             + w_vterm v_N^2 + sum_{i,k,j} (c1 t_ikj + c2 t_ikj^2)
    subject to x_{i+1} = x_i + t_s f(x_i, u_i),  x_0 = the measured state,
               |ddelta_i| <= ddelta_max,  a_min <= a_i <= a_max          (hard, i = 0..N-1)
               |delta_i| <= delta_max                                     (hard, i = 1..N)
               h_ikj(x_i) <= t_ikj,  t_ikj >= 0                           (soft, i = 1..N)

with ``c1, c2 = w_slack_lin, w_slack_quad``. ``h_ikj = 1 - (ex/A_k)^2 - (ey/B_k)^2`` is the
scaled ellipse inequality of ego disc j against obstacle k: ``(ex, ey)`` is the disc centre in
the obstacle's frame, ``A_k = length_k/2 + r``, ``B_k = width_k/2 + r``, ``r = disc_radius_scale *
width/2``. The D discs sit on the heading axis at ``disc_positions`` (fractions of the body
length from the rear bumper, which is ``rear_overhang`` behind the CoM). The tracking terms run
over stages 1..N-1 (the terminal stage carries ``w_vterm v_N^2`` only); the input terms over
every stage. Padding slots of ``Obstacles`` impose nothing (their rows are constant and
inactive). The command is ``v_cmd = clip(v_1, 0, v_op)`` and ``delta_cmd = delta_1``.

Solver: a primal-dual interior-point method applied directly to the nonlinear program, with a
FIXED number of iterations ``MPCParams.n_iters`` (``lax.fori_loop``; no ``while_loop``, so
``vmap`` runs every scene the same steps and ``jit`` compiles one program):

* Single shooting: the inputs ``u`` and the slacks ``t`` are the primal variables; every
  iteration rolls the nonlinear dynamics out again (in closed form: ``delta``, ``v``, ``theta``,
  ``x``/``y`` are cumulative sums in turn), so every plan is dynamically consistent.
* Newton steps use the Gauss-Newton Hessian: the cost's own curvature plus the barrier terms
  ``(y/sigma) grad c grad c'``, without the second derivatives of the dynamics and of the
  (concave) ellipse constraints, so it is positive definite. The step is an LQR over the
  linearised dynamics (5 states, 2 inputs), solved by a Riccati recursion in O(N); the slacks
  are eliminated per constraint in closed form. Mehrotra predictor-corrector: one
  factorisation, two solves. Infeasible start, fraction-to-boundary 0.99; after each step the
  slacks of the (nonlinear) obstacle rows are reset up to the new plan's actual margins.
* Safeguard: each iterate's merit (the exact soft-constrained cost plus 1e4 times the largest
  hard-bound violation) is tracked; the last iterate is returned unless it is worse than the
  best one seen (at 20 or 30 iterations it never was on 260 random scenes; at 10 cold
  iterations the best one replaced an unconverged last one in 24). The inputs are clipped to
  their box.
* Warm start (closed loop): ``shift(out.solution)`` moves the previous inputs, slacks and duals
  one stage ahead; the inequality slacks are re-initialised. The obstacles are translated to
  the ego CoM, so float32 keeps its resolution far from the world origin.

It finds a local solution, like the authors' acados SQP: from a cold start (steer toward the
operator's angle, brake to a stop over the horizon) it keeps the side of an obstacle that the
first Newton steps choose, and a mirror-symmetric scene (obstacle dead ahead, operator straight)
stays symmetric, so it brakes there. In closed loop the warm start keeps the previous decision.

Checked (float32, passenger car):

* accuracy against an independent float64 SLSQP solution of the same NLP (tests/sim/test_mpc.py,
  tests/helpers/reference_mpc.py), 100 random scenes of the test's generator (68 with active obstacle
  constraints): the same local optimum in 90; there the relative cost difference is 9.6e-8
  median, 8.0e-6 max, and the first commands differ by at most 5.4e-5 rad and 5.9e-4 m/s. Of
  the other 10, ours is the better local optimum in 8, the worse in 2. SLSQP started from our
  plan improves 97 of the 100 by less than 1e-3; the other 3 are slack-heavy (an unavoidable
  collision, where the concave constraints at large multipliers slow the Gauss-Newton steps),
  by 0.2-0.8%. On 400 scenes, 30 iterations match a 200-iteration solve to 1e-3 in cost in all
  but 4, in the steering command (1e-3 rad) in all and in the speed command (1e-2 m/s) in all
  but 1; 40 iterations leave 2 in cost, 0 in the commands.
* closed loop on the paper's five-obstacle scenario (20 Hz, warm starts): 5 m/s past obstacles
  1-3, a steering intervention of up to 0.18 rad at obstacle 4, a stop at CoM x = 99.55 m before
  obstacle 5, as the paper reports; 10 warm iterations gave the same trajectory as 30 cold ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc.core import dynamics
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import VehicleParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import DTypeLike, Float, Scalar, ScalarLike
from jax_acc.sim.params import MPCParams

__all__ = [
  "MPCSolution",
  "MPCOutput",
  "mpc_command",
  "shift",
  "rollout",
  "plan_cost",
  "obstacle_constraints",
  "make_problem",
]

Array = Any

_STEP_TO_BOUNDARY = 0.99
_SLACK_INIT = 0.1  # smallest initial inequality slack sigma (and obstacle slack margin)
_DUAL_FLOOR = 1e-3  # warm-started duals are lifted to at least this
_MU_FLOOR = 1e-7  # smallest complementarity target (cost units)
_HARD_PENALTY = 1e4  # merit weight of the largest hard-bound violation (safeguard only)
_MERIT_TOL = 1e-3  # the last iterate is kept unless its merit exceeds the best by this


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class MPCSolution:
  """Primal and dual iterate of the MPC, for warm starts. N = n_steps, K = obstacle capacity,
  D = number of ego discs. Row groups are stored stage-last (the layout the solver uses).

  Attributes:
    inputs: (N, 2) ``[ddelta, a]``, stages 0..N-1.
    slack: (K, D, N) obstacle slacks t, stages 1..N.
    dual_box: (4, N) duals of ``ddelta <= ddmax, -ddelta <= ddmax, a <= a_max, -a <= -a_min``.
    dual_steer: (2, N) duals of ``delta <= delta_max, -delta <= delta_max``, stages 1..N.
    dual_soft: (K, D, N) duals of ``h - t <= 0``.
    dual_slack: (K, D, N) duals of ``-t <= 0``.
  """

  inputs: Array
  slack: Array
  dual_box: Array
  dual_steer: Array
  dual_soft: Array
  dual_slack: Array


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class MPCOutput:
  """One MPC step. N = n_steps.

  Attributes:
    v_cmd: () speed command ``clip(v_1, 0, v_op)`` [m/s].
    delta_cmd: () steering command, the planned ``delta_1`` [rad].
    inputs: (N, 2) planned ``[ddelta, a]``, stages 0..N-1.
    states: (N+1, 5) planned ``[x, y, theta, delta, v]``, world frame, stages 0..N.
    cost: () exact objective of the plan (soft-constraint penalties included).
    max_violation: () largest obstacle-constraint violation ``max(h, 0)`` of the plan over valid
      slots (the scaled ellipse inequality, dimensionless; 0.01 puts a disc centre about 0.5%
      of the semi-axes inside the inflated ellipse).
    mu: () final mean complementarity of the interior point (a convergence diagnostic; 1e-7 is
      the floor).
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


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class _Rows:
  """The inequality rows ``c <= 0`` (or their slacks / duals / steps) by group, stage-last."""

  box: Array  # (4, N)
  steer: Array  # (2, N)
  soft: Array  # (K, D, N)
  slack: Array  # (K, D, N)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Problem:
  """Data of one MPC problem, in the ego-translated frame (origin at the current CoM)."""

  x0: Array  # (5,) initial state [0, 0, theta, delta, v]
  v_op: Array  # ()
  delta_op: Array  # ()
  centre: Array  # (K, 2) obstacle centres
  cos_yaw: Array  # (K,)
  sin_yaw: Array  # (K,)
  inv_a2: Array  # (K,) 1/A^2
  inv_b2: Array  # (K,) 1/B^2
  valid: Array  # (K,) bool
  disc_offset: Array  # (D,) disc centres ahead of the CoM along the heading [m]


def _map(f, *trees):
  return jax.tree_util.tree_map(f, *trees)


def make_problem(
  state: State,
  v_op: ScalarLike,
  delta_op: ScalarLike,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: MPCParams,
  dtype: DTypeLike | None = None,
) -> Problem:
  """The problem data of one MPC step, translated to the current CoM."""
  if dtype is None:
    dtype = jnp.result_type(state.x, state.v, obstacles.boxes, jnp.float32)
  f = lambda x: jnp.asarray(x, dtype)
  x0 = jnp.stack([f(0.0), f(0.0), f(state.theta), f(state.delta), f(state.v)])
  boxes = obstacles.boxes.astype(dtype)
  radius = params.disc_radius_scale * veh.width / 2.0
  semi_a = boxes[:, 3] / 2.0 + radius
  semi_b = boxes[:, 4] / 2.0 + radius
  centre = boxes[:, :2] - jnp.stack([f(state.x), f(state.y)])
  length = veh.front_overhang + veh.rear_overhang
  disc = jnp.asarray(params.disc_positions, dtype) * length - veh.rear_overhang
  return Problem(
    x0,
    f(v_op),
    f(delta_op),
    centre,
    jnp.cos(boxes[:, 2]),
    jnp.sin(boxes[:, 2]),
    1.0 / semi_a**2,
    1.0 / semi_b**2,
    jnp.asarray(obstacles.valid, bool),
    disc.astype(dtype),
  )


# ---------------------------------------------------------------------------------------------
# Model, constraints, cost.


def _cumsum0(x, x0, t_s):
  """``x0 + t_s * [0, cumsum(x)]``: (N,) increments -> (N+1,) values."""
  return x0 + t_s * jnp.concatenate([jnp.zeros((1,), x.dtype), jnp.cumsum(x)])


@jax.named_scope("jax_acc.sim.mpc.rollout")
def rollout(
  x0: Float[Array, " 5"], inputs: Float[Array, "steps 2"], veh: VehicleParams, params: MPCParams
) -> Float[Array, "stages 5"]:
  """States (N+1, 5) of the forward-Euler bicycle from ``x0`` (5,) under ``inputs`` (N, 2).

  Euler moves each state by its stage-i derivative; ``delta`` and ``v`` do not depend on the
  pose and ``theta`` not on ``x, y``, so the recursion is cumulative sums in turn (no time loop).
  """
  t_s = params.t_s
  delta = _cumsum0(inputs[:, 0], x0[3], t_s)
  v = _cumsum0(inputs[:, 1], x0[4], t_s)
  beta = dynamics.slip_angle(delta[:-1], veh)
  theta = _cumsum0(v[:-1] * jnp.sin(beta) / veh.lr, x0[2], t_s)
  x = _cumsum0(v[:-1] * jnp.cos(theta[:-1] + beta), x0[0], t_s)
  y = _cumsum0(v[:-1] * jnp.sin(theta[:-1] + beta), x0[1], t_s)
  return jnp.stack([x, y, theta, delta, v], axis=-1)


def _jacobian(states, veh: VehicleParams, params: MPCParams):
  """(N, 5, 5) ``A_i = d x_{i+1} / d x_i`` at stages 0..N-1 of ``states`` (N+1, 5)."""
  t_s = params.t_s
  th, de, v = states[:-1, 2], states[:-1, 3], states[:-1, 4]
  ratio = veh.lr / (veh.lf + veh.lr)
  tan_d = jnp.tan(de)
  beta = jnp.arctan(ratio * tan_d)
  dbeta = ratio * (1.0 + tan_d * tan_d) / (1.0 + (ratio * tan_d) ** 2)
  c, s = jnp.cos(th + beta), jnp.sin(th + beta)
  zero, one = jnp.zeros_like(v), jnp.ones_like(v)
  rows = [
    [one, zero, -t_s * v * s, -t_s * v * s * dbeta, t_s * c],
    [zero, one, t_s * v * c, t_s * v * c * dbeta, t_s * s],
    [zero, zero, one, t_s * v * jnp.cos(beta) * dbeta / veh.lr, t_s * jnp.sin(beta) / veh.lr],
    [zero, zero, zero, one, zero],
    [zero, zero, zero, zero, one],
  ]
  return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def obstacle_constraints(
  states: Float[Array, "samples 5"], problem: Problem
) -> tuple[
  Float[Array, "boxes discs samples"],
  Float[Array, "boxes discs samples"],
  Float[Array, "boxes discs samples"],
  Float[Array, "boxes discs samples"],
]:
  """Scaled ellipse inequalities ``h <= 0`` of the states ``states`` (S, 5), and gradients.

  Returns:
    h (K, D, S) (-1 at padding slots) and its derivatives with respect to the state's x, y and
    theta, each (K, D, S) (0 at padding slots). Stage-last, the solver's layout.
  """
  th = states[:, 2]
  cth, sth = jnp.cos(th)[None, :], jnp.sin(th)[None, :]
  off = problem.disc_offset[:, None]
  px = states[None, :, 0] + off * cth  # (D, S)
  py = states[None, :, 1] + off * sth
  rx = px[None] - problem.centre[:, 0, None, None]  # (K, D, S)
  ry = py[None] - problem.centre[:, 1, None, None]
  cy, sy = problem.cos_yaw[:, None, None], problem.sin_yaw[:, None, None]
  ex = cy * rx + sy * ry
  ey = -sy * rx + cy * ry
  ia, ib = problem.inv_a2[:, None, None], problem.inv_b2[:, None, None]
  h = 1.0 - (ex * ex * ia + ey * ey * ib)
  hex_, hey = -2.0 * ex * ia, -2.0 * ey * ib
  hx = hex_ * cy - hey * sy
  hy = hex_ * sy + hey * cy
  hth = hx * (-off * sth)[None] + hy * (off * cth)[None]
  valid = problem.valid[:, None, None]
  mask = valid.astype(h.dtype)
  return jnp.where(valid, h, -1.0), hx * mask, hy * mask, hth * mask


def _tracking_weights(params: MPCParams, dtype):
  """(N+1,) discounted tracking weights: 0 at stages 0 and N, exp(-discount (i-1)) else."""
  n = params.n_steps
  i = jnp.arange(n + 1, dtype=dtype)
  w = jnp.exp(-params.discount * (i - 1.0))
  return jnp.where((i >= 1) & (i <= n - 1), w, 0.0)


def _objective(inputs, states, h, problem: Problem, params: MPCParams):
  """Exact objective and largest obstacle violation, given ``h`` (K, D, N) of stages 1..N."""
  omega = _tracking_weights(params, states.dtype)
  track = omega * (
    params.w_delta * (states[:, 3] - problem.delta_op) ** 2
    + params.w_v * (states[:, 4] - problem.v_op) ** 2
  )
  excess = jnp.maximum(h, 0.0)
  cost = (
    jnp.sum(params.w_ddelta * inputs[:, 0] ** 2 + params.w_a * inputs[:, 1] ** 2)
    + jnp.sum(track)
    + params.w_vterm * states[-1, 4] ** 2
    + jnp.sum(params.w_slack_lin * excess + params.w_slack_quad * excess * excess)
  )
  return cost, jnp.max(excess, initial=0.0)


def plan_cost(
  inputs: Float[Array, "steps 2"],
  states: Float[Array, "stages 5"],
  problem: Problem,
  params: MPCParams,
) -> tuple[Scalar, Scalar]:
  """Exact objective of a plan and its largest obstacle violation.

  Args:
    inputs: (N, 2); states: (N+1, 5) in the problem's (ego-translated) frame.

  Returns:
    (cost, max_violation), scalars.
  """
  return _objective(inputs, states, obstacle_constraints(states[1:], problem)[0], problem, params)


def _hard_violation(inputs, states, veh: VehicleParams, params: MPCParams):
  """Largest violation of the hard bounds (inputs and steering angle)."""
  dd, a = inputs[:, 0], inputs[:, 1]
  return jnp.max(
    jnp.maximum(
      jnp.stack(
        [
          jnp.abs(dd) - params.ddelta_max,
          a - params.a_max,
          params.a_min - a,
          jnp.abs(states[1:, 3]) - veh.delta_max,
        ]
      ),
      0.0,
    )
  )


# ---------------------------------------------------------------------------------------------
# Riccati recursion of the Newton steps. Small products are written as sums of broadcast
# products: XLA's CPU backend fuses them into a few loops, where a dot on 5x5 blocks is a kernel
# launch each.


def _matmul(a, b):
  """(m, k) @ (k, n)."""
  return sum(a[:, k, None] * b[None, k, :] for k in range(a.shape[-1]))


def _matvec(a, x):
  """(m, k) @ (k,)."""
  return sum(a[:, k] * x[k] for k in range(a.shape[-1]))


def _rmatvec(a, x):
  """(k, m)' @ (k,)."""
  return sum(a[k, :] * x[k] for k in range(a.shape[-2]))


def _inv2(g):
  det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]
  return jnp.stack([jnp.stack([g[1, 1], -g[0, 1]]), jnp.stack([-g[1, 0], g[0, 0]])]) / det


def _riccati_factor(jac, q_hess, r_hess, q_lin, r_lin, t_s):
  """Backward Riccati factorisation of the LQR, fused with the backward pass of a first solve.

  LQR: minimise ``sum_{i=0}^{N-1} (1/2 du_i' diag(r_i) du_i + rl_i' du_i) + sum_{i=1}^{N}
  (1/2 dx_i' Q_i dx_i + q_i' dx_i)`` s.t. ``dx_{i+1} = A_i dx_i + t_s [0; I_2] du_i``, ``dx_0 =
  0``.

  Args:
    jac: (N, 5, 5) A_i; q_hess: (N+1, 5, 5) Q_i (stage 0 unused); r_hess: (N, 2) diagonal R_i;
    q_lin: (N+1, 5) q_i (stage 0 unused); r_lin: (N, 2).

  Returns:
    factor (N, 2, 13): per stage ``[B'P_{i+1}A_i (2, 5) | (R_i + B'P_{i+1}B)^-1 (2, 2) |
    feedback gain K_i (2, 5) | feedforward k_i of this solve (2, 1)]``, packed so that each scan
    step writes one array.
  """

  def backward(carry, stage):
    p_mat, p_vec = carry[:, :5], carry[:, 5]
    a_mat, q, r, ql, rl = stage
    pa = _matmul(p_mat, a_mat)  # P A
    h_mat = t_s * pa[3:5, :]  # B' P A  (2, 5)
    g_inv = _inv2(t_s * t_s * p_mat[3:5, 3:5] + jnp.diag(r))  # (R + B' P B)^-1
    k_mat = -_matmul(g_inv, h_mat)  # (2, 5)
    k = -_matvec(g_inv, rl + t_s * p_vec[3:5])
    p_new = q + _matmul(a_mat.T, pa) + _matmul(h_mat.T, k_mat)
    p_new = 0.5 * (p_new + p_new.T)
    p_vec_new = ql + _rmatvec(a_mat, p_vec) + _rmatvec(h_mat, k)
    return (
      jnp.concatenate([p_new, p_vec_new[:, None]], axis=1),
      jnp.concatenate([h_mat, g_inv, k_mat, k[:, None]], axis=1),
    )

  prev = lambda x: jnp.concatenate([jnp.zeros_like(x[:1]), x[1:-1]], axis=0)  # stages 0..N-1
  carry = jnp.concatenate([q_hess[-1], q_lin[-1][:, None]], axis=1)
  _, factor = lax.scan(
    backward, carry, (jac, prev(q_hess), r_hess, prev(q_lin), r_lin), reverse=True
  )
  return factor


def _riccati_backward(jac, factor, q_lin, r_lin, t_s):
  """Backward pass of a further solve: ``factor`` with its feedforward column replaced."""

  def backward(p_vec, stage):
    a_mat, f, ql, rl = stage
    h_mat, g_inv = f[:, :5], f[:, 5:7]
    k = -_matvec(g_inv, rl + t_s * p_vec[3:5])
    return ql + _rmatvec(a_mat, p_vec) + _rmatvec(h_mat, k), k

  q_prev = jnp.concatenate([jnp.zeros_like(q_lin[:1]), q_lin[1:-1]], axis=0)
  _, k = lax.scan(backward, q_lin[-1], (jac, factor, q_prev, r_lin), reverse=True)
  return jnp.concatenate([factor[..., :12], k[..., None]], axis=-1)


def _riccati_forward(jac, factor, t_s):
  """Forward pass: (du (N, 2), dx (N+1, 5)) of the solve whose feedforward ``factor`` holds."""

  def forward(dx, stage):
    a_mat, f = stage
    du = f[:, 12] + _matvec(f[:, 7:12], dx)
    nxt = _matvec(a_mat, dx) + t_s * jnp.concatenate([jnp.zeros((3,), dx.dtype), du])
    return nxt, jnp.concatenate([du, nxt])

  zero = jnp.zeros((5,), factor.dtype)
  _, out = lax.scan(forward, zero, (jac, factor))
  return out[:, :2], jnp.concatenate([zero[None], out[:, 2:]], axis=0)


# ---------------------------------------------------------------------------------------------
# Interior point. An iterate is (u (N, 2), t (K, D, N), sigma (R,), y (R,)): inputs, obstacle
# slacks, the slacks sigma > 0 of the R = 6 N + 2 K D N inequalities c + sigma = 0, and their
# duals y > 0. The rows are kept flat in the order of ``_Rows``: the elementwise work on them is
# then one kernel, where XLA's CPU runtime pays a launch per kernel.


def _split(v, k, d, n) -> _Rows:
  """Views of the flat rows (R,) by group."""
  m = k * d * n
  return _Rows(
    v[: 4 * n].reshape(4, n),
    v[4 * n : 6 * n].reshape(2, n),
    v[6 * n : 6 * n + m].reshape(k, d, n),
    v[6 * n + m :].reshape(k, d, n),
  )


def _flat(rows: _Rows):
  return jnp.concatenate([jnp.ravel(x) for x in (rows.box, rows.steer, rows.soft, rows.slack)])


def _inequalities(u, t, states, h, veh: VehicleParams, params: MPCParams):
  """Flat (R,) inequality values ``c <= 0``."""
  dd, a = u[:, 0], u[:, 1]
  delta = states[1:, 3]
  box = jnp.stack(
    [dd - params.ddelta_max, -params.ddelta_max - dd, a - params.a_max, params.a_min - a]
  )
  steer = jnp.stack([delta - veh.delta_max, -veh.delta_max - delta])
  return _flat(_Rows(box, steer, h - t, -t))


def _geometry(u, problem: Problem, veh: VehicleParams, params: MPCParams):
  """Rollout, linearisation and obstacle constraints of the inputs ``u``.

  Returns:
    states (N+1, 5), jac (N, 5, 5), h (K, D, N) and g (3, K, D, N) = dh/d(x, y, theta).
  """
  states = rollout(problem.x0, u, veh, params)
  h, hx, hy, hth = obstacle_constraints(states[1:], problem)
  return states, _jacobian(states, veh, params), h, jnp.stack([hx, hy, hth])


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # upper triangle of a 3x3
_SYM = ((0, 1, 2), (1, 3, 4), (2, 4, 5))  # its entries, by _PAIRS index


def _hessians(d: _Rows, g, params: MPCParams, dtype):
  """Gauss-Newton Hessian of the barrier subproblem, the slacks t eliminated.

  Args:
    d: barrier weights y / sigma by group; g: (3, K, D, N) constraint gradients.

  Returns:
    (q_hess (N+1, 5, 5), r_hess (N, 2), inv_ht (K, D, N) the inverse slack Hessians).
  """
  inv_ht = 1.0 / (2.0 * params.w_slack_quad + d.soft + d.slack)
  soft_hess = d.soft * (1.0 - d.soft * inv_ht)  # (K, D, N)
  # One reduction per entry: a stacked (6, K, D, N) product is materialised first (slow under
  # vmap), where each of these fuses its products into the reduction.
  q6 = [jnp.sum(g[i] * g[j] * soft_hess, axis=(0, 1)) for i, j in _PAIRS]  # 6 x (N,)
  n = params.n_steps
  omega = _tracking_weights(params, dtype)[1:]  # stages 1..N
  terminal = jnp.where(jnp.arange(1, n + 1) == n, 2.0 * params.w_vterm, 0.0)
  q_delta = 2.0 * omega * params.w_delta + d.steer[0] + d.steer[1]
  q_v = 2.0 * omega * params.w_v + terminal
  zero = jnp.zeros_like(q_v)
  entries = [[q6[_SYM[i][j]] for j in range(3)] + [zero, zero] for i in range(3)]
  entries += [[zero] * 3 + [q_delta, zero], [zero] * 4 + [q_v]]
  q = jnp.stack([jnp.stack(row, axis=-1) for row in entries], axis=-2)  # (N, 5, 5)
  q_hess = jnp.concatenate([jnp.zeros((1, 5, 5), dtype), q], axis=0)
  r_hess = jnp.stack(
    [2.0 * params.w_ddelta + d.box[0] + d.box[1], 2.0 * params.w_a + d.box[2] + d.box[3]], axis=-1
  )
  return q_hess, r_hess, inv_ht


def _linear_terms(w: _Rows, d: _Rows, inv_ht, g, u, t, states, problem: Problem, params: MPCParams):
  """Linear terms of the Newton LQR for ``w = y + e`` (see ``_iteration``).

  Returns:
    (q_lin (N+1, 5), r_lin (N, 2), rhs_t (K, D, N)).
  """
  c1, c2 = params.w_slack_lin, params.w_slack_quad
  rhs_t = w.soft + w.slack - c1 - 2.0 * c2 * t
  soft_grad = w.soft - d.soft * rhs_t * inv_ht  # (K, D, N)
  q_obs = [jnp.sum(soft_grad * g[i], axis=(0, 1)) for i in range(3)]  # 3 x (N,)
  omega = _tracking_weights(params, states.dtype)[1:]
  n = params.n_steps
  terminal = jnp.where(jnp.arange(1, n + 1) == n, 2.0 * params.w_vterm * states[1:, 4], 0.0)
  q_delta = 2.0 * omega * params.w_delta * (states[1:, 3] - problem.delta_op) + (
    w.steer[0] - w.steer[1]
  )
  q_v = 2.0 * omega * params.w_v * (states[1:, 4] - problem.v_op) + terminal
  q_lin = jnp.stack(q_obs + [q_delta, q_v], axis=-1)  # (N, 5)
  q_lin = jnp.concatenate([jnp.zeros((1, 5), q_lin.dtype), q_lin], axis=0)
  r_lin = jnp.stack(
    [
      2.0 * params.w_ddelta * u[:, 0] + w.box[0] - w.box[1],
      2.0 * params.w_a * u[:, 1] + w.box[2] - w.box[3],
    ],
    axis=-1,
  )
  return q_lin, r_lin, rhs_t


def _max_step(x, dx):
  """Largest alpha in (0, 1] keeping every entry of ``x + alpha dx`` above (1 - 0.99) x."""
  shrink = jnp.max(-dx / x)
  return jnp.where(shrink > _STEP_TO_BOUNDARY, _STEP_TO_BOUNDARY / shrink, 1.0)


def _merit(u, states, h, problem: Problem, veh: VehicleParams, params: MPCParams):
  """Exact soft-constrained objective plus a large penalty on hard-bound violations."""
  cost, _ = _objective(u, states, h, problem, params)
  return cost + _HARD_PENALTY * _hard_violation(u, states, veh, params)


@jax.named_scope("jax_acc.sim.mpc.ipm_iteration")
def _iteration(carry, problem: Problem, veh: VehicleParams, params: MPCParams):
  """One Mehrotra predictor-corrector step; tracks the best iterate seen (merit).

  The geometry of the iterate (rollout, Jacobians, obstacle constraints) travels in the loop
  carry: computed once at the end of the previous iteration it is materialised, where XLA's CPU
  fusion would otherwise recompute the trigonometry inside each consumer.
  """
  it, geo, best, best_merit = carry
  u, t, sig, y = it
  split = lambda v: _split(v, *t.shape)
  t_s = params.t_s
  states, jac, h, g = geo
  merit = _merit(u, states, h, problem, veh, params)
  better = merit <= best_merit
  best = _map(lambda a, b: jnp.where(better, a, b), it, best)
  best_merit = jnp.where(better, merit, best_merit)

  rp = _inequalities(u, t, states, h, veh, params) + sig  # primal residual c + sigma
  mu = jnp.mean(sig * y)
  d = y / sig
  dr = split(d)
  q_hess, r_hess, inv_ht = _hessians(dr, g, params, states.dtype)

  def direction(mu_target, corrector, factor=None):
    # Newton step of the perturbed KKT system with sigma y + corrector = mu_target. With
    # w = y + (mu_target - corrector - sigma y + y rp) / sigma, the step minimises the LQR
    # 1/2 dz' (H + J' D J) dz + (grad f + J' w)' dz; then dy = w - y + D J dz.
    w = y + (mu_target - corrector - sig * y + y * rp) / sig
    q_lin, r_lin, rhs_t = _linear_terms(split(w), dr, inv_ht, g, u, t, states, problem, params)
    if factor is None:
      factor = _riccati_factor(jac, q_hess, r_hess, q_lin, r_lin, t_s)
    else:
      factor = _riccati_backward(jac, factor, q_lin, r_lin, t_s)
    du, dx = _riccati_forward(jac, factor, t_s)
    dg = g[0] * dx[1:, 0] + g[1] * dx[1:, 1] + g[2] * dx[1:, 2]  # (K, D, N)
    dt = (rhs_t + dr.soft * dg) * inv_ht
    dc = _flat(
      _Rows(
        jnp.stack([du[:, 0], -du[:, 0], du[:, 1], -du[:, 1]]),
        jnp.stack([dx[1:, 3], -dx[1:, 3]]),
        dg - dt,
        -dt,
      )
    )
    return (du, dt, -rp - dc, w - y + d * dc), factor

  # Predictor (affine scaling) ...
  (_, _, dsig, dy), factor = direction(0.0, 0.0)
  alpha = jnp.minimum(_max_step(sig, dsig), _max_step(y, dy))
  mu_aff = jnp.mean((sig + alpha * dsig) * (y + alpha * dy))
  target = jnp.maximum((mu_aff / mu) ** 3 * mu, _MU_FLOOR)
  # ... then the corrector, on the same factorisation.
  (du, dt, dsig, dy), _ = direction(target, dsig * dy, factor)
  a_p, a_d = _max_step(sig, dsig), _max_step(y, dy)
  new = (u + a_p * du, t + a_p * dt, sig + a_p * dsig, y + a_d * dy)
  ok = jnp.isfinite(sum(jnp.sum(x) for x in new))
  new = _map(lambda a, b: jnp.where(ok, a, b), new, it)
  # Slack reset: the obstacle rows are the only nonlinear ones; where the new plan satisfies one
  # by more than its linearisation predicted, its slack takes the actual margin (sigma = t - h).
  # This halved the scenes that 30 iterations leave unconverged (4 against 8 of 400).
  geo_new = _geometry(new[0], problem, veh, params)
  u_n, t_n, sig_n, y_n = new
  rows = _split(sig_n, *t_n.shape)
  sig_n = _flat(dataclasses.replace(rows, soft=jnp.maximum(rows.soft, t_n - geo_new[2])))
  return (u_n, t_n, sig_n, y_n), geo_new, best, best_merit


def _cold_inputs(problem: Problem, veh: VehicleParams, params: MPCParams):
  """Cold start: steer toward the operator's angle at the rate limit and brake to a stop over
  the horizon (``a = -v0/T_H``, clipped), as every optimum stops near the horizon's end (the
  terminal weight). Against keeping the speed, it ended worse than the best of three cold
  starts in 3 of 264 random scenes instead of 7."""
  n, t_s = params.n_steps, params.t_s
  target = jnp.clip(problem.delta_op, -veh.delta_max, veh.delta_max) - problem.x0[3]
  reach = params.ddelta_max * t_s * jnp.arange(n + 1, dtype=problem.x0.dtype)
  path = jnp.clip(target, -reach, reach)
  dd = (path[1:] - path[:-1]) / t_s
  acc = jnp.clip(-problem.x0[4] / params.horizon, params.a_min, params.a_max)
  return jnp.stack([dd, jnp.zeros_like(dd) + acc], axis=-1)


def _initial_iterate(u, t, y, problem: Problem, veh: VehicleParams, params: MPCParams):
  """A strictly positive starting point around ``u``; ``t``, ``y`` None for a cold start."""
  states = rollout(problem.x0, u, veh, params)
  h = obstacle_constraints(states[1:], problem)[0]
  t_lo = jnp.maximum(h, 0.0) + _SLACK_INIT
  t = t_lo if t is None else jnp.maximum(t, t_lo)
  sig = jnp.maximum(-_inequalities(u, t, states, h, veh, params), _SLACK_INIT)
  y = jnp.ones_like(sig) if y is None else jnp.maximum(y, _DUAL_FLOOR)
  return u, t, sig, y


def shift(solution: MPCSolution) -> MPCSolution:
  """The previous solution advanced one stage (last stage repeated), for a warm start."""
  ahead = lambda x, axis: jnp.concatenate(
    [lax.slice_in_dim(x, 1, None, axis=axis), lax.slice_in_dim(x, -1, None, axis=axis)], axis=axis
  )
  return MPCSolution(
    inputs=ahead(solution.inputs, -2),
    slack=ahead(solution.slack, -1),
    dual_box=ahead(solution.dual_box, -1),
    dual_steer=ahead(solution.dual_steer, -1),
    dual_soft=ahead(solution.dual_soft, -1),
    dual_slack=ahead(solution.dual_slack, -1),
  )


@jax.named_scope("jax_acc.sim.mpc")
def mpc_command(
  state: State,
  v_op: ScalarLike,
  delta_op: ScalarLike,
  obstacles: Obstacles,
  veh: VehicleParams,
  params: MPCParams,
  warm_start: MPCSolution | None = None,
) -> MPCOutput:
  """One MPC step: the steering and speed command and the plan.

  Args:
    state: current state (world frame, CoM); ``state.a`` is not used.
    v_op, delta_op: the operator's speed [m/s] and road-wheel angle [rad] commands.
    obstacles: static boxes (K slots; padding slots impose nothing).
    veh, params: vehicle and MPC parameters.
    warm_start: e.g. ``shift(previous.solution)`` (same capacity and ``n_steps``); None for a
      cold start. The two cases compile separately.

  Returns:
    MPCOutput.
  """
  problem = make_problem(state, v_op, delta_op, obstacles, veh, params)
  dtype = problem.x0.dtype
  if warm_start is None:
    it = _initial_iterate(_cold_inputs(problem, veh, params), None, None, problem, veh, params)
  else:
    ws = warm_start
    y = _flat(_Rows(ws.dual_box, ws.dual_steer, ws.dual_soft, ws.dual_slack)).astype(dtype)
    it = _initial_iterate(ws.inputs.astype(dtype), ws.slack.astype(dtype), y, problem, veh, params)
  inf = jnp.asarray(jnp.inf, dtype)
  last, (states_last, _, h_last, _), best, best_merit = lax.fori_loop(
    0,
    params.n_iters,
    lambda _, c: _iteration(c, problem, veh, params),
    (it, _geometry(it[0], problem, veh, params), it, inf),
  )
  # The last iterate is returned unless it is clearly worse than the best one seen.
  merit_last = _merit(last[0], states_last, h_last, problem, veh, params)
  keep_last = merit_last <= best_merit + _MERIT_TOL * (1.0 + jnp.abs(best_merit))
  u, t, sig, y = _map(lambda a, b: jnp.where(keep_last, a, b), last, best)
  u = jnp.stack(
    [
      jnp.clip(u[:, 0], -params.ddelta_max, params.ddelta_max),
      jnp.clip(u[:, 1], params.a_min, params.a_max),
    ],
    axis=-1,
  )
  states = rollout(problem.x0, u, veh, params)
  cost, violation = plan_cost(u, states, problem, params)
  v_cmd = jnp.clip(states[1, 4], 0.0, jnp.maximum(problem.v_op, 0.0))
  origin = jnp.stack([jnp.asarray(state.x, dtype), jnp.asarray(state.y, dtype)])
  yr = _split(y, *t.shape)
  solution = MPCSolution(
    inputs=u, slack=t, dual_box=yr.box, dual_steer=yr.steer, dual_soft=yr.soft, dual_slack=yr.slack
  )
  return MPCOutput(
    v_cmd=v_cmd,
    delta_cmd=states[1, 3],
    inputs=u,
    states=states.at[:, :2].add(origin),
    cost=cost,
    max_violation=violation,
    mu=jnp.mean(sig * y),
    solution=solution,
  )
