"""Gradient tuning of the filter's weights and limits over a batch of closed-loop scenarios.

The pieces (``jax-acc tune CONFIG`` runs them; ``sweeps/tune_default.toml``):

* Scenarios: a sweep family (``jax_acc.studies.families``) of short runs that start close to obstacles;
  training and held-out scenarios are the family's scenarios under two seeds. Operators may
  track, steer randomly or swerve; link latency and faults are not part of tuning (a family
  with them is refused).
* ``closed_loop``: one run in the closed loop of ``jax_acc.sim.loop.simulate`` with the exact
  filter (``controllers.ACC``) or the relaxed one (``controllers.RelaxedACC``,
  ``jax_acc.core.relaxed.relaxed_command``: the gradient path).
* ``objective``: the cost of one run from its record (``jax_acc.studies.params.TuneObjective``), the
  same function for exact and relaxed records.
* ``Parametrisation``: unconstrained coordinates of the tuned fields that keep their bounds
  (``TUNE_BOUNDS``: positivity, ``a_min < 0 < a_max``, boxes).
* ``smoothed_loss`` (mean over the training scenarios, relaxed runs) for the optimiser, and
  ``evaluate`` (exact runs, ``vmap``-ped over scenarios) for every reported number.
* ``tune``: the optax loop with progress output and held-out evaluations.
"""

from __future__ import annotations

import dataclasses
import math
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from jax_acc.core import relaxed
from jax_acc.core.filter import safety_envelope
from jax_acc.core.params import ACCParams, RelaxParams, read_parsed, reject_unknown_keys
from jax_acc.core.typing import PathLike, Scalar
from jax_acc.sim import controllers, metrics, traffic
from jax_acc.sim import loop as simulation
from jax_acc.studies import families
from jax_acc.studies.params import TUNE_BOUNDS, TuneConfig, TuneObjective

__all__ = [
  "scenarios",
  "closed_loop",
  "objective",
  "Parametrisation",
  "smoothed_loss",
  "evaluate",
  "sharded_value_and_grad",
  "sharded_evaluate",
  "load_config",
  "tune",
  "summarise",
  "format_summary",
  "plot_learning_curve",
  "owed_braking",
  "TERMS",
]

_PERIOD = simulation.CONTROLLER_STEPS  # plant steps per controller step (5: 20 Hz)
_box_distance = relaxed.finite_grads(metrics.box_distance)


# --- scenarios -------------------------------------------------------------------------------


def scenarios(family: families.Family, seed: int, count: int) -> dict:
  """``count`` scenarios of ``family`` under ``seed``, batched (leading axis ``count``).

  Returns:
    dict of ``families.scenario``'s entries (``initial``, ``obstacles``, ``vehicle``, ``sim``,
    ``operator``, ...), each leaf with a leading axis.

  Raises:
    ValueError: the family draws link latency or faults (not part of the tuning loop).
  """
  moving = [f"[link] {k}" for k, (lo, hi) in family.ranges["link"].items() if hi > 0] + [
    f"[faults] {k}" for k, (lo, hi) in family.ranges["faults"].items() if hi > 0
  ]
  if moving:
    raise ValueError(
      f"family {family.name!r} draws {moving}: tuning runs model neither "
      "link latency nor faults; set them to [0, 0]"
    )
  fam = family.replace(seed=seed)
  return jax.jit(jax.vmap(lambda i: families.scenario(fam, i)))(jnp.arange(count))


# --- closed loop ----------------------------------------------------------------------------


