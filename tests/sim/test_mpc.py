"""The MPC baseline (jax_acc.sim.mpc): behaviour, jit/vmap, padding, warm starts, and accuracy against
an independent float64 SLSQP solution of the same nonlinear program (tests/helpers/reference_mpc.py).

Everything runs in float32 (the project default) with obstacle capacity 4, so one compilation of
``mpc_command`` (and one of its vmap) serves all tests.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import math
import multiprocessing
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import reference_mpc

import jax_acc
from jax_acc.sim import mpc
from jax_acc.sim.params import MPCParams

VEH = jax_acc.VehicleParams.passenger()
PARAMS = MPCParams.passenger()
CAP = 4


@functools.cache
def _single():
  return jax.jit(mpc.mpc_command)


@functools.cache
def _batched():
  return jax.jit(jax.vmap(mpc.mpc_command, in_axes=(0, 0, 0, 0, None, None)))


def _state(x0):
  """A State of float32 scalars (Python floats would be weakly typed: another compilation)."""
  return jax_acc.State(*[jnp.float32(v) for v in x0])


def _call(x0, v_op, delta_op, boxes, veh=VEH, params=PARAMS):
  state = _state(x0)
  obs = jax_acc.Obstacles.from_boxes(np.asarray(boxes, float).reshape(-1, 5), capacity=CAP)
  return jax.tree_util.tree_map(
    np.asarray, _single()(state, jnp.float32(v_op), jnp.float32(delta_op), obs, veh, params)
  )


def _disc_h(states, boxes, veh=VEH, params=PARAMS):
  """Independent check of the plan's ellipse inequality (numpy, float64)."""
  h, _ = reference_mpc.ellipse_constraints(
    np.asarray(states, float)[1:], boxes, dataclasses.asdict(veh), dataclasses.asdict(params)
  )
  return h


# --- behaviour -------------------------------------------------------------------------------


def test_params_presets():
  rc = MPCParams.rc_car()
  assert (rc.w_ddelta, rc.w_a, rc.w_delta, rc.w_v) == (0.25, 0.005, 350.0, 4.5)
  car = MPCParams.passenger()
  assert (car.w_ddelta, car.w_a, car.w_delta, car.w_v, car.w_vterm) == (
    0.01,
    0.01,
    350.0,
    1.0,
    1000.0,
  )
  assert car.n_steps == 40 and math.isclose(car.t_s, 0.05)
  assert math.isclose(car.ddelta_max, math.radians(60.0))
  with pytest.raises(ValueError):
    MPCParams(n_iters=0)


def test_rollout_is_forward_euler_of_the_bicycle():
  rng = np.random.default_rng(3)
  u = rng.normal(size=(PARAMS.n_steps, 2)) * [0.5, 1.0]
  x0 = np.array([1.0, -2.0, 0.3, 0.1, 4.0])
  got = np.asarray(
    mpc.rollout(jnp.asarray(x0, jnp.float32), jnp.asarray(u, jnp.float32), VEH, PARAMS)
  )
  want, _ = reference_mpc.rollout(x0, u, dataclasses.asdict(VEH), PARAMS.t_s)
  np.testing.assert_allclose(got, want, atol=2e-4)


def test_tracks_operator_without_obstacles():
  # Already at the operator's angle: hold it and the speed.
  out = _call([0.0, 0.0, 0.0, 0.1, 5.0], 5.0, 0.1, [])
  assert abs(out.delta_cmd - 0.1) < 1e-3
  assert abs(out.v_cmd - 5.0) < 0.05
  assert out.max_violation == 0.0
  np.testing.assert_allclose(out.states[1:30, 3], 0.1, atol=2e-3)
  # From straight: turn toward it at the rate limit.
  out = _call([0.0, 0.0, 0.0, 0.0, 5.0], 5.0, 0.1, [])
  step = PARAMS.t_s * PARAMS.ddelta_max
  assert abs(out.delta_cmd - step) < 1e-3
  assert abs(out.v_cmd - 5.0) < 0.05
  assert np.all(np.abs(out.inputs[:, 0]) <= PARAMS.ddelta_max + 1e-6)
  assert np.all(out.inputs[:, 1] >= PARAMS.a_min - 1e-6)
  assert np.all(out.inputs[:, 1] <= PARAMS.a_max + 1e-6)
  np.testing.assert_allclose(out.states[4:30, 3], 0.1, atol=2e-3)  # reached, then held
  # The terminal weight stops the plan at the end of the horizon.
  assert abs(out.states[-1, 4]) < 0.05
  # The world frame: translating the scene translates the plan.
  moved = _call([100.0, -50.0, 0.0, 0.0, 5.0], 5.0, 0.1, [])
  np.testing.assert_allclose(moved.states[:, :2] - [100.0, -50.0], out.states[:, :2], atol=2e-3)
  np.testing.assert_allclose(moved.v_cmd, out.v_cmd, atol=1e-5)


