"""The fused CPU kernel of the QP's interior point (jax_acc.kernels.qp) against the JAX version.

Both run the same algorithm in float32; the kernel's accuracy against the exact solver is in
test_velocity_qp.py (parametrised over both). Here: the two agree scene by scene, cold and
warm-started, under jit, vmap (any batch shape) and grad; the selection rule of
``ACCParams.qp_solver``; and the fallback when the kernel cannot be built.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.qp_instances import make_instances
from helpers.scene_helpers import random_scenes

import jax_acc
from jax_acc.core import dynamics, velocity_qp
from jax_acc.kernels import qp as qp_kernel

VEH = jax_acc.VehicleParams.passenger()
KERNEL = jax_acc.ACCParams(qp_solver="kernel")
JAX = jax_acc.ACCParams(qp_solver="jax")


@functools.cache
def _batched(params, warm):
  axes = (0, 0, 0, None, None, 0) if warm else (0, 0, 0, None, None)
  return jax.jit(jax.vmap(jax_acc.compute_command, in_axes=axes))


def _compare(a, b):
  """Agreement of two batched FilterOutputs: the same decisions, the same commands."""
  fa, fb = np.asarray(a.fail_safe), np.asarray(b.fail_safe)
  both = ~fa & ~fb
  dv = np.abs(np.asarray(a.v_cmd) - np.asarray(b.v_cmd))[both]
  print(
    f"fail-safe agreement {np.mean(fa == fb):.4f}; |v_cmd diff| quantiles 0.5/0.98/1: "
    f"{np.quantile(dv, [0.5, 0.98, 1.0])}"
  )
  assert np.mean(fa == fb) >= 0.995, (fa != fb).sum()
  assert both.sum() >= 0.5 * both.size
  # Two float32 runs of the same iterations part where round-off steers them to different
  # (equally converged) iterates: almost all agree to 1e-4 m/s, none by more than 0.01 m/s
  # (the accuracy that matters is 0.05 m/s against the exact optimum, test_velocity_qp.py).
  dv = np.abs(np.asarray(a.v_cmd) - np.asarray(b.v_cmd))[both]
  da = np.abs(np.asarray(a.a_cmd) - np.asarray(b.a_cmd))[both]
  assert np.mean(dv <= 1e-4) >= 0.98 and np.max(dv) <= 1e-2, np.sort(dv)[-5:]
  # a_1 = a_0 + (v_1 - v_0 - t a_0) 2/t: its differences are those of v_1 times 2/t_s = 20.
  assert np.mean(da <= 2e-3) >= 0.98 and np.max(da) <= 0.2, np.sort(da)[-5:]
  obj_a, obj_b = np.asarray(a.objective)[both], np.asarray(b.objective)[both]
  assert np.mean(np.abs(obj_a - obj_b) <= 1e-3 * np.maximum(np.abs(obj_b), 1.0)) >= 0.99
  return both


def test_kernel_equals_jax_version_cold_and_warm():
  state, v_des, obs = random_scenes(1200, seed=21)
  cold_k = _batched(KERNEL, False)(state, v_des, obs, VEH, KERNEL)
  cold_j = _batched(JAX, False)(state, v_des, obs, VEH, JAX)
  _compare(cold_k, cold_j)
  # One step along the plan, warm-started from the shifted solution (as in the closed loop).
  beta = dynamics.slip_angle(state.delta, VEH)
  course, s1 = state.theta + beta, cold_j.progress[:, 1]
  nxt = state.replace(
    x=state.x + s1 * jnp.cos(course),
    y=state.y + s1 * jnp.sin(course),
    v=cold_j.velocity[:, 1],
    a=cold_j.acceleration[:, 1],
  )
  warm = velocity_qp.shift(cold_j.solution)
  _compare(
    _batched(KERNEL, True)(nxt, v_des, obs, VEH, KERNEL, warm),
    _batched(JAX, True)(nxt, v_des, obs, VEH, JAX, warm),
  )


def test_kernel_equals_jax_version_at_a_stage_count_not_a_multiple_of_four():
  """N = 13: 143 rows per scene (the kernel's unrolled reductions have a remainder) and its
  stage-major rows indexed for another N."""
  kernel, jax_ = (jax_acc.ACCParams(qp_solver=q, n_steps=13) for q in ("kernel", "jax"))
  state, v_des, obs = random_scenes(600, seed=22)
  _compare(
    _batched(kernel, False)(state, v_des, obs, VEH, kernel),
    _batched(jax_, False)(state, v_des, obs, VEH, jax_),
  )


def test_kernel_on_qp_instances_of_every_kind():
  """The QP alone on the suite's instances (every kind of helpers.qp_instances)."""
  instances = make_instances(160, seed=3)
  col = lambda k: jnp.asarray(np.array([d[k] for d in instances]), jnp.float32)

  def one(params, v0, a0, v_des, s_safe, kappa):
    problem = velocity_qp.make_problem(v0, a0, v_des, s_safe, kappa, params)
    sol = velocity_qp.solve(problem, params)
    s, v, a = velocity_qp.rollout(sol.jerk, v0, a0, params)
    cost, viol_p, viol_v = velocity_qp.objective(s, v, a, sol.jerk, problem, params)
    gap = velocity_qp.N_ROWS * params.n_steps * sol.mu
    converged = (
      (viol_p <= params.qp_tol_progress)
      & (viol_v <= params.qp_tol_speed)
      & (gap <= params.qp_tol_gap * (1.0 + jnp.abs(cost)))
    )
    return v[1], cost, converged

  args = [col(k) for k in ("v0", "a0", "v_des", "s_safe", "kappa")]
  vk, ck, ok_k = (np.asarray(x) for x in jax.jit(jax.vmap(functools.partial(one, KERNEL)))(*args))
  vj, cj, ok_j = (np.asarray(x) for x in jax.jit(jax.vmap(functools.partial(one, JAX)))(*args))
  assert np.mean(ok_k == ok_j) >= 0.99 and ok_j.mean() >= 0.95
  both = ok_k & ok_j
  assert np.mean(np.abs(vk - vj)[both] <= 1e-4) >= 0.98
  assert np.max(np.abs(vk - vj)[both]) <= 1e-2
  assert np.mean(np.abs(ck - cj)[both] <= 1e-3 * np.maximum(np.abs(cj[both]), 1.0)) >= 0.98


def test_kernel_batch_shapes_unbatched_nested_and_empty():
  state, v_des, obs = random_scenes(24, seed=5)
  flat = _batched(KERNEL, False)(state, v_des, obs, VEH, KERNEL)
  single = jax.jit(jax_acc.compute_command)
  for i in (0, 7, 23):
    one = single(
      jax.tree_util.tree_map(lambda x: x[i], state),
      v_des[i],
      jax.tree_util.tree_map(lambda x: x[i], obs),
      VEH,
      KERNEL,
    )
    np.testing.assert_array_equal(np.asarray(one.jerk), np.asarray(flat.jerk[i]))
  nested = jax.jit(
    jax.vmap(
      jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)),
      in_axes=(0, 0, 0, None, None),
    )
  )
  shape = lambda x: x.reshape((4, 6) + x.shape[1:])
  out = nested(
    jax.tree_util.tree_map(shape, state),
    shape(v_des),
    jax.tree_util.tree_map(shape, obs),
    VEH,
    KERNEL,
  )
  np.testing.assert_array_equal(np.asarray(out.jerk).reshape(24, -1), np.asarray(flat.jerk))
  empty = _batched(KERNEL, False)(
    *jax.tree_util.tree_map(lambda x: x[:0], (state, v_des, obs)), VEH, KERNEL
  )
  assert empty.v_cmd.shape == (0,)


