"""The fused CPU kernel of the QP's interior point (jax_acc.kernels.qp) against the JAX version.

Both run the same algorithm in float32; the kernel's accuracy against the exact solver is in
test_velocity_qp.py (parametrised over both). Here: the two agree scene by scene, cold and
warm-started, under jit and vmap (any batch shape); the kernel's derivative against finite
differences of the exact solver; the selection rule of ``ACCParams.qp_solver``; and the fallback
when the kernel cannot be built.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.qp_instances import make_instances
from helpers.reference_qp import solve_reference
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


# The gradient test: d v_1 / d theta of the kernel-solved QP against central differences of the
# exact solver, theta the weights and limits and the QP's data (the names and full-scale changes
# of benchmarks/qp_derivatives.py; each derivative is scaled to m/s of command per full-scale
# change of its parameter).
GRAD_NAMES = ("w_vdes", "w_vterm", "a_min", "a_max", "j_max", "v_des", "s_safe", "v0", "a0")
GRAD_SCALES = np.array([12.5, 5000.0, 3.5, 2.0, 15.0, 10.0, 10.0, 10.0, 3.5])
# Kinds of helpers.qp_instances where the command moves with a parameter, and those parameters
# (each derivative of at least 10 times its tolerance below, asserted).
GRAD_SIZEABLE = {
  "braking": ("w_vdes", "v_des"),  # j_0 inside its bounds: v_1 trades tracking against slack
  "a_min_limit": ("a_min",),  # a_1 = a_min: d v_1 / d a_min = t/2
  "a_max_limit": ("a_max",),  # a_1 = a_max: d v_1 / d a_max = t/2
  "terminal": ("j_max",),  # j_0 = -j_max: d v_1 / d j_max = -t^2/2
}
GRAD_PER_KIND = 6  # seed 13
GRAD_STEP = 1e-4  # of each full scale (benchmarks/qp_derivatives.py's step scan)
# |kernel - reference| <= rtol |reference| + atol, scaled. Measured on these 24 instances: the
# largest relative error where the derivative is sizeable (the kind), the largest absolute error
# where it is zero; the bounds 3-5 times those. The float32 unrolled derivative (docs/qp-
# derivatives.md: p90 7e-3 over its instances) is far from exact where the float32 iterate is
# loosely converged; in "braking" the command moves with a_min and w_vterm through the slack of
# every stage, which the iterate (stopped at a complementarity of 1e-6 |objective|) resolves
# loosely: measured errors of 9.5 times and 16 % of derivatives about 1e-3, not compared.
GRAD_TOL = {
  #          rtol   atol        measured: relative (where sizeable), absolute (where zero)
  "w_vdes": (0.1, 2e-4),  # 2.4e-2 (braking), 3.6e-5
  "w_vterm": (0.1, 2e-4),  # -, 4.0e-5
  "a_min": (0.03, 1e-3),  # 9.0e-3 (a_min_limit), 2.5e-4
  "a_max": (0.01, 2e-4),  # 3.3e-3 (a_max_limit), 2.9e-5
  "j_max": (1e-3, 1e-3),  # 2.2e-4 (terminal), 2.3e-4
  "v_des": (0.1, 3e-4),  # 2.4e-2 (braking), 6.3e-5
  "s_safe": (0.1, 2e-2),  # -, 3.8e-3 (braking)
  "v0": (0.01, 1e-3),  # 1.8e-3, -
  "a0": (0.05, 1e-3),  # 1.5e-2, -
}
GRAD_NOT_COMPARED = {("braking", "a_min"), ("braking", "w_vterm")}


def _v1_kernel(theta, kappa):
  """v_1 of the QP solved by the kernel, ``theta`` the ``GRAD_NAMES`` values."""
  p = KERNEL.replace(**dict(zip(GRAD_NAMES[:5], theta[:5])))
  v_des, s_safe, v0, a0 = theta[5:]
  sol = velocity_qp.solve(velocity_qp.make_problem(v0, a0, v_des, s_safe, kappa, p), p)
  return velocity_qp.rollout(sol.jerk, v0, a0, p)[1][1]


def _v1_exact(theta, kappa):
  """v_1 of the exact solution (Clarabel to 1e-12), NaN if not solved."""
  v_des, s_safe, v0, a0 = theta[5:]
  overrides = dict(zip(GRAD_NAMES[:5], theta[:5]))
  r = solve_reference(v0, a0, v_des, s_safe, kappa, KERNEL, tol=1e-12, **overrides)
  return r["v"][1] if r["status"] == "optimal" else np.nan


def test_gradient_through_kernel_matches_exact_finite_differences():
  """The kernel's derivative of the command v_1 (its custom_jvp: the JAX version's iterations,
  unrolled; reverse mode, as tuning uses it) against central differences of Clarabel (float64),
  on instances whose active set does not change within the step (forward and backward
  differences agree), where the command moves with w_vdes, v_des, a_min, a_max and j_max."""
  kinds = tuple(GRAD_SIZEABLE)
  instances = make_instances(GRAD_PER_KIND * len(kinds), seed=13, kinds=kinds)
  kind = np.array([d["kind"] for d in instances])
  theta = np.array(
    [
      [getattr(KERNEL, k) for k in GRAD_NAMES[:5]] + [d[k] for k in GRAD_NAMES[5:]]
      for d in instances
    ]
  )
  kappa = np.array([d["kappa"] for d in instances])
  v1 = np.array([_v1_exact(th, ka) for th, ka in zip(theta, kappa)])
  plus, minus = np.empty_like(theta), np.empty_like(theta)
  h = GRAD_STEP * GRAD_SCALES
  for i, (th, ka) in enumerate(zip(theta, kappa)):
    for k in range(len(GRAD_NAMES)):
      for sign, out in ((1.0, plus), (-1.0, minus)):
        out[i, k] = _v1_exact(th + sign * h * (np.arange(len(GRAD_NAMES)) == k), ka)
  assert np.all(np.isfinite(plus)) and np.all(np.isfinite(minus)) and np.all(np.isfinite(v1))
  ref = (plus - minus) / (2 * h) * GRAD_SCALES
  # The derivative exists at these instances: one-sided differences agree (measured 2.5e-7).
  kink = np.abs((plus - v1[:, None]) - (v1[:, None] - minus)) / h * GRAD_SCALES
  assert np.all(kink <= 1e-4), np.max(kink, axis=0)
  g = jax.jit(jax.vmap(jax.grad(_v1_kernel)))(
    jnp.asarray(theta, jnp.float32), jnp.asarray(kappa, jnp.float32)
  )
  g = np.asarray(g, np.float64) * GRAD_SCALES
  assert np.all(np.isfinite(g))
  rtol, atol = (np.array([GRAD_TOL[n][c] for n in GRAD_NAMES]) for c in (0, 1))
  compared = ~np.array([[(k, n) in GRAD_NOT_COMPARED for n in GRAD_NAMES] for k in kind])
  bad = (np.abs(g - ref) > rtol * np.abs(ref) + atol) & compared
  assert not bad.any(), [
    (kind[i], GRAD_NAMES[k], float(g[i, k]), float(ref[i, k])) for i, k in zip(*np.nonzero(bad))
  ]
  # The parameters each kind is for move the command well above their tolerance floor.
  for k, names in GRAD_SIZEABLE.items():
    for n in names:
      c = GRAD_NAMES.index(n)
      assert np.all(np.abs(ref[kind == k, c]) >= 10 * atol[c]), (k, n, ref[kind == k, c])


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