def closed_loop(
  params: ACCParams,
  scenario: dict,
  duration: float,
  relax: RelaxParams | None = None,
  qp_derivative: str = "onestep",
  checkpoint: bool = False,
) -> simulation.Record:
  """One tuning run of ``scenario`` in ``jax_acc.sim.loop.simulate`` (zero latency, no faults).

  Args:
    params: the filter's parameters.
    scenario: one scenario (``scenarios``' entries without the batch axis).
    duration: simulated time [s] (static).
    relax: None for the exact filter (``controllers.ACC``: evaluation), the temperatures for
      the relaxed one (``controllers.RelaxedACC``: the gradient path, with the operator's
      non-finite cotangents zeroed).
    qp_derivative, checkpoint: the relaxed filter's QP derivative (``relaxed.QP_DERIVATIVES``)
      and whether to rematerialise each controller step in the backward pass.

  Returns:
    the run's ``simulation.Record`` (its ``gate`` is the relaxed fail-safe gate, 0/1 for the
    exact filter).
  """
  veh, sim = scenario["vehicle"], scenario["sim"]
  if relax is None:
    controller = controllers.ACC(veh, params, sim.accel_feedback)
  else:
    controller = controllers.RelaxedACC(veh, params, relax, sim.accel_feedback, qp_derivative)
  return simulation.simulate(
    scenario["initial"],
    scenario["obstacles"],
    veh,
    params,
    sim,
    controller,
    duration,
    operator_model=scenario["operator"],
    checkpoint=checkpoint,
    finite_grads=relax is not None,
  )


# --- objective -------------------------------------------------------------------------------


def owed_braking(
  rec: simulation.Record, scenario: dict, obj: TuneObjective, relax: RelaxParams | None = None
) -> Scalar:
  """``b_T`` of ``TuneObjective``: the deceleration still owed at the end of the run [m/s^2].

  The tree of the default ``ACCParams`` from the final state: exact (``relax=None``,
  ``filter.safety_envelope``) or relaxed (``relaxed.soft_safety_envelope``).
  """
  ref = jax.tree_util.tree_map(lambda x: jnp.asarray(x, rec.v.dtype), ACCParams())
  state = rec.state(-1).replace(a=0.0)
  obstacles, veh = scenario["obstacles"], scenario["vehicle"]
  if isinstance(obstacles, traffic.Trajectory):  # what the filter would be told at the end
    obstacles = traffic.observe(obstacles, rec.t[-1], scenario["sim"].prediction)
  if relax is None:
    env = safety_envelope(state, obstacles, veh, ref)
  else:
    env = relaxed.soft_safety_envelope(state, obstacles, veh, ref, relax)
  v = state.v
  owed = 0.5 * v * v * (1.0 / jnp.maximum(env.s_safe, obj.s_floor) - 1.0 / env.progress[-1])
  return jnp.clip(owed, 0.0, obj.b_cap)


def objective(
  rec: simulation.Record, scenario: dict, obj: TuneObjective, relax: RelaxParams | None = None
) -> dict:
  """The cost of one run (``TuneObjective``) and its terms.

  Args:
    rec: the run's record (``t, x, y, theta, delta, v, a`` are read), at least two controller
      periods (0.1 s) long: the jerk term differences their accelerations.
    scenario: the run's scenario (``vehicle``, ``obstacles``, ``operator``, ``initial``).
    relax: None for the exact terminal term (evaluation), the temperatures for the relaxed
      one (gradient path).

  Returns:
    dict of () arrays: ``total`` and the terms ``progress`` (the distance over
    ``v_des * T``, a reward: it enters ``total`` with a minus sign), ``speed``, ``jerk``,
    ``decel``, ``safety``, ``terminal`` (the squared, scaled ``owed_braking``); and
    ``collision`` (bool: the body overlapped a box).

  Raises:
    ValueError: the record is shorter than two controller periods.
  """
  if rec.t.shape[-1] < 2 * _PERIOD:
    raise ValueError(
      f"a run of {rec.t.shape[-1]} plant steps: the tuning objective needs at least two "
      "controller periods (0.1 s), the jerk term differences their accelerations"
    )
  veh, obstacles = scenario["vehicle"], scenario["obstacles"]
  dt = simulation.PLANT_DT
  v_des = jnp.maximum(scenario["operator"].v_des, obj.v_des_floor)
  duration = rec.t[-1]
  progress = jnp.sum(rec.v) * dt / (v_des * duration)
  speed = jnp.mean(((rec.v - scenario["operator"].v_des) / v_des) ** 2)
  a_mean = rec.a.reshape(-1, _PERIOD).mean(axis=1)  # speed change per controller period
  jerk = jnp.mean((jnp.diff(a_mean) / (_PERIOD * dt * obj.j_ref)) ** 2)
  decel = jnp.mean((jnp.maximum(-a_mean, 0.0) / obj.a_ref) ** 2)
  # Safety margin at the controller instants: the body's distance to the nearest valid box.
  sample = slice(_PERIOD - 1, None, _PERIOD)
  body = metrics.body_box(rec.x[sample], rec.y[sample], rec.theta[sample], veh)
  boxes, valid = traffic.truth_at(obstacles, rec.t[sample])
  dist = _box_distance(body[:, None, :], boxes)
  dist = jnp.min(jnp.where(valid, dist, 1e3 * obj.d_margin), axis=-1)
  safety = jnp.mean(jnp.maximum(1.0 - dist / obj.d_margin, 0.0) ** 2)
  terminal = (owed_braking(rec, scenario, obj, relax) / obj.a_ref) ** 2
  total = (
    -obj.w_progress * progress
    + obj.w_speed * speed
    + obj.w_jerk * jerk
    + obj.w_decel * decel
    + obj.w_safety * safety
    + obj.w_terminal * terminal
  )
  hit = metrics.body_collisions(rec.x, rec.y, rec.theta, *traffic.truth_at(obstacles, rec.t), veh)
  return dict(
    total=total,
    progress=progress,
    speed=speed,
    jerk=jerk,
    decel=decel,
    safety=safety,
    terminal=terminal,
    collision=jnp.any(hit),
  )


