"""compute_command: API contract, jit / vmap / grad behaviour and the fail-safe rules."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.scene_helpers import random_scenes

import jax_acc
from jax_acc.core import filter as filter_lib
from jax_acc.core import velocity_qp
from jax_acc.core.datatypes import CarriedProgress, State

VEH = jax_acc.VehicleParams.passenger()
PARAMS = jax_acc.ACCParams()
PAPER_BOXES = np.array(
  [
    [17.5, 6.0, 0.0, 2.5, 2.5],
    [35.0, -4.0, 0.0, 2.5, 2.5],
    [52.5, 3.0, 0.0, 2.5, 2.5],
    [70.0, -2.0, 0.0, 2.5, 2.5],
    [105.0, 0.0, 0.0, 5.0, 5.0],
  ]
)


def take(tree, i):
  return jax.tree_util.tree_map(lambda x: x[i], tree)


@functools.cache
def _single():
  return jax.jit(jax_acc.compute_command)


def test_output_fields_and_shapes():
  obs = jax_acc.Obstacles.from_boxes(PAPER_BOXES, capacity=8)
  out = _single()(jax_acc.State(v=5.0), 5.0, obs, VEH, PARAMS)
  n, m = PARAMS.n_steps, PARAMS.n_branches
  shapes = dict(
    v_cmd=(),
    a_cmd=(),
    s_safe=(),
    safe_progress=(m,),
    kappa_crit=(n + 1,),
    velocity=(n + 1,),
    progress=(n + 1,),
    acceleration=(n + 1,),
    tree=(m, n + 1, 5),
    collision=(m, n + 1),
    fail_safe=(),
  )
  for name, shape in shapes.items():
    assert getattr(out, name).shape == shape, name
  assert out.collision.dtype == jnp.bool_ and out.fail_safe.dtype == jnp.bool_
  assert out.fail_safe_cause.shape == () and out.fail_safe_cause.dtype == jnp.int32
  # Paper scenario start: free for 5 m/s, command keeps the desired speed.
  assert not bool(out.fail_safe) and int(out.fail_safe_cause) == 0
  assert abs(float(out.v_cmd) - 5.0) < 0.02
  assert float(out.progress[-1]) <= float(out.s_safe) + 0.02
  assert float(out.velocity[0]) == 5.0


def test_vmap_over_1000_scenes_equals_one_by_one_calls():
  count = 1000
  state, v_des, obs = random_scenes(count, seed=1)
  batched = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
    state, v_des, obs, VEH, PARAMS
  )
  single = _single()
  # Batched and single programs round differently in float32: the command, the tree and the
  # objective agree to round-off. Whole profiles are not compared: with zero stage weights the
  # optimal profile is not unique (v_1 is), so its tail moves with round-off.
  tolerances = dict(
    v_cmd=2e-3, a_cmd=2e-2, s_safe=1e-4, safe_progress=1e-4, kappa_crit=1e-5, tree=1e-3
  )
  mismatched_flags = 0
  for i in range(count):
    one = single(take(state, i), v_des[i], take(obs, i), VEH, PARAMS)
    if bool(one.fail_safe) != bool(batched.fail_safe[i]):
      # Only a solve that ends within a factor 20 of the duality-gap tolerance may flip between
      # the two programs (an extreme slack-heavy scene still converging at the last iteration;
      # seed 1 has one at 0.08 / 1.4 of it).
      mu = np.array([float(one.solution.mu), float(batched.solution.mu[i])])
      cost = np.array([float(one.objective), float(batched.objective[i])])
      ratio = velocity_qp.N_ROWS * PARAMS.n_steps * mu / (PARAMS.qp_tol_gap * (1 + cost))
      assert np.all((ratio > 0.05) & (ratio < 20.0)), (i, ratio)
      assert bool(one.qp_converged) != bool(batched.qp_converged[i])
      mismatched_flags += 1
      continue
    # A fail-safe scene's plan is not used (often an infeasible problem): compare its command.
    for name, atol in (tolerances if not bool(one.fail_safe) else dict(v_cmd=0.0)).items():
      np.testing.assert_allclose(
        np.asarray(getattr(one, name)),
        np.asarray(getattr(batched, name))[i],
        atol=atol,
        rtol=1e-4,
        err_msg=f"scene {i} field {name}",
      )
    if not bool(one.fail_safe):
      np.testing.assert_allclose(
        float(one.objective), float(batched.objective[i]), rtol=1e-3, atol=1e-3
      )
    np.testing.assert_array_equal(np.asarray(one.collision), np.asarray(batched.collision)[i])
  assert mismatched_flags <= 5, mismatched_flags
  # The batch is not trivial: it holds stops, fail-safes and free runs.
  assert 0.02 < float(jnp.mean(batched.fail_safe)) < 0.9
  assert float(jnp.max(batched.v_cmd)) > 5.0


def test_jit_and_eager_agree():
  obs = jax_acc.Obstacles.from_boxes(PAPER_BOXES, capacity=8)
  state = jax_acc.State(x=55.0, y=0.5, theta=0.05, delta=0.02, v=3.0, a=-0.5)
  eager = jax_acc.compute_command(state, 5.0, obs, VEH, PARAMS)
  jitted = _single()(state, 5.0, obs, VEH, PARAMS)
  np.testing.assert_allclose(float(eager.v_cmd), float(jitted.v_cmd), atol=1e-4)
  np.testing.assert_allclose(eager.tree, jitted.tree, atol=1e-4)


def test_command_is_the_plans_first_stage():
  """Without the fail-safe, ``v_cmd`` and ``a_cmd`` are stage 1 of the plan, and they obey the
  plan's kinematics over one stage from the measured state: v_1 = v_0 + t_s (a_0 + a_1) / 2
  (constant jerk over the stage), here on scenes that brake, cruise and speed up."""
  obs = jax_acc.Obstacles.from_boxes(PAPER_BOXES, capacity=8)
  f = _single()
  checked = 0
  for x, v, a, v_des in [(0.0, 5.0, 0.0, 5.0), (10.0, 3.0, 0.5, 6.0), (38.0, 4.5, -0.5, 5.0)]:
    state = jax_acc.State(x=x, v=v, a=a)
    out = f(state, v_des, obs, VEH, PARAMS)
    assert not bool(out.fail_safe)
    assert float(out.v_cmd) == float(out.velocity[1]) and float(out.a_cmd) == float(
      out.acceleration[1]
    )
    kinematic = v + PARAMS.t_s * (a + float(out.a_cmd)) / 2.0
    np.testing.assert_allclose(float(out.v_cmd), kinematic, atol=1e-5)
    checked += abs(float(out.a_cmd) - float(out.acceleration[2])) > 1e-3
  assert checked >= 1  # a_1 differs from a_2 somewhere, so the stage index matters


def test_fail_safe_when_safe_progress_below_threshold():
  # A box right in front of the car: the second tree state already collides.
  obs = jax_acc.Obstacles.from_boxes([[4.2, 0.0, 0.0, 1.0, 3.0]], capacity=4)
  out = _single()(jax_acc.State(v=3.0), 5.0, obs, VEH, PARAMS)
  assert float(out.s_safe) < PARAMS.s_safe_min
  assert bool(out.fail_safe) and float(out.v_cmd) == 0.0 and float(out.a_cmd) == 0.0
  # That rule alone (the QP is skipped there, so its non-convergence is not a cause).
  assert int(out.fail_safe_cause) == filter_lib.NO_ROOM


def test_fail_safe_when_solver_does_not_converge():
  obs = jax_acc.Obstacles.from_boxes(PAPER_BOXES, capacity=8)
  state = jax_acc.State(x=0.0, v=9.5, delta=0.4)
  out = _single()(state, 10.0, obs, VEH, PARAMS.replace(qp_iters=1))
  assert not bool(out.qp_converged)
  assert bool(out.fail_safe) and float(out.v_cmd) == 0.0
  assert int(out.fail_safe_cause) == filter_lib.QP_FAILED
  good = _single()(state, 10.0, obs, VEH, PARAMS)
  assert bool(good.qp_converged) and int(good.fail_safe_cause) == 0


@pytest.mark.parametrize("field", ["progress", "velocity", "acceleration"])
def test_a_non_finite_plan_is_never_converged(field, monkeypatch):
  """A plan with one non-finite value in any of its profiles (here +inf at the last stage, which
  no other profile depends on) is not converged, so the command is the fail-safe stop. (+inf,
  not NaN: a NaN also spoils the objective and fails the duality-gap check, while +inf passes
  it, so only the plan's own finiteness check stands in the way.)"""

  rollout = velocity_qp.rollout
  index = {"progress": 0, "velocity": 1, "acceleration": 2}[field]

  def broken(*args, **kwargs):
    out = list(rollout(*args, **kwargs))
    out[index] = out[index].at[-1].set(jnp.inf)
    return tuple(out)

  monkeypatch.setattr(filter_lib.velocity_qp, "rollout", broken)
  plan = filter_lib.plan_velocity(
    jax_acc.State(v=3.0), 5.0, 20.0, jnp.zeros(PARAMS.n_steps + 1), PARAMS
  )
  assert not bool(plan.converged)
  monkeypatch.setattr(filter_lib.velocity_qp, "rollout", rollout)
  plan = filter_lib.plan_velocity(
    jax_acc.State(v=3.0), 5.0, 20.0, jnp.zeros(PARAMS.n_steps + 1), PARAMS
  )
  assert bool(plan.converged)


# Non-finite inputs and padding: tests/core/test_validation.py (every field, single and batched).


def test_qp_is_skipped_below_s_safe_min_and_nothing_else_changes():
  """Where s_safe < s_safe_min the QP does not run (the command is the stop whatever the plan):
  its plan is the starting point, qp_converged False. Every other scene's plan is bit for bit
  that of the QP run without the skip, and every command is the one the unskipped QP gives."""
  state, v_des, obs = random_scenes(600, seed=17)
  batched = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))
  out = batched(state, v_des, obs, VEH, PARAMS)
  # The same executable with a threshold no scene is below: no skip; the rule applied after.
  ref = batched(state, v_des, obs, VEH, PARAMS.replace(s_safe_min=-1e9))
  below = np.asarray(ref.s_safe) < PARAMS.s_safe_min
  jerk = np.asarray(ref.jerk)
  fail = np.asarray(ref.fail_safe) | below
  v_cmd = np.where(below, 0.0, np.asarray(ref.v_cmd))
  skipped = np.asarray(out.s_safe) < PARAMS.s_safe_min
  assert 0.1 < skipped.mean() < 0.9  # both kinds are well represented
  np.testing.assert_array_equal(np.asarray(out.jerk)[~skipped], jerk[~skipped])
  np.testing.assert_array_equal(np.asarray(out.fail_safe), fail)
  np.testing.assert_array_equal(np.asarray(out.v_cmd), v_cmd)
  # Skipped: the cold starting point (zero jerk, unit duals), unsolved, the stop.
  assert np.all(np.asarray(out.jerk)[skipped] == 0.0)
  assert np.all(np.asarray(out.solution.duals)[skipped] == 1.0)
  assert not np.any(np.asarray(out.qp_converged)[skipped])
  assert np.all(np.asarray(out.fail_safe)[skipped]) and np.all(np.asarray(out.v_cmd)[skipped] == 0)
  # A warm start passes through a skipped step unchanged (its duals raised to >= 1e-2).
  warm = jax_acc.QPSolution(
    jerk=jnp.full((600, PARAMS.n_steps), 0.25),
    duals=jnp.full((600, 11, PARAMS.n_steps), 1e-3),
    mu=jnp.zeros(600),
  )
  out_w = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None, 0)))(
    state, v_des, obs, VEH, PARAMS, warm
  )
  assert np.all(np.asarray(out_w.jerk)[skipped] == 0.25)
  assert np.all(np.asarray(out_w.solution.duals)[skipped] == np.float32(1e-2))


