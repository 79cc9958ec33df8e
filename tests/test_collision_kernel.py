"""The first-collision CPU kernel (jax_acc.collision_kernel) against the JAX search.

The kernel runs collision.py's test on the same tree states but stops each branch at its first
collision and culls far boxes: its first colliding stages must equal the JAX search's over
collision.collision_matrix everywhere, for both tests, including hits at the culling radius,
touching boxes, padding slots and every batch shape; the filter's outputs must not depend on
``ACCParams.collision_solver``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jax_acc
from jax_acc import collision, collision_kernel, dynamics, safe_progress, tree
from test_filter import random_scenes

VEH = jax_acc.VehicleParams.passenger()


@functools.lru_cache(maxsize=None)
def _first_both(test):
  params = jax_acc.ACCParams(collision_test=test)
  a, b = collision.ellipse_semi_axes(VEH, params)

  def one(state, obs):
    boxes = collision.boxes_to_frame(obs.boxes, state.x, state.y, state.theta)
    states, _ = tree.build_tree(state.delta, state.v, VEH, params)
    x, y, th = states[..., 0], states[..., 1], states[..., 2]
    hits = collision.collision_matrix(x, y, th, boxes, obs.valid, VEH, params)
    kernel = collision_kernel.first_collision(x, y, dynamics.cos_sin(th), boxes, obs.valid,
                                              a, b, test == "exact")
    return safe_progress.first_collision(hits), kernel

  return jax.jit(jax.vmap(one))


@pytest.mark.parametrize("test", ["point", "exact"])
def test_kernel_first_collision_equals_the_jax_search(test):
  state, _, obs = random_scenes(3000, seed=41)
  want, got = (np.asarray(x) for x in _first_both(test)(state, obs))
  n1 = jax_acc.ACCParams().n_steps + 1
  # Both kinds are well represented: branches that collide at various stages, and free ones.
  assert 0.2 < np.mean(want < n1) < 0.95 and len(np.unique(want)) > 20
  np.testing.assert_array_equal(got, want)


def _scene(boxes, capacity=4, **state):
  obs = jax_acc.Obstacles.from_boxes(boxes, capacity=capacity)
  st = jax_acc.State(**{"x": 0.0, "y": 0.0, "theta": 0.0, "delta": 0.0, "v": 0.0, "a": 0.0,
                        **state})
  batch = lambda t: jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], t)
  return batch(st), batch(obs)


@pytest.mark.parametrize("test", ["point", "exact"])
def test_hits_at_the_culling_radius_and_touching_boxes(test):
  """A long thin box whose far end just reaches into the ellipse's tip is the farthest hit the
  culling must keep; the same box moved out until it only touches collides for neither."""
  params = jax_acc.ACCParams(collision_test=test)
  a, _ = collision.ellipse_semi_axes(VEH, params)
  a = float(a)
  length, width = 6.0, 0.02
  for inside, expect in ((1e-3, True), (-1e-3, False)):
    # Along the heading: the box spans [a - inside, a - inside + length] on the x axis.
    centre = a - inside + length / 2
    state, obs = _scene([[centre, 0.0, 0.0, length, width]], v=0.0)
    want, got = (np.asarray(x)[0] for x in _first_both(test)(state, obs))
    np.testing.assert_array_equal(got, want)
    assert bool(want[0] == 0) == expect, (inside, want)
  # Diagonal far box just out of reach at every state of a standing car: nothing to find.
  far = a + 0.5 * math.hypot(3.0, 2.0) + 0.5
  state, obs = _scene([[far / math.sqrt(2), far / math.sqrt(2), math.pi / 4, 3.0, 2.0]])
  want, got = (np.asarray(x)[0] for x in _first_both(test)(state, obs))
  np.testing.assert_array_equal(got, want)
  assert np.all(want == params.n_steps + 1)


def test_padding_slots_never_collide():
  boxes = np.zeros((1, 4, 5), np.float32)
  boxes[0, :, 3:] = 10.0                                        # huge boxes on the car ...
  obs = jax_acc.Obstacles(boxes=jnp.asarray(boxes), valid=jnp.zeros((1, 4), bool))   # ... padding
  state = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32)[None],
                                 jax_acc.State(x=0.0, y=0.0, v=5.0))
  want, got = (np.asarray(x) for x in _first_both("point")(state, obs))
  assert np.all(got == want) and np.all(got == jax_acc.ACCParams().n_steps + 1)


def test_filter_outputs_do_not_depend_on_the_collision_solver():
  state, v_des, obs = random_scenes(400, seed=43)
  outs = {}
  for solver in ("kernel", "jax"):
    params = jax_acc.ACCParams(collision_solver=solver)
    f = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))
    outs[solver] = f(state, v_des, obs, VEH, params)
  for name in ("v_cmd", "a_cmd", "s_safe", "safe_progress", "fail_safe", "collision"):
    np.testing.assert_array_equal(np.asarray(getattr(outs["kernel"], name)),
                                  np.asarray(getattr(outs["jax"], name)), err_msg=name)


def test_batch_shapes_unbatched_nested_and_empty():
  state, v_des, obs = random_scenes(12, seed=44)
  params = jax_acc.ACCParams(collision_solver="kernel")
  flat = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
      state, v_des, obs, VEH, params)
  take = lambda t, i: jax.tree_util.tree_map(lambda v: v[i], t)
  one = jax.jit(jax_acc.compute_command)(take(state, 5), v_des[5], take(obs, 5), VEH, params)
  np.testing.assert_array_equal(np.asarray(one.safe_progress), np.asarray(flat.safe_progress[5]))
  shape = lambda t: jax.tree_util.tree_map(lambda v: v.reshape((3, 4) + v.shape[1:]), t)
  nested = jax.jit(jax.vmap(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)),
                            in_axes=(0, 0, 0, None, None)))(
      shape(state), shape(v_des), shape(obs), VEH, params)
  np.testing.assert_array_equal(np.asarray(nested.safe_progress).reshape(12, -1),
                                np.asarray(flat.safe_progress))
  empty = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))(
      *jax.tree_util.tree_map(lambda v: v[:0], (state, v_des, obs)), VEH, params)
  assert empty.safe_progress.shape == (0, params.n_branches)


def _hlo(params, dtype=np.float32, capacity=8):
  state, v_des, obs = random_scenes(2, seed=0, dtype=dtype, capacity=capacity)
  f = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  return jax.jit(f).lower(state, v_des, obs, VEH, params).as_text()


def test_solver_selection_and_fallback(monkeypatch):
  assert collision_kernel.TARGET in _hlo(jax_acc.ACCParams())
  assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(collision_solver="jax"))
  # More obstacle slots than the kernel takes: the JAX search, or an error where insisted on.
  assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(), capacity=70)
  with pytest.raises(ValueError, match="obstacle slots"):
    _hlo(jax_acc.ACCParams(collision_solver="kernel"), capacity=70)
  with pytest.raises(ValueError, match="collision_solver"):
    jax_acc.ACCParams(collision_solver="fast")
  monkeypatch.setattr(collision_kernel, "_load", lambda: (False, "no compiler here (test)"))
  collision_kernel.warn_unavailable.cache_clear()
  try:
    with pytest.warns(RuntimeWarning, match="no compiler here"):
      assert collision_kernel.TARGET not in _hlo(jax_acc.ACCParams(qp_solver="jax"))
    with pytest.raises(RuntimeError, match="no compiler here"):
      _hlo(jax_acc.ACCParams(collision_solver="kernel"))
  finally:
    collision_kernel.warn_unavailable.cache_clear()


def test_kernel_builds_from_source_into_an_empty_cache(monkeypatch, tmp_path):
  import ctypes
  from jax_acc import kernel_build
  monkeypatch.setenv("JAX_ACC_CACHE_DIR", str(tmp_path))
  path = kernel_build.build(collision_kernel.SOURCE)
  assert path.parent == tmp_path and path.is_file()
  lib = ctypes.cdll.LoadLibrary(str(path))
  assert hasattr(lib, "JaxAccFirstCollision") and hasattr(lib, "jax_acc_first_collision_batch")
  mtime = path.stat().st_mtime_ns
  assert kernel_build.build(collision_kernel.SOURCE) == path and path.stat().st_mtime_ns == mtime
