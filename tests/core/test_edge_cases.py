"""Edge cases with their expected behaviour (issue 7, point 3; documented in jax_acc.core.filter).

An obstacle overlapping the car at the start, a stopped car on a free road, speeds above v_max
or negative, steering beyond delta_max, a full obstacle capacity, the rc-car preset at its scale.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from helpers.scene_helpers import (
  EXACT,
  PARAMS,
  RC,
  VEH,
  assert_finite,
  assert_stop,
  command,
  f32,
  place,
)

import jax_acc
from jax_acc.core import collision
from jax_acc.core import filter as filter_lib

T_S = PARAMS.t_s
PRESETS = {"passenger": VEH, "rc_car": RC}


def tree_progress(v):
  """(N+1,) progress of the tree from speed v (docs/method.md, step 1, with the speed floor)."""
  v0 = max(v, PARAMS.v_tree_floor)
  speeds = np.maximum(v0 - np.arange(PARAMS.n_steps) * T_S * v0 / PARAMS.horizon, 0.0)
  return np.concatenate([[0.0], np.cumsum(T_S * speeds)])


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("params", [PARAMS, EXACT], ids=["point", "exact"])
def test_obstacle_overlapping_the_car_at_the_start_stops(preset, params):
  veh = PRESETS[preset]
  w = veh.width
  overlaps = {
    "small box on the CoM": [0.0, 0.0, 0.3, 0.2 * w, 0.2 * w],
    "box across the rear bumper": [-veh.rear_overhang, 0.2 * w, 0.0, 0.6 * w, 0.6 * w],
    "box around the whole car": [0.0, 0.0, 0.0, 4 * veh.length, 4 * w],
  }
  for name, box in overlaps.items():
    for v in (0.0, 0.6 * PARAMS.v_max):
      state, obs = place([box], pose=(35.0, -12.0, 2.5), v=v, delta=0.1)
      out = command(state, jnp.float32(5.0), obs, veh, params)
      assert bool(jnp.all(out.collision[:, 0])), name
      assert float(out.s_safe) == 0.0 and bool(jnp.all(out.safe_progress == 0.0)), name
      assert_stop(out, (name, v))


@pytest.mark.parametrize("preset,v_des,after_1s", [("passenger", 5.0, 1.8), ("rc_car", 1.0, 0.99)])
def test_stopped_car_on_a_free_road_starts_moving(preset, v_des, after_1s):
  """From standstill the tree's speed floor (1 m/s) gives room to start; the jerk and
  acceleration limits ramp the speed up. The loop feeds the plan's (v_1, a_1) back as the next
  (v, a), as the authors did. The acceleration carried into v_des overshoots it (measured: the
  rc car peaks at 1.094 m/s, then settles): the command stays within the per-step bound of
  tests/core/test_properties.py."""
  veh = PRESETS[preset]
  far = [[30.0 * veh.length, 0.0, 0.0, veh.length, veh.width]]  # in the lane, out of reach
  v, a, x, speeds = 0.0, 0.0, 0.0, []
  for _ in range(int(round(2.0 / T_S))):
    state, obs = place(far, pose=(x, 0.0, 0.0), v=v, a=a)
    out = command(state, jnp.float32(v_des), obs, veh, PARAMS)
    assert not bool(out.fail_safe)
    assert float(out.v_cmd) <= max(v_des, v + T_S * max(a, 0.0)) + 0.05
    x, v, a = x + T_S * v, float(out.v_cmd), float(out.a_cmd)
    speeds.append(v)
  speeds = np.array(speeds)
  reached = int(np.argmax(speeds >= v_des - 0.01)) if np.any(speeds >= v_des - 0.01) else None
  assert speeds[0] > 0.0 and np.all(np.diff(speeds[:reached]) >= 0.0)
  assert speeds[19] > after_1s
  if reached is not None:  # settled at the end
    assert abs(speeds[-1] - v_des) < 0.01


@pytest.mark.parametrize("v", [-0.05, PARAMS.v_min])
def test_small_negative_speed_is_read_as_standstill(v):
  state, obs = place([[20.0, 1.0, 0.0, 2.0, 2.0]], v=0.0, a=0.5)
  ref = command(state, jnp.float32(4.0), obs, VEH, PARAMS)
  out = command(state.replace(v=jnp.float32(v)), jnp.float32(4.0), obs, VEH, PARAMS)
  assert not bool(out.fail_safe) and float(out.v_cmd) > 0.0
  for name in ("v_cmd", "a_cmd", "s_safe", "velocity", "tree"):
    np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=name)


@pytest.mark.parametrize("v", [-0.11, -0.5, -5.0])
def test_reversing_gives_the_fail_safe_stop(v):
  """Below v_min the car reverses: the forward-only tree does not describe it."""
  state, obs = place([[20.0, 1.0, 0.0, 2.0, 2.0]], v=v)
  out = command(state, jnp.float32(4.0), obs, VEH, PARAMS)
  assert_stop(out, v)
  assert int(out.fail_safe_cause) == filter_lib.REVERSING  # a finite state: that rule alone


def test_speed_above_v_max_is_braked_to_v_max():
  """The hard bound v_n <= v_max holds from stage 1: one step of braking far beyond a_min
  (paid as slack), so the command is v_max. Far above it the solve fails: the stop.

  By hand, from ``a_0 = 0``: the plan reaches ``v_1 = v_max`` with one jerk,
  ``v_1 = v + t_s^2/2 j_0``, so ``a_1 = t_s j_0 = 2 (v_max - v) / t_s`` (-20 m/s^2 from 10.5 m/s,
  -200 from 15); measured: the solve converges up to 18 m/s and fails from 20 m/s (the speed
  bound is then violated by more than qp_tol_speed: 1.4 m/s from 25 m/s).
  """
  empty = jax_acc.Obstacles.empty(8)
  for v in (10.5, 12.0, 15.0, 25.0, 100.0):
    state = f32(jax_acc.State(v=v))
    out = command(state, jnp.float32(PARAMS.v_max), empty, VEH, PARAMS)
    assert_finite(out, v)
    if v <= 15.0:
      assert not bool(out.fail_safe), v
      assert abs(float(out.v_cmd) - PARAMS.v_max) <= 1e-4, v
      np.testing.assert_allclose(float(out.a_cmd), 2 * (PARAMS.v_max - v) / T_S, rtol=1e-4)
      assert float(jnp.max(out.velocity[1:])) <= PARAMS.v_max + 1e-4, v
    else:
      assert_stop(out, v)
      assert not bool(out.qp_converged), v
      assert float(jnp.max(out.velocity[1:])) > PARAMS.v_max + PARAMS.qp_tol_speed, v
  # A desired speed above v_max is capped too.
  out = command(f32(jax_acc.State(v=8.0)), jnp.float32(30.0), empty, VEH, PARAMS)
  assert not bool(out.fail_safe) and float(out.v_cmd) <= PARAMS.v_max


@pytest.mark.parametrize("preset", PRESETS)
def test_steering_beyond_delta_max_is_read_as_delta_max(preset):
  veh = PRESETS[preset]
  boxes = {
    "passenger": [[6.0, 2.5, 0.2, 2.0, 2.0], [5.5, -3.0, -0.4, 1.0, 2.0]],
    "rc_car": [[0.9, 0.4, 0.2, 0.2, 0.2], [0.8, -0.45, -0.4, 0.1, 0.2]],
  }[preset]
  for delta in (1.5 * veh.delta_max, math.pi / 2, 10.0, -1.2 * veh.delta_max, -7.0):
    clipped = math.copysign(veh.delta_max, delta)
    state, obs = place(
      boxes, pose=(3.0, 4.0, 0.5), v=3.0 if preset == "passenger" else 0.8, delta=delta
    )
    out = command(state, jnp.float32(5.0), obs, veh, PARAMS)
    ref = command(state.replace(delta=jnp.float32(clipped)), jnp.float32(5.0), obs, veh, PARAMS)
    for name in (
      "v_cmd",
      "a_cmd",
      "s_safe",
      "safe_progress",
      "kappa_crit",
      "tree",
      "collision",
      "fail_safe",
    ):
      np.testing.assert_array_equal(
        getattr(out, name), getattr(ref, name), err_msg=f"{name} at delta={delta}"
      )
    assert bool(jnp.any(out.collision)), "the scene must matter"


def test_full_obstacle_capacity():
  """The capacity's last slot counts like any other; one more box is an error."""
  decisive = [12.0, 0.5, 0.3, 2.0, 2.0]  # in the lane, within reach
  far = [[200.0 + 10 * k, 50.0, 0.0, 2.0, 2.0] for k in range(7)]
  state, alone = place([decisive], v=8.0)
  ref = command(state, jnp.float32(8.0), alone, VEH, PARAMS)
  assert 0.1 < float(ref.s_safe) < float(tree_progress(8.0)[-1])
  for slot in range(8):
    boxes = far[:slot] + [decisive] + far[slot:]
    _, obs = place(boxes, v=8.0)
    assert bool(jnp.all(obs.valid))
    out = command(state, jnp.float32(8.0), obs, VEH, PARAMS)
    np.testing.assert_array_equal(out.collision, ref.collision, err_msg=f"slot {slot}")
    assert float(out.v_cmd) == float(ref.v_cmd) and float(out.s_safe) == float(ref.s_safe)
  with pytest.raises(ValueError, match="boxes has 9 rows, more than capacity=8"):
    place(far + [decisive, decisive], v=8.0)