def test_kernel_scene_results_do_not_depend_on_the_batch():
  """The kernel streams scenes through its SIMD lanes (a lane that stops takes the next scene):
  a scene's iterate, with any iteration budget, is bit for bit the same in any batch order and
  equals the JAX version's budgeted loop up to round-off (at budget 0, and after one
  iteration)."""
  instances = make_instances(96, seed=11)
  col = lambda k: jnp.asarray(np.array([d[k] for d in instances]), jnp.float32)
  problems = jax.vmap(velocity_qp.make_problem, in_axes=(0, 0, 0, 0, 0, None))(
    *[col(k) for k in ("v0", "a0", "v_des", "s_safe", "kappa")], KERNEL
  )
  n = KERNEL.n_steps
  budget = np.random.default_rng(2).integers(0, KERNEL.qp_iters + 3, 96)
  budget[::12] = 0
  budget = jnp.asarray(budget, jnp.int32)
  cold = (jnp.zeros((96, n)), jnp.ones((96, 11, n)))

  def kernel(pr, b):
    return jax.jit(jax.vmap(lambda p, j, d, bb: qp_kernel.iterate(p, KERNEL, j, d, bb)))(
      pr, *cold, b
    )

  (it, moved) = kernel(problems, budget)
  perm = np.random.default_rng(3).permutation(96)
  (it_p, moved_p) = kernel(jax.tree_util.tree_map(lambda x: x[perm], problems), budget[perm])
  for x, x_p in zip(it, it_p):
    np.testing.assert_array_equal(np.asarray(x)[perm], np.asarray(x_p))
  moved = np.asarray(moved)
  np.testing.assert_array_equal(moved[perm], np.asarray(moved_p))
  assert np.all(moved <= np.minimum(np.asarray(budget), KERNEL.qp_iters))
  it_full, moved_full = kernel(problems, jnp.full(96, KERNEL.qp_iters, jnp.int32))
  moved_full = np.asarray(moved_full)
  # A budget stops the run there; one at least the full run's count changes nothing.
  short = np.asarray(budget) < moved_full
  assert short.any() and (~short).any()
  np.testing.assert_array_equal(moved[short], np.asarray(budget)[short])
  for x, x_f in zip(it, it_full):
    np.testing.assert_array_equal(np.asarray(x)[~short], np.asarray(x_f)[~short])
  # Budget 0: the starting point, as in the JAX version.
  zero = np.asarray(budget) == 0
  assert zero.any()
  np.testing.assert_array_equal(np.asarray(it[0])[zero], 0.0)
  it_jax = jax.jit(jax.vmap(lambda p, j, d, bb: velocity_qp._iterate_jax(p, JAX, j, d, bb)))(
    problems, *cold, budget
  )
  np.testing.assert_array_equal(np.asarray(it[0])[zero], np.asarray(it_jax[0])[zero])
  for x, x_j in zip(it[1:], it_jax[1:]):  # XLA's rollout rounds differently (1 ulp)
    np.testing.assert_allclose(np.asarray(x)[zero], np.asarray(x_j)[zero], rtol=1e-5)
  # One iteration: the two float32 runs have not parted yet (measured on these scenes: within
  # half this tolerance; after 2 and 3 iterations 1 and 11 of the 96 scenes part beyond it, where
  # round-off steers the two to different iterates).
  one = jnp.ones(96, jnp.int32)
  it_1 = kernel(problems, one)[0][0]
  it_jax_1 = jax.jit(jax.vmap(lambda p, j, d, bb: velocity_qp._iterate_jax(p, JAX, j, d, bb)))(
    problems, *cold, one
  )[0]
  np.testing.assert_allclose(np.asarray(it_1), np.asarray(it_jax_1), rtol=1e-3, atol=1e-3)


