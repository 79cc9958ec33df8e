"""Random velocity-QP instances of four kinds: free road, tight s_safe, curvature-limited speed,
slack-active (an early lateral bound below the reachable speed, or a stop that needs more than
a_min)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jax_acc
from jax_acc.core import tree, velocity_qp

KINDS = ("free", "tight", "curvature", "slack")


def make_instances(count, seed=0, params=None, veh=None):
  """Returns a list of dicts (v0, a0, v_des, s_safe, kappa (N+1,), kind)."""
  params = params or jax_acc.ACCParams()
  veh = veh or jax_acc.VehicleParams.passenger()
  rng = np.random.default_rng(seed)
  out = []
  for i in range(count):
    kind = KINDS[i % len(KINDS)]
    v0 = rng.uniform(0.0, 10.0)
    a0 = rng.uniform(-2.0, 1.5)
    v_des = rng.uniform(0.0, 10.0)
    delta = rng.uniform(-0.05, 0.05)
    full = float(np.asarray(tree.build_tree(0.0, v0, veh, params)[1])[-1])
    s_safe = full
    if kind == "tight":
      stop = v0 * v0 / (2 * 3.0) + 0.3 * v0
      s_safe = rng.uniform(0.6, 1.5) * max(stop, 0.2) + 0.1
    elif kind == "curvature":
      delta = rng.choice([-1, 1]) * rng.uniform(0.1, 0.6)
      v0 = rng.uniform(2.0, 8.0)
      s_safe = full if rng.uniform() < 0.5 else rng.uniform(1.0, 2.0) * (v0 * v0 / 6.0 + 0.5)
    elif kind == "slack":
      v0 = rng.uniform(4.0, 10.0)
      if rng.uniform() < 0.5:
        delta = rng.choice([-1, 1]) * rng.uniform(0.3, 0.6)  # lateral bound below v0 early on
        s_safe = full
      else:
        s_safe = rng.uniform(0.35, 0.8) * v0 * v0 / (2 * 3.5) + 0.2  # needs a < a_min
    kappa = np.asarray(tree.critical_curvature(delta, veh, params), np.float64)
    out.append(dict(v0=v0, a0=a0, v_des=v_des, s_safe=s_safe, kappa=kappa, kind=kind, delta=delta))
  return out


def solve_batch(instances, params):
  """jit(vmap) of the solver on float32 instances.

  Returns:
    dict of (instances,) float64 numpy arrays: ``v1``, ``a1`` (the plan's first speed and
    acceleration), ``cost``, ``viol_progress``, ``viol_speed``, ``s_max`` (the plan's largest
    progress).
  """

  def one(v0, a0, v_des, s_safe, kappa):
    problem = velocity_qp.make_problem(v0, a0, v_des, s_safe, kappa, params)
    sol = velocity_qp.solve(problem, params)
    s, v, a = velocity_qp.rollout(sol.jerk, v0, a0, params)
    cost, viol_p, viol_v = velocity_qp.objective(s, v, a, sol.jerk, problem, params)
    return v[1], a[1], cost, viol_p, viol_v, jnp.max(s)

  col = lambda k: jnp.asarray(np.array([d[k] for d in instances]), jnp.float32)
  out = jax.jit(jax.vmap(one))(col("v0"), col("a0"), col("v_des"), col("s_safe"), col("kappa"))
  names = ("v1", "a1", "cost", "viol_progress", "viol_speed", "s_max")
  return {name: np.asarray(x, np.float64) for name, x in zip(names, out)}
