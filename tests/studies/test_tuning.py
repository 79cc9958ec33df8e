"""Gradient tuning (jax_acc.studies.tuning): the objective, the parametrisation, parameter files,
configs, the gradient of the smoothed objective against central differences, and the relaxed
controller's runs and objective against the exact ones as the temperatures go to 0."""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jax_acc
from jax_acc.core import velocity_qp
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, RelaxParams, load_acc_params, save_acc_params
from jax_acc.sim import loop as simulation
from jax_acc.studies import families, tuning
from jax_acc.studies.params import TuneObjective

SWEEPS = Path(__file__).resolve().parents[2] / "sweeps"
OBJ = TuneObjective()
# One compiled program per record length for the hand cases (eager calls trace op by op).
_objective = jax.jit(tuning.objective, static_argnums=(2,))


@functools.cache
def _family():
  return families.load_family(SWEEPS / "tune_family.toml")


def _pick(family, seed, indices, dtype=jnp.float32):
  """Scenarios ``indices`` of ``family`` under ``seed``, batched, floats cast to ``dtype``."""
  fam = family.replace(seed=seed)
  batch = jax.jit(jax.vmap(lambda i: families.scenario(fam, i)))(jnp.asarray(indices))
  return jax.tree_util.tree_map(
    lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, batch
  )


def _take(batch, i):
  return jax.tree_util.tree_map(lambda x: x[i], batch)


def _record(x, v, a=None, y=None):
  """A Record of a straight run (the fields the objective does not read are zeros)."""
  t = simulation.PLANT_DT * np.arange(1, len(x) + 1)
  zero = np.zeros_like(x)
  fields = {f.name: zero for f in dataclasses.fields(simulation.Record)}
  fields.update(t=t, x=x, v=v, y=zero if y is None else y, a=zero if a is None else a)
  return simulation.Record(**{k: jnp.asarray(v) for k, v in fields.items()})


def _scenario(boxes, v_des):
  sim = jax_acc.sim.params.SimParams()
  return dict(
    vehicle=jax_acc.VehicleParams.passenger(),
    obstacles=Obstacles.from_boxes(boxes, capacity=2),
    operator=jax_acc.sim.operator.Operator.tracking(sim.replace(operator_v_des=v_des)),
    initial=State(v=v_des),
  )


def test_objective_hand_cases():
  n = 100  # 1 s at 100 Hz
  # Free road at the desired speed: full progress, no tracking error, no discomfort, no
  # safety loss, nothing owed at the end.
  v = np.full(n, 5.0)
  free = _objective(
    _record(5.0 * simulation.PLANT_DT * np.arange(1, n + 1), v),
    _scenario(np.zeros((0, 5)), 5.0),
    OBJ,
  )
  assert float(free["progress"]) == pytest.approx(1.0, abs=1e-6)
  for term in ("speed", "jerk", "decel", "safety", "terminal"):
    assert float(free[term]) == pytest.approx(0.0, abs=1e-9), term
  assert float(free["total"]) == pytest.approx(-OBJ.w_progress, abs=1e-6)
  assert not bool(free["collision"])
  # Half the desired speed: progress 1/2, speed term (1/2)^2.
  half = _objective(
    _record(2.5 * simulation.PLANT_DT * np.arange(1, n + 1), v / 2),
    _scenario(np.zeros((0, 5)), 5.0),
    OBJ,
  )
  assert float(half["progress"]) == pytest.approx(0.5, abs=1e-6)
  assert float(half["speed"]) == pytest.approx(0.25, abs=1e-6)
  # Constant braking at a_ref: the deceleration term is 1, the jerk term 0.
  brake = _objective(
    _record(np.zeros(n), v, a=np.full(n, -OBJ.a_ref)), _scenario(np.zeros((0, 5)), 5.0), OBJ
  )
  assert float(brake["decel"]) == pytest.approx(1.0, rel=1e-6)
  assert float(brake["jerk"]) == pytest.approx(0.0, abs=1e-9)
  # Standing with the body's front 0.25 m from a box (half the margin): safety (1/2)^2; a box
  # overlapping the body counts as a collision and the full safety loss.
  front = jax_acc.VehicleParams.passenger().front_overhang
  near = _scenario(np.array([[front + 0.25 + 1.0, 0.0, 0.0, 2.0, 2.0]]), 5.0)
  still = _objective(_record(np.zeros(n), np.zeros(n)), near, OBJ)
  assert float(still["safety"]) == pytest.approx(0.25, rel=1e-4)
  assert not bool(still["collision"]) and float(still["terminal"]) == 0.0
  hit = _scenario(np.array([[front + 0.5, 0.0, 0.0, 2.0, 2.0]]), 5.0)
  crashed = _objective(_record(np.zeros(n), np.zeros(n)), hit, OBJ)
  assert bool(crashed["collision"]) and float(crashed["safety"]) == pytest.approx(1.0)
  # Arriving fast just before a box: braking is owed at the end (capped at b_cap).
  owed = _objective(_record(np.zeros(n), v), near, OBJ)
  assert float(owed["terminal"]) == pytest.approx((OBJ.b_cap / OBJ.a_ref) ** 2, rel=1e-5)
  # The jerk term needs two controller periods (10 plant steps).
  with pytest.raises(ValueError, match="two controller periods"):
    _objective(_record(np.zeros(9), np.zeros(9)), near, OBJ)


