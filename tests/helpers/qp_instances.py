"""Random velocity-QP instances in kinds, each built so that one part of the problem decides the
optimum (``KINDS``), and the test of that: the active set of an exact solution (``active_set``)
and what each kind must show in it (``COVERS``).

The QP (jax_acc.core.velocity_qp): minimise ``w_vdes (v_1 - v_des)^2 + w_vterm v_N^2`` plus the
slack cost of the soft bounds ``a_min <= a_n <= a_max`` and ``|j_n| <= j_max``, subject to the
hard bounds ``s_n <= s_safe`` (progress) and ``v_min <= v_n <= v_upper_n`` (``v_upper`` the
lateral limit ``sqrt(a_lat_max / |kappa_n|)`` below ``v_max``). With the default weights the
command ``v_1 = v_0 + t a_0 + t^2/2 j_0`` moves only with ``j_0``, whose slack cost (50 per
m/s^3) outweighs the tracking term's pull (about 0.03 (v_des - v_1) per m/s^3): so the soft
bounds are only violated where something harder forces it (the terminal speed, a hard bound, or
a starting acceleration beyond a bound), and the kinds are built from those causes:

* ``free``: nothing active (no slack, no hard bound binding; ``j_0`` may be at ``+-j_max``,
  the command moving toward ``v_des`` as fast as the jerk bound allows): slow, nearly
  straight, far from any obstacle; the plan stops within the horizon inside every bound.
* ``terminal``: straight road at 8-10 m/s: stopping within the 2 s horizon needs more than
  ``a_min``, and the optimum trades that slack against ``w_vterm v_N^2`` (``|v_N|`` about 0.1
  m/s: the terminal weight decides it).
* ``braking``: at 7.2-7.6 m/s (``a_min`` stops 7 m/s within the horizon), already braking
  beyond ``a_min`` at about the deceleration that stops, ``v_des`` a little below the speed at
  stage 1: ``a_min`` slack at every stage, ``v_N`` about 0.1 m/s, and ``j_0`` inside its bounds,
  where the tracking term balances the slack cost of stage 1: ``v_1`` moves with ``w_vdes`` and
  ``w_vterm``. (Elsewhere the tracking term's pull, small against the slack costs, holds ``j_0``
  at a jerk bound or lets ``v_1`` reach ``v_des``, and ``v_1`` does not move with ``w_vdes``.)
* ``a_min``: a tight ``s_safe`` that needs more than ``a_min`` (and no more jerk than
  ``j_max``, ``a_0`` already near ``a_min``): ``a_min`` slack and the progress bound.
* ``a_max``: accelerating above ``a_max`` (``a_0`` in [2.9, 4]) with ``v_des`` ahead:
  ``a_max`` slack alone.
* ``a_min_limit``: braking about as hard as ``a_min`` at 5-6.5 m/s, ``v_des`` far below: the
  command brakes as hard as the acceleration bound allows without slack, ``a_1 = a_min`` with
  ``j_0`` inside its bounds (``v_1`` moves with ``a_min``: ``dv_1/da_min = t/2``).
* ``a_max_limit``: accelerating at about ``a_max`` from below 3 m/s, ``v_des`` far above:
  ``a_1 = a_max`` without slack (``dv_1/da_max = t/2``).
* ``j_max``: nearly stopped and still braking hard: ``v_n >= v_min`` needs a jerk above
  ``j_max`` (slack) to end the braking.
* ``-j_max``: accelerating just below the lateral limit of a sharp turn: a jerk below
  ``-j_max`` (slack) ends the acceleration in time.
* ``progress``: ``s_safe`` between the shortest stop within the bounds and the stop after full
  jerk ``j_0 = j_max``, with ``v_des`` ahead: the progress bound holds ``j_0`` (and the command)
  back, without slack.
* ``lateral``: at the lateral limit of a sharp turn with ``v_des`` above it: ``v_1`` is the
  limit, without slack.
* ``emergency_stop``, ``emergency_turn``: emergency stops, slack-heavy: ``s_safe`` far too
  short for ``a_min``, or a lateral limit far below ``v_0`` early on; several soft bounds at once,
  slacks up to thousands of m/s^2 (or m/s^3), the command set by the hard bound.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jax_acc
from jax_acc.core import tree, velocity_qp

KINDS = (
  "free",
  "terminal",
  "braking",
  "a_min",
  "a_max",
  "a_min_limit",
  "a_max_limit",
  "j_max",
  "-j_max",
  "progress",
  "lateral",
  "emergency_stop",
  "emergency_turn",
)
#: The soft bounds (their slack rows), as in helpers.reference_qp.SOFT_BOUNDS.
SOFT = ("a_max", "a_min", "j_max", "-j_max")
#: ``active_set``'s thresholds: a slack above ``SLACK_TOL`` (m/s^2 or m/s^3), a multiplier of a
#: hard bound above ``DUAL_TOL`` (Clarabel solves to 1e-10), ``|v_N|`` above ``V_N_TOL`` m/s,
#: ``|j_0|`` within ``J_0_TOL`` m/s^3 of ``j_max``.
SLACK_TOL, DUAL_TOL, V_N_TOL, J_0_TOL = 1e-6, 1e-6, 1e-2, 1e-3


def _soft(active):
  return active & set(SOFT)


#: What each kind's exact optimum must show, a predicate of its ``active_set``.
COVERS = {
  "free": lambda s: not s - {"j_0"},
  "terminal": lambda s: "v_N" in s and _soft(s) == {"a_min"},
  "braking": lambda s: _soft(s) == {"a_min"} and "v_N" in s and "j_0" not in s,
  "a_min": lambda s: _soft(s) == {"a_min"} and "progress" in s,
  "a_max": lambda s: _soft(s) == {"a_max"},
  "a_min_limit": lambda s: s == {"a_1"},
  "a_max_limit": lambda s: s == {"a_1"},
  "j_max": lambda s: _soft(s) == {"j_max"},
  "-j_max": lambda s: _soft(s) == {"-j_max"},
  "progress": lambda s: not _soft(s) and "progress" in s,
  "lateral": lambda s: not _soft(s) and "v_upper" in s,
  "emergency_stop": lambda s: len(_soft(s)) >= 2 and "progress" in s,
  "emergency_turn": lambda s: len(_soft(s)) >= 2 and "v_upper" in s,
}


def active_set(ref, params=None) -> frozenset:
  """The parts of an exact solution (``helpers.reference_qp.solve_reference``) that bind: the
  soft bounds with slack (``SOFT``), the hard rows with a positive multiplier (``progress``,
  ``v_upper``, ``v_min``), ``v_N`` where the terminal speed is clearly nonzero, ``j_0`` where
  the first jerk (the command's) is at or beyond ``+-j_max``, and ``a_1`` where the command's
  acceleration is at ``a_min`` or ``a_max`` (within ``SLACK_TOL``)."""
  params = params or jax_acc.ACCParams()
  out = {k for k, x in zip(SOFT, np.max(ref["slack"], axis=1)) if x > SLACK_TOL}
  out |= {k for k in ("progress", "v_upper", "v_min") if np.max(ref["duals"][k]) > DUAL_TOL}
  if abs(ref["v"][-1]) > V_N_TOL:
    out.add("v_N")
  if abs(ref["j"][0]) > params.j_max - J_0_TOL:
    out.add("j_0")
  if min(abs(ref["a"][1] - params.a_min), abs(ref["a"][1] - params.a_max)) <= SLACK_TOL:
    out.add("a_1")
  return frozenset(out)


def _stop_distance(v0, a0, j0, params):
  """Progress of the hardest stop within the bounds after the jerk ``j0`` at stage 0: jerk
  ``-j_max`` down to ``a_min``, then ``a_min``, until the speed reaches 0 (discrete stages)."""
  t = params.t_s
  s, v, a, j = 0.0, v0, a0, j0
  for _ in range(params.n_steps):
    s, v, a = s + t * v + t * t / 2 * a + t**3 / 6 * j, v + t * a + t * t / 2 * j, a + t * j
    if v <= 0.0:
      break
    j = max(-params.j_max, (params.a_min - a) / t)
  return s


def make_instances(count, seed=0, params=None, veh=None, kinds=KINDS):
  """Returns a list of dicts (v0, a0, v_des, s_safe, kappa (N+1,), kind), the kinds in turn."""
  params = params or jax_acc.ACCParams()
  veh = veh or jax_acc.VehicleParams.passenger()
  rng = np.random.default_rng(seed)
  t, n = params.t_s, params.n_steps
  straight = np.zeros(n + 1)

  def curvature(delta):
    return np.asarray(tree.critical_curvature(delta, veh, params), np.float64)

  def limit(kappa):
    return np.minimum(params.v_max, np.sqrt(params.a_lat_max / np.maximum(np.abs(kappa), 1e-9)))

  def far(v0):  # the tree's full progress, plus a margin: the progress bound never binds
    return float(np.asarray(tree.build_tree(0.0, v0, veh, params)[1])[-1]) + 5.0

  out = []
  for i in range(count):
    kind = kinds[i % len(kinds)]
    v_des = rng.uniform(0.0, 10.0)
    kappa = straight
    if kind == "free":
      v0, a0 = rng.uniform(0.5, 4.0), rng.uniform(-1.5, 1.2)  # a_1 inside [a_min, a_max]
      kappa = curvature(rng.uniform(-0.05, 0.05)) if rng.uniform() < 0.5 else straight
      s_safe = far(v0)
    elif kind == "terminal":
      v0, a0 = rng.uniform(8.0, 10.0), rng.uniform(-1.0, 1.5)
      s_safe = far(v0)
    elif kind == "braking":
      v0 = rng.uniform(7.2, 7.6)  # a_min stops 7 m/s within the horizon
      a0 = -v0 / params.horizon + rng.uniform(-0.3, 0.0)  # about the deceleration to stop
      v_des = v0 + t * a0 - rng.uniform(0.1, 0.5)  # a little below the speed at stage 1
      s_safe = far(v0)
    elif kind == "a_min":
      v0, a0 = rng.uniform(4.0, 8.0), rng.uniform(-3.5, -2.5)
      s_safe = rng.uniform(0.6, 0.9) * v0 * v0 / (2 * 3.5) + 0.1
    elif kind == "a_max":
      v0, a0 = rng.uniform(0.0, 3.0), rng.uniform(2.9, 4.0)
      v_des = rng.uniform(v0 + 1.0, 10.0)
      s_safe = far(v0)
    elif kind == "a_min_limit":
      v0, a0 = rng.uniform(5.0, 6.5), rng.uniform(-4.2, -3.6)
      v_des = rng.uniform(0.0, 2.0)
      s_safe = far(v0)
    elif kind == "a_max_limit":
      v0, a0 = rng.uniform(0.0, 3.0), rng.uniform(1.4, 1.9)
      v_des = rng.uniform(v0 + 2.0, 10.0)
      s_safe = far(v0)
    elif kind == "j_max":
      v0, a0 = rng.uniform(0.0, 0.1), rng.uniform(-3.3, -2.8)
      v_des = rng.uniform(0.0, 2.0)
      s_safe = 5.0
    elif kind == "-j_max":
      kappa = curvature(rng.choice([-1, 1]) * 0.6)
      v0, a0 = limit(kappa[1:]).min() - rng.uniform(0.0, 0.04), rng.uniform(1.2, 2.0)
      s_safe = far(v0)
    elif kind == "progress":
      v0, a0 = rng.uniform(2.0, 6.0), rng.uniform(-1.0, 1.0)
      v_des = rng.uniform(v0 + 0.5, 10.0)
      lo = _stop_distance(v0, a0, -params.j_max, params)
      hi = _stop_distance(v0, a0, params.j_max, params)
      s_safe = lo + rng.uniform(0.2, 0.8) * (hi - lo)
    elif kind == "lateral":
      kappa = curvature(rng.choice([-1, 1]) * 0.6)
      a0 = rng.uniform(-1.5, -0.8)
      v0 = limit(kappa[1]) - t * a0 + rng.uniform(-0.015, 0.0)  # v_1 reaches the limit
      v_des = rng.uniform(limit(kappa[1]) + 0.5, 10.0)
      s_safe = far(v0)
    elif kind == "emergency_stop":
      v0, a0 = rng.uniform(4.0, 10.0), rng.uniform(-2.0, 1.5)
      s_safe = rng.uniform(0.3, 0.6) * v0 * v0 / (2 * 3.5) + 0.2  # needs a < a_min
    elif kind == "emergency_turn":
      v0, a0 = rng.uniform(4.0, 10.0), rng.uniform(-2.0, 1.5)
      kappa = curvature(rng.choice([-1, 1]) * rng.uniform(0.3, 0.6))  # limit below v0
      s_safe = far(v0)
    else:
      raise ValueError(f"unknown kind {kind!r}")
    out.append(dict(v0=v0, a0=a0, v_des=v_des, s_safe=s_safe, kappa=kappa, kind=kind))
  return out


def solve_batch(instances, params, eval_params=None):
  """jit(vmap) of the solver on float32 instances.

  Args:
    eval_params: the parameters of the plan's objective (default ``params``).

  Returns:
    dict of (instances,) float64 numpy arrays: ``v1``, ``a1`` (the plan's first speed and
    acceleration), ``vN`` (its terminal speed), ``cost``, ``viol_progress``, ``viol_speed``,
    ``s_max`` (the plan's largest progress), ``gap`` (the interior point's duality-gap bound
    ``11 N mu``).
  """
  eval_params = eval_params or params

  def one(v0, a0, v_des, s_safe, kappa):
    problem = velocity_qp.make_problem(v0, a0, v_des, s_safe, kappa, params)
    sol = velocity_qp.solve(problem, params)
    s, v, a = velocity_qp.rollout(sol.jerk, v0, a0, params)
    cost, viol_p, viol_v = velocity_qp.objective(s, v, a, sol.jerk, problem, eval_params)
    gap = velocity_qp.N_ROWS * params.n_steps * sol.mu
    return v[1], a[1], v[-1], cost, viol_p, viol_v, jnp.max(s), gap

  col = lambda k: jnp.asarray(np.array([d[k] for d in instances]), jnp.float32)
  out = jax.jit(jax.vmap(one))(col("v0"), col("a0"), col("v_des"), col("s_safe"), col("kappa"))
  names = ("v1", "a1", "vN", "cost", "viol_progress", "viol_speed", "s_max", "gap")
  return {name: np.asarray(x, np.float64) for name, x in zip(names, out)}
