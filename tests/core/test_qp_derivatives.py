"""The one-step QP derivative against the implicit-function derivative of the QP's KKT point.

tests/core/test_relaxed.py checks ``solve_onestep``'s derivative in the filter's parameters
against finite differences (5 %); this checks it, for the parameters and the problem data
(``v_des``, ``s_safe``, ``v0``, ``a0``: ``s_safe`` carries the collision gradients of the
relaxed filter), against the derivative it approximates: the implicit function theorem on the
QP's KKT conditions at the same converged iterate, with a dense solve (docs/qp-derivatives.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.core import tree, velocity_qp
from jax_acc.core.params import ACCParams, VehicleParams

NAMES = ("w_vdes", "w_vterm", "a_min", "a_max", "j_max", "v_des", "s_safe", "v0", "a0")
# m/s of command per full-scale change of each parameter (benchmarks/qp_derivatives.py).
SCALES = np.array([12.5, 5000.0, 3.5, 2.0, 15.0, 10.0, 10.0, 10.0, 3.5])
# The one-step derivative's error against the implicit one (scaled gradient, relative): at most
# 4.9e-3 on the 64 instances of benchmarks/qp_derivatives.py (float64, mu <= 1e-10; p90
# 8.1e-4); 8e-5 to 1.6e-3 on these three, depending on how XLA compiles it (round-off in the
# Riccati solve; docs/qp-derivatives.md).
TOL = 1e-2


def _build(theta, kappa, base):
  p = base.replace(
    w_vdes=theta[0], w_vterm=theta[1], a_min=theta[2], a_max=theta[3], j_max=theta[4]
  )
  return p, velocity_qp.make_problem(theta[7], theta[8], theta[5], theta[6], kappa, p)


def _kkt(z, theta, kappa, base):
  """Stationarity of the Lagrangian in (jerk, t) and complementarity ``y * c = 0``, written
  from the problem statement; ``z = (jerk (N), t (4, N), y (11, N))`` flat."""
  n = base.n_steps
  p, problem = _build(theta, kappa, base)
  x, y = z[: 5 * n], z[5 * n :]

  def lagrangian(x):
    jerk, t = x[:n], x[n:].reshape(4, n)
    s, v, a = velocity_qp.rollout(jerk, problem.v0, problem.a0, p)
    rows = [
      s[1:] - problem.s_safe,
      v[1:] - problem.v_upper,
      p.v_min - v[1:],
      a[1:] - p.a_max - t[0],
      p.a_min - a[1:] - t[1],
      jerk - p.j_max - t[2],
      -p.j_max - jerk - t[3],
    ]
    c = jnp.concatenate([jnp.stack(rows), -t]).ravel()
    cost = p.w_vdes * (v[1] - problem.v_des) ** 2 + p.w_vterm * v[-1] ** 2
    cost += jnp.sum(p.w_slack_lin * t + p.w_slack_quad * t * t)
    return cost + y @ c, c

  stationarity, c = jax.grad(lagrangian, has_aux=True)(x)
  return jnp.concatenate([stationarity, y * c])


def test_onestep_derivative_is_the_implicit_function_derivative():
  """``solve_onestep`` differentiates ``_newton_map`` at the iterate (its wiring, the value
  bit-identical to ``solve``'s, is tested in test_relaxed.py); here that derivative at one
  iterate against the dense implicit-function derivative at the same iterate (one forward
  solve compiled, for the test's time)."""
  # (v0, a0, v_des, s_safe, delta), rounded from instances 0, 3, 5 of the benchmark's: free
  # road, slack-active (a stop within 1.9 m at 5.6 m/s), tight s_safe.
  cases = np.array(
    [
      (8.05, 0.828, 5.153, 8.251, -0.021),
      (5.629, 0.368, 0.608, 1.915, 0.006),
      (8.722, -1.935, 7.075, 16.206, -0.05),
    ]
  )
  with jax.enable_x64(True), pytest.MonkeyPatch.context() as mp:
    # The QP stopped at mu <= 1e-10, as in tests/core/test_relaxed.py.
    mp.setattr(velocity_qp, "_MU_STOP", 1e-10)
    mp.setattr(velocity_qp, "_MU_REL", 0.0)
    mp.setattr(velocity_qp, "_RESIDUAL_STOP", 1e-9)
    base = jax.tree_util.tree_map(jnp.float64, ACCParams(qp_iters=60))
    defaults = [getattr(base, k) for k in NAMES[:5]]
    # theta: NAMES' values; v_des, s_safe, v0, a0 from the cases.
    theta = jnp.asarray([defaults + list(c[[2, 3, 0, 1]]) for c in cases])
    n = base.n_steps

    def both(theta, delta):
      kappa = tree.critical_curvature(delta, VehicleParams.passenger(), base)
      p, problem = _build(theta, kappa, base)
      jerk, t, sigma, y = velocity_qp._iterate(problem, p, None)

      def v1(jerk, theta):
        return velocity_qp.rollout(jerk, theta[7], theta[8], base)[1][1]

      def onestep(theta):
        p, problem = _build(theta, kappa, base)
        return v1(velocity_qp._newton_map((jerk, t, sigma, y), problem, p)[0], theta)

      z = jnp.concatenate([jerk, t.ravel(), y.ravel()])
      dz = -jnp.linalg.solve(
        jax.jacfwd(_kkt, 0)(z, theta, kappa, base), jax.jacfwd(_kkt, 1)(z, theta, kappa, base)
      )
      dv_djerk, dv_dtheta = jax.grad(v1, (0, 1))(jerk, theta)
      return jax.grad(onestep)(theta), dv_djerk @ dz[:n] + dv_dtheta

    # Without XLA's backend optimisations: they took half of the test's time.
    args = (theta, jnp.asarray(cases[:, 4]))
    compiled = (
      jax.jit(jax.vmap(both))
      .lower(*args)
      .compile(compiler_options={"xla_backend_optimization_level": 0})
    )
    got, want = (np.asarray(g) * SCALES for g in compiled(*args))
  err = np.linalg.norm(got - want, axis=1) / np.maximum(np.linalg.norm(want, axis=1), 1.0)
  assert np.all(err <= TOL), err
  # Not vacuous: every command moves with the data, and some parameter other than v0 and a0
  # acts in each.
  assert np.all(np.linalg.norm(want, axis=1) > 1.0), want
  assert np.all(np.max(np.abs(want[:, :7]), axis=1) > 1e-3), want