def test_warm_start_reproduces_cold_command():
  obs = jax_acc.Obstacles.from_boxes(PAPER_BOXES, capacity=8)
  state = jax_acc.State(x=40.0, y=0.3, v=4.0, a=-0.3)
  cold = _single()(state, 5.0, obs, VEH, PARAMS)
  warm = _single()(state, 5.0, obs, VEH, PARAMS, velocity_qp.shift(cold.solution))
  assert abs(float(warm.v_cmd) - float(cold.v_cmd)) < 0.01


# --- gradients -----------------------------------------------------------------------------

# Fields on which v_cmd depends only through discrete decisions (thresholds, collision hits):
# their derivative is zero almost everywhere, and both grad and finite differences must say so.
ZERO_GRADIENT_FIELDS = (
  "s_safe_min",
  "ellipse_margin",
  "qp_tol_progress",
  "qp_tol_speed",
  "qp_tol_gap",
)


def _gradient_candidates(count=96, seed=3):
  rng = np.random.default_rng(seed)
  scenes = []
  for i in range(count):
    a0 = rng.uniform(-1.5, 1.0)
    if i % 3 == 0:  # below the tree's speed floor, accelerating toward a close stop
      v, a0 = rng.uniform(0.3, 0.95), rng.uniform(1.0, 2.0)
    elif i % 3 == 1 and i % 2 == 0:
      # Just above v_max, so that the hard speed bound sets v_1. With the default v_max = 10
      # that bound is never active (from 10 m/s the stop within the tree's 10.25 m brakes
      # harder than a_min from the first stage), so these points use v_max = 6.
      v, a0 = rng.uniform(6.02, 6.3), rng.uniform(0.0, 1.0)
    else:
      v = rng.uniform(1.0, 10.0)
    delta = rng.choice([-1, 1]) * rng.uniform(0.0, 0.5)
    v_des = rng.uniform(9.5, 12.0) if i % 5 == 0 else rng.uniform(0.0, 10.0)
    k = rng.integers(0, 4)
    boxes = [
      [
        rng.uniform(6.0, 30.0),
        rng.uniform(-6, 6),
        rng.uniform(-1, 1),
        rng.uniform(1, 4),
        rng.uniform(1, 4),
      ]
      for _ in range(k)
    ]
    if i % 3 == 0:  # a box just beyond the ego ellipse: s_safe scales with the tree speed
      boxes.append([rng.uniform(4.4, 5.0), rng.uniform(-0.5, 0.5), 0.0, 1.0, 2.0])
    overrides = dict(v_max=6.0) if 6.0 < v < 7.0 else {}
    if overrides:
      delta, v_des = 0.0, 8.0
    scenes.append(
      (jax_acc.State(x=0.0, y=0.0, theta=0.0, delta=delta, v=v, a=a0), v_des, boxes, overrides)
    )
  return scenes


