"""The planned stop (``ACCParams.stop_margin``) in closed loop: a straight approach to a box
across the lane, with the paper's plan (margin 0) and with a margin.

The paper's plan stops exactly at ``s_safe``, so the car is still moving when ``s_safe`` falls
below ``s_safe_min`` and the approach ends in the fail-safe stop; with a margin the car comes to
rest on the plan, short of the box, with ``s_safe`` above the threshold.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

import jax_acc
from jax_acc.core import filter as filter_lib
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.sim import loop as simulation
from jax_acc.sim.params import SimParams

VEH = jax_acc.VehicleParams.passenger()
BOX = np.array([[40.0, 0.0, 0.0, 2.0, 4.0]])  # across the lane, its face at 39 m


@functools.cache
def _approach():
  obstacles = Obstacles.from_boxes(BOX, capacity=2)
  sim = SimParams(operator_v_des=5.0)
  run = lambda params: simulation.simulate(State(v=5.0), obstacles, VEH, params, sim, "acc", 10.0)
  return jax.jit(run)  # the margin is a traced leaf: one program for every value


@functools.cache
def _run(margin, memory="none"):
  rec = _approach()(jax_acc.ACCParams(stop_margin=margin, progress_memory=memory))
  return jax.tree_util.tree_map(np.asarray, rec)


def test_paper_plan_ends_the_approach_in_the_fail_safe_stop():
  rec = _run(0.0)
  steps = rec.fail_safe[::5]
  first = np.argmax(steps)
  assert steps.any()
  # It fires while the car still moves (measured 0.86 m/s), because s_safe fell below the
  # threshold: the "no room" rule alone.
  assert rec.v[5 * first] > 0.5, rec.v[5 * first]
  assert rec.fail_safe_cause[5 * first] == filter_lib.NO_ROOM
  # ... and then braked at the plant's clamp (8 m/s^2 over 50 ms).
  a_mean = rec.a.reshape(-1, 5).mean(1)
  assert a_mean[first:].min() < -7.0


def test_stop_margin_ends_the_approach_at_rest_on_the_plan():
  rec = _run(0.3)
  assert not rec.fail_safe.any()
  still = np.nonzero(rec.v < 0.01)[0]
  assert still.size and rec.t[still[0]] < 9.0
  # At rest short of the box, with s_safe above the threshold and within the margin's reach,
  # and not far short of where the paper's plan stops (measured: s_safe 0.28 m, 0.26 m short).
  assert rec.x[-1] + VEH.front_overhang < BOX[0, 0] - BOX[0, 3] / 2
  assert 0.1 < rec.s_safe[-1] <= 0.35, rec.s_safe[-1]
  short = _run(0.0).x[-1] - rec.x[-1]
  assert 0.1 < short < 0.4, short
  # The plan's braking stays near a_min = -3.5 m/s^2 (the 50 ms means; measured 5.0 at the
  # last period, where the plant stops at 0 m/s).
  a_mean = rec.a.reshape(-1, 5).mean(1)
  assert a_mean.min() > -5.5, a_mean.min()


def test_carried_progress_changes_nothing_before_the_box_and_ends_the_approach_at_rest():
  """``progress_memory = "travel"``: while the tree does not reach the box (the first 5 s, the
  car 14 m short of where the tree meets it) the run is the same as without it, bit for bit; the
  approach still ends at rest on the plan, not in the fail-safe, and not nearer the box."""
  plain, carried = _run(0.3), _run(0.3, "travel")
  early = plain.t <= 5.0
  for name in ("x", "v", "a", "v_cmd", "s_safe"):
    np.testing.assert_array_equal(getattr(carried, name)[early], getattr(plain, name)[early])
  assert not carried.fail_safe.any()
  assert carried.v[-1] < 0.01 and 0.1 < carried.s_safe[-1]
  assert carried.x[-1] <= plain.x[-1] + 1e-6
