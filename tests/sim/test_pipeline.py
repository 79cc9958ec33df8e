"""The perception pipeline in the closed loop (``simulate(..., perception_model=...)``): the
paper scenario fed by the passenger car's lidar against the same scenario fed the true boxes,
a blackout with and without the obstacle memory, and the loop without a pipeline against
today's loop bit for bit."""

from __future__ import annotations

import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import paper_runs

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics, scenarios
from jax_acc.sim.faults import Faults
from jax_acc.sim.pipeline import Pipeline

#: sha256 of the paper scenario's ACC Record (every field, sorted by name, float32 bytes) as
#: the loop gave it before ``perception_model`` existed (main at 8d66214, jax 0.10.2, x86-64
#: CPU). A different jax or CPU may legitimately change the bits: then recompute it at a commit
#: without the pipeline, never from the code under test.
TODAY = "719702edf549ed88338c3a1e241dd8a3d81d0e8c9d51830c7d5053a1d9aaee93"
TODAY_JAX = "0.10.2"


def _digest(rec) -> str:
  h = hashlib.sha256()
  for name in sorted(vars(rec)):
    h.update(name.encode())
    h.update(np.ascontiguousarray(getattr(rec, name)).tobytes())
  return h.hexdigest()


@pytest.mark.skipif(jax.__version__ != TODAY_JAX, reason="the digest is of jax " + TODAY_JAX)
def test_no_perception_model_is_todays_loop_bit_for_bit():
  rec, _ = paper_runs.paper_run("acc")  # simulate(...) with perception_model left at None
  assert _digest(rec) == TODAY


def test_a_trajectory_world_is_refused():
  sc = scenarios.paper()
  with pytest.raises(ValueError, match="static Obstacles only"):
    simulation.simulate(
      jax_acc.State(v=sc.v0),
      paper_runs.paper_world(standing_traffic=True),
      sc.vehicle,
      paper_runs.PARAMS,
      sc.sim,
      perception_model=Pipeline.preset("passenger"),
    )


#: The four runs of ``_lidar_runs``: (memory, blackout). The blackout (every detection missed)
#: is 1.5 s from t = 20 s, when the car stands in front of obstacle 4.
_RUNS = ((False, False), (True, False), (False, True), (True, True))


@functools.cache
def _lidar_runs():
  """(Record of numpy arrays with a leading axis of 4, (4, T) body collisions): the paper
  scenario through the passenger lidar, ``_RUNS``, in one compiled ``vmap``."""
  sc = scenarios.paper()
  world = paper_runs.paper_world()
  pipes = [Pipeline.preset("passenger", memory=m, key=(0, 7)) for m, _ in _RUNS]
  fault = [Faults(miss_time=20.0, miss_duration=1.5) if b else Faults() for _, b in _RUNS]
  stack = lambda trees: jax.tree_util.tree_map(
    lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees
  )

  def run(pipe, fl):
    return simulation.simulate(
      jax_acc.State(v=sc.v0),
      world,
      sc.vehicle,
      paper_runs.PARAMS,
      sc.sim,
      "acc",
      sc.duration,
      fault_model=fl,
      perception_model=pipe,
    )

  rec = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(run))(stack(pipes), stack(fault)))
  hit = jax.vmap(
    lambda x, y, th: metrics.body_collisions(x, y, th, world.boxes, world.valid, sc.vehicle)
  )(rec.x, rec.y, rec.theta)
  return rec, np.asarray(hit)


def _take(rec, k):
  return jax.tree_util.tree_map(lambda x: x[k], rec)


def _min_speed_near(rec, x_obstacle):
  m = (rec.x > x_obstacle - 8.0) & (rec.x < x_obstacle + 2.0)
  return rec.v[m].min()


def _stop_x(rec):
  stopped = rec.v < 1e-3
  assert stopped.any()
  return rec.x[np.argmax(stopped)]


def test_lidar_fed_acc_stops_like_the_box_fed_one():
  """No memory (the paper's chain): no collision, the same standstill before obstacle 4 and the
  same passes of obstacles 1-3, never faster than the box-fed run. Measured (key (0, 7)):
  standstill at 65.16 m against 65.35 m; lowest speeds near obstacles 1-3 5.00 / 3.67 / 1.77
  m/s against 5.00 / 3.81 / 2.22 (the lidar's boxes of the obstacles beside the path reach
  further toward it than the truth: margin, partial-view depth, noise)."""
  box, _ = paper_runs.paper_run("acc")
  recs, hit = _lidar_runs()
  rec = _take(recs, 0)
  assert not hit[0].any()
  assert _stop_x(box) - 0.5 <= _stop_x(rec) <= _stop_x(box) + 0.05
  assert rec.x[-1] == pytest.approx(_stop_x(rec), abs=0.05)  # and it stays there
  for x_obstacle, slower in ((17.5, 0.05), (35.0, 0.3), (52.5, 0.6)):
    near_box, near = _min_speed_near(box, x_obstacle), _min_speed_near(rec, x_obstacle)
    assert near_box - slower <= near <= near_box + 0.05, x_obstacle
  np.testing.assert_array_equal(rec.delta_cmd[::5], rec.delta_op[::5])  # steering untouched


def test_the_memory_holds_the_obstacles_through_a_blackout():
  """A 1.5 s blackout while the car stands before obstacle 4: without the memory the filter is
  told free road and the car drives into the box (measured: to x = 67.76 m); with it the held
  boxes keep it where it stood, the plant's path the same as without the blackout. The memory
  run is slower: it stops first beside obstacle 3 (measured 52.63 m: the fused boxes grow
  toward the path, docs/perception.md) and ends 0.39 m short of the box-fed standstill."""
  box, _ = paper_runs.paper_run("acc")
  recs, hit = _lidar_runs()
  assert hit[2].any() and not hit[0].any()  # no memory: the blackout makes the collision
  assert not hit[1].any() and not hit[3].any()
  held, held_blind = _take(recs, 1), _take(recs, 3)
  np.testing.assert_allclose(held_blind.x, held.x, atol=1e-3)
  assert _stop_x(box) - 1.0 <= held.x[-1] <= _stop_x(box) + 0.05
  assert np.all(held.v <= box.v.max() + 0.05)