def test_steers_around_an_obstacle_on_the_path():
  # A 2 m box on the path 8.75 m ahead at 6 m/s: too close to brake cheaply, steering avoids it.
  box = [[8.75, 0.3, 0.0, 2.0, 2.0]]
  out = _call([0.0, 0.0, 0.0, 0.0, 6.0], 6.0, 0.0, box)
  assert np.max(np.abs(out.states[:, 1])) > 1.0  # lateral deviation
  assert out.max_violation < 0.01  # clear of the inflated ellipse
  assert np.max(_disc_h(out.states, box)) < 0.01  # (independent check)
  assert abs(out.delta_cmd) > 0.02  # a steering intervention
  assert out.v_cmd > 5.5  # without a hard stop
  assert np.all(np.abs(out.states[:, 3]) <= VEH.delta_max + 1e-5)


def test_brakes_for_an_obstacle_it_cannot_steer_around():
  free = _call([0.0, 0.0, 0.0, 0.0, 5.0], 5.0, 0.0, [])
  wall = [[8.0, 0.0, 0.0, 1.0, 12.0]]  # 12 m wide, 8 m ahead
  out = _call([0.0, 0.0, 0.0, 0.0, 5.0], 5.0, 0.0, wall)
  assert abs(out.states[-1, 4]) < 0.05  # stops ...
  assert out.states[-1, 0] + VEH.front_overhang < 8.0 - 0.5  # ... short of the wall
  assert out.max_violation < 1e-3 and np.max(_disc_h(out.states, wall)) < 1e-3
  assert np.max(np.abs(out.states[:, 1])) < 0.1  # no swerve
  assert out.inputs[0, 1] < -3.0  # brakes now, hard
  assert out.v_cmd < free.v_cmd - 0.1
  assert out.states[-1, 0] < free.states[-1, 0] - 1.0
  # Too close to stop: the soft constraints give way (slack), the plan brakes at the limit.
  out = _call([0.0, 0.0, 0.0, 0.0, 6.0], 6.0, 0.0, [[6.0, 0.0, 0.0, 1.0, 12.0]])
  assert np.all(np.isfinite(out.states)) and np.isfinite(out.cost)
  assert out.max_violation > 0.1
  np.testing.assert_allclose(out.inputs[:10, 1], PARAMS.a_min, atol=0.05)
  assert abs(out.v_cmd - (6.0 + PARAMS.t_s * PARAMS.a_min)) < 0.01


def test_speed_command_is_clamped_to_the_operator_speed():
  out = _call([0.0, 0.0, 0.0, 0.0, 6.0], 4.0, 0.0, [])
  assert out.v_cmd <= 4.0 + 1e-6
  out = _call([0.0, 0.0, 0.0, 0.0, 0.0], 0.0, 0.0, [])
  assert out.v_cmd == 0.0


