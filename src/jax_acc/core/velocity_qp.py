"""The velocity optimiser: the soft-constrained QP of the paper, solved exactly by a structured
primal-dual interior-point method with a fixed iteration budget.

The problem (step 5 of the method), point mass ``x_n = [s_n, v_n, a_n]``, jerk input
``j_n``, exact discretisation of piecewise-constant jerk over ``t = t_s``::

    s_{n+1} = s_n + t v_n + t^2/2 a_n + t^3/6 j_n
    v_{n+1} = v_n + t a_n + t^2/2 j_n
    a_{n+1} = a_n + t j_n,                         x_0 = [0, v, a]

    minimise   w_vdes (v_1 - v_des)^2 + w_vterm v_N^2 + sum_k (c1 t_k + c2 t_k^2)
    subject to s_n <= s_safe,  v_min <= v_n <= vub_n = min(v_max, sqrt(a_lat_max/|kappa_n|))
               (hard, n = 1..N),
               a_min - t <= a_n <= a_max + t  (soft, n = 1..N),
               -j_max - t <= j_n <= j_max + t (soft, n = 0..N-1),  every slack t >= 0,

with ``c1 = w_slack_lin``, ``c2 = w_slack_quad``. The soft bounds are exact penalties: the slack
variables ``t >= 0`` (box constraints) carry the paper's cost, so the optimum is the exact
soft-constrained optimum, with no finite penalty weight to bias it.

How it is solved (fixed iteration count: ``jit``/``vmap``-friendly, no ``while_loop``,
reverse-mode differentiable by unrolling):

* Mehrotra predictor-corrector primal-dual interior point over ``(j, t)`` with 11 rows of N
  inequalities (3 hard, 4 soft, 4 slack boxes), each with its own slack ``sigma`` and dual ``y``.
  Starting points need not be feasible.
* ``lax.optimization_barrier`` marks the shared intermediates (barrier weights, directions,
  the new iterate): without it XLA's CPU fusion recomputed long elementwise chains in each of
  their consumers, and an iteration took about twice as long.
* Each Newton system is a linear-quadratic regulator problem over the triple integrator: every
  inequality touches one state component or one jerk, so after eliminating ``sigma``, ``y`` and
  the slacks ``t`` (closed form, per stage) its Hessian is diagonal in the states. A Riccati
  recursion factors it in O(N) (``lax.scan``, 3x3 matrices written out); predictor and corrector
  share the factorisation.
* ``jax_acc.core.filter`` checks the plan's hard-constraint violation and turns one above
  ``qp_tol_progress`` / ``qp_tol_speed`` (an infeasible or unconverged solve) into the fail-safe
  stop.

A first version used augmented-Lagrangian multiplier updates around a semismooth-Newton inner
solve; it needed far more than 100 Newton steps on slack-heavy instances (each step moved the
active set by a few constraints), so it was replaced by this method (see the README).

The iterations run either here, in JAX, or in the same algorithm's fused CPU kernel
(``jax_acc.kernels.qp``), as ``ACCParams.qp_solver`` selects (default: the kernel for float32 on
CPU); derivatives are always this version's.

Accuracy against Clarabel is measured in tests/core/test_velocity_qp.py (both implementations) and
stated in the README.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from jax_acc.core.datatypes import QPSolution
from jax_acc.core.params import ACCParams
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import BoolScalar, Float, Scalar, ScalarLike
from jax_acc.kernels import build as kernel_build
from jax_acc.kernels import qp as qp_kernel

__all__ = [
  "QPProblem",
  "make_problem",
  "rollout",
  "solve",
  "solve_onestep",
  "objective",
  "shift",
  "N_ROWS",
]

Array = Any

# Inequality rows c <= 0, each (N,): hard 0 progress, 1 upper speed, 2 lower speed (stages 1..N);
# soft 3 upper acceleration, 4 lower acceleration (stages 1..N), 5 upper jerk, 6 lower jerk
# (stages 0..N-1), each minus its slack t_{row-3}; 7..10 the slack boxes -t_k <= 0.
N_ROWS = 11
_SIGN_HARD = (1.0, 1.0, -1.0)  # d c / d (s, v, v)
_SIGN_SOFT = (1.0, -1.0, 1.0, -1.0)  # d c / d (a, a, j, j)
_STEP_TO_BOUNDARY = 0.99
# An iterate with mean complementarity below _MU_STOP (cost units; the duality gap is at most
# 11 N times it) and inequality residuals below _RESIDUAL_STOP is converged and kept; on the soft
# rows and slack boxes below _RESIDUAL_STOP (1 + |t|), t their slack: float32 resolves a row
# c = g - t no finer than a few ulp of t, and slack-heavy emergency plans carry t ~ 1e3 (with an
# absolute test they never stopped and spent the whole budget: 21 % of the benchmark's scenes).
_MU_STOP = 1e-6
_RESIDUAL_STOP = 1e-5
# ... or below _MU_REL times the objective: float32 cannot resolve slacks much smaller than that.
_MU_REL = 1e-6
# Stages per iteration of the stage scans (rollout, Riccati factor and solve); read at trace
# time (benchmarks/qp_unroll.py measures the choices).
SCAN_UNROLL = 1


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class QPProblem:
  """Data of one velocity QP.

  Attributes:
    v0, a0: () initial speed [m/s] and acceleration [m/s^2] (stage 0).
    v_des: () desired speed [m/s].
    s_safe: () safe progress, the hard bound of ``s_n`` [m].
    v_upper: (N,) hard upper speed bound of stages 1..N (``min(v_max, sqrt(a_lat_max/|kappa_n|))``)
      [m/s].
  """

  v0: Array
  a0: Array
  v_des: Array
  s_safe: Array
  v_upper: Array


def make_problem(
  v0: ScalarLike,
  a0: ScalarLike,
  v_des: ScalarLike,
  s_safe: ScalarLike,
  kappa: Float[Array, " stages"],
  params: ACCParams,
) -> QPProblem:
  """Builds the QP data; ``kappa`` is the (N+1,) critical curvature of stages 0..N."""
  kabs = jnp.maximum(jnp.abs(kappa[1:]), 1e-9)
  v_upper = jnp.minimum(params.v_max, jnp.sqrt(params.a_lat_max / kabs))
  return QPProblem(v0, a0, v_des, s_safe, v_upper)


def _coefficients(params: ACCParams):
  t = params.t_s
  return t, t * t / 2.0, t * t * t / 6.0


@jax.named_scope("jax_acc.qp.rollout")
def rollout(
  jerk: Float[Array, " steps"], v0: ScalarLike, a0: ScalarLike, params: ACCParams
) -> tuple[Float[Array, " stages"], Float[Array, " stages"], Float[Array, " stages"]]:
  """States of the point mass under ``jerk`` (N,) from ``[0, v0, a0]``.

  Returns:
    (s, v, a), each (N+1,), stages 0..N.
  """
  t, t2, t3 = _coefficients(params)

  def step(x, j):
    s, v, a = x
    nxt = (s + t * v + t2 * a + t3 * j, v + t * a + t2 * j, a + t * j)
    return nxt, nxt

  zero = jnp.zeros_like(v0 + a0 + jerk[0])
  _, (s, v, a) = lax.scan(step, (zero, zero + v0, zero + a0), jerk, unroll=SCAN_UNROLL)
  cat = lambda x0, xs: jnp.concatenate([jnp.reshape(x0, (1,)), xs])
  return cat(zero, s), cat(zero + v0, v), cat(zero + a0, a)


def _constraints(s, v, a, jerk, problem: QPProblem, params: ACCParams):
  """(7, N) constraint values g <= 0 before slacks: 3 hard rows, then the 4 soft bounds."""
  return jnp.stack(
    [
      s[1:] - problem.s_safe,
      v[1:] - problem.v_upper,
      params.v_min - v[1:],
      a[1:] - params.a_max,
      params.a_min - a[1:],
      jerk - params.j_max,
      -params.j_max - jerk,
    ]
  )


def objective(
  s: Float[Array, " stages"],
  v: Float[Array, " stages"],
  a: Float[Array, " stages"],
  jerk: Float[Array, " steps"],
  problem: QPProblem,
  params: ACCParams,
) -> tuple[Scalar, Scalar, Scalar]:
  """Exact objective of the soft-constrained QP (no regularisation) and the max hard violation.

  Returns:
    (objective, violation_progress [m], violation_speed [m/s]), scalars.
  """
  g = _constraints(s, v, a, jerk, problem, params)
  excess = jnp.maximum(g[3:], 0.0)
  slack_cost = jnp.sum(params.w_slack_lin * excess + params.w_slack_quad * excess * excess)
  cost = params.w_vdes * (v[1] - problem.v_des) ** 2 + params.w_vterm * v[-1] ** 2 + slack_cost
  return cost, jnp.max(jnp.maximum(g[0], 0.0)), jnp.max(jnp.maximum(g[1:3], 0.0))


def _riccati_factor(qs, qv, qa, r_diag, params: ACCParams):
  """Backward Riccati factorisation of the LQR with diagonal stage Hessians.

  The LQR: minimise ``sum_{n=1..N} 1/2 dx_n' diag(qs, qv, qa)_n dx_n + grad_n' dx_n +
  sum_{n=0..N-1} 1/2 r_n du_n^2 + rl_n du_n`` subject to ``dx_{n+1} = A dx_n + B du_n``,
  ``dx_0 = 0``, with ``A = [[1, t, t^2/2], [0, 1, t], [0, 0, 1]]``, ``B = [t^3/6, t^2/2, t]``.

  Args:
    qs, qv, qa: (N+1,) state Hessian diagonals of stages 0..N (stage 0 unused).
    r_diag: (N,) jerk Hessians, > 0.

  Returns:
    factor: per stage n = 0..N-1, ``(h0, h1, h2, inv_g)``, each (N,): ``B'P_{n+1}A`` and
    ``1/(r_n + B'P_{n+1}B)``.
  """
  t, t2, t3 = _coefficients(params)
  b1, b2, b3 = t3, t2, t

  def backward(carry, stage):
    pss, psv, psa, pvv, pva, paa = carry
    q_s, q_v, q_a, rr = stage
    w0 = pss * b1 + psv * b2 + psa * b3  # P B
    w1 = psv * b1 + pvv * b2 + pva * b3
    w2 = psa * b1 + pva * b2 + paa * b3
    inv_g = 1.0 / (rr + b1 * w0 + b2 * w1 + b3 * w2)
    h0, h1, h2 = w0, t * w0 + w1, t2 * w0 + t * w1 + w2  # B' P A
    cv0, cv1 = t * pss + psv, t * psv + pvv  # A' P A, written out
    ca0, ca1 = t2 * pss + t * psv + psa, t2 * psv + t * pvv + pva
    ca2 = t2 * psa + t * pva + paa
    new = (
      q_s + pss - h0 * h0 * inv_g,
      cv0 - h0 * h1 * inv_g,
      ca0 - h0 * h2 * inv_g,
      q_v + t * cv0 + cv1 - h1 * h1 * inv_g,
      t * ca0 + ca1 - h1 * h2 * inv_g,
      q_a + t2 * ca0 + t * ca1 + ca2 - h2 * h2 * inv_g,
    )
    return new, (h0, h1, h2, inv_g)

  zero = jnp.zeros_like(qs[-1])
  terminal = (qs[-1], zero, zero, qv[-1], zero, qa[-1])
  _, factor = lax.scan(
    backward, terminal, (qs[:-1], qv[:-1], qa[:-1], r_diag), reverse=True, unroll=SCAN_UNROLL
  )
  return factor


def _riccati_solve(factor, grad_s, grad_v, grad_a, r_lin, params: ACCParams):
  """Solves the factored LQR for the linear terms (grad_* (N+1,), r_lin (N,)).

  Returns:
    (du (N,), ds, dv, da (N+1,)): the minimiser, jerk step and state steps.
  """
  t, t2, t3 = _coefficients(params)
  b1, b2, b3 = t3, t2, t

  def backward(carry, stage):
    ps, pv, pa = carry
    (h0, h1, h2, inv_g), g_s, g_v, g_a, rl = stage
    small_g = rl + b1 * ps + b2 * pv + b3 * pa
    k = -small_g * inv_g
    new = (g_s + ps + h0 * k, g_v + t * ps + pv + h1 * k, g_a + t2 * ps + t * pv + pa + h2 * k)
    return new, k

  _, k = lax.scan(
    backward,
    (grad_s[-1], grad_v[-1], grad_a[-1]),
    (factor, grad_s[:-1], grad_v[:-1], grad_a[:-1], r_lin),
    reverse=True,
    unroll=SCAN_UNROLL,
  )

  def forward(x, stage):
    ds, dv, da = x
    (h0, h1, h2, inv_g), k_n = stage
    du = k_n - (h0 * ds + h1 * dv + h2 * da) * inv_g
    nxt = (ds + t * dv + t2 * da + t3 * du, dv + t * da + t2 * du, da + t * du)
    return nxt, (du,) + nxt

  zero = jnp.zeros_like(k[0])
  _, (du, ds, dv, da) = lax.scan(forward, (zero, zero, zero), (factor, k), unroll=SCAN_UNROLL)
  cat = lambda xs: jnp.concatenate([jnp.zeros((1,), xs.dtype), xs])
  return du, cat(ds), cat(dv), cat(da)


# An IPM iterate is the tuple (jerk (N,), soft slacks t (4, N), inequality slacks sigma (11, N),
# duals y (11, N)).


def _inequalities(jerk, t, problem: QPProblem, params: ACCParams):
  """(11, N) inequality values c <= 0 and the states (s, v, a) of ``jerk``."""
  s, v, a = rollout(jerk, problem.v0, problem.a0, params)
  g = _constraints(s, v, a, jerk, problem, params)
  return jnp.concatenate([g[:3], g[3:] - t, -t]), (s, v, a)


def _scaling(t, sigma, y, v, problem: QPProblem, params: ACCParams):
  """What predictor and corrector share: barrier weights, slack elimination, Riccati factor."""
  c2 = params.w_slack_quad
  inv_sigma = 1.0 / sigma
  d = y * inv_sigma
  # Soft pairs (rows 3..6 with their boxes 7..10): the slack step dt is eliminated per stage.
  d_a = d[3:7]
  inv_h = 1.0 / (2.0 * c2 + d_a + d[7:])
  keep = (2.0 * c2 + d[7:]) * inv_h  # 1 - d_a inv_h, without its cancellation
  soft_hess = d_a * keep
  n = params.n_steps
  idx = jnp.arange(n + 1)
  track_h = jnp.where(idx == 1, 2.0 * params.w_vdes, 0.0) + jnp.where(
    idx == n, 2.0 * params.w_vterm, 0.0
  )
  track_g = jnp.where(idx == 1, 2.0 * params.w_vdes * (v - problem.v_des), 0.0) + jnp.where(
    idx == n, 2.0 * params.w_vterm * v, 0.0
  )
  factor = _riccati_factor(
    _pad(d[0]),
    _pad(d[1] + d[2]) + track_h,
    _pad(soft_hess[0] + soft_hess[1]),
    soft_hess[2] + soft_hess[3],
    params,
  )
  return lax.optimization_barrier((inv_sigma, d, inv_h, keep, track_g, factor))


def _pad(x):
  """Prepends stage 0 (no cost) to a (N,) stage-1..N array."""
  return jnp.concatenate([jnp.zeros((1,), x.dtype), x])


def _direction(t, sigma, y, rp, scaling, mu_target, corrector, params: ACCParams):
  """One Newton direction of the perturbed KKT system (see module docstring).

  ``sigma y + corrector = mu_target`` is the linearised complementarity target; ``rp = c +
  sigma`` the primal residual.

  Returns:
    (dj (N,), dt (4, N), dsigma (11, N), dy (11, N)).
  """
  inv_sigma, d, inv_h, keep, track_g, factor = scaling
  w = y + (mu_target - corrector - sigma * y + y * rp) * inv_sigma  # y + e
  d_a = d[3:7]
  box_rhs = w[7:] - params.w_slack_lin - 2.0 * params.w_slack_quad * t
  rhs_t = w[3:7] + box_rhs
  sign_soft = jnp.asarray(_SIGN_SOFT, rp.dtype)[:, None]
  # w_a - d_a rhs_t inv_h, written so that nothing cancels where d_a >> the box's d.
  soft_grad = sign_soft * (w[3:7] * keep - d_a * inv_h * box_rhs)
  sign_hard = jnp.asarray(_SIGN_HARD, rp.dtype)[:, None]
  hard_grad = sign_hard * w[:3]
  dj, ds, dv, da = _riccati_solve(
    factor,
    _pad(hard_grad[0]),
    _pad(hard_grad[1] + hard_grad[2]) + track_g,
    _pad(soft_grad[0] + soft_grad[1]),
    soft_grad[2] + soft_grad[3],
    params,
  )
  dcomp = jnp.stack([da[1:], da[1:], dj, dj])  # component of each soft row
  dt = (rhs_t + d_a * sign_soft * dcomp) * inv_h
  dc = jnp.concatenate(
    [sign_hard * jnp.stack([ds[1:], dv[1:], dv[1:]]), sign_soft * dcomp - dt, -dt]
  )
  dsigma = -rp - dc
  dy = w - y + d * dc
  return lax.optimization_barrier((dj, dt, dsigma, dy))


def _max_step(inv_x, dx):
  """Largest alpha in (0, 1] with ``x + alpha dx >= (1 - tau) x`` for all entries (x > 0)."""
  shrink = jnp.max(-dx * inv_x)  # alpha_max = 1 / shrink where shrink > 0
  return jnp.where(shrink * 1.0 > _STEP_TO_BOUNDARY, _STEP_TO_BOUNDARY / shrink, 1.0)


@jax.named_scope("jax_acc.qp.ipm_iteration")
def _iteration(it, problem: QPProblem, params: ACCParams, allowed=True):
  """One predictor-corrector iteration; the iterate is kept where it has converged, where the
  step is not finite, or where ``allowed`` (() bool) is False."""
  jerk, t, sigma, y = it
  c, (_, v, _) = _inequalities(jerk, t, problem, params)
  rp = c + sigma
  mu = jnp.mean(sigma * y)
  # Converged iterates are kept: pushing mu further in float32 only amplifies round-off.
  cost = (
    params.w_vdes * (v[1] - problem.v_des) ** 2
    + params.w_vterm * v[-1] ** 2
    + jnp.sum(params.w_slack_lin * t + params.w_slack_quad * t * t)
  )
  mu_stop = jnp.maximum(_MU_STOP, _MU_REL * jnp.abs(cost))
  tol_soft = _RESIDUAL_STOP * (1.0 + jnp.abs(t))
  done = (
    (mu <= mu_stop)
    & jnp.all(jnp.abs(rp[:3]) <= _RESIDUAL_STOP)
    & jnp.all(jnp.abs(rp[3:7]) <= tol_soft)
    & jnp.all(jnp.abs(rp[7:]) <= tol_soft)
  )
  scaling = _scaling(t, sigma, y, v, problem, params)
  inv_sigma, inv_y = scaling[0], 1.0 / y
  # Predictor (affine scaling) ...
  _, _, dsig, dy = _direction(t, sigma, y, rp, scaling, 0.0, 0.0, params)
  alpha = jnp.minimum(_max_step(inv_sigma, dsig), _max_step(inv_y, dy))
  mu_aff = jnp.mean((sigma + alpha * dsig) * (y + alpha * dy))
  target = jnp.maximum((mu_aff / mu) ** 3 * mu, 0.1 * mu_stop)
  # ... then the corrector, on the same factorisation.
  dj, dt, dsig, dy = _direction(t, sigma, y, rp, scaling, target, dsig * dy, params)
  a_p, a_d = _max_step(inv_sigma, dsig), _max_step(inv_y, dy)
  new = lax.optimization_barrier((jerk + a_p * dj, t + a_p * dt, sigma + a_p * dsig, y + a_d * dy))
  ok = allowed & ~done & jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in new]))
  return tuple(jnp.where(ok, x_new, x_old) for x_new, x_old in zip(new, it))


def _initial_iterate(jerk, problem: QPProblem, params: ACCParams, duals=None):
  """A strictly positive starting point around ``jerk`` (feasibility is not required)."""
  s, v, a = rollout(jerk, problem.v0, problem.a0, params)
  g = _constraints(s, v, a, jerk, problem, params)
  t = jnp.maximum(g[3:], 0.0) + 1.0
  c = jnp.concatenate([g[:3], g[3:] - t, -t])
  sigma = jnp.maximum(-c, 1.0)
  y = jnp.ones_like(sigma) if duals is None else jnp.maximum(duals, 1e-2)
  return jerk, t, sigma, y


@jax.named_scope("jax_acc.qp.solve")
def solve(
  problem: QPProblem,
  params: ACCParams,
  init: QPSolution | None = None,
  skip: BoolScalar | None = None,
) -> QPSolution:
  """Solves the velocity QP with ``params.qp_iters`` predictor-corrector iterations.

  Args:
    problem: ``make_problem(...)``.
    init: optional warm start (jerk and duals, e.g. ``shift`` of the previous plan).
    skip: optional () bool: where True no iteration runs and the result is the starting point
      (``init``'s jerk, its duals raised to at least 1e-2). ``jax_acc.core.filter`` skips the scenes
      with ``s_safe < s_safe_min``, whose command is the fail-safe stop whatever the plan.

  Returns:
    QPSolution (jerk (N,), duals (11, N), final complementarity ``mu``).
  """
  jerk, _, sigma, y = _iterate(problem, params, init, skip)
  return QPSolution(jerk=jerk, duals=y, mu=jnp.mean(sigma * y))


def _iterate(problem: QPProblem, params: ACCParams, init: QPSolution | None, skip=None):
  """The final iterate ``(jerk, t, sigma, y)`` of ``params.qp_iters`` iterations from ``init``
  (the cold start if None; none where ``skip``), by the implementation ``params.qp_solver``
  selects."""
  n = params.n_steps
  dtype = jnp.result_type(problem.v0, problem.a0, problem.v_upper)
  if init is None:
    jerk0, duals0 = jnp.zeros((n,), dtype), jnp.ones((N_ROWS, n), dtype)
  else:
    jerk0, duals0 = init.jerk.astype(dtype), init.duals.astype(dtype)
  # Iterations each scene may take: the budget, or 0 where skipped.
  budget = jnp.int32(params.qp_iters)
  if skip is not None:
    budget = jnp.where(skip, 0, budget).astype(jnp.int32)
  if _use_kernel(params, dtype):
    return _iterate_kernel(problem, params, jerk0, duals0, budget, init is None)
  return _iterate_jax(problem, params, jerk0, duals0, budget)


def _use_kernel(params: ACCParams, dtype) -> bool:
  """Whether ``params.qp_solver`` asks for (and the dtype allows) the fused CPU kernel."""
  unsupported = (
    ""
    if jnp.dtype(dtype) == jnp.float32
    else f"runs in float32; this problem is {jnp.dtype(dtype)}"
  )
  return kernel_build.select("qp_solver", params.qp_solver, qp_kernel.KERNEL, unsupported)


def _iterate_jax(problem: QPProblem, params: ACCParams, jerk0, duals0, budget):
  """``min(budget, params.qp_iters)`` iterations in JAX from ``_initial_iterate(jerk0, ...,
  duals0)`` (the loop runs ``qp_iters`` times; past the budget the iterate is kept)."""
  it = _initial_iterate(jerk0, problem, params, duals0)
  return lax.fori_loop(
    0, params.qp_iters, lambda i, x: _iteration(x, problem, params, i < budget), it
  )


@functools.partial(jax.custom_jvp, nondiff_argnums=(5,))
def _iterate_kernel(problem: QPProblem, params: ACCParams, jerk0, duals0, budget, cold: bool):
  """``_iterate_jax``'s iterate computed by the CPU kernel (the JAX version on other platforms);
  its derivative is ``_iterate_jax``'s. ``cold``: ``jerk0``, ``duals0`` are the cold start,
  which the kernel fills in itself."""
  return lax.platform_dependent(
    problem,
    params,
    jerk0,
    duals0,
    budget,
    cpu=lambda *args: qp_kernel.iterate(*args, cold=cold)[0],
    default=_iterate_jax,
  )


@_iterate_kernel.defjvp
def _iterate_kernel_jvp(cold, primals, tangents):
  _, tangent_out = jax.jvp(_iterate_jax, primals, tangents)
  return _iterate_kernel(*primals, cold), tangent_out


def _newton_map(it, problem: QPProblem, params: ACCParams):
  """One full Newton step (no step-length rule) at ``it`` of the KKT system perturbed by the
  iterate's own complementarity products (``sigma_i y_i`` held fixed, elementwise), so that its
  derivative at a converged iterate is that of the perturbed KKT point."""
  jerk, t, sigma, y = it
  c, (_, v, _) = _inequalities(jerk, t, problem, params)
  scaling = _scaling(t, sigma, y, v, problem, params)
  dj, dt, dsig, dy = _direction(t, sigma, y, c + sigma, scaling, sigma * y, 0.0, params)
  return jerk + dj, t + dt, sigma + dsig, y + dy


@jax.named_scope("jax_acc.qp.solve_onestep")
def solve_onestep(
  problem: QPProblem,
  params: ACCParams,
  init: QPSolution | None = None,
  skip: BoolScalar | None = None,
) -> QPSolution:
  """``solve``'s value, with the derivative of one Newton step at its result.

  The ``qp_iters`` iterations run without derivatives (their inputs are ``stop_gradient``-ed);
  the result ``z`` is returned as ``z + (N(z) - stop_gradient(N(z)))`` with ``N`` one full
  Newton step of the perturbed KKT system at ``z`` (``_newton_map``). The value is ``z``
  exactly; the derivative is ``dN/d(problem, params)`` at fixed ``z``, which at a converged
  iterate is the implicit-function derivative of the perturbed KKT point ("one-step
  differentiation"). It costs about one iteration's derivative instead of ``qp_iters``'
  (unrolling, ``solve``), and ignores the dependence on ``init`` (zero for a converged solve).
  Where the budget ran out before convergence it is an approximation of the unrolled derivative.
  """
  const = lax.stop_gradient
  it = _iterate(
    const(problem),
    jax.tree_util.tree_map(const, params),
    None if init is None else jax.tree_util.tree_map(const, init),
    skip,
  )
  new = _newton_map(it, problem, params)
  it = tuple(
    x + jnp.where(jnp.isfinite(x_new), x_new - const(x_new), 0.0) for x, x_new in zip(it, new)
  )
  jerk, _, sigma, y = it
  return QPSolution(jerk=jerk, duals=const(y), mu=const(jnp.mean(sigma * y)))


def shift(solution: QPSolution) -> QPSolution:
  """The previous plan advanced one stage, for warm-starting the next control instant."""
  shift1 = lambda x: jnp.concatenate([x[..., 1:], x[..., -1:]], axis=-1)
  return QPSolution(jerk=shift1(solution.jerk), duals=shift1(solution.duals), mu=solution.mu)
