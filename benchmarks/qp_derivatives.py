"""Derivatives of the velocity QP's command: unrolled, one-step, jaxopt implicit, finite differences.

    nice .venv/bin/python benchmarks/qp_derivatives.py [--count 64] [--out FILE]

Needs the ``bench`` and ``test`` extras (jaxopt; cvxpy and Clarabel). On ``--count`` instances of
tests/helpers/qp_instances.py (its ``KINDS``, the same number of each) it computes the gradient of
the commanded speed ``v_1`` with respect to ``NAMES`` (five ``ACCParams`` fields and four problem
data) by

* ``unroll``: reverse mode through the interior point's iterations (``velocity_qp.solve``);
* ``onestep``: one Newton step at the result (``velocity_qp.solve_onestep``);
* ``twostep``: a proposal, written here from velocity_qp's pieces: two Newton steps at the
  result, whose derivative is the one-step derivative plus one step of iterative refinement of
  its linear solve (``v1_twostep``);
* ``jaxopt_lu`` / ``jaxopt_cg``: ``jaxopt.implicit_diff.custom_root`` around the same converged
  iterate, with jaxopt's KKT optimality function of the QP (stationarity and complementarity,
  built by jaxopt from the objective and the inequalities written out below), its linear system
  solved by jaxopt's dense LU or by its default, conjugate gradients on the normal equations
  (``jaxopt_cg``, production setting only);

in two settings: float64 with the QP stopped at mu <= 1e-10 (60 iterations, as in
tests/core/test_relaxed.py), and production float32 (25 iterations, the QP's own stopping rule,
the CPU kernel's forward iterate where it builds). The reference is central differences of an
exact solve (Clarabel through cvxpy, float64, tolerances 1e-12), with a relative step chosen
from a scan on a subset; an instance whose one-sided differences disagree (the active set
changes within the step: the derivative does not exist there) is counted and left out.

Errors are on the scaled gradient (each ``d v_1 / d theta_k`` times ``SCALES[k]``: m/s of
command per full-scale change of the parameter): per instance ``|g - ref| / max(|ref|, 1)``
(relative where the command is sensitive, absolute in m/s where it is pinned by a hard bound);
per parameter ``|g_k - ref_k| / max(|ref_k|, 0.01)``. Times are per instance, the gradient of
``v_1`` over the whole batch under ``jit(vmap(grad))``, after a warm-up run: the fastest call
in up to ``--reps`` rounds that run every method in turn (the same load for all on a shared
machine). Writes ``--out`` (JSON) and prints the tables of docs/qp-derivatives.md.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import importlib.metadata
import json
import os
import platform
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import cvxpy as cp  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

with warnings.catch_warnings():
  warnings.simplefilter("ignore")
  from jaxopt import implicit_diff, linear_solve  # noqa: E402
  from jaxopt._src.implicit_diff import make_kkt_optimality_fun  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from helpers.qp_instances import KINDS, make_instances  # noqa: E402
from helpers.reference_qp import solve_reference  # noqa: E402

import jax_acc  # noqa: E402
from jax_acc.core import velocity_qp  # noqa: E402

NAMES = ("w_vdes", "w_vterm", "a_min", "a_max", "j_max", "v_des", "s_safe", "v0", "a0")
# Full-scale change of each parameter: the ACCParams defaults' magnitudes, v_max for speeds,
# 10 m for s_safe, |a_min| for a0.
SCALES = np.array([12.5, 5000.0, 3.5, 2.0, 15.0, 10.0, 10.0, 10.0, 3.5])
PARAMS = jax_acc.ACCParams()
N = PARAMS.n_steps
METHODS = ("unroll", "onestep", "twostep", "jaxopt_lu", "jaxopt_cg")
# The stop thresholds of the float64 setting (tests/core/test_relaxed.py): at mu <= 1e-10 the
# solution is smooth at the finite-difference step; running on to mu -> 0 makes the KKT system
# too ill-conditioned for its derivative.
TIGHT = {"_MU_STOP": 1e-10, "_MU_REL": 0.0, "_RESIDUAL_STOP": 1e-9}
# jaxopt's default linear solve (CG on the normal equations, tolerance 1e-5) runs in the
# production setting only: its error is that tolerance's in either.
SETTINGS = {
  "float64_tight": dict(dtype=jnp.float64, qp_iters=60, stop=TIGHT, methods=METHODS[:-1]),
  "float32_production": dict(dtype=jnp.float32, qp_iters=PARAMS.qp_iters, stop={}, methods=METHODS),
}
ROWS = (
  "progress",
  "v_upper",
  "v_min",
  "a_max",
  "a_min",
  "j_max",
  "-j_max",
  "slack a_max",
  "slack a_min",
  "slack j_max",
  "slack -j_max",
)


@contextlib.contextmanager
def _stop_rule(stop):
  saved = {k: getattr(velocity_qp, k) for k in stop}
  for k, v in stop.items():
    setattr(velocity_qp, k, v)
  try:
    yield
  finally:
    for k, v in saved.items():
      setattr(velocity_qp, k, v)


# --- the QP as a function of theta -----------------------------------------------------------


def _build(theta, kappa, base):
  p = base.replace(
    w_vdes=theta[0], w_vterm=theta[1], a_min=theta[2], a_max=theta[3], j_max=theta[4]
  )
  return p, velocity_qp.make_problem(theta[7], theta[8], theta[5], theta[6], kappa, p)


def _v1(jerk, theta, p):
  return velocity_qp.rollout(jerk, theta[7], theta[8], p)[1][1]


def v1_library(solve, base):
  """v_1(theta, kappa) through ``solve`` (``velocity_qp.solve`` or ``solve_onestep``)."""

  def f(theta, kappa):
    p, problem = _build(theta, kappa, base)
    return _v1(solve(problem, p).jerk, theta, p)

  return f


def _newton(it, mu_target, problem, params):
  """One full Newton step of the KKT system perturbed to ``sigma y = mu_target`` (held fixed)."""
  jerk, t, sigma, y = it
  c, (_, v, _) = velocity_qp._inequalities(jerk, t, problem, params)
  scaling = velocity_qp._scaling(t, sigma, y, v, problem, params)
  dj, dt, dsig, dy = velocity_qp._direction(t, sigma, y, c + sigma, scaling, mu_target, 0.0, params)
  return jerk + dj, t + dt, sigma + dsig, y + dy


def v1_twostep(base):
  """The proposal: ``solve_onestep`` with two Newton steps at the result (the second one from
  the first's point, to the same target ``sigma y``). The value is the iterate's; the
  derivative is the one-step derivative plus one step of iterative refinement of its linear
  solve (the second step's derivative in the point is ``I - R J``, ``R`` the Riccati solve,
  ``J`` the exact KKT Jacobian)."""
  const = jax.lax.stop_gradient

  def f(theta, kappa):
    p, problem = _build(theta, kappa, base)
    it = velocity_qp._iterate(const(problem), jax.tree_util.tree_map(const, p), None)
    mu_target = it[2] * it[3]
    new = _newton(_newton(it, mu_target, problem, p), mu_target, problem, p)
    return _v1(it[0] + (new[0] - const(new[0])), theta, p)

  return f


def kkt_optimality(base):
  """jaxopt's KKT optimality function of the QP over ``z = (jerk (N), t (4N), y (11N))``.

  The QP over ``x = (jerk, t)``: the objective and the 11 rows of inequalities ``c(x) <= 0``
  (velocity_qp's order: progress, upper and lower speed, soft acceleration and jerk bounds minus
  their slacks, the slack boxes ``-t <= 0``), written from the problem statement; jaxopt adds
  stationarity of the Lagrangian and complementarity ``y * c = 0``.
  """

  def states(x, theta, kappa):
    p, problem = _build(theta, kappa, base)
    jerk, t = x[:N], x[N:].reshape(4, N)
    return p, problem, jerk, t, velocity_qp.rollout(jerk, problem.v0, problem.a0, p)

  def objective(x, args):
    p, problem, _, t, (_, v, _) = states(x, *args)
    track = p.w_vdes * (v[1] - problem.v_des) ** 2 + p.w_vterm * v[-1] ** 2
    return track + jnp.sum(p.w_slack_lin * t + p.w_slack_quad * t * t)

  def inequalities(x, args):
    p, problem, jerk, t, (s, v, a) = states(x, *args)
    rows = [
      s[1:] - problem.s_safe,
      v[1:] - problem.v_upper,
      p.v_min - v[1:],
      a[1:] - p.a_max - t[0],
      p.a_min - a[1:] - t[1],
      jerk - p.j_max - t[2],
      -p.j_max - jerk - t[3],
    ]
    return jnp.concatenate([jnp.stack(rows), -t]).ravel()

  kkt = make_kkt_optimality_fun(objective, None, inequalities)

  def optimality(z, theta, kappa):
    r = kkt((z[: 5 * N], None, z[5 * N :]), (theta, kappa), None, (theta, kappa))
    return jnp.concatenate([r[0], r[2]])  # stationarity, complementarity

  return optimality


def v1_jaxopt(base, solve):
  """v_1 at the interior point's iterate, differentiated by jaxopt's implicit differentiation."""

  @implicit_diff.custom_root(kkt_optimality(base), solve=solve)
  def kkt_point(z0, theta, kappa):
    del z0
    p, problem = _build(theta, kappa, base)
    jerk, t, _, y = velocity_qp._iterate(problem, p, None)
    return jnp.concatenate([jerk, t.ravel(), y.ravel()])

  def f(theta, kappa):
    z = kkt_point(jnp.zeros(16 * N, theta.dtype), theta, kappa)
    p, _ = _build(theta, kappa, base)
    return _v1(z[:N], theta, p)

  return f


def diagnostics(base):
  """Per instance: v_1, filter convergence, and the active rows (dual > slack) of the iterate."""

  def f(theta, kappa):
    p, problem = _build(theta, kappa, base)
    jerk, _, sigma, y = velocity_qp._iterate(problem, p, None)
    s, v, a = velocity_qp.rollout(jerk, problem.v0, problem.a0, p)
    cost, viol_p, viol_v = velocity_qp.objective(s, v, a, jerk, problem, p)
    gap = velocity_qp.N_ROWS * N * jnp.mean(sigma * y)
    converged = (
      (viol_p <= p.qp_tol_progress)
      & (viol_v <= p.qp_tol_speed)
      & (gap <= p.qp_tol_gap * (1.0 + jnp.abs(cost)))
      & jnp.all(jnp.isfinite(v))
    )
    return v[1], converged, y > sigma

  return f


# --- reference: Clarabel through cvxpy, float64 --------------------------------------------


class Reference:
  """The QP of tests/helpers/reference_qp.py with cvxpy Parameters (compiled once), returning
  v_1 and the active rows in velocity_qp's order."""

  def __init__(self, params):
    n, ts = params.n_steps, float(params.horizon) / params.n_steps
    self.par = {k: cp.Parameter(nonneg=k.startswith("w_")) for k in NAMES}
    self.v_upper = cp.Parameter(n)
    par = self.par
    j, e, t = cp.Variable(n), cp.Variable(), cp.Variable((4, n))
    s, v, a = cp.Variable(n + 1), cp.Variable(n + 1), cp.Variable(n + 1)
    # Rows as ``lhs <= rhs``, so that each dual is that of ``lhs - rhs <= 0``.
    self.rows = [
      s[1:] <= par["s_safe"],
      v[1:] <= self.v_upper,
      float(params.v_min) <= v[1:],
      a[1:] <= par["a_max"] + t[0],
      par["a_min"] - t[1] <= a[1:],
      j <= par["j_max"] + t[2],
      -par["j_max"] - t[3] <= j,
      -t <= 0,
    ]
    self.lhs_minus_rhs = [
      s[1:] - par["s_safe"],
      v[1:] - self.v_upper,
      float(params.v_min) - v[1:],
      a[1:] - par["a_max"] - t[0],
      par["a_min"] - t[1] - a[1:],
      j - par["j_max"] - t[2],
      -par["j_max"] - t[3] - j,
      -t,
    ]
    dynamics = [
      s[0] == 0,
      v[0] == par["v0"],
      a[0] == par["a0"],
      s[1:] == s[:-1] + ts * v[:-1] + ts**2 / 2 * a[:-1] + ts**3 / 6 * j,
      v[1:] == v[:-1] + ts * a[:-1] + ts**2 / 2 * j,
      a[1:] == a[:-1] + ts * j,
      e == v[1] - par["v_des"],
    ]
    cost = (
      par["w_vdes"] * cp.square(e)
      + par["w_vterm"] * cp.square(v[n])
      + float(params.w_slack_lin) * cp.sum(t)
      + float(params.w_slack_quad) * cp.sum_squares(t)
    )
    self.problem = cp.Problem(cp.Minimize(cost), dynamics + self.rows)
    assert self.problem.is_dpp()
    self.v, self.a_lat_max, self.v_max = v, float(params.a_lat_max), float(params.v_max)
    self.relaxed = 0  # solves that fell back to tolerances 1e-10

  def solve(self, theta, kappa, active=False):
    for k, x in zip(NAMES, theta):
      self.par[k].value = float(x)
    kabs = np.maximum(np.abs(np.asarray(kappa, np.float64)[1:]), 1e-9)
    self.v_upper.value = np.minimum(self.v_max, np.sqrt(self.a_lat_max / kabs))
    # Tolerances 1e-12; where Clarabel cannot reach them (a few perturbed instances), 1e-10.
    for tol in (1e-12, 1e-10):
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        self.problem.solve(
          solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, max_iter=500
        )
      if self.problem.status == "optimal":
        break
      self.relaxed += 1
    if self.problem.status != "optimal":
      return (np.nan, None) if active else np.nan
    v1 = float(self.v.value[1])
    if not active:
      return v1
    dual = np.concatenate([np.atleast_2d(c.dual_value) for c in self.rows])
    slack = -np.concatenate([np.atleast_2d(g.value) for g in self.lhs_minus_rhs])
    return v1, (dual > slack, np.maximum(dual, slack))


def finite_differences(ref, theta, kappa, rel_step, v1_0):
  """Central, forward and backward differences of v_1, each (9,), relative step ``rel_step``."""
  plus, minus = np.empty(len(NAMES)), np.empty(len(NAMES))
  for k in range(len(NAMES)):
    h = rel_step * SCALES[k]
    for sign, out in ((1.0, plus), (-1.0, minus)):
      th = theta.copy()
      th[k] += sign * h
      out[k] = ref.solve(th, kappa)
  h = rel_step * SCALES
  return (plus - minus) / (2 * h), (plus - v1_0) / h, (v1_0 - minus) / h


# --- statistics ------------------------------------------------------------------------------


def _quantiles(x):
  x = np.asarray(x, np.float64)
  if x.size == 0:
    return dict(median=None, p90=None, max=None)
  return dict(median=float(np.median(x)), p90=float(np.quantile(x, 0.9)), max=float(np.max(x)))


def errors(grad, ref):
  """Per-instance and per-parameter errors of scaled gradients (see the module docstring)."""
  d, r = grad * SCALES, ref * SCALES
  per_instance = np.linalg.norm(d - r, axis=1) / np.maximum(np.linalg.norm(r, axis=1), 1.0)
  per_param = np.abs(d - r) / np.maximum(np.abs(r), 0.01)
  return per_instance, per_param


def _interleaved_times(fns, args, rounds, budget=15.0):
  """Seconds per call of each compiled ``fns[name](*args)``: the fastest call of up to
  ``rounds`` rounds that run every function in turn, so that all see the same load on a
  shared machine (fewer rounds, at least two, where they pass ``budget`` seconds). In a round
  a function runs often enough to take 0.1 s."""
  once = {}
  for name, fn in fns.items():
    jax.block_until_ready(fn(*args))  # compiles, if not yet
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    once[name] = time.perf_counter() - t0
  best, spent = dict(once), 0.0
  for r in range(rounds):
    for name, fn in fns.items():
      for _ in range(max(1, int(0.1 / once[name]))):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        elapsed = time.perf_counter() - t0
        best[name] = min(best[name], elapsed)
        spent += elapsed
    if r >= 1 and spent > budget:
      break
  return best


def _machine():
  return dict(
    platform=platform.platform(),
    processor=platform.processor() or platform.machine(),
    cpu_count=os.cpu_count(),
    loadavg=list(os.getloadavg()),
    shared="2 cores shared with other jobs during the run: times are indicative",
    python=platform.python_version(),
    **{
      k: importlib.metadata.version(k)
      for k in ("jax", "jaxlib", "jaxopt", "numpy", "cvxpy", "clarabel")
    },
  )


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--count", type=int, default=64)
  parser.add_argument("--seed", type=int, default=5)
  parser.add_argument("--scan", type=int, default=12, help="instances of the step scan")
  parser.add_argument("--steps", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5])
  parser.add_argument("--reps", type=int, default=5, help="timing rounds")
  parser.add_argument("--out", default="benchmarks/results/qp_derivatives.json")
  args = parser.parse_args(argv)
  t_start = time.perf_counter()
  machine = _machine()

  instances = make_instances(args.count, seed=args.seed)
  kinds = np.array([d["kind"] for d in instances])
  theta = np.array(
    [[getattr(PARAMS, k) for k in NAMES[:5]] + [d[k] for k in NAMES[5:]] for d in instances]
  )
  kappa = np.array([d["kappa"] for d in instances])

  # Reference: the step scan, then central differences at the chosen step.
  ref = Reference(PARAMS)
  t0 = time.perf_counter()
  base = [ref.solve(th, ka, active=True) for th, ka in zip(theta, kappa)]
  v1_ref = np.array([b[0] for b in base])
  ref_ok = np.isfinite(v1_ref)
  # The parametrised problem is the tests' reference problem: v_1 on the first 8 instances.
  same = max(
    abs(
      v1_ref[i]
      - solve_reference(
        *(instances[i][k] for k in ("v0", "a0", "v_des", "s_safe", "kappa")), PARAMS
      )["v"][1]
    )
    for i in range(min(8, args.count))
  )
  scan_idx = [i for i in range(args.count) if ref_ok[i]][: args.scan]
  scan = {
    h: np.array([finite_differences(ref, theta[i], kappa[i], h, v1_ref[i])[0] for i in scan_idx])
    for h in args.steps
  }
  scan_ok = np.all([np.all(np.isfinite(fd), axis=1) for fd in scan.values()], axis=0)
  agreement = {}
  for h_big, h_small in zip(args.steps, args.steps[1:]):
    per, _ = errors(scan[h_big][scan_ok], scan[h_small][scan_ok])
    agreement[f"{h_big:g} vs {h_small:g}"] = _quantiles(per)
  # The larger step of the best-agreeing pair (less round-off from the solver's tolerance).
  pairs = list(zip(args.steps, args.steps[1:]))
  best = min(
    range(len(pairs)), key=lambda i: agreement[f"{pairs[i][0]:g} vs {pairs[i][1]:g}"]["p90"]
  )
  step = pairs[best][0]
  central, kink = np.full((args.count, len(NAMES)), np.nan), np.zeros(args.count, bool)
  for i in range(args.count):
    if not ref_ok[i]:
      continue
    c, fwd, bwd = finite_differences(ref, theta[i], kappa[i], step, v1_ref[i])
    central[i] = c
    kink[i] = errors(fwd[None], bwd[None])[0][0] > 1e-3
  ref_ok &= np.all(np.isfinite(central), axis=1)
  t_ref = time.perf_counter() - t0
  ref_active = [b[1] for b in base]
  weak = np.array([a is not None and bool(np.any(a[1] < 1e-5)) for a in ref_active])
  print(
    f"reference: {int(ref_ok.sum())}/{args.count} solved, step {step:g} x scale "
    f"(scan {agreement}), {int(kink.sum())} kinks, {time.perf_counter() - t0:.0f} s",
    flush=True,
  )

  results = dict(
    command=" ".join(
      ["nice .venv/bin/python benchmarks/qp_derivatives.py", *(argv or sys.argv[1:])]
    ),
    date=datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
    machine=machine,
    instances=dict(
      count=args.count, seed=args.seed, kinds={k: int(np.sum(kinds == k)) for k in KINDS}
    ),
    parameters=dict(names=list(NAMES), scales=SCALES.tolist()),
    reference=dict(
      solver="Clarabel 1e-12 via cvxpy (float64), central differences",
      step_scan=agreement,
      rel_step=step,
      max_v1_difference_to_reference_qp=float(same),
      solved=int(ref_ok.sum()),
      solves_at_tolerance_1e_10=ref.relaxed,
      kinks=int(kink.sum()),
      weakly_active_row=int(weak.sum()),
      seconds=round(t_ref, 1),
    ),
    settings={},
  )

  for setting, cfg in SETTINGS.items():
    dtype = cfg["dtype"]
    base_params = jax.tree_util.tree_map(
      lambda x: jnp.asarray(x, dtype), PARAMS.replace(qp_iters=cfg["qp_iters"])
    )
    th, ka = jnp.asarray(theta, dtype), jnp.asarray(kappa, dtype)
    out = dict(methods={})
    with _stop_rule(cfg["stop"]):
      v1, converged, active = jax.jit(jax.vmap(diagnostics(base_params)))(th, ka)
      fns = {
        "unroll": lambda: v1_library(velocity_qp.solve, base_params),
        "onestep": lambda: v1_library(velocity_qp.solve_onestep, base_params),
        "twostep": lambda: v1_twostep(base_params),
        "jaxopt_lu": lambda: v1_jaxopt(base_params, linear_solve.solve_lu),
        "jaxopt_cg": lambda: v1_jaxopt(base_params, linear_solve.solve_normal_cg),
      }
      grads, compiled = {}, {}
      for name in cfg["methods"]:
        t0 = time.perf_counter()
        compiled[name] = jax.jit(jax.vmap(jax.grad(fns[name]())))
        grads[name] = np.asarray(compiled[name](th, ka), np.float64)  # compiles
        print(f"{setting} {name}: compiled in {time.perf_counter() - t0:.0f} s", flush=True)
      compiled["value"] = jax.jit(jax.vmap(v1_library(velocity_qp.solve, base_params)))
      times = _interleaved_times(compiled, (th, ka), args.reps)
      for name in cfg["methods"]:
        out["methods"][name] = dict(ms_per_instance=times[name] / args.count * 1e3)
    converged = np.asarray(converged)
    active = np.asarray(active)
    # Active rows that differ from Clarabel's, on rows that Clarabel resolves clearly (dual or
    # slack above 1e-3): an interior point stopped at mu cannot classify rows within ~mu of
    # the boundary, and a weakly active row is either.
    rows_differ = np.array(
      [
        (active[i] != ref_active[i][0]) & (ref_active[i][1] > 1e-3)
        if ref_active[i] is not None
        else np.zeros_like(active[i])
        for i in range(args.count)
      ]
    )
    differs = np.any(rows_differ, axis=(1, 2))
    used = converged & ref_ok & ~kink
    out.update(
      value_ms_per_instance=times["value"] / args.count * 1e3,
      converged=int(converged.sum()),
      used=int(used.sum()),
      v1_error_max=float(np.max(np.abs(np.asarray(v1, np.float64) - v1_ref)[converged & ref_ok])),
      active_set_differs=float(np.mean(differs[used])),
      differing_rows={
        r: int(rows_differ[used][:, j].sum())
        for j, r in enumerate(ROWS)
        if rows_differ[used][:, j].any()
      },
    )
    for name in cfg["methods"]:
      g = grads[name]
      finite = np.all(np.isfinite(g), axis=1)
      per_inst, per_param = errors(np.where(np.isfinite(g), g, 0.0), central)
      ok = used & finite
      m = out["methods"][name]
      m.update(
        non_finite=float(np.mean(~finite[used])),
        error=_quantiles(per_inst[ok]),
        error_per_kind={k: _quantiles(per_inst[ok & (kinds == k)]) for k in KINDS},
        error_per_parameter={p: _quantiles(per_param[ok, j]) for j, p in enumerate(NAMES)},
        error_active_set_differs=_quantiles(per_inst[ok & differs]),
      )
    lu = grads["jaxopt_lu"]
    out["vs_jaxopt_lu"] = {
      k: _quantiles(errors(grads[k], lu)[0][used]) for k in ("onestep", "twostep")
    }
    results["settings"][setting] = out

  results["wall_seconds"] = round(time.perf_counter() - t_start, 1)
  results["machine"]["loadavg_end"] = list(os.getloadavg())
  os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(results, f, indent=1)
  print_tables(results)
  return 0


