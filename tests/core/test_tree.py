"""The trajectory tree against an independent float64 forward-Euler loop (tests/helpers/reference_tree.py).

Checks ``jax_acc.core.tree.build_tree`` (vehicle frame) and ``compute_command(...).tree`` (world frame,
from a non-trivial start pose) for both vehicle presets: steering saturation inside the horizon,
initial steering beyond ``delta_max``, the tree-speed floor, progress, and the critical curvature
``kappa_crit``. JAX runs in float32 (the default), the reference in float64; positions agree to
1e-4 m.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import reference_tree as ref

import jax_acc
from jax_acc.core import tree

PRESETS, CASES, ALL_CASES = ref.PRESETS, ref.CASES, ref.ALL_CASES
PARAMS = jax_acc.ACCParams()
POS_TOL = 1e-4  # [m], float32 vs float64
ANGLE_TOL = 1e-5  # [rad]
CAPACITY = 8  # the same obstacle capacity as test_safe_progress: one compilation is shared
START_POSE = (12.3, -4.5, 2.1)

_compute = jax.jit(jax_acc.compute_command)


def _filter_output(veh, delta, v, pose=START_POSE):
  state = jax_acc.State(
    x=float(pose[0]), y=float(pose[1]), theta=float(pose[2]), delta=float(delta), v=float(v), a=0.0
  )
  obs = jax_acc.Obstacles.empty(capacity=CAPACITY)
  return _compute(state, 3.0, obs, veh, PARAMS)


def _assert_states_close(got, want):
  got = np.asarray(got, np.float64)
  np.testing.assert_allclose(got[..., 0], want[..., 0], rtol=0, atol=POS_TOL, err_msg="x")
  np.testing.assert_allclose(got[..., 1], want[..., 1], rtol=0, atol=POS_TOL, err_msg="y")
  np.testing.assert_allclose(got[..., 2], want[..., 2], rtol=0, atol=ANGLE_TOL, err_msg="theta")
  np.testing.assert_allclose(got[..., 3], want[..., 3], rtol=0, atol=ANGLE_TOL, err_msg="delta")
  np.testing.assert_allclose(got[..., 4], want[..., 4], rtol=0, atol=1e-5, err_msg="v")


def test_reference_is_meaningful():
  """The chosen cases exercise what they claim (guards the test design, not the library)."""
  for name, make in PRESETS.items():
    veh = make()
    dmax = veh.delta_max
    saturating = [(d, v) for d, v in CASES[name] if abs(d) < dmax]
    n_sat = 0
    for d, v in saturating:
      states, _ = ref.tree_np(d, v, veh, PARAMS)
      # A branch that starts below the limit and reaches it strictly inside the horizon.
      reached = np.abs(states[:, 1:-1, 3]) >= dmax - 1e-12
      n_sat += int(np.any(reached))
    assert n_sat == len(saturating), name
    assert any(abs(d) > dmax for d, _ in CASES[name]), name
  # Branch rates span [-ddmax, ddmax] with 0 in the middle (M odd).
  rates = ref.branch_rates_np(PARAMS)
  assert rates[0] == -PARAMS.ddelta_max and rates[-1] == PARAMS.ddelta_max
  assert rates[PARAMS.n_branches // 2] == 0.0


@pytest.mark.parametrize("name,delta,v", ALL_CASES)
def test_build_tree_matches_euler_loop(name, delta, v):
  veh = PRESETS[name]()
  states, progress = tree.build_tree(delta, v, veh, PARAMS)
  want, want_progress = ref.tree_np(delta, v, veh, PARAMS)
  assert states.shape == (PARAMS.n_branches, PARAMS.n_steps + 1, 5)
  assert progress.shape == (PARAMS.n_steps + 1,)
  _assert_states_close(states, want)
  # Progress is the same along every branch (the speed profile ignores steering).
  for m in range(PARAMS.n_branches):
    np.testing.assert_allclose(np.asarray(progress), want_progress[m], rtol=0, atol=POS_TOL)


@pytest.mark.parametrize("name", list(PRESETS))
def test_compute_command_tree_in_world_frame(name):
  veh = PRESETS[name]()
  for delta, v in CASES[name]:
    out = _filter_output(veh, delta, v)
    want, _ = ref.tree_np(delta, v, veh, PARAMS, pose=START_POSE)
    assert out.tree.shape == (PARAMS.n_branches, PARAMS.n_steps + 1, 5)
    _assert_states_close(out.tree, want)


@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("v", [0.0, 0.5])
def test_speed_floor(name, v):
  veh = PRESETS[name]()
  out = _filter_output(veh, 0.1, v)
  speed = np.asarray(out.tree[..., 4])
  # v0 = max(v, 1.0) = 1.0 on every branch; a_stop = -1/T_H brings it to 0 at n = N.
  np.testing.assert_allclose(speed[:, 0], 1.0, rtol=0, atol=1e-7)
  expected = np.maximum(1.0 - np.arange(PARAMS.n_steps + 1) * PARAMS.t_s / PARAMS.horizon, 0.0)
  np.testing.assert_allclose(speed, np.broadcast_to(expected, speed.shape), rtol=0, atol=1e-6)
  want, _ = ref.tree_np(0.1, v, veh, PARAMS, pose=START_POSE)
  _assert_states_close(out.tree, want)


@pytest.mark.parametrize("name", list(PRESETS))
def test_initial_delta_is_clipped(name):
  veh = PRESETS[name]()
  for delta in (veh.delta_max + 0.3, -veh.delta_max - 0.2):
    states, _ = tree.build_tree(delta, 4.0, veh, PARAMS)
    d = np.asarray(states[..., 3])
    np.testing.assert_allclose(d[:, 0], np.sign(delta) * veh.delta_max, rtol=0, atol=1e-7)
    assert np.all(np.abs(d) <= veh.delta_max + 1e-6)


@pytest.mark.parametrize("name,delta,v", ALL_CASES)
def test_kappa_crit_matches_reference(name, delta, v):
  veh = PRESETS[name]()
  want = ref.critical_curvature_np(delta, veh, PARAMS)
  np.testing.assert_allclose(
    np.asarray(tree.critical_curvature(delta, veh, PARAMS)), want, rtol=1e-5, atol=1e-6
  )


@pytest.mark.parametrize("name", list(PRESETS))
def test_compute_command_kappa_crit(name):
  veh = PRESETS[name]()
  for delta, v in CASES[name]:
    out = _filter_output(veh, delta, v)
    want = ref.critical_curvature_np(delta, veh, PARAMS)
    assert out.kappa_crit.shape == (PARAMS.n_steps + 1,)
    np.testing.assert_allclose(np.asarray(out.kappa_crit), want, rtol=1e-5, atol=1e-6)
  # delta = 0 takes the -ddmax branch: negative curvature after stage 0.
  out = _filter_output(veh, 0.0, 5.0)
  k = np.asarray(out.kappa_crit)
  assert k[0] == 0.0 and np.all(k[1:] < 0.0)


@pytest.mark.parametrize("name", list(PRESETS))
def test_tolerance_discriminates_update_order(name):
  """The comparison can fail: updating delta before the pose moves the tree by far more than
  POS_TOL, and so does a tree without the speed floor."""
  veh = PRESETS[name]()
  delta, v = CASES[name][1]
  states = np.asarray(tree.build_tree(delta, v, veh, PARAMS)[0], np.float64)
  wrong, _ = ref.tree_np(delta, v, veh, PARAMS, order="delta_first")
  assert np.max(np.abs(states[..., :2] - wrong[..., :2])) > 100 * POS_TOL
  slow = np.asarray(tree.build_tree(0.0, 0.5, veh, PARAMS)[0], np.float64)
  params_no_floor = PARAMS.replace(v_tree_floor=0.0)
  no_floor, _ = ref.tree_np(0.0, 0.5, veh, params_no_floor)
  assert np.max(np.abs(slow[..., 0] - no_floor[..., 0])) > 100 * POS_TOL


@pytest.mark.parametrize("name", list(PRESETS))
def test_tree_in_float64_keeps_float64_precision(name):
  """With float64 enabled, float64 inputs give a float64 tree (the branch rates included) that
  matches the numpy loop to 1e-9 m, where float32 is off by ~1e-6; float32 inputs still give a
  float32 tree (the inputs, not the global setting, choose the precision)."""
  veh = PRESETS[name]()
  delta, v = CASES[name][1]
  with jax.enable_x64(True):
    states, progress = tree.build_tree(np.float64(delta), np.float64(v), veh, PARAMS)
    assert states.dtype == np.float64 and progress.dtype == np.float64
    single, _ = tree.build_tree(np.float32(delta), np.float32(v), veh, PARAMS)
    assert single.dtype == np.float32
  want, want_progress = ref.tree_np(delta, v, veh, PARAMS)
  np.testing.assert_allclose(np.asarray(states), want, rtol=0, atol=1e-9)
  np.testing.assert_allclose(np.asarray(progress), want_progress[0], rtol=0, atol=1e-9)