def test_parametrisation_round_trip_and_constraints():
  fields = ("w_vdes", "a_min", "a_max", "j_max", "a_lat_max", "ddelta_max", "ellipse_margin")
  para = tuning.Parametrisation.make(fields)
  base = ACCParams()
  u = para.to_unconstrained(base)
  back = para.to_params(u, base)
  for name in fields:
    assert float(getattr(back, name)) == pytest.approx(
      float(getattr(base, name)), rel=1e-5, abs=1e-6
    )
  rng = np.random.default_rng(0)
  for scale in (1.0, 10.0, 50.0):
    z = {k: jnp.float32(rng.normal() * scale) for k in fields}
    p = para.to_params(z, base)
    assert float(p.a_min) < 0.0 < float(p.a_max) and float(p.a_min) >= -8.0
    assert float(p.w_vdes) >= 0.0 and float(p.j_max) >= 0.0
    # A saturated sigmoid reaches the bound itself, rounded to float32.
    assert 0.0 <= float(p.a_lat_max) <= np.float32(9.81 / 2)
    assert 1.0 <= float(p.ddelta_max) <= 2.0
  with pytest.raises(ValueError, match="not a float field"):
    tuning.Parametrisation.make(("n_steps",))
  with pytest.raises(ValueError, match="no bounds"):
    tuning.Parametrisation.make(("v_max",))
  with pytest.raises(ValueError, match="strictly inside"):
    tuning.Parametrisation.make(("a_min",), {"a_min": (-3.0, 0.0)}).to_unconstrained(base)
  with pytest.raises(ValueError, match="not tuned"):
    tuning.Parametrisation.make(("a_min",), {"a_max": (0.0, 3.0)})


def test_acc_params_file_round_trip_and_errors(tmp_path):
  params = ACCParams(w_vdes=17.25, a_min=-4.125, qp_iters=30, collision_test="exact")
  path = tmp_path / "p.json"
  save_acc_params(path, params, note="test")
  assert load_acc_params(path) == params
  blob = json.loads(path.read_text())
  assert blob["format"] == "jax-acc/ACCParams" and blob["version"] == 1
  for change, match in (
    (lambda b: b["params"].update(w_vdez=1.0), "unknown ACCParams fields"),
    (lambda b: b.update(version=2), "version 2"),
    (lambda b: b.update(format="x"), "not an ACCParams file"),
    (lambda b: b["params"].update(qp_iters=2.5), "qp_iters must be int"),
    (lambda b: b.update(extra=1), "unknown keys"),
  ):
    bad = copy.deepcopy(blob)
    change(bad)
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=match):
      load_acc_params(path)
  with pytest.raises(FileNotFoundError):
    load_acc_params(tmp_path / "missing.json")