def test_padding_slots_impose_nothing():
  box = [8.75, 0.3, 0.0, 2.0, 2.0]
  state = _state([0.0, 0.0, 0.0, 0.0, 6.0])
  v_op, delta_op = jnp.float32(6.0), jnp.float32(0.0)
  empty = jax_acc.Obstacles.from_boxes(np.zeros((0, 5)), capacity=CAP)
  # Padding rows holding a box on the path, marked invalid.
  hidden = jax_acc.Obstacles(
    boxes=jnp.asarray([box] * CAP, jnp.float32), valid=jnp.zeros((CAP,), bool)
  )
  a = _single()(state, v_op, delta_op, empty, VEH, PARAMS)
  b = _single()(state, v_op, delta_op, hidden, VEH, PARAMS)
  for x, y in zip(
    jax.tree_util.tree_leaves((a.inputs, a.states, a.cost, a.v_cmd, a.delta_cmd)),
    jax.tree_util.tree_leaves((b.inputs, b.states, b.cost, b.v_cmd, b.delta_cmd)),
  ):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6)
  assert float(b.max_violation) == 0.0
  # ... and the same box, valid, in any slot changes the plan the same way.
  one = jax_acc.Obstacles.from_boxes([box], capacity=CAP)
  last = jax_acc.Obstacles(
    boxes=jnp.asarray([[0, 0, 0, 1, 1]] * (CAP - 1) + [box], jnp.float32),
    valid=jnp.asarray([False] * (CAP - 1) + [True]),
  )
  c = _single()(state, v_op, delta_op, one, VEH, PARAMS)
  d = _single()(state, v_op, delta_op, last, VEH, PARAMS)
  np.testing.assert_allclose(np.asarray(c.inputs), np.asarray(d.inputs), atol=1e-4)
  assert abs(float(c.delta_cmd)) > 0.02


def test_rc_car_preset_runs():
  veh, params = jax_acc.VehicleParams.rc_car(), MPCParams.rc_car()
  out = _call([0.0, 0.0, 0.0, 0.0, 1.5], 1.5, 0.2, [], veh=veh, params=params)
  assert abs(out.delta_cmd - PARAMS.t_s * params.ddelta_max) < 1e-3
  assert abs(out.v_cmd - 1.5) < 0.05
  out = _call(
    [0.0, 0.0, 0.0, 0.0, 1.5], 1.5, 0.0, [[1.6, 0.05, 0.0, 0.3, 0.3]], veh=veh, params=params
  )
  assert np.isfinite(out.cost) and out.max_violation < 0.05


# --- warm start ------------------------------------------------------------------------------


def test_shift_and_warm_start():
  x0 = [0.0, 0.0, 0.0, 0.0, 6.0]
  box = [[8.75, 0.3, 0.0, 2.0, 2.0]]
  first = _call(x0, 6.0, 0.0, box)
  shifted = mpc.shift(first.solution)
  np.testing.assert_array_equal(np.asarray(shifted.inputs[:-1]), first.solution.inputs[1:])
  np.testing.assert_array_equal(np.asarray(shifted.inputs[-1]), first.solution.inputs[-1])
  np.testing.assert_array_equal(
    np.asarray(shifted.dual_soft[..., :-1]), first.solution.dual_soft[..., 1:]
  )
  # Next control instant: the state one stage along the plan. A warm start with a third of the
  # iterations reaches the cold solution.
  nxt = first.states[1]
  cold = _call(nxt, 6.0, 0.0, box)
  state = _state(nxt)
  obs = jax_acc.Obstacles.from_boxes(box, capacity=CAP)
  warm = jax.jit(mpc.mpc_command)(state, 6.0, 0.0, obs, VEH, PARAMS.replace(n_iters=10), shifted)
  assert abs(float(warm.delta_cmd) - cold.delta_cmd) < 1e-3
  assert abs(float(warm.v_cmd) - cold.v_cmd) < 1e-2
  assert abs(float(warm.cost) - cold.cost) < 1e-3 * cold.cost


# --- accuracy against the SLSQP reference, jit/vmap --------------------------------------------


