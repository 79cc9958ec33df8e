"""The velocity QP against an exact solver (cvxpy + Clarabel, float64) of the same problem.

The comparisons run for both implementations of the interior point (``ACCParams.qp_solver``):
the fused CPU kernel and the JAX version, on instances of every kind of helpers.qp_instances
(each kind built so that one part of the problem decides the optimum: asserted from the exact
solution's active set), with bounds per kind from the errors measured.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.qp_instances import COVERS, KINDS, active_set, make_instances, solve_batch
from helpers.reference_qp import solve_reference

import jax_acc
from jax_acc.core import velocity_qp

PARAMS = jax_acc.ACCParams()
PER_KIND = 30
COUNT = PER_KIND * len(KINDS)  # seed 7

SOLVERS = ("kernel", "jax")

# Accuracy per kind against the exact optimum: the largest error of either solver on these
# instances (float32, 25 iterations), and the bound, 3-5 times that (and for v_1 at least 5e-6
# m/s, a few float32 ulp of a speed near 10 m/s). The float32 interior point stops at a
# complementarity of max(1e-6, 1e-6 |objective|); where the optimum is flat in j_0 ("braking":
# the slack cost's curvature in j_0 is small; "progress") that leaves v_1 up to a few 1e-4 m/s
# off, and the slack-heavy emergency plans leave v_N loosely fixed. a_1 = a_0 + t j_0 and
# v_1 = v_0 + t a_0 + t^2/2 j_0, so a_1's error is 2/t = 40 times v_1's (checked in v_1's units).
# Columns: |v_1 - exact| [m/s], |v_N - exact| [m/s], (objective - exact) / max(|exact|, 1).
BOUNDS = {
  # kind: bounds                    measured max (seed 7, 30 of each kind; kernel or JAX)
  "free": (2e-5, 1e-5, 1e-5),  # 4.6e-6, 1.6e-6, 1.4e-6
  "terminal": (5e-6, 3e-5, 3e-5),  # 9.0e-7, 7.6e-6, 9.1e-6
  "braking": (1e-3, 3e-5, 2e-5),  # 2.4e-4, 8.0e-6, 5.3e-6
  "a_min": (5e-6, 1e-4, 1e-4),  # 6.8e-7, 2.2e-5, 3.0e-5
  "a_max": (5e-6, 1e-5, 1e-5),  # 7.2e-7, 2.0e-6, 1.9e-6
  "a_min_limit": (1e-5, 1e-5, 1e-5),  # 2.4e-6, 3.4e-6, 1.6e-6
  "a_max_limit": (2e-5, 2e-5, 1e-5),  # 4.5e-6, 3.8e-6, 2.1e-6
  "j_max": (5e-6, 1e-5, 1e-5),  # 4.3e-8, 2.6e-6, 2.6e-6
  "-j_max": (5e-6, 2e-5, 5e-5),  # 2.4e-7, 4.5e-6, 1.2e-5
  "progress": (3e-4, 1e-5, 2e-4),  # 9.4e-5, 2.0e-6, 5.0e-5
  "lateral": (2e-5, 1e-5, 1e-5),  # 3.8e-6, 2.1e-6, 2.0e-6
  "emergency_stop": (5e-4, 1e-4, 1e-4),  # 1.3e-4, 1.8e-5, 3.1e-5
  "emergency_turn": (1e-5, 0.2, 1e-4),  # 2.6e-6, 6.2e-2, 2.0e-5
}
# Instances of each kind whose exact optimum shows what the kind is for (helpers.qp_instances.
# COVERS), of 30; measured: all 30 of every kind but emergency_turn (29).
MIN_COVERED = 27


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
  return instances, refs, solve_batch(instances, PARAMS.replace(qp_solver=solver))


def _kinds(instances):
  return np.array([d["kind"] for d in instances])


def test_instances_cover_every_kind():
  """Each kind's exact optima bind what the kind is for (a generator change that loses it fails
  here): free road with nothing active, the terminal speed, each soft bound's slack on its own,
  the acceleration bounds reached without slack, the progress and lateral bounds without slack,
  and the slack-heavy emergency stops."""
  instances, refs = _references()
  assert all(r["status"] == "optimal" for r in refs)
  kinds = _kinds(instances)
  covered = {}
  for kind in KINDS:
    sets = [active_set(r) for r, k in zip(refs, kinds) if k == kind]
    assert len(sets) == PER_KIND
    covered[kind] = sum(COVERS[kind](s) for s in sets)
  short = {k: n for k, n in covered.items() if n < MIN_COVERED}
  assert not short, covered
  # The terminal weight decides these: |v_N| about 0.1 m/s (measured: all 30 of either kind
  # above 0.1).
  v_n = np.array([abs(r["v"][-1]) for r in refs])
  for kind in ("terminal", "braking"):
    assert np.sum(v_n[kinds == kind] > 0.05) >= MIN_COVERED, kind
  # Emergency plans: slacks beyond 10 (measured 30 and 29 of 30; up to 1.5e2 and 5.7e3).
  slack = np.array([np.max(r["slack"]) for r in refs])
  for kind in ("emergency_stop", "emergency_turn"):
    assert np.sum(slack[kinds == kind] > 10.0) >= MIN_COVERED, kind


def _per_kind(kinds, err, column):
  """The kinds whose largest error passes its bound, with that error."""
  worst = {k: float(np.max(err[kinds == k])) for k in KINDS}
  return {
    k: f"{e:.2e} > {BOUNDS[k][column]:.0e}" for k, e in worst.items() if e > BOUNDS[k][column]
  }


@pytest.mark.parametrize("solver", SOLVERS)
def test_command_matches_exact_solver(solver):
  instances, refs, ours = _comparison(solver)
  kinds = _kinds(instances)
  dv = np.abs(ours["v1"] - np.array([r["v"][1] for r in refs]))
  da = np.abs(ours["a1"] - np.array([r["a"][1] for r in refs]))
  dn = np.abs(ours["vN"] - np.array([r["v"][-1] for r in refs]))
  for err, column in ((dv, 0), (da * PARAMS.t_s / 2.0, 0), (dn, 1)):  # a_1's in v_1's units
    assert not _per_kind(kinds, err, column), _per_kind(kinds, err, column)


@pytest.mark.parametrize("solver", SOLVERS)
def test_objective_matches_exact_optimum(solver):
  instances, refs, ours = _comparison(solver)
  ro = np.array([r["objective"] for r in refs])
  err = (ours["cost"] - ro) / np.maximum(np.abs(ro), 1.0)
  assert not _per_kind(_kinds(instances), err, 2), _per_kind(_kinds(instances), err, 2)
  # A plan within the hard bounds beats the exact optimum by round-off at most (measured
  # -1.4e-5 relative; bound -5e-5).
  feasible = (ours["viol_progress"] <= 1e-4) & (ours["viol_speed"] <= 1e-4)
  assert feasible.mean() >= 0.99
  assert np.all(err[feasible] >= -5e-5), np.sort(err[feasible])[:5]


@pytest.mark.parametrize("solver", SOLVERS)
def test_planned_progress_respects_safe_progress(solver):
  """Plans that the interior point itself counts converged (its duality-gap bound, not the
  progress check) keep within s_safe, and where the exact optimum's progress bound binds the
  plan uses it: its largest progress is s_safe."""
  instances, refs, ours = _comparison(solver)
  s_safe = np.array([d["s_safe"] for d in instances])
  excess = ours["s_max"] - s_safe
  converged = ours["gap"] <= PARAMS.qp_tol_gap * (1.0 + np.abs(ours["cost"]))
  assert converged.mean() >= 0.99  # measured: all 390
  # Measured max 4.3e-6 m (float32 progress of up to 20 m); bound 2e-5 m (qp_tol_progress, the
  # filter's check, is 0.02 m).
  assert np.all(excess[converged] <= 2e-5), np.sort(excess[converged])[-5:]
  # A positive multiplier of the progress bound at the exact optimum binds every optimum (90
  # instances: the a_min, progress and emergency_stop kinds): measured shortfall at most
  # 3.4e-4 m; bound 1e-3 m.
  binding = np.array([np.max(r["duals"]["progress"]) > 1e-3 for r in refs])
  assert binding.sum() >= 80
  assert np.all(excess[binding] >= -1e-3), np.sort(excess[binding])[:5]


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


def test_shift_advances_the_plan_one_stage():
  """``shift``: every stage moves one earlier and the last is repeated (hand case)."""
  n = PARAMS.n_steps
  jerk = jnp.arange(n, dtype=jnp.float32)
  duals = jnp.arange(3 * n, dtype=jnp.float32).reshape(3, n)
  out = velocity_qp.shift(velocity_qp.QPSolution(jerk=jerk, duals=duals, mu=jnp.float32(0.5)))
  np.testing.assert_array_equal(out.jerk, np.r_[np.arange(1, n), n - 1])
  np.testing.assert_array_equal(out.duals, np.c_[duals[:, 1:], duals[:, -1:]])
  assert float(out.mu) == 0.5


def test_float64_problems_run_the_jax_solver_and_the_kernel_refuses_them():
  """The QP kernel is float32 only: under x64 a float64 problem with ``qp_solver="auto"`` runs
  the JAX solver (the same solution as ``"jax"``), and ``"kernel"`` says why it cannot."""
  kappa = jnp.zeros(PARAMS.n_steps + 1)
  with jax.enable_x64(True):
    problem = velocity_qp.make_problem(
      jnp.float64(4.0), jnp.float64(0.0), jnp.float64(6.0), jnp.float64(12.0), kappa, PARAMS
    )
    auto = velocity_qp.solve(problem, PARAMS.replace(qp_solver="auto"))
    plain = velocity_qp.solve(problem, PARAMS.replace(qp_solver="jax"))
    assert auto.jerk.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(auto.jerk), np.asarray(plain.jerk))
    with pytest.raises(ValueError, match="runs in float32; this problem is float64"):
      velocity_qp.solve(problem, PARAMS.replace(qp_solver="kernel"))
