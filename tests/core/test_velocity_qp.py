"""The velocity QP against an exact solver (cvxpy + Clarabel, float64) of the same problem.

The comparisons run for both implementations of the interior point (``ACCParams.qp_solver``):
the fused CPU kernel and the JAX version.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.qp_instances import KINDS, make_instances, solve_batch
from helpers.reference_qp import solve_reference

import jax_acc
from jax_acc.core import velocity_qp

PARAMS = jax_acc.ACCParams()
COUNT = 240  # 60 of each kind


SOLVERS = ("kernel", "jax")


@functools.cache
def _references():
  instances = make_instances(COUNT, seed=7)
  refs = [
    solve_reference(d["v0"], d["a0"], d["v_des"], d["s_safe"], d["kappa"], PARAMS)
    for d in instances
  ]
  return instances, refs


@functools.cache
def _comparison(solver="kernel"):
  instances, refs = _references()
  out = solve_batch(instances, PARAMS.replace(qp_solver=solver))
  v1, a1, cost, s_max = out["v1"], out["a1"], out["cost"], out["s_max"]
  viol_p, viol_v = out["viol_progress"], out["viol_speed"]
  return instances, refs, dict(v1=v1, a1=a1, cost=cost, viol_p=viol_p, viol_v=viol_v, s_max=s_max)


def test_instances_cover_every_kind_and_the_exact_optimum_uses_slack():
  instances, refs = _references()
  assert all(r["status"] == "optimal" for r in refs)
  kinds = [d["kind"] for d in instances]
  for kind in KINDS:
    assert kinds.count(kind) >= 50
  # Slack-active: the exact optimum violates a soft bound (brakes beyond a_min).
  slack_active = [r for d, r in zip(instances, refs) if np.min(r["a"]) < PARAMS.a_min - 1.0]
  assert len(slack_active) >= 40
  # Curvature-limited: the lateral bound is active somewhere in the exact optimum.
  curv_limited = 0
  for d, r in zip(instances, refs):
    kabs = np.maximum(np.abs(d["kappa"][1:]), 1e-9)
    v_upper = np.minimum(PARAMS.v_max, np.sqrt(PARAMS.a_lat_max / kabs))
    curv_limited += bool(np.any((v_upper < PARAMS.v_max) & (r["v"][1:] > v_upper - 1e-3)))
  assert curv_limited >= 30


@pytest.mark.parametrize("solver", SOLVERS)
def test_command_matches_exact_solver(solver):
  instances, refs, ours = _comparison(solver)
  rv = np.array([r["v"][1] for r in refs])
  ra = np.array([r["a"][1] for r in refs])
  dv = np.abs(ours["v1"] - rv)
  da = np.abs(ours["a1"] - ra)
  assert np.mean(dv <= 0.05) >= 0.99, np.sort(dv)[-5:]
  assert np.mean(da <= 0.1) >= 0.99, np.sort(da)[-5:]
  # The worst cases are still close: no silent gross error.
  assert np.quantile(dv, 0.995) <= 0.2


@pytest.mark.parametrize("solver", SOLVERS)
def test_objective_matches_exact_optimum(solver):
  _, refs, ours = _comparison(solver)
  ro = np.array([r["objective"] for r in refs])
  err = np.abs(ours["cost"] - ro)
  ok = (err <= 1e-3 * np.abs(ro)) | (err <= 1e-3)
  assert np.mean(ok) >= 0.99, np.sort(err / np.maximum(np.abs(ro), 1.0))[-5:]
  # A feasible plan can never beat the exact optimum by more than round-off.
  feasible = (ours["viol_p"] <= 1e-3) & (ours["viol_v"] <= 1e-3)
  assert np.all(ours["cost"][feasible] >= ro[feasible] * (1 - 1e-4) - 1e-3)


@pytest.mark.parametrize("solver", SOLVERS)
def test_planned_progress_respects_safe_progress(solver):
  instances, _, ours = _comparison(solver)
  s_safe = np.array([d["s_safe"] for d in instances])
  converged = (ours["viol_p"] <= PARAMS.qp_tol_progress) & (ours["viol_v"] <= PARAMS.qp_tol_speed)
  assert np.mean(converged) >= 0.99
  # Converged plans exceed s_safe by at most 0.02 m; unconverged ones become the fail-safe stop.
  assert np.all(ours["s_max"][converged] <= s_safe[converged] + 0.02)


def test_infeasible_instance_is_reported():
  # 10 m/s with 0.15 m of safe progress cannot be met even with unbounded jerk (v_1 >= -0.1).
  kappa = jnp.zeros(PARAMS.n_steps + 1)
  problem = velocity_qp.make_problem(10.0, 0.0, 10.0, 0.15, kappa, PARAMS)
  sol = velocity_qp.solve(problem, PARAMS)
  s, v, a = velocity_qp.rollout(sol.jerk, 10.0, 0.0, PARAMS)
  _, viol_p, viol_v = velocity_qp.objective(s, v, a, sol.jerk, problem, PARAMS)
  assert max(float(viol_p), float(viol_v)) > PARAMS.qp_tol_progress
  assert np.all(np.isfinite(np.asarray(sol.jerk)))


def test_riccati_step_equals_dense_newton_solve():
  """The structured O(N) solve equals a dense solve of the same LQR (float64)."""
  with jax.enable_x64(True):
    n = PARAMS.n_steps
    rng = np.random.default_rng(0)
    qs, qv, qa, gs, gv, ga = [jnp.asarray(rng.uniform(0, 10, n + 1)) for _ in range(6)]
    rd = jnp.asarray(rng.uniform(0.1, 1.0, n))
    rl = jnp.asarray(rng.normal(size=n))
    factor = velocity_qp._riccati_factor(qs, qv, qa, rd, PARAMS)
    du, ds, dv, da = velocity_qp._riccati_solve(factor, gs, gv, ga, rl, PARAMS)

    def model(u):
      s, v, a = velocity_qp.rollout(u, 0.0, 0.0, PARAMS)
      return (
        0.5 * jnp.sum(qs[1:] * s[1:] ** 2 + qv[1:] * v[1:] ** 2 + qa[1:] * a[1:] ** 2)
        + jnp.sum(gs[1:] * s[1:] + gv[1:] * v[1:] + ga[1:] * a[1:])
        + 0.5 * jnp.sum(rd * u**2)
        + jnp.sum(rl * u)
      )

    zero = jnp.zeros(n)
    u = -jnp.linalg.solve(jax.hessian(model)(zero), jax.grad(model)(zero))
    np.testing.assert_allclose(du, u, atol=1e-9, rtol=1e-9)
    s, v, a = velocity_qp.rollout(u, 0.0, 0.0, PARAMS)
    np.testing.assert_allclose(dv, v, atol=1e-9)
    np.testing.assert_allclose(ds, s, atol=1e-9)


def test_rollout_is_exact_discretisation():
  """rollout equals the closed form of piecewise-constant jerk integrated exactly."""
  t = PARAMS.t_s
  jerk = np.linspace(-3, 3, PARAMS.n_steps)
  s, v, a = (
    np.asarray(x, np.float64) for x in velocity_qp.rollout(jnp.asarray(jerk), 4.0, 1.0, PARAMS)
  )
  ss, vv, aa = 0.0, 4.0, 1.0
  for n, j in enumerate(jerk):
    ss, vv, aa = ss + t * vv + t**2 / 2 * aa + t**3 / 6 * j, vv + t * aa + t**2 / 2 * j, aa + t * j
    np.testing.assert_allclose([s[n + 1], v[n + 1], a[n + 1]], [ss, vv, aa], atol=1e-4)


@pytest.mark.parametrize("solver", SOLVERS)
def test_small_budget_is_less_accurate_and_flagged(solver):
  """The iteration budget matters: with few iterations, unconverged solves are flagged."""
  instances, refs = _references()
  out = solve_batch(instances, PARAMS.replace(qp_iters=10, qp_solver=solver))
  v1, viol_p, viol_v = out["v1"], out["viol_progress"], out["viol_speed"]
  rv = np.array([r["v"][1] for r in refs])
  bad = np.abs(v1 - rv) > 0.05
  flagged = (viol_p > PARAMS.qp_tol_progress) | (viol_v > PARAMS.qp_tol_speed)
  assert bad.any()
  # Most inaccurate commands are caught by the feasibility check (they become fail-safe stops).
  assert np.mean(flagged[bad]) >= 0.5