def test_grad_matches_central_differences_for_every_float_field():
  """jax.grad (reverse mode through the unrolled solver) against central differences."""
  with jax.enable_x64(True):
    params64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), PARAMS)
    names = jax_acc.ACCParams.float_fields()

    def perturbed(params):
      """The parameter sets for central differences, stacked: per field +h, -h, +h/2, -h/2."""
      base = np.array([float(getattr(params, n)) for n in names])
      steps = 1e-5 * np.maximum(np.abs(base), 1e-2)
      offsets = np.zeros((len(names), 4, len(names)))
      for k in range(len(names)):
        offsets[k, :, k] = steps[k] * np.array([1.0, -1.0, 0.5, -0.5])
      stacked = base + offsets.reshape(-1, len(names))
      return params.replace(**{n: jnp.asarray(stacked[:, k]) for k, n in enumerate(names)}), steps

    def v_cmd(params, state, v_des, obs):
      return jax_acc.compute_command(state, v_des, obs, VEH, params).v_cmd

    values = jax.jit(jax.vmap(v_cmd, in_axes=(0, None, None, None)))
    grad = jax.jit(jax.grad(v_cmd))
    good = {n: 0 for n in names}
    for state, v_des, boxes, overrides in _gradient_candidates():
      point = params64.replace(**{k: jnp.float64(v) for k, v in overrides.items()})
      batch, steps = perturbed(point)
      state = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), state)
      obs = jax_acc.Obstacles.from_boxes(
        np.array(boxes).reshape(-1, 5), capacity=4, dtype=jnp.float64
      )
      g = grad(point, state, jnp.float64(v_des), obs)
      f = np.asarray(values(batch, state, jnp.float64(v_des), obs)).reshape(len(names), 4)
      for k, name in enumerate(names):
        analytic = float(getattr(g, name))
        assert np.isfinite(analytic), name
        d1 = (f[k, 0] - f[k, 1]) / (2 * steps[k])
        d2 = (f[k, 2] - f[k, 3]) / steps[k]
        if name in ZERO_GRADIENT_FIELDS:
          if d1 == 0.0 and d2 == 0.0:
            assert analytic == 0.0, name
          continue
        # A non-degenerate point: a clear, stable derivative (no active-set change inside +-h);
        # "clear" is relative to the field's scale (w_vdes moves v_cmd only through slack-heavy
        # plans, by about 1e-6 m/s per unit).
        scale = max(abs(float(getattr(point, name))), 1e-2)
        if abs(d1) * scale > 1e-5 and abs(d1 - d2) <= 1e-3 * abs(d1):
          assert abs(analytic - d1) <= 0.05 * abs(d1), (name, analytic, d1)
          good[name] += 1
    for name in names:
      if name not in ZERO_GRADIENT_FIELDS:
        assert good[name] >= 10, (name, good[name])