# --- parametrisation -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Parametrisation:
  """Unconstrained coordinates ``u`` of the tuned ACCParams fields.

  Per field, from its bounds ``(low, high)``: ``x = low + exp(u)`` (lower bound only),
  ``high - exp(u)`` (upper only), ``low + (high - low) sigmoid(u)`` (both), ``u`` (none).
  Every ``u`` gives admissible parameters; the base's value must lie strictly inside.
  """

  fields: tuple
  bounds: tuple  # per field (low, high), None: unbounded

  @classmethod
  def make(
    cls,
    fields: Sequence[str],
    overrides: Mapping[str, tuple[float | None, float | None]] | None = None,
  ) -> Parametrisation:
    overrides = dict(overrides or {})
    known = ACCParams.float_fields()
    bounds = []
    for name in fields:
      if name not in known:
        raise ValueError(f"cannot tune {name!r}: not a float field of ACCParams {known}")
      if name not in overrides and name not in TUNE_BOUNDS:
        raise ValueError(f"no bounds for {name!r}: give [bounds] {name} = [low, high]")
      low, high = overrides.get(name, TUNE_BOUNDS.get(name))
      if low is not None and high is not None and not low < high:
        raise ValueError(f"bounds of {name!r} must have low < high, got {(low, high)}")
      bounds.append((low, high))
    reject_unknown_keys(overrides, fields, "[bounds] names fields that are not tuned: {unknown}")
    return cls(tuple(fields), tuple(bounds))

  def to_unconstrained(self, params: ACCParams) -> dict:
    """``{field: u}`` of ``params``; raises ``ValueError`` if a value is not inside its bounds."""
    u = {}
    for name, (low, high) in zip(self.fields, self.bounds):
      x = float(getattr(params, name))
      if (low is not None and not x > low) or (high is not None and not x < high):
        raise ValueError(f"{name} = {x} is not strictly inside its bounds {(low, high)}")
      if low is not None and high is not None:
        p = (x - low) / (high - low)
        u[name] = math.log(p / (1.0 - p))
      elif low is not None:
        u[name] = math.log(x - low)
      elif high is not None:
        u[name] = math.log(high - x)
      else:
        u[name] = x
    return {k: jnp.float32(v) for k, v in u.items()}

  def to_params(self, u: dict, base: ACCParams) -> ACCParams:
    """``base`` with the tuned fields set from ``u`` (differentiable)."""
    values = {}
    for name, (low, high) in zip(self.fields, self.bounds):
      z = u[name]
      if low is not None and high is not None:
        values[name] = low + (high - low) * jax.nn.sigmoid(z)
      elif low is not None:
        values[name] = low + jnp.exp(z)
      elif high is not None:
        values[name] = high - jnp.exp(z)
      else:
        values[name] = z
    return base.replace(**values)


