"""The paper scenario's closed loops, one compiled program per controller and world, shared by
the test files that need them (tests/sim/test_simulation.py, tests/sim/test_traffic.py): the
same function gives the same program, which the session's XLA cache then serves to every
worker."""

from __future__ import annotations

import functools

import jax
import numpy as np

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics, scenarios, traffic

PARAMS = jax_acc.ACCParams()


def paper_world(standing_traffic: bool = False):
  """The paper's boxes: static ``Obstacles``, or the same boxes as standing road users (a
  ``traffic.Trajectory`` over the scenario's duration)."""
  sc = scenarios.paper()
  if not standing_traffic:
    return jax_acc.Obstacles.from_boxes(sc.boxes, capacity=sc.capacity)
  rows = [traffic.constant(box, 0.0) for box in sc.boxes]
  return traffic.render(traffic.Script.stack(rows, capacity=sc.capacity), sc.duration)


@functools.cache
def paper_run(controller: str, standing_traffic: bool = False):
  """(Record of numpy arrays, (T,) bool body collisions) of the paper scenario's closed loop."""
  sc = scenarios.paper()
  world = paper_world(standing_traffic)
  run = jax.jit(
    lambda i, w: simulation.simulate(
      i, w, sc.vehicle, PARAMS, sc.sim, controller, sc.duration, sc.mpc
    )
  )
  rec = jax.tree_util.tree_map(np.asarray, run(jax_acc.State(v=sc.v0), world))
  static = paper_world()
  hit = metrics.body_collisions(rec.x, rec.y, rec.theta, static.boxes, static.valid, sc.vehicle)
  return rec, np.asarray(hit)