def test_carried_progress_hand_cases():
  """``carried_progress`` against values worked by hand on a tree of unit stages: the carried
  value, lowered by the distance travelled, replaces s_safe only where it is lower (by at most
  the stage after s_safe), a collision limits s_safe and s_safe has not grown; nothing carried
  (or a non-finite value) gives s_safe."""
  progress = jnp.arange(10.0)  # p_n = n m: p_N = 9 m
  here = State(x=3.0, y=4.0)  # 5 m from the origin
  carried = CarriedProgress(s_plan=10.6, s_safe=6.5, x=0.0, y=0.0)
  plan = lambda s, c=carried: float(filter_lib.carried_progress(s, progress, here, c))
  cases = [
    # (s_safe, carried, expected): why
    (6.0, carried, 5.6),  # flat staircase: 10.6 m carried less 5 m travelled
    (6.0, dataclasses.replace(carried, s_plan=7.0), 5.0),  # 2 m, but at most one stage below
    (1.5, carried, 1.5),  # s_safe fell below the carried value: s_safe
    (6.6, carried, 6.6),  # s_safe grew (6.6 > 6.5): released
    (9.0, carried, 9.0),  # a free tree (s_safe = p_N): nothing to keep off
    (6.0, None, 6.0),
    (6.0, CarriedProgress.empty(jnp.float32(3.0), jnp.float32(4.0)), 6.0),
    (6.0, dataclasses.replace(carried, s_plan=jnp.nan), 6.0),
  ]
  for s, c, expected in cases:
    np.testing.assert_allclose(plan(s, c), expected, atol=1e-5, err_msg=str((s, c)))
  empty = CarriedProgress.empty(jnp.float32(3.0), jnp.float32(4.0))
  assert (float(empty.x), float(empty.y)) == (3.0, 4.0) and not np.isfinite(float(empty.s_plan))
  # At rest (nothing travelled): the carried value itself, with a finite derivative.
  still = CarriedProgress(s_plan=6.2, s_safe=6.5, x=3.0, y=4.0)
  at = lambda x: filter_lib.carried_progress(6.4, progress, here.replace(x=x), still)
  assert float(at(3.0)) == pytest.approx(6.2) and float(jax.grad(at)(3.0)) == 0.0