def test_load_config_reads_the_default_and_refuses_unknown_keys(tmp_path):
  config, family, _ = tuning.load_config(SWEEPS / "tune_default.toml")
  assert config.train_scenarios == 256 and family.name == "tune_family"
  assert "ellipse_margin" in config.fields and dict(config.optimizer_args)["eps"] > 0
  text = (SWEEPS / "tune_default.toml").read_text()
  bad = tmp_path / "bad.toml"
  (tmp_path / "tune_family.toml").write_text((SWEEPS / "tune_family.toml").read_text())
  bad.write_text("learning_rat = 0.1\n" + text)  # a top-level key
  with pytest.raises(ValueError, match="unknown keys"):
    tuning.load_config(bad)
  bad.write_text(text.replace("[relax]", "[relax]\ntau_hot = 1.0"))
  with pytest.raises(ValueError, match=r"unknown keys \['tau_hot'\] in \[relax\]"):
    tuning.load_config(bad)


def _gradient_batch(dtype):
  """Near-obstacle scenarios of the tuning family, plus two where the filter must brake beyond
  a_min at once (obstacles within the envelope at the start): there the QP's soft bounds are
  active, so its weights act."""
  fam = _family()
  hard = copy.deepcopy(fam.ranges)
  hard["obstacles"]["start_gap"] = (-8.0, -4.0)
  hard["operator"]["v_des"] = (5.0, 10.0)
  hard["obstacles"]["lateral"] = (-1.5, 1.5)
  a = _pick(fam, 1, [35, 45, 9, 52], dtype)
  b = _pick(fam.replace(ranges=hard), 7, [53, 22], dtype)
  # And one that starts far below its desired speed on a free stretch, so that a_max binds.
  slow = copy.deepcopy(fam.ranges)
  slow["operator"]["start_speed"] = (0.2, 0.3)
  slow["operator"]["v_des"] = (7.0, 9.0)
  slow["obstacles"]["lateral"] = (3.5, 4.0)
  c = _pick(fam.replace(ranges=slow), 5, [0], dtype)
  return jax.tree_util.tree_map(lambda x, y, z: jnp.concatenate([x, y, z]), a, b, c)


def test_smoothed_objective_gradient_matches_central_differences():
  """jax.grad of the smoothed objective (relaxed filter, one-step QP derivative) against
  central differences in the unconstrained coordinates, for every tuned field, float64, with
  the QP stopped at mu <= 1e-10 (60 iterations) so that the function is smooth at the step
  h = 1e-4 (the production stop, mu ~ 1e-6 in float32, puts jumps larger than h's differences
  into the value; benchmarks/tune_gradients.py measures the production gradient against this
  one)."""
  config, _, _ = tuning.load_config(SWEEPS / "tune_default.toml")
  with jax.enable_x64(True), pytest.MonkeyPatch.context() as mp:
    mp.setattr(velocity_qp, "_MU_STOP", 1e-10)
    mp.setattr(velocity_qp, "_MU_REL", 0.0)
    mp.setattr(velocity_qp, "_RESIDUAL_STOP", 1e-9)
    batch = _gradient_batch(jnp.float64)
    base = jax.tree_util.tree_map(jnp.float64, ACCParams(qp_iters=60))
    relax = jax.tree_util.tree_map(jnp.float64, RelaxParams())
    para = tuning.Parametrisation.make(config.fields, dict(config.bounds))
    u = {k: jnp.float64(v) for k, v in para.to_unconstrained(ACCParams()).items()}
    duration = 0.5

    def loss(u):
      return tuning.smoothed_loss(para.to_params(u, base), batch, duration, OBJ, relax)[0]

    grad = jax.jit(jax.grad(loss))(u)
    h = 1e-4
    names = list(config.fields)
    stack = {
      k: jnp.stack([v + h * s * (k == n) for n in names for s in (1.0, -1.0)]) for k, v in u.items()
    }
    values = np.asarray(jax.jit(jax.vmap(loss))(stack)).reshape(len(names), 2)
    report = {}
    for i, name in enumerate(names):
      fd = (values[i, 0] - values[i, 1]) / (2 * h)
      g = float(grad[name])
      report[name] = (g, fd)
      if abs(fd) > 1e-7:
        assert abs(g - fd) <= 0.05 * abs(fd), (name, g, fd)
      else:  # no first-order effect: both say so
        assert abs(g) <= 1e-7, (name, g, fd)
    clear = [n for n, (g, fd) in report.items() if abs(fd) > 1e-7]
    for name in (
      "a_min",
      "a_max",
      "j_max",
      "a_lat_max",
      "ddelta_max",
      "ellipse_margin",
      "w_vdes",
      "w_slack_lin",
      "w_slack_quad",
    ):
      assert name in clear, report


