"""Exact reference of the velocity QP: the same soft-constrained problem, solved by Clarabel.

Written from the problem statement (docs/method.md, step 5: exact discretisation of
piecewise-constant jerk), independently of jax_acc.core.velocity_qp: explicit slack variables, cvxpy
modelling, an interior-point solver run to tight tolerances in float64.

The problem is built once per set of fixed fields (``ReferenceQP``, with cvxpy Parameters for the
problem data and for the weights and limits that the derivative tests perturb), so that a solve
costs Clarabel's time, not cvxpy's canonicalisation.
"""

from __future__ import annotations

import functools
import math
import warnings

import cvxpy as cp
import numpy as np

#: The parameters of ``ReferenceQP.solve`` that are ``ACCParams`` fields (the others are fixed
#: when the problem is built).
PARAM_NAMES = ("w_vdes", "w_vterm", "a_min", "a_max", "j_max")
#: Soft bounds in the order of the slack rows: a_n <= a_max, a_n >= a_min, j_n <= j_max,
#: j_n >= -j_max.
SOFT_BOUNDS = ("a_max", "a_min", "j_max", "-j_max")
#: The inequality rows, each (N,): the hard bounds, then the soft ones.
ROWS = ("progress", "v_upper", "v_min") + SOFT_BOUNDS


class ReferenceQP:
  """The QP with the fixed fields of ``params`` (``n_steps``, ``horizon``, ``v_min``, ``v_max``,
  ``a_lat_max``, ``w_slack_lin``, ``w_slack_quad``); see ``solve``."""

  def __init__(self, params):
    n = params.n_steps
    t = float(params.horizon) / n
    self.n, self.v_max, self.a_lat_max = n, float(params.v_max), float(params.a_lat_max)
    self.par = {k: cp.Parameter(nonneg=k.startswith("w_")) for k in PARAM_NAMES}
    self.data = {k: cp.Parameter() for k in ("v0", "a0", "v_des", "s_safe")}
    self.v_upper = cp.Parameter(n)
    par, data = self.par, self.data
    j, e = cp.Variable(n), cp.Variable()
    s, v, a = cp.Variable(n + 1), cp.Variable(n + 1), cp.Variable(n + 1)
    slack = cp.Variable((4, n), nonneg=True)
    cons = [
      s[0] == 0,
      v[0] == data["v0"],
      a[0] == data["a0"],
      s[1:] == s[:-1] + t * v[:-1] + t**2 / 2 * a[:-1] + t**3 / 6 * j,
      v[1:] == v[:-1] + t * a[:-1] + t**2 / 2 * j,
      a[1:] == a[:-1] + t * j,
      e == v[1] - data["v_des"],
    ]
    self.rows = dict(
      progress=s[1:] <= data["s_safe"],
      v_upper=v[1:] <= self.v_upper,
      v_min=v[1:] >= float(params.v_min),
      a_max=a[1:] <= par["a_max"] + slack[0],
      a_min=a[1:] >= par["a_min"] - slack[1],
      j_max=j <= par["j_max"] + slack[2],
      **{"-j_max": j >= -par["j_max"] - slack[3]},
    )
    cons += list(self.rows.values())
    cost = (
      par["w_vdes"] * cp.square(e)
      + par["w_vterm"] * cp.square(v[n])
      + float(params.w_slack_lin) * cp.sum(slack)
      + float(params.w_slack_quad) * cp.sum_squares(slack)
    )
    self.problem = cp.Problem(cp.Minimize(cost), cons)
    assert self.problem.is_dpp()
    self.vars = dict(s=s, v=v, a=a, j=j, slack=slack)

  def solve(self, v0, a0, v_des, s_safe, kappa, params, tol=1e-10, **overrides):
    """Solves one instance.

    Args:
      kappa: (N+1,) critical curvature of stages 0..N.
      params: jax_acc.ACCParams: the ``PARAM_NAMES`` fields (read as plain floats), unless
        ``overrides`` gives them.
      tol: Clarabel's gap and feasibility tolerances.

    Returns:
      dict: ``v``, ``s``, ``a`` (N+1,), ``j`` (N,), ``slack`` (4, N) (``SOFT_BOUNDS`` order),
      ``v_upper`` (N,) (stages 1..N), ``duals`` (a dict of (N,) multipliers, >= 0, of the rows
      ``ROWS``: progress ``s_n <= s_safe``, speed ``v_n <= v_upper_n`` and ``v_n >= v_min``
      (stages 1..N), the soft bounds (``SOFT_BOUNDS``)), ``objective``, ``status``; None values
      and a NaN objective if not solved.
    """
    for k in PARAM_NAMES:
      self.par[k].value = float(overrides.get(k, getattr(params, k)))
    for k, x in zip(("v0", "a0", "v_des", "s_safe"), (v0, a0, v_des, s_safe)):
      self.data[k].value = float(x)
    kabs = np.maximum(np.abs(np.asarray(kappa, np.float64)[1:]), 1e-9)
    self.v_upper.value = np.minimum(self.v_max, np.sqrt(self.a_lat_max / kabs))
    failed = dict(
      v=None,
      s=None,
      a=None,
      j=None,
      slack=None,
      duals=None,
      v_upper=self.v_upper.value,
      objective=math.nan,
    )
    try:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        self.problem.solve(
          solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, max_iter=500
        )
    except cp.error.SolverError:
      return dict(failed, status="error")
    status = self.problem.status
    if status not in ("optimal", "optimal_inaccurate"):
      return dict(failed, status=status)
    out = {k: np.array(x.value, np.float64) for k, x in self.vars.items()}
    out["duals"] = {k: np.array(c.dual_value, np.float64) for k, c in self.rows.items()}
    return dict(out, v_upper=self.v_upper.value.copy(), objective=self.problem.value, status=status)


# The fields of ACCParams a ReferenceQP is built for (the others are its cvxpy Parameters).
_FIXED = ("n_steps", "horizon", "v_min", "v_max", "a_lat_max", "w_slack_lin", "w_slack_quad")


@functools.cache
def _reference(fixed: tuple) -> ReferenceQP:
  return ReferenceQP(type("Fixed", (), dict(zip(_FIXED, fixed))))


def reference_for(params) -> ReferenceQP:
  """The (cached) ``ReferenceQP`` of ``params``' fixed fields."""
  return _reference(
    (params.n_steps, *(float(getattr(params, k)) for k in _FIXED if k != "n_steps"))
  )


def solve_reference(v0, a0, v_des, s_safe, kappa, params, tol=1e-10, **overrides):
  """``ReferenceQP.solve`` of the problem with ``params``' fixed fields (see there)."""
  return reference_for(params).solve(v0, a0, v_des, s_safe, kappa, params, tol, **overrides)