# --- losses ----------------------------------------------------------------------------------


def smoothed_loss(
  params: ACCParams,
  batch: dict,
  duration: float,
  obj: TuneObjective,
  relax: RelaxParams,
  qp_derivative: str = "onestep",
  checkpoint: bool = False,
) -> tuple[Scalar, dict]:
  """Mean objective over a batch of scenarios under the relaxed filter (the gradient path).

  Returns:
    (mean total (), per-scenario terms dict of (B,)).
  """

  def one(scenario):
    rec = closed_loop(params, scenario, duration, relax, qp_derivative, checkpoint)
    return objective(rec, scenario, obj, relax)

  terms = jax.vmap(one)(batch)
  return jnp.mean(terms["total"]), terms


def _scenario_mesh(devices=None):
  """(mesh over ``devices`` (default: all local ones) with the axis ``"scenario"``, the spec
  that splits a batch's leading axis over it)."""
  devices = list(jax.local_devices() if devices is None else devices)
  return (
    jax.sharding.Mesh(np.array(devices), ("scenario",)),
    jax.sharding.PartitionSpec("scenario"),
  )


def sharded_value_and_grad(
  para: Parametrisation,
  base: ACCParams,
  duration: float,
  obj: TuneObjective,
  relax: RelaxParams,
  qp_derivative: str = "onestep",
  checkpoint: bool = False,
  devices: Sequence[jax.Device] | None = None,
) -> Callable[[dict, dict], tuple[tuple[Scalar, dict], dict]]:
  """A jitted ``(u, batch) -> ((mean total, per-scenario terms), d mean / d u)``.

  The batch (leading axis divisible by the device count) is split over ``devices`` (default:
  all local devices; on a CPU ``--xla_force_host_platform_device_count`` makes one per core):
  each device differentiates the sum over its share, and the shares' values and gradients are
  summed (``psum``).
  """
  mesh, spec = _scenario_mesh(devices)

  def local(u, batch, count):
    def part(u):
      _, terms = smoothed_loss(
        para.to_params(u, base), batch, duration, obj, relax, qp_derivative, checkpoint
      )
      return jnp.sum(terms["total"]) / count, terms

    (value, terms), grads = jax.value_and_grad(part, has_aux=True)(u)
    return lax.psum(value, "scenario"), terms, lax.psum(grads, "scenario")

  mapped = jax.shard_map(
    local,
    mesh=mesh,
    in_specs=(jax.sharding.PartitionSpec(), spec, jax.sharding.PartitionSpec()),
    out_specs=(jax.sharding.PartitionSpec(), spec, jax.sharding.PartitionSpec()),
    check_vma=False,
  )

  @jax.jit
  def run(u, batch):
    count = jax.tree_util.tree_leaves(batch)[0].shape[0]
    value, terms, grads = mapped(u, batch, jnp.float32(count))
    return (value, terms), grads

  return run


def sharded_evaluate(
  duration: float, obj: TuneObjective, devices: Sequence[jax.Device] | None = None
) -> Callable[[ACCParams, dict], dict]:
  """A jitted ``(params, batch) -> evaluate(params, batch, ...)`` with the batch split over
  ``devices`` (as ``sharded_value_and_grad``)."""
  mesh, spec = _scenario_mesh(devices)
  mapped = jax.shard_map(
    lambda p, b: evaluate(p, b, duration, obj),
    mesh=mesh,
    in_specs=(jax.sharding.PartitionSpec(), spec),
    out_specs=spec,
    check_vma=False,
  )
  return jax.jit(mapped)