def test_rc_car_at_its_scale():
  """The 1:10 car with the default controller: its own ellipse, tree and stop distances."""
  a, b = collision.ellipse_semi_axes(RC, PARAMS)
  assert math.isclose(float(a), math.sqrt(2) * 0.365, rel_tol=1e-6)
  assert math.isclose(float(b), math.sqrt(2) * 0.125, rel_tol=1e-6)
  progress = tree_progress(1.0)
  v_des = jnp.float32(1.0)
  # Free road at 1 m/s: the full tree progress, the desired speed kept.
  state, obs = place([], v=1.0)
  out = command(state, v_des, obs, RC, PARAMS)
  assert not bool(out.fail_safe) and abs(float(out.v_cmd) - 1.0) < 0.01
  np.testing.assert_allclose(float(out.s_safe), progress[-1], rtol=1e-5)
  # A 0.2 m box 1 m ahead in the lane: the straight branch first touches its rear face (a test
  # point) when x + a > 0.9; s_safe is the progress of the last state before.
  _, obs = place([[1.0, 0.0, 0.0, 0.2, 0.2]], v=1.0)
  out = command(state, v_des, obs, RC, PARAMS)
  expected = progress[progress + float(a) < 0.9][-1]
  np.testing.assert_allclose(float(out.s_safe), expected, rtol=1e-5)
  assert not bool(out.fail_safe) and float(out.v_cmd) <= 1.0
  assert float(jnp.max(out.progress)) <= float(out.s_safe) + PARAMS.qp_tol_progress
  # A box 0.35 m beside the CoM: clear of the rc car's ellipse on every branch, while the
  # passenger car's ellipse would overlap it at the start.
  _, obs = place([[0.0, 0.35, 0.0, 0.2, 0.1]], v=1.0)
  out = command(state, v_des, obs, RC, PARAMS)
  assert not bool(jnp.any(out.collision)) and not bool(out.fail_safe)
  assert_stop(command(state, v_des, obs, VEH, PARAMS))


@pytest.mark.parametrize("params", [PARAMS, EXACT], ids=["point", "exact"])
def test_degenerate_boxes(params):
  """Boxes of zero length or width (an Obstacles built directly; from_boxes rejects them) are
  segments or points: they collide where they meet the ellipse and nowhere else. (The exact
  test used to divide 0 by 0 on their zero-length edges, and to count the origin as inside
  every zero-area box.)"""
  state = f32(jax_acc.State(v=5.0))
  for size in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
    for x, hit in ((2.0, True), (30.0, False)):
      obs = jax_acc.Obstacles(
        boxes=jnp.asarray([[x, 0.0, 0.3, *size]] * 8, jnp.float32), valid=jnp.arange(8) < 1
      )
      out = command(state, jnp.float32(5.0), obs, VEH, params)
      assert bool(jnp.all(out.collision[:, 0])) == hit, (size, x)
      assert bool(out.fail_safe) == hit, (size, x)