def test_carried_progress_bounds_the_plan_and_leaves_the_fail_safe_rules_alone():
  """compute_command with a carried value below s_safe: ``s_plan`` is it (at most one tree
  stage below s_safe), the plan keeps within it, and s_safe (which the fail-safe rules test) is
  the same as without it."""
  from jax_acc.core import tree

  state = State(v=3.0)
  obs = jax_acc.Obstacles.from_boxes(np.array([[7.0, 0.0, 0.0, 1.0, 4.0]]), capacity=2)
  run = jax.jit(lambda c: jax_acc.compute_command(state, 3.0, obs, VEH, PARAMS, None, c))
  free = run(CarriedProgress.empty(jnp.float32(0.0), jnp.float32(0.0)))
  s = float(free.s_safe)
  progress = np.asarray(tree.build_tree(0.0, 3.0, VEH, PARAMS)[1])
  stage = progress[progress > s + 1e-6].min() - s  # the stage after s_safe
  assert 1.0 < s < progress[-1] and float(free.s_plan) == s and 0.05 < stage < 0.2
  for lowered, expected in ((s - 0.4 * stage, s - 0.4 * stage), (s - 1.5, s - stage)):
    # carried 0.5 m ahead of the car's position now: 0.5 m travelled
    out = run(CarriedProgress(s_plan=lowered + 0.5, s_safe=s, x=-0.5, y=0.0))
    assert float(out.s_safe) == s and not bool(out.fail_safe)
    assert float(out.s_plan) == pytest.approx(expected, abs=1e-5)
    assert float(out.progress.max()) <= expected + PARAMS.qp_tol_progress
    assert float(out.v_cmd) <= float(free.v_cmd) + 1e-6


