"""An independent float64 reference of the MPC baseline's nonlinear program (numpy + scipy SLSQP).

Written from the authors' formulation (docs/method.md, "The MPC baseline") without using
``jax_acc``: forward-Euler CoM kinematic bicycle, the authors' cost, hard input and steering bounds,
and the soft ellipse constraints of the 4 ego discs with explicit slack variables ``t >= 0`` (cost
``c1 t + c2 t^2``). Gradients are exact (forward sensitivities of the rollout). SLSQP is a local
method, like the solver under test.

Constraints that no plan can violate are dropped to keep SLSQP small: stage i's CoM stays within
``|v0| t_i + max|a| t_i^2 / 2`` (Euler sum) of the start, so a disc cannot reach an ellipse whose
centre is farther than that plus the disc offset plus the ellipse's larger semi-axis.

Plain numpy data in and out (dicts of floats and lists), so the solves can run in worker
processes (``solve_cold``, ``solve_from``).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize


def _derivative_and_jacobian(x, veh):
  """f = (x', y', theta') and d f / d state (3, 5) at one state."""
  _, _, th, de, v = x
  wheelbase = veh["lf"] + veh["lr"]
  tb = veh["lr"] * np.tan(de) / wheelbase
  beta = np.arctan(tb)
  dbeta = (veh["lr"] / wheelbase) / np.cos(de) ** 2 / (1.0 + tb * tb)
  c, s = np.cos(th + beta), np.sin(th + beta)
  f = np.array([v * c, v * s, v * np.sin(beta) / veh["lr"]])
  jac = np.zeros((3, 5))
  jac[:, 2] = [-v * s, v * c, 0.0]
  jac[:, 3] = [-v * s * dbeta, v * c * dbeta, v * np.cos(beta) * dbeta / veh["lr"]]
  jac[:, 4] = [c, s, np.sin(beta) / veh["lr"]]
  return f, jac


def rollout(x0, u, veh, t_s):
  """States (N+1, 5) and sensitivities d state / d u (N+1, 5, 2N), u flattened row-major."""
  n = u.shape[0]
  states = np.zeros((n + 1, 5))
  states[0] = x0
  sens = np.zeros((n + 1, 5, 2 * n))
  for i in range(n):
    f, jac = _derivative_and_jacobian(states[i], veh)
    states[i + 1, :3] = states[i, :3] + t_s * f
    states[i + 1, 3] = states[i, 3] + t_s * u[i, 0]
    states[i + 1, 4] = states[i, 4] + t_s * u[i, 1]
    a_mat = np.eye(5)
    a_mat[:3] += t_s * jac
    sens[i + 1] = a_mat @ sens[i]
    sens[i + 1, 3, 2 * i] += t_s
    sens[i + 1, 4, 2 * i + 1] += t_s
  return states, sens


def disc_offsets(veh, p):
  length = veh["front_overhang"] + veh["rear_overhang"]
  return np.asarray(p["disc_positions"]) * length - veh["rear_overhang"]


def ellipse_constraints(states, boxes, veh, p):
  """h (S, K, D) of the scaled ellipse inequality and dh / d(x, y, theta) (S, K, D, 3)."""
  radius = p["disc_radius_scale"] * veh["width"] / 2.0
  offs = disc_offsets(veh, p)
  th = states[:, 2]
  heading = np.stack([np.cos(th), np.sin(th)], -1)[:, None, :]  # (S, 1, 2)
  normal = np.stack([-np.sin(th), np.cos(th)], -1)[:, None, :]
  centres = states[:, None, :2] + offs[None, :, None] * heading  # (S, D, 2)
  d_centres = offs[None, :, None] * normal  # d/dtheta
  hs, gs = [], []
  for cx, cy, yaw, length, width in np.asarray(boxes, float).reshape(-1, 5):
    semi_a, semi_b = length / 2 + radius, width / 2 + radius
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    e = (centres - np.array([cx, cy])) @ rot  # R' (p - c)
    h = 1.0 - (e[..., 0] / semi_a) ** 2 - (e[..., 1] / semi_b) ** 2
    grad_e = np.stack([-2 * e[..., 0] / semi_a**2, -2 * e[..., 1] / semi_b**2], -1)
    grad_p = grad_e @ rot.T
    grad_th = np.sum(grad_p * d_centres, -1)
    hs.append(h)
    gs.append(np.concatenate([grad_p, grad_th[..., None]], -1))
  if not hs:
    return np.zeros((len(states), 0, len(offs))), np.zeros((len(states), 0, len(offs), 3))
  return np.stack(hs, 1), np.stack(gs, 1)


def _weights(p):
  n = p["n_steps"]
  i = np.arange(n + 1)
  return np.where((i >= 1) & (i <= n - 1), np.exp(-p["discount"] * (i - 1.0)), 0.0)


def plan_cost(u, x0, boxes, v_op, delta_op, veh, p):
  """Exact objective (soft penalties at their optimal slacks) and max violation of a plan."""
  t_s = p["horizon"] / p["n_steps"]
  states, _ = rollout(np.asarray(x0, float), np.asarray(u, float), veh, t_s)
  om = _weights(p)
  cost = np.sum(p["w_ddelta"] * u[:, 0] ** 2 + p["w_a"] * u[:, 1] ** 2)
  cost += np.sum(
    om * (p["w_delta"] * (states[:, 3] - delta_op) ** 2 + p["w_v"] * (states[:, 4] - v_op) ** 2)
  )
  cost += p["w_vterm"] * states[-1, 4] ** 2
  h, _ = ellipse_constraints(states[1:], boxes, veh, p)
  excess = np.maximum(h, 0.0)
  cost += np.sum(p["w_slack_lin"] * excess + p["w_slack_quad"] * excess**2)
  return float(cost), float(excess.max(initial=0.0)), states


def cold_guess(x0, delta_op, veh, p):
  """Steer toward the operator's angle at the rate limit, zero acceleration."""
  n, t_s = p["n_steps"], p["horizon"] / p["n_steps"]
  target = np.clip(delta_op, -veh["delta_max"], veh["delta_max"]) - x0[3]
  reach = p["ddelta_max"] * t_s * np.arange(n + 1)
  path = np.clip(target, -reach, reach)
  return np.stack([np.diff(path) / t_s, np.zeros(n)], -1)


def solve_reference(instance, veh, p, u_init, maxiter=500):
  """SLSQP on the soft-constrained NLP from ``u_init`` (N, 2).

  Args:
    instance: dict with ``x0`` (5,) world state, ``v_op``, ``delta_op``, ``boxes`` (K, 5) (valid
      obstacles only).

  Returns:
    dict: ``inputs`` (N, 2), ``cost``, ``max_violation``, ``status``, ``nit``.
  """
  x0 = np.asarray(instance["x0"], float)
  v_op, delta_op = float(instance["v_op"]), float(instance["delta_op"])
  boxes = np.asarray(instance["boxes"], float).reshape(-1, 5)
  n = p["n_steps"]
  t_s = p["horizon"] / n
  k_obs, n_disc = len(boxes), len(p["disc_positions"])
  om = _weights(p)

  steps = np.arange(n)
  reach = (
    abs(x0[4]) * t_s * (steps + 1)
    + max(p["a_max"], -p["a_min"]) * t_s * t_s * steps * (steps + 1) / 2
  )
  radius = p["disc_radius_scale"] * veh["width"] / 2
  if k_obs:
    dist = np.hypot(boxes[:, 0] - x0[0], boxes[:, 1] - x0[1])
    semi = np.maximum(boxes[:, 3], boxes[:, 4]) / 2 + radius
    offset = np.max(np.abs(disc_offsets(veh, p)))
    near = dist[None, :] - semi[None, :] - offset <= reach[:, None] + 1e-6  # (N, K)
  else:
    near = np.zeros((n, 0), bool)
  keep = np.repeat(near[:, :, None], n_disc, axis=2).reshape(-1)
  n_soft = int(keep.sum())
  cache = {}

  def evaluate(z):
    key = z.tobytes()
    if key not in cache:
      cache.clear()
      u = z[: 2 * n].reshape(n, 2)
      states, sens = rollout(x0, u, veh, t_s)
      h, g = ellipse_constraints(states[1:], boxes, veh, p)
      cache[key] = (u, states, sens, h, g)
    return cache[key]

  def objective(z):
    u, states, sens, _, _ = evaluate(z)
    t = z[2 * n :]
    cost = np.sum(p["w_ddelta"] * u[:, 0] ** 2 + p["w_a"] * u[:, 1] ** 2)
    cost += np.sum(
      om * (p["w_delta"] * (states[:, 3] - delta_op) ** 2 + p["w_v"] * (states[:, 4] - v_op) ** 2)
    )
    cost += p["w_vterm"] * states[-1, 4] ** 2
    cost += np.sum(p["w_slack_lin"] * t + p["w_slack_quad"] * t * t)
    gx = np.zeros((n + 1, 5))
    gx[:, 3] = 2 * om * p["w_delta"] * (states[:, 3] - delta_op)
    gx[:, 4] = 2 * om * p["w_v"] * (states[:, 4] - v_op)
    gx[-1, 4] += 2 * p["w_vterm"] * states[-1, 4]
    gu = np.einsum("ni,nij->j", gx, sens)
    gu += np.stack([2 * p["w_ddelta"] * u[:, 0], 2 * p["w_a"] * u[:, 1]], -1).reshape(-1)
    return cost, np.concatenate([gu, p["w_slack_lin"] + 2 * p["w_slack_quad"] * t])

  def constraints(z):  # all >= 0
    _, states, _, h, _ = evaluate(z)
    t = z[2 * n :]
    return np.concatenate(
      [t - h.reshape(-1)[keep], veh["delta_max"] - states[1:, 3], veh["delta_max"] + states[1:, 3]]
    )

  def constraints_jac(z):
    _, _, sens, _, g = evaluate(z)
    jac_h = np.einsum("nkdi,nij->nkdj", g, sens[1:, :3, :]).reshape(-1, 2 * n)[keep]
    jac_d = sens[1:, 3, :]
    return np.concatenate(
      [
        np.concatenate([-jac_h, np.eye(n_soft)], 1),
        np.concatenate([-jac_d, np.zeros((n, n_soft))], 1),
        np.concatenate([jac_d, np.zeros((n, n_soft))], 1),
      ],
      0,
    )

  u_init = np.asarray(u_init, float)
  states0, _ = rollout(x0, u_init, veh, t_s)
  h0, _ = ellipse_constraints(states0[1:], boxes, veh, p)
  z0 = np.concatenate([u_init.reshape(-1), np.maximum(h0.reshape(-1)[keep], 0.0)])
  bounds = [(-p["ddelta_max"], p["ddelta_max"]), (p["a_min"], p["a_max"])] * n + [
    (0.0, None)
  ] * n_soft
  res = minimize(
    objective,
    z0,
    jac=True,
    method="SLSQP",
    bounds=bounds,
    constraints=[dict(type="ineq", fun=constraints, jac=constraints_jac)],
    options=dict(maxiter=maxiter, ftol=1e-10),
  )
  u = res.x[: 2 * n].reshape(n, 2)
  u = np.stack(
    [np.clip(u[:, 0], -p["ddelta_max"], p["ddelta_max"]), np.clip(u[:, 1], p["a_min"], p["a_max"])],
    -1,
  )
  cost, violation, states = plan_cost(u, x0, boxes, v_op, delta_op, veh, p)
  return dict(
    inputs=u,
    states=states,
    cost=cost,
    max_violation=violation,
    status=int(res.status),
    nit=int(res.nit),
  )


def solve_cold(args):
  """Worker: SLSQP from the cold guess (steer toward the operator's angle, zero acceleration)."""
  instance, veh, p = args
  x0 = np.asarray(instance["x0"], float)
  return solve_reference(instance, veh, p, cold_guess(x0, float(instance["delta_op"]), veh, p))


def solve_from(args):
  """Worker: SLSQP from a given input sequence (N, 2)."""
  instance, veh, p, u_start = args
  return solve_reference(instance, veh, p, u_start)