def test_relaxed_runs_and_objective_tend_to_the_exact_ones_as_temperature_goes_to_zero():
  """The relaxed controller (``closed_loop`` with temperatures, the gradient path) against the
  exact one (``relax=None``, evaluation) on 32 scenarios of the tuning family: the objective
  and the runs themselves converge as every temperature goes to 0."""
  fam = _family()
  batch = _pick(fam, 2, np.arange(32))
  params = jax.tree_util.tree_map(jnp.float32, ACCParams())

  def runs(relax):
    def one(s):
      rec = tuning.closed_loop(params, s, fam.duration, relax)
      return rec, tuning.objective(rec, s, OBJ, relax)

    return jax.vmap(one)(batch)

  exact_rec, exact = jax.jit(lambda: runs(None))()
  smooth = jax.jit(runs)
  errors = []
  for factor in (1.0, 0.1, 0.01, 0.001):
    rec, terms = smooth(RelaxParams().scaled(factor))
    errors.append(abs(float(jnp.mean(terms["total"]) - jnp.mean(exact["total"]))))
  # Mean objective error measured 1.5e-2, 9.8e-4, 9.5e-5, 6.1e-6 at the four factors; per
  # scenario 2.5e-5 at the 90th percentile at x 0.001.
  assert errors[-1] < 2e-3 and errors[-1] < errors[0] / 5, errors
  per_scenario = np.abs(np.asarray(terms["total"] - exact["total"]))
  assert np.quantile(per_scenario, 0.9) < 2e-3, per_scenario
  # The runs themselves, and the gate equals the exact one's 0/1 at every control instant
  # (measured: all of them within 1e-3).
  dv = np.max(np.abs(np.asarray(rec.v - exact_rec.v)), axis=1)
  dx = np.max(np.hypot(np.asarray(rec.x - exact_rec.x), np.asarray(rec.y - exact_rec.y)), axis=1)
  # At temperatures x 0.001 (measured on 32 scenarios): |dv| max over the run 4.3e-4 m/s at the
  # 90th percentile of scenarios, 1.6e-3 at most; path 7.1e-5 m, 3.9e-4 m at most.
  assert np.quantile(dv, 0.9) < 2e-3 and dv.max() < 1e-2, dv
  assert np.quantile(dx, 0.9) < 5e-4 and dx.max() < 2e-3, dx
  gate, exact_gate = np.asarray(rec.gate[:, ::5]), np.asarray(exact_rec.gate[:, ::5])
  assert np.mean(np.abs(gate - exact_gate) < 1e-3) > 0.99, np.abs(gate - exact_gate).max()


def test_a_family_loads_tuned_params_and_its_digest_changes(tmp_path):
  tuned = ACCParams(a_min=-4.25, j_max=22.5)
  save_acc_params(tmp_path / "tuned.json", tuned)
  text = (SWEEPS / "tune_family.toml").read_text()
  (tmp_path / "plain.toml").write_text(text)
  (tmp_path / "tuned.toml").write_text('acc_params = "tuned.json"\n' + text)
  plain = families.load_family(tmp_path / "plain.toml")
  with_file = families.load_family(tmp_path / "tuned.toml")
  assert plain.acc == ACCParams() and with_file.acc == tuned
  assert with_file.digest != plain.digest
  (tmp_path / "missing.toml").write_text('acc_params = "nope.json"\n' + text)
  with pytest.raises(FileNotFoundError, match="nope.json"):
    families.load_family(tmp_path / "missing.toml")