def test_a_scene_on_the_division_fallback_leaves_its_lane_mates_alone():
  """The kernel takes 1/sigma and 1/y from one division 1/(sigma y) and falls back to two
  divisions in a lane whose product leaves [1e-30, 1e30]: a warm start with duals of 1e34
  puts one scene there; the 15 scenes streaming beside it must not notice."""
  instances = make_instances(16, seed=12)
  col = lambda k: jnp.asarray(np.array([d[k] for d in instances]), jnp.float32)
  problems = jax.vmap(velocity_qp.make_problem, in_axes=(0, 0, 0, 0, 0, None))(
    *[col(k) for k in ("v0", "a0", "v_des", "s_safe", "kappa")], KERNEL
  )
  n = KERNEL.n_steps
  jerk0, duals0 = jnp.zeros((16, n)), jnp.ones((16, 11, n))
  run = jax.jit(jax.vmap(lambda p, j, d: qp_kernel.iterate(p, KERNEL, j, d)))
  plain, _ = run(problems, jerk0, duals0)
  odd, _ = run(problems, jerk0, duals0.at[3].set(1e34))
  others = np.arange(16) != 3
  assert not np.array_equal(np.asarray(plain[0])[3], np.asarray(odd[0])[3])
  for x, x_odd in zip(plain, odd):
    np.testing.assert_array_equal(np.asarray(x)[others], np.asarray(x_odd)[others])