def _fmt(x):
  return "-" if x is None else f"{x:.1e}"


def print_tables(results):
  print("\n| setting | method | error median | p90 | max | non-finite | ms / instance |")
  print("|---|---|---|---|---|---|---|")
  for setting, out in results["settings"].items():
    for name, m in out["methods"].items():
      e = m["error"]
      print(
        f"| {setting} | {name} | {_fmt(e['median'])} | {_fmt(e['p90'])} | {_fmt(e['max'])} "
        f"| {m['non_finite']:.0%} | {m['ms_per_instance']:.3g} |"
      )
    print(f"| {setting} | (value only) | | | | | {out['value_ms_per_instance']:.3g} |")
  for setting, out in results["settings"].items():
    print(
      f"\n{setting}: {out['converged']} converged, {out['used']} used; active set differs from "
      f"Clarabel's in {out['active_set_differs']:.0%}; max |v_1 - exact| "
      f"{out['v1_error_max']:.1e}; against jaxopt_lu: {out['vs_jaxopt_lu']}; differing rows "
      f"{out['differing_rows']}"
    )
    print("| method | " + " | ".join(NAMES) + " |")
    print("|---|" + "---|" * len(NAMES))
    for name, m in out["methods"].items():
      cells = [_fmt(m["error_per_parameter"][p]["p90"]) for p in NAMES]
      print(f"| {name} (p90) | " + " | ".join(cells) + " |")
  print(f"\n({results['wall_seconds']:.0f} s)")


if __name__ == "__main__":
  sys.exit(main())