def evaluate(params: ACCParams, batch: dict, duration: float, obj: TuneObjective) -> dict:
  """The exact filter's objective per scenario: ``closed_loop`` ``vmap``-ped.

  Returns:
    dict of (B,) arrays: the terms of ``objective`` (``total``, ..., ``collision``) and
    ``fail_safe_steps`` (controller steps with the fail-safe stop).
  """

  def one(scenario):
    rec = closed_loop(params, scenario, duration)
    out = objective(rec, scenario, obj)
    out["fail_safe_steps"] = jnp.sum(rec.fail_safe[::_PERIOD])
    return out

  return jax.vmap(one)(batch)


# --- configuration and the optimisation loop ------------------------------------------------


def _float32(params: ACCParams) -> ACCParams:
  return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)


def _section(cls, table, name):
  if not isinstance(table, dict):
    raise ValueError(f"[{name}] must be a table")
  reject_unknown_keys(
    table,
    [f.name for f in dataclasses.fields(cls)],
    f"unknown keys {{unknown}} in [{name}]; known: {{known}}",
  )
  return cls(**{k: float(v) for k, v in table.items()})


def load_config(path: PathLike) -> tuple[TuneConfig, families.Family, Path]:
  """Reads a tune config (TOML; keys of ``TuneConfig``, sections ``[relax]``, ``[objective]``,
  ``[bounds]``); unknown keys raise ``ValueError``.

  Returns:
    (config, the family it names (path relative to the config), the config's path).
  """
  path, raw = read_parsed(path, "tune config", tomllib.loads, tomllib.TOMLDecodeError, "TOML")
  raw = dict(raw)
  raw.pop("name", None)
  raw.pop("description", None)
  kw = {}
  if "relax" in raw:
    kw["relax"] = _section(RelaxParams, raw.pop("relax"), "relax")
  if "objective" in raw:
    kw["objective"] = _section(TuneObjective, raw.pop("objective"), "objective")
  if "bounds" in raw:
    b = raw.pop("bounds")
    if not isinstance(b, dict) or any(not isinstance(v, list) or len(v) != 2 for v in b.values()):
      raise ValueError('[bounds] maps field names to [low, high] (use "none" for no bound)')
    kw["bounds"] = tuple(
      (k, tuple(None if x == "none" else float(x) for x in v)) for k, v in b.items()
    )
  known = [f.name for f in dataclasses.fields(TuneConfig)] + ["name", "description"]
  reject_unknown_keys(raw, known, f"{path}: unknown keys {{unknown}}; known: {{known}}")
  if "fields" in raw:
    raw["fields"] = tuple(raw["fields"])
  if "optimizer_args" in raw:
    if not isinstance(raw["optimizer_args"], dict):
      raise ValueError("optimizer_args must be a table, e.g. {eps = 1e-3}")
    raw["optimizer_args"] = tuple(sorted(raw["optimizer_args"].items()))
  config = TuneConfig(**raw, **kw)
  if config.qp_derivative not in relaxed.QP_DERIVATIVES:
    raise ValueError(f"qp_derivative must be one of {sorted(relaxed.QP_DERIVATIVES)}")
  if not hasattr(optax, config.optimizer):
    raise ValueError(f"optimizer {config.optimizer!r} is not an optax optimiser")
  family = families.load_family(path.parent / config.family)
  return config, family, path