def test_kernel_propagates_non_finite_problem_data_like_jax():
  n = KERNEL.n_steps
  kappa = jnp.zeros(n + 1)
  for s_safe, v0 in ((jnp.nan, 5.0), (10.0, jnp.inf), (jnp.inf, 4.0)):
    outs = []
    for params in (KERNEL, JAX):
      problem = velocity_qp.make_problem(
        jnp.float32(v0), jnp.float32(0.0), jnp.float32(5.0), jnp.float32(s_safe), kappa, params
      )
      outs.append(
        [
          np.asarray(x)
          for x in jax.jit(lambda p, params=params: velocity_qp._iterate(p, params, None))(problem)
        ]
      )
    # NaN and inf travel through both the same way (NaN-propagating max/min in the kernel).
    for xk, xj in zip(*outs):
      np.testing.assert_array_equal(np.isfinite(xk), np.isfinite(xj))
      np.testing.assert_array_equal(np.isnan(xk), np.isnan(xj))


def test_gradient_through_kernel_is_the_jax_versions():
  """custom_jvp: the tangent is the JAX version's, evaluated at the JAX iterates; only the
  primal values downstream of the QP (the kernel's plan) differ by round-off."""
  state, v_des, obs = random_scenes(8, seed=8)
  names = ("w_vdes", "a_min", "j_max", "a_lat_max", "horizon")
  values = tuple(jnp.float32(getattr(JAX, n)) for n in names)

  def grads(params):
    def v_cmd(values, st, vd, ob):
      p = params.replace(**dict(zip(names, values)))
      return jax_acc.compute_command(st, vd, ob, VEH, p).v_cmd

    g = jax.jit(jax.vmap(jax.grad(v_cmd), in_axes=(None, 0, 0, 0)))(values, state, v_des, obs)
    return np.stack([np.asarray(x) for x in g], axis=-1)  # (scenes, fields)

  gk, gj = grads(KERNEL), grads(JAX)
  assert np.all(np.isfinite(gk)) and np.abs(gj).max() > 0
  scale = np.abs(gj).max(axis=1, keepdims=True)
  assert np.all(np.abs(gk - gj) <= 1e-3 * scale + 1e-7), np.abs(gk - gj) / scale


def _hlo(params, dtype=jnp.float32):
  state, v_des, obs = random_scenes(2, seed=0, dtype=dtype)
  f = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  return jax.jit(f).lower(state, v_des, obs, VEH, params).as_text()


def test_solver_selection():
  assert qp_kernel.TARGET in _hlo(jax_acc.ACCParams())  # auto, float32, CPU
  assert qp_kernel.TARGET in _hlo(KERNEL)
  assert qp_kernel.TARGET not in _hlo(JAX)
  with jax.enable_x64(True):
    assert qp_kernel.TARGET not in _hlo(jax_acc.ACCParams(), jnp.float64)  # auto: JAX
    with pytest.raises(ValueError, match="float32"):
      _hlo(KERNEL, jnp.float64)
  with pytest.raises(ValueError, match="qp_solver"):
    jax_acc.ACCParams(qp_solver="fast")


def test_unavailable_kernel_falls_back_with_one_warning(monkeypatch):
  monkeypatch.setattr(qp_kernel.KERNEL, "load", lambda: (False, "no compiler here (test)"))
  monkeypatch.setattr(qp_kernel.KERNEL, "warned", False)
  with pytest.warns(RuntimeWarning, match="no compiler here"):
    text = _hlo(jax_acc.ACCParams())
  assert qp_kernel.TARGET not in text
  with pytest.raises(RuntimeError, match="no compiler here"):
    _hlo(KERNEL)


def test_build_failure_names_the_compiler(monkeypatch, tmp_path):
  monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
  monkeypatch.setenv("JAX_ACC_CACHE_DIR", str(tmp_path))
  qp_kernel.library_path.cache_clear()
  try:
    with pytest.raises(RuntimeError, match="no C.. compiler"):
      qp_kernel.library_path()
  finally:
    qp_kernel.library_path.cache_clear()


def test_kernel_builds_from_source_into_an_empty_cache(monkeypatch, tmp_path):
  """CI machines may find the library in a cache: build it once more from the source here."""
  import ctypes

  monkeypatch.setenv("JAX_ACC_CACHE_DIR", str(tmp_path))
  qp_kernel.library_path.cache_clear()
  try:
    path = qp_kernel.library_path()
    assert path.parent == tmp_path and path.is_file()
    lib = ctypes.cdll.LoadLibrary(str(path))
    assert hasattr(lib, "JaxAccQpSolve") and hasattr(lib, "jax_acc_qp_solve_batch")
    mtime = path.stat().st_mtime_ns
    qp_kernel.library_path.cache_clear()
    assert qp_kernel.library_path() == path and path.stat().st_mtime_ns == mtime  # reused
  finally:
    qp_kernel.library_path.cache_clear()