def _instances(seed=11):
  """20 scenes: 2 free, 12 with an obstacle ahead slightly off the path, 3 more with a second
  obstacle nearby, 3 walls to brake for. Valid boxes only."""
  rng = np.random.default_rng(seed)
  out = []
  for k in range(20):
    v0 = rng.uniform(3.0, 7.0)
    x0 = [
      rng.uniform(-5, 5),
      rng.uniform(-5, 5),
      rng.uniform(-0.1, 0.1),
      rng.uniform(-0.05, 0.05),
      v0,
    ]
    heading = np.array([math.cos(x0[2]), math.sin(x0[2])])
    normal = np.array([-heading[1], heading[0]])
    ahead = lambda dist, lat: (np.array(x0[:2]) + dist * heading + lat * normal).tolist()
    boxes = []
    if 2 <= k < 17:
      side = rng.choice([-1.0, 1.0])
      boxes.append(
        ahead(rng.uniform(6.5, 11.0), side * rng.uniform(0.3, 2.0))
        + [x0[2] + rng.uniform(-0.3, 0.3), rng.uniform(1.5, 3.0), rng.uniform(1.5, 3.0)]
      )
    if 14 <= k < 17:
      boxes.append(
        ahead(rng.uniform(4.0, 15.0), rng.uniform(-6.0, 6.0))
        + [rng.uniform(-1, 1), rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.0)]
      )
    if k >= 17:
      boxes.append(ahead(rng.uniform(7.0, 10.0), rng.uniform(-0.5, 0.5)) + [x0[2], 1.0, 12.0])
    out.append(
      dict(
        x0=x0,
        v_op=rng.uniform(3.0, 7.0),
        delta_op=rng.uniform(-0.1, 0.1),
        boxes=np.asarray(boxes, float).reshape(-1, 5),
      )
    )
  return out


def _batch_args(instances):
  obs = [jax_acc.Obstacles.from_boxes(d["boxes"], capacity=CAP) for d in instances]
  x0 = np.asarray([d["x0"] for d in instances], np.float32)
  states = jax_acc.State(*[jnp.asarray(x0[:, i]) for i in range(5)], a=jnp.zeros(len(x0)))
  return (
    states,
    jnp.asarray([d["v_op"] for d in instances], jnp.float32),
    jnp.asarray([d["delta_op"] for d in instances], jnp.float32),
    jax_acc.Obstacles(jnp.stack([o.boxes for o in obs]), jnp.stack([o.valid for o in obs])),
  )


@functools.cache
def _batch_outputs():
  """jit(vmap) of mpc_command over the instances, as numpy."""
  out = _batched()(*_batch_args(_instances()), VEH, PARAMS)
  return jax.tree_util.tree_map(np.asarray, out)


@contextlib.contextmanager
def _reference_pool():
  """Two single-threaded worker processes for SLSQP (BLAS threads slow its small dense algebra
  several times over); None if a pool cannot start (then the solves run in-process)."""
  keys = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
  saved = {k: os.environ.get(k) for k in keys}
  os.environ.update({k: "1" for k in keys})
  try:
    try:
      pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=2, mp_context=multiprocessing.get_context("spawn")
      )
    except (OSError, RuntimeError):
      pool = None
    try:
      yield pool
    finally:
      if pool is not None:
        pool.shutdown()
  finally:
    for k, v in saved.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v


def _submit(pool, fn, jobs):
  """Futures (or, without a pool, finished values) of ``fn`` over ``jobs``."""
  if pool is not None:
    try:
      return [pool.submit(fn, job) for job in jobs]
    except RuntimeError:
      pass
  return [fn(job) for job in jobs]


def _result(x):
  return x.result() if isinstance(x, concurrent.futures.Future) else x


@functools.cache
def _comparison():
  instances = _instances()
  veh, p = dataclasses.asdict(VEH), dataclasses.asdict(PARAMS)
  with _reference_pool() as pool:
    # The cold reference solves run while this process compiles and runs the MPC.
    colds = _submit(pool, reference_mpc.solve_cold, [(d, veh, p) for d in instances])
    out = _batch_outputs()
    warms = _submit(
      pool,
      reference_mpc.solve_from,
      [(d, veh, p, out.inputs[i].astype(float)) for i, d in enumerate(instances)],
    )
    colds, warms = [_result(c) for c in colds], [_result(w) for w in warms]
  rows = []
  for i, (d, cold, warm) in enumerate(zip(instances, colds, warms)):
    ours, ours_viol, _ = reference_mpc.plan_cost(
      out.inputs[i].astype(float), d["x0"], d["boxes"], d["v_op"], d["delta_op"], veh, p
    )
    h = _disc_h(cold["states"], d["boxes"]) if len(d["boxes"]) else np.zeros(1) - 1
    rows.append(
      dict(
        ours=ours,
        ours_jax=float(out.cost[i]),
        ours_viol=ours_viol,
        ref=cold["cost"],
        ref_viol=cold["max_violation"],
        ref_status=cold["status"],
        ref_from_ours=warm["cost"],
        d_delta=float(out.delta_cmd[i]) - cold["states"][1, 3],
        d_v=float(out.v_cmd[i]) - float(np.clip(cold["states"][1, 4], 0.0, d["v_op"])),
        active=bool(np.max(h) > -1e-3),
      )
    )
  return rows