def tune(
  config: TuneConfig,
  family: families.Family,
  base: ACCParams | None = None,
  log: Callable[[str], None] = print,
) -> dict:
  """Runs the optimisation; every held-out number uses the exact filter.

  Returns:
    dict: ``params`` (the tuned ACCParams, after the last step), ``base``, ``history`` (list
    of per-step dicts: step, loss, grad_norm, elapsed, and every ``eval_every`` steps the
    held-out exact objective and collisions), ``held_out`` (the final exact evaluations of
    ``base`` and ``params``: per-scenario arrays), ``timing``.
  """
  base = ACCParams() if base is None else base
  grad_base = base if config.grad_qp_iters == 0 else base.replace(qp_iters=config.grad_qp_iters)
  para = Parametrisation.make(config.fields, dict(config.bounds))
  duration = family.duration
  t0 = time.perf_counter()
  train = scenarios(family, config.train_seed, config.train_scenarios)
  held = scenarios(family, config.held_out_seed, config.held_out_scenarios)

  n_dev = len(jax.local_devices())
  for name, count in (
    ("train_scenarios", config.train_scenarios),
    ("held_out_scenarios", config.held_out_scenarios),
  ):
    if count % n_dev:
      raise ValueError(f"{name} = {count} is not a multiple of the {n_dev} devices")
  grad_sharded = sharded_value_and_grad(
    para,
    grad_base,
    duration,
    config.objective,
    config.relax,
    config.qp_derivative,
    config.checkpoint,
  )
  grad_fn = lambda u: grad_sharded(u, train)
  eval_sharded = sharded_evaluate(duration, config.objective)
  exact_fn = lambda p: eval_sharded(p, held)
  make = getattr(optax, config.optimizer)
  opt = make(config.learning_rate, **dict(config.optimizer_args))
  if config.clip_norm > 0:
    opt = optax.chain(optax.clip_by_global_norm(config.clip_norm), opt)

  # Replicated over the devices, as the sharded step returns them (else the second step
  # recompiles for the new input sharding).
  replicated = jax.sharding.NamedSharding(_scenario_mesh()[0], jax.sharding.PartitionSpec())
  u = jax.device_put(para.to_unconstrained(base), replicated)
  state = jax.device_put(opt.init(u), replicated)

  @jax.jit
  def update(u, state, grads):
    updates, state = opt.update(grads, state, u)
    return optax.apply_updates(u, updates), state

  def held_out(params):
    params = jax.device_put(_float32(params), replicated)
    return {k: np.asarray(v) for k, v in exact_fn(params).items()}

  history = []
  t_compile = time.perf_counter()
  base_eval = held_out(base)
  t_eval = time.perf_counter() - t_compile
  log(
    f"held-out exact objective of the base parameters: {base_eval['total'].mean():.5f}, "
    f"collisions {int(base_eval['collision'].sum())}/{len(base_eval['total'])} "
    f"(evaluation incl. compile {t_eval:.1f} s)"
  )
  start = time.perf_counter()
  compile_s = None
  for step in range(config.steps + 1):
    params = para.to_params(u, base)
    row = dict(step=step)
    if step % config.eval_every == 0 or step == config.steps:
      ev = held_out(params) if step > 0 else base_eval
      row.update(held_out=float(ev["total"].mean()), held_out_collisions=int(ev["collision"].sum()))
    if step == config.steps:
      row.update(elapsed=time.perf_counter() - start)
      history.append(row)
      break
    (value, terms), grads = grad_fn(u)
    value = float(value)
    if compile_s is None:
      compile_s = time.perf_counter() - start
    gnorm = float(optax.global_norm(grads))
    if not np.isfinite(value) or not np.isfinite(gnorm):
      raise FloatingPointError(f"step {step}: loss {value}, gradient norm {gnorm}")
    u, state = update(u, state, grads)
    row.update(loss=value, grad_norm=gnorm, elapsed=time.perf_counter() - start)
    history.append(row)
    msg = (
      f"step {step:4d}  train loss {value:9.5f}  |grad| {gnorm:8.3g}  "
      f"elapsed {row['elapsed']:7.1f} s"
    )
    if "held_out" in row:
      msg += f"  held-out exact {row['held_out']:9.5f} ({row['held_out_collisions']} collisions)"
    log(msg)
  params = para.to_params(u, base)
  final_eval = held_out(params)
  total_s = time.perf_counter() - start
  log(
    f"tuned: held-out exact objective {final_eval['total'].mean():.5f} (base "
    f"{base_eval['total'].mean():.5f}), collisions {int(final_eval['collision'].sum())} "
    f"(base {int(base_eval['collision'].sum())}); {config.steps} steps in {total_s:.1f} s "
    f"(first step incl. compile {compile_s:.1f} s)"
  )
  elapsed = [r["elapsed"] for r in history if "loss" in r]
  per_step = float(np.median(np.diff(elapsed))) if len(elapsed) > 1 else float("nan")
  return dict(
    params=params,
    base=base,
    history=history,
    held_out=dict(base=base_eval, tuned=final_eval),
    timing=dict(
      total_s=total_s,
      first_step_s=compile_s,
      median_step_s=per_step,
      steps=config.steps,
      train_scenarios=config.train_scenarios,
      devices=n_dev,
      setup_s=time.perf_counter() - t0 - total_s,
    ),
  )


