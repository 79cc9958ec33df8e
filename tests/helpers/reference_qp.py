"""Exact reference of the velocity QP: the same soft-constrained problem, solved by Clarabel.

Written from the problem statement (docs/method.md, step 5: exact discretisation of
piecewise-constant jerk), independently of jax_acc.core.velocity_qp: explicit slack variables, cvxpy
modelling, an interior-point solver run to tight tolerances in float64.
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np


def solve_reference(v0, a0, v_des, s_safe, kappa, params):
  """Returns a dict with v, s, a (N+1,), j (N,), objective, status; None values if infeasible.

  Args:
    kappa: (N+1,) critical curvature of stages 0..N.
    params: jax_acc.ACCParams (read as plain floats).
  """
  n = params.n_steps
  t = float(params.horizon) / n
  j = cp.Variable(n)
  s = cp.Variable(n + 1)
  v = cp.Variable(n + 1)
  a = cp.Variable(n + 1)
  t_au, t_al = cp.Variable(n, nonneg=True), cp.Variable(n, nonneg=True)
  t_ju, t_jl = cp.Variable(n, nonneg=True), cp.Variable(n, nonneg=True)
  cons = [
    s[0] == 0,
    v[0] == v0,
    a[0] == a0,
    s[1:] == s[:-1] + t * v[:-1] + t**2 / 2 * a[:-1] + t**3 / 6 * j,
    v[1:] == v[:-1] + t * a[:-1] + t**2 / 2 * j,
    a[1:] == a[:-1] + t * j,
  ]
  kabs = np.maximum(np.abs(np.asarray(kappa, np.float64)[1:]), 1e-9)
  v_upper = np.minimum(float(params.v_max), np.sqrt(float(params.a_lat_max) / kabs))
  cons += [
    s[1:] <= s_safe,
    v[1:] <= v_upper,
    v[1:] >= float(params.v_min),
    a[1:] <= float(params.a_max) + t_au,
    a[1:] >= float(params.a_min) - t_al,
    j <= float(params.j_max) + t_ju,
    j >= -float(params.j_max) - t_jl,
  ]
  c1, c2 = float(params.w_slack_lin), float(params.w_slack_quad)
  slack = cp.hstack([t_au, t_al, t_ju, t_jl])
  cost = (
    float(params.w_vdes) * cp.square(v[1] - v_des)
    + float(params.w_vterm) * cp.square(v[n])
    + c1 * cp.sum(slack)
    + c2 * cp.sum_squares(slack)
  )
  prob = cp.Problem(cp.Minimize(cost), cons)
  try:
    prob.solve(
      solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500
    )
  except cp.error.SolverError:
    return dict(status="error", v=None, s=None, a=None, j=None, objective=math.nan)
  if prob.status not in ("optimal", "optimal_inaccurate"):
    return dict(status=prob.status, v=None, s=None, a=None, j=None, objective=math.nan)
  return dict(status=prob.status, v=v.value, s=s.value, a=a.value, j=j.value, objective=prob.value)
