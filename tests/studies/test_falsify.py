"""Falsification (jax_acc.studies.falsify): the signed clearance, the RATES operator, the relaxed
closed loop's derivative in the steering sequence against central differences (float64), the
planted failure found by the search (and not in the shipped filter within the same budget), a
saved counterexample replayed to the same collision, and one-line config errors."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.core import velocity_qp
from jax_acc.core.datatypes import State
from jax_acc.core.params import VehicleParams
from jax_acc.sim import metrics, operator
from jax_acc.sim.params import SimParams
from jax_acc.studies import falsify

CONFIGS = Path(__file__).resolve().parents[2] / "falsify"


@functools.cache
def _planted():
  return falsify.load_space(CONFIGS / "planted_narrow_tree.toml")


def test_signed_distance_hand_cases_and_against_sampled_translation():
  """Disjoint: the distance; overlapping: minus the smallest translation that separates, found
  here by trying translations along 720 directions (independent of the SAT axes)."""
  unit = jnp.array([0.0, 0.0, 0.0, 2.0, 2.0])
  f = jax.jit(metrics.box_signed_distance)
  assert abs(float(f(unit, jnp.array([3.0, 0.0, 0.0, 2.0, 2.0]))) - 1.0) < 1e-6
  assert abs(float(f(unit, jnp.array([1.5, 0.2, 0.0, 2.0, 2.0]))) + 0.5) < 1e-6
  assert abs(float(f(unit, jnp.array([0.0, 0.0, 0.0, 2.0, 2.0]))) + 2.0) < 1e-6
  rng = np.random.default_rng(3)
  n = 30
  a = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-1, 1, n), np.full(n, 4.0),
                       np.full(n, 2.0)])  # fmt: skip
  b = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n),
                       rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n)])  # fmt: skip
  depth = np.asarray(f(jnp.asarray(a), jnp.asarray(b)))
  angles = np.linspace(0, 2 * np.pi, 360, endpoint=False)
  steps = np.linspace(0, 4, 1001)
  moved = np.asarray(b)[:, None, None, :].repeat(len(angles), 1).repeat(len(steps), 2)
  moved[..., 0] += np.cos(angles)[None, :, None] * steps[None, None, :]
  moved[..., 1] += np.sin(angles)[None, :, None] * steps[None, None, :]
  apart = ~np.asarray(jax.jit(metrics.boxes_overlap)(jnp.asarray(a)[:, None, None], moved))
  along = np.where(apart.any(axis=-1), steps[np.argmax(apart, axis=-1)], np.inf)
  first = along.min(axis=-1)  # the smallest separating translation
  overlapping = depth < 0
  assert overlapping.sum() >= 10, overlapping.sum()  # the sample reaches the overlap branch
  # Sampled: 360 directions, steps of 4 mm (measured: within 4.0e-3 m).
  np.testing.assert_allclose(-depth[overlapping], first[overlapping], atol=6e-3)


def test_rates_operator_follows_its_segments_and_the_clamps():
  """``operator.RATES`` by hand: rate k over segment k, the last one held, the angle clamp."""
  veh, sim = VehicleParams.passenger(), SimParams()
  op = operator.Operator(kind=operator.RATES, rate_limit=2.0, steer_rates=jnp.array([0.5, -1.0]),
                         segment_time=0.1)  # fmt: skip
  step = jax.jit(lambda t, d: operator.steering(t, State(), d, op, veh, sim))
  assert abs(float(step(0.02, 0.0)) - 0.5 * 0.02) < 1e-7
  assert abs(float(step(0.14, 0.1)) - (0.1 - 0.02)) < 1e-7
  assert abs(float(step(5.0, 0.1)) - (0.1 - 0.02)) < 1e-7  # beyond the last segment: held
  assert abs(float(step(0.02, 0.6100)) - veh.delta_max) < 1e-6  # the angle clamp


def test_relaxed_objective_gradient_in_the_steering_rates_matches_central_differences():
  """jax.grad of the relaxed closed loop's minimum clearance in the steering rates (unit-cube
  coordinates) against central differences, float64, QP stopped at mu <= 1e-10 (as the tuning
  gradient test: the production stop puts jumps larger than h's differences into the value).
  Small: 3 segments over 2 s, M = 5, N = 20."""
  text = (CONFIGS / "in_envelope.toml").read_text().replace("duration = 4.0", "duration = 2.0")
  text = text.replace('vehicle = "passenger"', 'vehicle = "passenger"\nstart_gap = 0.0')
  text += "\n[acc]\nn_branches = 5\nn_steps = 20\nqp_iters = 60\n"
  space = falsify.parse_space(text)
  # A box ahead and to the left, near enough that the filter brakes and the clearance is small.
  u = np.array([0.6, 0.7, 0.8, 0.5, 0.0, 0.62, 0.5, 0.5, 0.5])
  with jax.enable_x64(True), pytest.MonkeyPatch.context() as mp:
    mp.setattr(velocity_qp, "_MU_STOP", 1e-10)
    mp.setattr(velocity_qp, "_MU_REL", 0.0)
    mp.setattr(velocity_qp, "_RESIDUAL_STOP", 1e-9)
    value = lambda u: falsify.relaxed_objective(space, u)
    base, grad = jax.jit(jax.value_and_grad(value))(jnp.asarray(u))
    base, grad = float(base), np.asarray(grad)
    h = 1e-5
    probes = np.stack([u + h * s * np.eye(len(u))[i] for i in range(3) for s in (1.0, -1.0)])
    values = np.asarray(jax.jit(jax.vmap(value))(jnp.asarray(probes))).reshape(3, 2)
  fd = (values[:, 0] - values[:, 1]) / (2 * h)
  assert 0.0 < base < 5.0, base  # the box within the run's reach
  assert np.all(np.abs(fd) > 1e-3), fd  # every segment moves the clearance
  # Measured: relative errors below 1e-6 (14.949058 against 14.949050, 5.561145, 0.464270).
  np.testing.assert_allclose(grad[:3], fd, rtol=1e-2)


@functools.cache
def _planted_search():
  space = _planted()
  return space, falsify.search(space, space.search.replace(generations=8, stop_at_collision=True))


def test_search_finds_the_planted_failure_and_not_in_the_shipped_filter():
  """The planted variant (tree envelope 0.3 rad/s, M = 3, operator up to 1.5 rad/s): the CEM
  finds a collision within 8 generations of 256; the same search of the shipped filter with
  its operator inside the envelope finds none (its best clearance stays positive)."""
  space, result = _planted_search()
  assert result.steps_to_collision is not None, result.history
  assert result.evaluation.collision[0] and result.evaluation.objective[0] < 0
  shipped = falsify.load_space(CONFIGS / "in_envelope.toml")
  control = falsify.search(shipped, space.search.replace(generations=8))
  assert not control.evaluation.collision.any(), control.evaluation
  assert control.evaluation.objective[0] > 0


def test_counterexample_is_saved_confirmed_and_replays_to_the_same_collision(tmp_path):
  space, result = _planted_search()
  summary = falsify.run_falsify(space, tmp_path, space.search.replace(generations=8,
                                stop_at_collision=True), keep=2)  # fmt: skip
  assert summary["collision"] and summary["counterexamples"] >= 1
  space2, rows = falsify.load_candidates(tmp_path)
  assert rows[0]["confirmed_collision"] and rows[0]["confirmed_objective"] < 0
  again = falsify.replay(tmp_path, 0)
  assert again.collision
  assert again.objective == rows[0]["confirmed_objective"]
  assert again.collision_time == rows[0]["collision_time"]
  # The exact overlap test agrees with the signed clearance sample by sample.
  hit = metrics.body_collisions(again.record.x, again.record.y, again.record.theta,
                                again.scenario["obstacles"].boxes,
                                again.scenario["obstacles"].valid, space.vehicle_params)  # fmt: skip
  np.testing.assert_array_equal(np.asarray(hit), again.clearance < 0)


@pytest.mark.parametrize(
  "edit, message",
  [
    (("name = ", "nom = "), "unknown key 'nom'"),
    (("segments = 3", "segments = 0"), "[steering] segments must be >= 1"),
    (("rate = [-5.0, 5.0]", "rate = [-6.0, 6.0]"), "exceeds the plant's steering rate"),
    (("v_des = [2.0, 8.0]", "v_des = [2.0, 12.0]"), "exceeds ACCParams.v_max"),
    (('method = "cem"', 'method = "cmaes"'), "[search] method must be one of"),
    (("lateral = [-4.0, 4.0]", "lateral = [4.0, -4.0]"), "[obstacles] lateral must have"),
    (("n_branches = 3", "n_branchs = 3"), "did you mean 'n_branches'"),
  ],
)
def test_bad_configs_are_one_line_errors(edit, message):
  text = (CONFIGS / "planted_narrow_tree.toml").read_text()
  assert edit[0] in text
  with pytest.raises(ValueError) as err:
    falsify.parse_space(text.replace(*edit), source="x.toml")
  assert message in str(err.value) and "\n" not in str(err.value), str(err.value)
  assert str(err.value).startswith("x.toml: ")