# --- reporting -------------------------------------------------------------------------------

TERMS = ("total", "progress", "speed", "jerk", "decel", "safety", "terminal")


def summarise(result: dict, config: TuneConfig) -> dict:
  """JSON-ready summary of ``tune``'s result: held-out means (base, tuned), collisions,
  fail-safe steps, the tuned fields' values, timing."""
  out = dict(fields={}, held_out={}, timing=result["timing"])
  for name in config.fields:
    out["fields"][name] = dict(
      base=float(getattr(result["base"], name)), tuned=float(getattr(result["params"], name))
    )
  for which, ev in result["held_out"].items():
    row = {k: float(np.mean(ev[k])) for k in TERMS}
    row["collisions"] = int(np.sum(ev["collision"]))
    row["fail_safe_steps"] = float(np.mean(ev["fail_safe_steps"]))
    row["scenarios"] = int(len(ev["total"]))
    out["held_out"][which] = row
  base, tuned = result["held_out"]["base"]["total"], result["held_out"]["tuned"]["total"]
  out["held_out"]["improved_share"] = float(np.mean(tuned < base))
  out["held_out"]["paired_difference_se"] = float(
    np.std(tuned - base, ddof=1) / math.sqrt(len(base))
  )
  return out


def format_summary(summary: dict) -> str:
  """A Markdown table of ``summarise``'s held-out numbers and the tuned values."""
  lines = [
    "| held-out, exact filter | " + " | ".join(TERMS) + " | collisions | fail-safe steps |",
    "|---" * (len(TERMS) + 3) + "|",
  ]
  for which in ("base", "tuned"):
    row = summary["held_out"][which]
    lines.append(
      f"| {which} | "
      + " | ".join(f"{row[k]:.4f}" for k in TERMS)
      + f" | {row['collisions']}/{row['scenarios']} | {row['fail_safe_steps']:.2f} |"
    )
  ho = summary["held_out"]
  lines.append(
    f"\ntuned better on {100 * ho['improved_share']:.1f} % of the held-out scenarios; "
    f"mean difference {ho['tuned']['total'] - ho['base']['total']:+.4f} "
    f"(standard error {ho['paired_difference_se']:.4f})\n"
  )
  lines.append("| field | default | tuned |")
  lines.append("|---|---|---|")
  for name, v in summary["fields"].items():
    lines.append(f"| {name} | {v['base']:.4g} | {v['tuned']:.4g} |")
  return "\n".join(lines)


def plot_learning_curve(
  history: Sequence[dict], path: PathLike, title: str = "jax-acc tune"
) -> None:
  """Training loss (relaxed filter) per step and the held-out exact objective to a PNG."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  steps = [r["step"] for r in history if "loss" in r]
  loss = [r["loss"] for r in history if "loss" in r]
  ev = [(r["step"], r["held_out"]) for r in history if "held_out" in r]
  fig, ax = plt.subplots(figsize=(7, 4))
  ax.plot(steps, loss, lw=1.2, label="training scenarios, relaxed filter (the loss)")
  ax.plot(
    [e[0] for e in ev], [e[1] for e in ev], "o-", lw=1.2, label="held-out scenarios, exact filter"
  )
  if ev:
    ax.axhline(ev[0][1], color="0.5", ls="--", lw=0.8, label="held-out, default parameters")
  ax.set_xlabel("optimiser step")
  ax.set_ylabel("objective (mean over scenarios, lower is better)")
  ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend()
  fig.tight_layout()
  Path(path).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)
