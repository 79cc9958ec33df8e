"""The smooth relaxations (jax_acc.core.relaxed), the signed clearance and the one-step QP derivative.

Checked: the clearance's sign is the collision test; the soft pieces are the exact ones with 0/1
indicators; relaxed_command tends to compute_command as the temperatures go to 0 (s_safe,
v_cmd, fail-safe); gradients are finite and reach the fields the exact filter cannot
differentiate (ellipse margin); solve_onestep has solve's value and the solution's derivative.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.scene_helpers import explicit_scenes, moving_scenes, random_scenes

import jax_acc
from jax_acc.core import collision, relaxed, safe_progress, tree, velocity_qp
from jax_acc.core.datatypes import ObstacleMotion, Obstacles, PredictedPoses
from jax_acc.core.params import RelaxParams

VEH = jax_acc.VehicleParams.passenger()
PARAMS = jax_acc.ACCParams()


def _tree_clearance(state, obs, params, fn):
  states, _ = tree.build_tree(state.delta, state.v, VEH, params)
  local = collision.boxes_to_frame(obs.boxes, state.x, state.y, state.theta)
  return fn(states[..., 0], states[..., 1], states[..., 2], local, obs.valid, VEH, params)


@pytest.mark.parametrize("test", ["point", "exact"])
def test_clearance_sign_is_the_collision_test(test):
  params = PARAMS.replace(collision_test=test)
  state, _, obs = random_scenes(400, seed=21, capacity=6)
  both = jax.jit(
    jax.vmap(
      lambda s, o: (
        _tree_clearance(s, o, params, collision.clearance),
        _tree_clearance(s, o, params, collision.collision_matrix),
      )
    )
  )
  clear, hits = map(np.asarray, both(state, obs))
  np.testing.assert_array_equal(clear < 0.0, hits)
  assert 0.05 < hits.mean() < 0.5
  # Scenes without a valid box are FAR everywhere.
  empty = np.asarray(obs.valid).sum(axis=1) == 0
  assert empty.any() and np.all(clear[empty] == collision.FAR)


def test_clearance_gradient_matches_finite_differences():
  with jax.enable_x64(True):
    box = jnp.array([[6.0, 1.2, 0.3, 2.0, 1.5]])
    valid = jnp.array([True])
    for test in ("point", "exact"):

      def f(x, y, theta, margin):
        params = PARAMS.replace(collision_test=test, ellipse_margin=margin)
        return collision.clearance(x, y, theta, box, valid, VEH, params)

      f = jax.jit(f)  # one compiled program each (eager calls compile every operation)
      point = (jnp.float64(1.3), jnp.float64(0.4), jnp.float64(0.1), jnp.float64(0.05))
      grads = jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))(*point)
      for k in range(4):
        h = 1e-6
        up = list(point)
        down = list(point)
        up[k] = up[k] + h
        down[k] = down[k] - h
        fd = (f(*up) - f(*down)) / (2 * h)
        assert abs(float(grads[k]) - float(fd)) <= 1e-6 + 1e-5 * abs(float(fd)), (test, k)
        assert abs(float(fd)) > 1e-3, (test, k)


def test_soft_branch_safe_progress_with_hard_indicators_is_exact():
  with jax.enable_x64(True):
    rng = np.random.default_rng(4)
    m, n = 17, 41
    progress = jnp.asarray(np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 0.3, n - 1))]))
    hits = rng.uniform(size=(m, n)) < rng.uniform(0.0, 0.2, (m, 1))
    hits[0] = False  # a free branch
    hits[1, 0] = True  # colliding at state 0
    clear = jnp.where(jnp.asarray(hits), -1.0, 1.0)
    soft = relaxed.soft_branch_safe_progress(clear, progress, 1e-4)
    exact = safe_progress.branch_safe_progress(jnp.asarray(hits), progress)
    np.testing.assert_allclose(np.asarray(soft), np.asarray(exact), atol=1e-12)
    assert float(soft[0]) == pytest.approx(float(progress[-1])) and float(soft[1]) == 0.0


def test_softmin_bounds_and_limit():
  x = jnp.asarray(np.random.default_rng(0).uniform(0.0, 5.0, (50, 17)))
  for tau in (1.0, 0.1, 0.01):
    soft = np.asarray(relaxed.softmin(x, tau))
    hard = np.asarray(jnp.min(x, axis=-1))
    assert np.all(soft <= hard + 1e-6) and np.all(soft >= hard - tau * np.log(17) - 1e-6)


@functools.cache
def _relaxed_batch():
  return jax.jit(
    jax.vmap(
      lambda s, v, o, r: relaxed.relaxed_command(s, v, o, VEH, PARAMS, r), in_axes=(0, 0, 0, None)
    )
  )


def test_relaxed_command_tends_to_exact_as_temperature_goes_to_zero():
  state, v_des, obs = random_scenes(500, seed=5, capacity=8)
  exact = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
    state, v_des, obs, VEH, PARAMS
  )
  quantiles = {}
  for factor in (1.0, 0.1, 0.01, 0.001):
    out = _relaxed_batch()(state, v_des, obs, RelaxParams().scaled(factor)).out
    ds = np.abs(np.asarray(out.s_safe - exact.s_safe))
    dv = np.abs(np.asarray(out.v_cmd - exact.v_cmd))
    # The QP's convergence (an exact 0/1 rule in both) may flip where a solve ends at the
    # tolerance and s_safe moved by round-off; elsewhere the fail-safe decisions must agree.
    same_qp = np.asarray(out.qp_converged) == np.asarray(exact.qp_converged)
    flags = np.mean((np.asarray(out.fail_safe) == np.asarray(exact.fail_safe))[same_qp])
    quantiles[factor] = (
      np.quantile(ds, 0.99),
      np.quantile(dv, 0.99),
      np.median(ds),
      flags,
      1.0 - same_qp.mean(),
    )
  med = [quantiles[f][2] for f in (1.0, 0.1, 0.01, 0.001)]
  assert all(a > 5 * b for a, b in zip(med, med[1:])), med  # about linear in tau
  ds99, dv99, _, flags, flips = quantiles[0.001]
  assert ds99 < 1e-3 and dv99 < 2e-3 and flags == 1.0 and flips <= 0.01, quantiles[0.001]


def test_relaxed_gradients_are_finite_and_reach_the_margin():
  state, v_des, obs = random_scenes(200, seed=8, capacity=6)

  def v_cmd(params, s, v, o):
    return relaxed.relaxed_command(s, v, o, VEH, params, RelaxParams(), None, "onestep").out.v_cmd

  grads = jax.jit(jax.vmap(jax.grad(v_cmd), in_axes=(None, 0, 0, 0)))(PARAMS, state, v_des, obs)
  for name in jax_acc.ACCParams.float_fields():
    assert np.all(np.isfinite(np.asarray(getattr(grads, name)))), name
  # The exact filter's v_cmd has zero derivative in the margin; the relaxed one does not.
  assert np.mean(np.abs(np.asarray(grads.ellipse_margin)) > 1e-3) > 0.05
  assert np.mean(np.abs(np.asarray(grads.ddelta_max)) > 1e-3) > 0.05


def test_finite_grads_replaces_nan_cotangents():
  f = lambda x: jnp.where(x > 0.0, jnp.sqrt(x), 0.0)
  assert np.isnan(float(jax.grad(f)(0.0)))
  assert float(jax.grad(relaxed.finite_grads(f))(0.0)) == 0.0
  assert float(jax.grad(relaxed.finite_grads(f))(4.0)) == pytest.approx(0.25)


def test_onestep_has_solve_value_and_the_solution_derivative():
  """Value: bit-identical to solve. Derivative: that of the exactly solved QP against central
  differences, in float64 with the solver stopped at mu <= 1e-10 (60 iterations): at that
  accuracy the solution is smooth at the step h (the production stop at mu ~ 1e-6 puts jumps of
  that size into the value), while running on to mu -> 0 makes the KKT system too ill-conditioned
  for its own derivative."""
  with jax.enable_x64(True), pytest.MonkeyPatch.context() as mp:
    mp.setattr(velocity_qp, "_MU_STOP", 1e-10)
    mp.setattr(velocity_qp, "_MU_REL", 0.0)
    mp.setattr(velocity_qp, "_RESIDUAL_STOP", 1e-9)
    params = jax.tree_util.tree_map(jnp.float64, PARAMS.replace(qp_iters=60))
    # (v0, a0, v_des, s_safe, delta): braking to a near stop, tracking, a curve, accelerating
    # into a_max, a reversing-free start.
    cases = jnp.asarray(
      [
        (5.0, 0.0, 8.0, 6.0, 0.1),
        (8.0, 0.5, 9.0, 30.0, 0.3),
        (3.0, -0.5, 6.0, 2.5, 0.0),
        (9.0, 0.0, 10.0, 12.0, 0.45),
        (2.0, 1.0, 7.0, 20.0, -0.2),
        (3.0, 1.9, 9.0, 60.0, 0.0),
      ],
      jnp.float64,
    )
    names = (
      "a_min",
      "a_max",
      "j_max",
      "a_lat_max",
      "w_vdes",
      "w_vterm",
      "w_slack_lin",
      "w_slack_quad",
    )

    def v1(p, case, solve):
      v0, a0, v_des, s_safe, delta = case
      kappa = tree.critical_curvature(delta, VEH, p)
      problem = velocity_qp.make_problem(v0, a0, v_des, s_safe, kappa, p)
      sol = solve(problem, p)
      return velocity_qp.rollout(sol.jerk, v0, a0, p)[1][1]

    both = jax.jit(
      jax.vmap(
        lambda c: (v1(params, c, velocity_qp.solve), v1(params, c, velocity_qp.solve_onestep))
      )
    )
    a, b = both(cases)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    grad = jax.jit(
      jax.vmap(jax.grad(lambda p, c: v1(p, c, velocity_qp.solve_onestep)), in_axes=(None, 0))
    )(params, cases)

    # Central differences of every name at once: a stack of 2 x len(names) parameter sets.
    steps = {n: 1e-6 * max(abs(float(getattr(params, n))), 1.0) for n in names}
    sets = [
      params.replace(**{n: getattr(params, n) + sign * steps[n]})
      for n in names
      for sign in (1.0, -1.0)
    ]
    stack = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *sets)
    values = jax.jit(
      jax.vmap(
        jax.vmap(lambda p, c: v1(p, c, velocity_qp.solve), in_axes=(None, 0)), in_axes=(0, None)
      )
    )(stack, cases)
    values = np.asarray(values).reshape(len(names), 2, len(cases))
    clear = {}
    for i, name in enumerate(names):
      fd = (values[i, 0] - values[i, 1]) / (2 * steps[name])
      g = np.asarray(getattr(grad, name))
      np.testing.assert_allclose(g, fd, rtol=0.05, atol=1e-7, err_msg=name)
      clear[name] = int(np.sum(np.abs(fd) > 1e-5))
    # Every limit acts in some case; the weights only where a soft bound competes (rarely).
    for name in ("a_min", "a_max", "j_max", "a_lat_max"):
      assert clear[name] >= 1, clear


@pytest.mark.parametrize("kind", ["ctrv", "poses"])
def test_relaxed_s_safe_is_differentiable_in_the_road_users_motion(kind):
  """Moving obstacles keep the relaxed filter differentiable: the soft s_safe's derivative in
  the road users' speed (a factor on every velocity, or on every predicted displacement) against
  central differences, float64, 80 scenes, of which at least 10 feel the speed (measured 19 and
  23, the largest difference 8e-7)."""
  with jax.enable_x64(True):
    make = moving_scenes if kind == "ctrv" else explicit_scenes
    state, _, obs = make(80, seed=51)
    to64 = lambda t: jax.tree_util.tree_map(
      lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, t
    )
    state, obs = to64(state), to64(obs)
    params = PARAMS.replace(collision_solver="jax")

    def s_safe(scale, s, o):
      if kind == "ctrv":
        motion = ObstacleMotion(o.motion.velocity * scale, o.motion.yaw_rate)
      else:
        here = o.boxes[None, :, :2]
        xy = here + scale * (o.motion.pose[..., :2] - here)
        motion = PredictedPoses(o.motion.time, o.motion.pose.at[..., :2].set(xy), o.motion.now)
      moved = Obstacles(o.boxes, o.valid, motion)
      return relaxed.soft_safety_envelope(s, moved, VEH, params, RelaxParams()).s_safe

    grad = jax.jit(jax.vmap(jax.value_and_grad(s_safe), in_axes=(None, 0, 0)))
    f = jax.jit(jax.vmap(s_safe, in_axes=(None, 0, 0)))
    _, g = grad(1.0, state, obs)
    h = 1e-5
    fd = (f(1.0 + h, state, obs) - f(1.0 - h, state, obs)) / (2 * h)
    g, fd = np.asarray(g), np.asarray(fd)
    felt = np.abs(fd) > 1e-3
    assert felt.sum() >= 10, felt.sum()
    np.testing.assert_allclose(g[felt], fd[felt], rtol=1e-3, atol=1e-6)