def test_progress_bound_hand_cases():
  """``progress_bound`` against values worked by hand: the margin grows with how far the
  collision sits before the tree's end, never asks a moving car for less than one stage of
  travel, holds a car at rest, never exceeds s_safe, and is the paper's s_safe at margin 0."""
  p = PARAMS.replace(stop_margin=0.3)  # t_s = 2 s / 40 = 0.05 s
  bound = lambda s, reach, v, params=p: float(filter_lib.progress_bound(s, reach, v, params))
  cases = [
    # (s_safe, reach, v0, expected): why
    (3.0, 5.0, 2.0, 2.7),  # collision well before the tree's end: the full margin
    (5.0, 5.0, 5.0, 5.0),  # free road (s_safe = reach): no margin
    (4.9, 5.0, 5.0, 4.8),  # the collision 0.1 m before the end: margin 0.1
    (0.2, 1.0, 2.0, 0.1),  # moving, within the margin: one stage at 2 m/s
    (0.05, 1.0, 2.0, 0.05),  # ... but never beyond s_safe
    (0.2, 1.0, 0.0, 0.0),  # at rest within the margin: stay
    (0.5, 1.0, 0.0, 0.2),  # at rest beyond it: move up to the margin
  ]
  for s, reach, v, expected in cases:
    np.testing.assert_allclose(bound(s, reach, v), expected, atol=1e-6, err_msg=str((s, reach, v)))
  rng = np.random.default_rng(0)
  s, reach = rng.uniform(0.0, 10.0, (2, 200))
  reach = np.maximum(s, reach)
  v = rng.uniform(0.0, 10.0, 200)
  b = np.asarray(jax.vmap(filter_lib.progress_bound, (0, 0, 0, None))(s, reach, v, p))
  assert np.all(b <= s + 1e-6) and np.all(b >= np.minimum(s, 0.05 * v) - 1e-6)
  paper = jax.vmap(filter_lib.progress_bound, (0, 0, 0, None))(s, reach, v, PARAMS)
  np.testing.assert_array_equal(np.asarray(paper), s.astype(np.float32))