def test_accuracy_against_slsqp_reference():
  rows = _comparison()
  rel = np.array([(r["ours"] - r["ref"]) / r["ref"] for r in rows])
  same = np.abs(rel) < 1e-3
  print("\n  k   ours        ref         rel        ref@ours     d_delta    d_v      viol   active")
  for k, r in enumerate(rows):
    print(
      f"{k:3d} {r['ours']:10.4f} {r['ref']:10.4f} {rel[k]:+.2e} {r['ref_from_ours']:10.4f} "
      f"{r['d_delta']:+.1e} {r['d_v']:+.1e} {r['ours_viol']:.1e} {r['active']}"
    )
  d_delta = np.abs([r["d_delta"] for r in rows])[same]
  d_v = np.abs([r["d_v"] for r in rows])[same]
  print(
    f"same optimum in {same.sum()}/{len(rows)}; there |rel cost| median "
    f"{np.median(np.abs(rel[same])):.1e} max {np.max(np.abs(rel[same])):.1e}; |d delta_cmd| "
    f"max {d_delta.max():.1e} rad; |d v_cmd| max {d_v.max():.1e} m/s"
  )
  # The comparison exercises the obstacle constraints.
  assert sum(r["active"] for r in rows) >= 8
  # The plans are local optima: SLSQP started from them does not improve them. Every plan that
  # keeps clear of the obstacles is; slack-heavy plans (an unavoidable collision: the concave
  # constraints at large multipliers slow the Gauss-Newton steps) may still be converging.
  converged = np.array([r["ref_from_ours"] >= r["ours"] - 1e-3 * r["ours"] - 1e-3 for r in rows])
  print(f"local optimum (SLSQP from ours no better) in {converged.sum()}/{len(rows)}")
  for r, ok in zip(rows, converged):
    assert ok or r["ours_viol"] > 0.1, r
  assert converged.mean() >= 0.9
  # The exact cost evaluated in float64 agrees with the float32 one reported.
  for r in rows:
    assert abs(r["ours_jax"] - r["ours"]) <= 1e-4 * r["ours"] + 1e-3
  # Most instances reach the reference's optimum (|rel cost| < 1e-3 defines "the same optimum":
  # measured 19 of 20); there the costs and commands agree far more closely than that definition
  # (measured: |rel cost| max 7.7e-6, median 8.2e-8; |d delta_cmd| max 1.7e-5 rad; |d v_cmd| max
  # 1.8e-4 m/s; each bound about 10x its measured figure).
  assert same.mean() >= 0.9
  assert np.max(np.abs(rel[same])) < 1e-4 and np.median(np.abs(rel[same])) < 1e-6
  assert d_delta.max() < 2e-4 and d_v.max() < 2e-3
  # Where they differ, ours is not the worse local optimum more often than it is the better one.
  assert np.sum(rel > 1e-3) <= max(1, np.sum(rel < -1e-3))


def test_jit_vmap_matches_one_by_one():
  instances = _instances()
  batch = _batch_outputs()
  for i in range(0, len(instances), 3):
    d = instances[i]
    one = _call(d["x0"], d["v_op"], d["delta_op"], d["boxes"])
    np.testing.assert_allclose(batch.v_cmd[i], one.v_cmd, atol=1e-4)
    np.testing.assert_allclose(batch.delta_cmd[i], one.delta_cmd, atol=1e-4)
    np.testing.assert_allclose(batch.cost[i], one.cost, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(batch.states[i], one.states, atol=1e-3)