def test_tune_cli_runs_and_saves_params_history_and_plot(tmp_path):
  """`jax-acc tune` end to end on a tiny config (2 + 2 scenarios of 0.1 s, 2 steps, one CPU
  device): the tuned file loads, the tuned fields moved and stay inside their bounds, the
  others are the defaults, and the held-out numbers come from the exact filter."""
  import subprocess
  import sys

  family = (SWEEPS / "tune_family.toml").read_text().replace("duration = 1.0", "duration = 0.1")
  assert "duration = 0.1" in family
  (tmp_path / "fam.toml").write_text(family)
  (tmp_path / "tiny.toml").write_text(
    'family = "fam.toml"\ntrain_scenarios = 2\nheld_out_scenarios = 2\nsteps = 2\n'
    'eval_every = 1\nfields = ["a_min", "j_max"]\nlearning_rate = 0.1\n'
  )
  out = tmp_path / "out"
  run = subprocess.run(
    [
      sys.executable,
      "-m",
      "jax_acc.cli",
      "tune",
      str(tmp_path / "tiny.toml"),
      "--out",
      str(out),
      "--cpu-devices",
      "1",
    ],
    capture_output=True,
    text=True,
    timeout=900,
  )
  assert run.returncode == 0, run.stdout + run.stderr
  assert "step    1  train loss" in run.stdout and "held-out exact" in run.stdout
  tuned = load_acc_params(out / "acc_params.json")
  base = ACCParams()
  # Each tuned field took real steps, far beyond round-off (float32 u: ~1e-7): in the
  # unconstrained coordinates, 2 Adam steps of 0.1 with eps 1e-2 (measured: a_min -6.1e-3,
  # j_max -0.153).
  space = tuning.Parametrisation.make(["a_min", "j_max"])
  u_tuned, u_base = space.to_unconstrained(tuned), space.to_unconstrained(base)
  assert all(abs(float(u_tuned[k] - u_base[k])) > 1e-3 for k in u_base), (u_tuned, u_base)
  assert -8.0 < tuned.a_min < 0.0 and tuned.j_max > 0.0
  assert tuned.replace(a_min=base.a_min, j_max=base.j_max) == base
  history = json.loads((out / "history.json").read_text())
  assert [r["step"] for r in history] == [0, 1, 2] and all("held_out" in r for r in history)
  assert all(np.isfinite(r["loss"]) for r in history[:2])
  summary = json.loads((out / "summary.json").read_text())
  assert summary["held_out"]["base"]["scenarios"] == 2
  assert (out / "learning_curve.png").stat().st_size > 10_000


def test_every_shipped_family_tune_config_and_tuned_file_loads():
  """The files under sweeps/ the docs' commands use: families and tune configs parse, and
  each tuned parameter file loads and respects the bounds of the config that wrote it."""
  import tomllib

  configs = []
  for path in sorted(SWEEPS.glob("*.toml")):
    if "family" in tomllib.loads(path.read_text()):  # a tune config names its family
      configs.append(tuning.load_config(path))
    else:
      families.load_family(path)
  assert {c[2].name for c in configs} >= {"tune_default.toml", "tune_2s.toml"}
  for config, _, path in configs:
    if not config.save_params:
      continue
    tuned = load_acc_params(path.parent / config.save_params)
    para = tuning.Parametrisation.make(config.fields, dict(config.bounds))
    para.to_unconstrained(tuned)  # raises unless strictly inside the bounds
    assert float(tuned.ddelta_max) >= 1.047 and float(tuned.ellipse_margin) >= -0.001
