"""Falsification: search for the operator inputs and scenes that break the filter.

A sweep samples its family; this module searches a declared space for the smallest clearance
between the car's body and an obstacle, and confirms what it finds with the exact filter and
the exact collision check (``jax-acc falsify CONFIG --out DIR``; docs/falsification.md).

The pieces:

* ``Space`` (``load_space``, ``parse_space``): a falsification config (TOML, ``falsify/*.toml``),
  declared like a sweep family: the operator's steering as ``segments`` piecewise-constant
  steering rates (``operator.RATES``) within ``[steering] rate`` (in units of the tree's
  ``ACCParams.ddelta_max``: ``[-1, 1]`` is the filter's envelope, larger steers faster than it
  assumes, up to the plant's ``SimParams.plant_steer_rate``), the desired speed (the car starts
  at it on the x axis, heading +x), and ``count`` boxes: ``gap`` [m] beyond the safe start
  distance of the sweep families (every box starts beyond the tree's reach), ``lateral`` [m],
  ``yaw``, ``length``, ``width``. A candidate is a point ``u`` of the unit cube ``[0, 1]^D``
  (``Space.names`` names the coordinates), ``Space.inputs`` maps it onto the ranges.
* ``scene``: the closed-loop scenario of one input vector (the dict ``tuning.closed_loop``
  takes); ``clearance``: the body-obstacle signed distance over a run
  (``metrics.box_signed_distance``: below zero the penetration depth); the objective is its
  minimum over the run's plant samples.
* ``evaluator``: the exact filter's objective of a batch of candidates (one jitted ``vmap``);
  ``relaxed_value_and_grad``: the relaxed closed loop's objective and its derivative in ``u``.
* ``search``: the cross-entropy method over populations of closed loops (``cem``), gradient
  steps with optax Adam through the relaxed loop (``gradient``, from random starts), both
  (``cem+gradient``: gradient steps from the best candidates of the CEM) or uniform sampling
  (``random``, the Monte-Carlo baseline). Each step's candidates are measured with the exact
  filter; the gradient only proposes.
* ``confirm`` / ``replay``: a saved input re-run with the exact filter, its collision by the
  exact body-box overlap test (``metrics.closed_loop_metrics``); ``run_falsify`` writes a
  results folder (``candidates.parquet``, ``history.json``, ``summary.json``, the config).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jax_acc.core import collision, relaxed
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, RelaxParams, VehicleParams, reject_unknown_keys
from jax_acc.core.typing import Array, Float, PathLike
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics, operator
from jax_acc.sim.params import SimParams
from jax_acc.studies import families, tuning

__all__ = [
  "Space",
  "SearchConfig",
  "METHODS",
  "parse_space",
  "load_space",
  "scene",
  "clearance",
  "run_objective",
  "Evaluation",
  "evaluator",
  "relaxed_objective",
  "relaxed_value_and_grad",
  "SearchResult",
  "search",
  "Confirmation",
  "confirm",
  "run_falsify",
  "load_candidates",
  "replay",
]

#: The search methods (``SearchConfig.method``).
METHODS = ("cem", "gradient", "cem+gradient", "random")

_SPACE_SECTIONS = {
  "steering": dict(segments=4, rate=[-1.0, 1.0]),
  "speed": dict(v_des=[2.0, 10.0]),
  "obstacles": dict(
    count=1,
    gap=[0.0, 20.0],
    lateral=[-4.0, 4.0],
    yaw=[-0.8, 0.8],
    length=[0.5, 4.0],
    width=[0.5, 3.0],
  ),
}
_TOP = dict(name=None, description="", duration=4.0, vehicle="passenger", start_gap=2.0)
#: Per-box coordinates, in the order of ``Space.names``.
_BOX_KEYS = ("gap", "lateral", "yaw", "length", "width")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
  """The ``[search]`` section: how the space is searched.

  Attributes:
    method: one of ``METHODS``.
    seed: PRNG seed of the search.
    population: closed loops per CEM generation (and per ``random`` batch).
    generations: CEM generations (``random``: batches).
    elite_fraction: share of a generation whose inputs set the next one's mean and spread.
    min_std: floor of the CEM's spread per coordinate (unit-cube units).
    smoothing: weight of the new elite statistics in the CEM update (1: replace).
    refine: candidates refined by gradient steps (the best of the CEM, or random starts).
    gradient_steps: optax Adam steps per refined candidate.
    learning_rate: Adam's step size (unit-cube units).
    stop_at_collision: end the search at the first generation (or step) that holds a
      collision of the exact filter.
  """

  method: str = "cem+gradient"
  seed: int = 0
  population: int = 256
  generations: int = 10
  elite_fraction: float = 0.1
  min_std: float = 0.02
  smoothing: float = 0.8
  refine: int = 8
  gradient_steps: int = 10
  learning_rate: float = 0.005
  stop_at_collision: bool = False

  def replace(self, **changes) -> SearchConfig:
    return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Space:
  """A parsed falsification config (module docstring). ``text`` is the file as read.

  Attributes:
    name, description: from the file.
    duration: each closed loop's simulated time [s].
    vehicle: the vehicle preset (``families.VEHICLES``).
    start_gap: the boxes' start distance beyond the tree's reach at t = 0 [m] (as a family's
      ``[obstacles] start_gap``), before ``gap``.
    acc, sim: the filter's and the simulator's parameters (``[acc]``, ``[sim]`` overrides).
    segments: steering-rate segments over the run.
    ranges: key -> (low, high): ``rate`` [x ddelta_max], ``v_des`` [m/s] and the box keys.
    count: boxes.
    relax: the relaxed filter's temperatures (``[relax]``) for the gradient steps.
    search: the ``[search]`` section.
  """

  name: str
  description: str
  duration: float
  vehicle: str
  start_gap: float
  acc: ACCParams
  sim: SimParams
  segments: int
  ranges: dict
  count: int
  relax: RelaxParams
  search: SearchConfig
  text: str

  def replace(self, **changes) -> Space:
    return dataclasses.replace(self, **changes)

  @property
  def names(self) -> tuple[str, ...]:
    """The coordinates of a candidate, in order: ``rate_0 .. rate_{S-1}`` [rad/s], ``v_des``
    [m/s], then per box ``gap_k, lateral_k`` [m], ``yaw_k`` [rad], ``length_k, width_k`` [m]."""
    boxes = tuple(f"{key}_{k}" for k in range(self.count) for key in _BOX_KEYS)
    return tuple(f"rate_{i}" for i in range(self.segments)) + ("v_des",) + boxes

  @property
  def bounds(self) -> tuple[np.ndarray, np.ndarray]:
    """(low (D,), high (D,)) of the physical inputs, in ``names`` order (rates in rad/s)."""
    r, dd = self.ranges, float(self.acc.ddelta_max)
    lows = [r["rate"][0] * dd] * self.segments + [r["v_des"][0]]
    highs = [r["rate"][1] * dd] * self.segments + [r["v_des"][1]]
    for _ in range(self.count):
      lows += [r[key][0] for key in _BOX_KEYS]
      highs += [r[key][1] for key in _BOX_KEYS]
    return np.array(lows), np.array(highs)

  @property
  def vehicle_params(self) -> VehicleParams:
    return VehicleParams.preset(self.vehicle)

  @property
  def steps_per_run(self) -> int:
    """Controller steps (20 Hz) of one closed loop."""
    return int(-(-round(self.duration * 1000) // round(simulation.CONTROLLER_DT * 1000)))

  def inputs(self, u: Float[Array, "*batch D"]) -> Float[Array, "*batch D"]:
    """Physical inputs (``names``) of unit-cube points ``u`` (clipped to the cube)."""
    low, high = self.bounds
    u = jnp.clip(u, 0.0, 1.0)
    return jnp.asarray(low, u.dtype) + jnp.asarray(high - low, u.dtype) * u


def _number(section, key, value, low=None, integer=False):
  kinds = (int,) if integer else (int, float)
  if isinstance(value, bool) or not isinstance(value, kinds) or not math.isfinite(value):
    raise ValueError(
      f"{section}{key} must be {'an integer' if integer else 'a number'}, got {value!r}"
    )
  if low is not None and value < low:
    raise ValueError(f"{section}{key} must be >= {low:g}, got {value!r}")
  return value


def parse_space(text: str, source: str | None = None) -> Space:
  """Parses and validates a falsification config's TOML text.

  Errors are one-line ``ValueError`` naming the key, prefixed with ``source`` if given.
  """
  try:
    return _parse_space(text)
  except ValueError as err:
    if source is None:
      raise
    raise ValueError(f"{source}: {err}") from None


def _parse_space(text: str) -> Space:
  try:
    raw = tomllib.loads(text)
  except tomllib.TOMLDecodeError as err:
    raise ValueError(f"not valid TOML: {err}") from None
  known = sorted(set(_TOP) | set(_SPACE_SECTIONS) | {"acc", "sim", "relax", "search"})
  reject_unknown_keys(raw, known, "unknown {keys} at the top level; {hint}")
  top = {k: raw.get(k, v) for k, v in _TOP.items()}
  if not isinstance(top["name"], str) or not top["name"]:
    raise ValueError('a falsification config needs a name = "..." at the top level')
  if not isinstance(top["description"], str):
    raise ValueError(f"description must be a string, got {top['description']!r}")
  duration = _number("", "duration", top["duration"], 0.1)
  if duration > 60:
    raise ValueError(f"duration must be at most 60 s, got {duration!r}")
  if top["vehicle"] not in families.VEHICLES:
    raise ValueError(f"vehicle must be one of {list(families.VEHICLES)}, got {top['vehicle']!r}")
  start_gap = _number("", "start_gap", top["start_gap"], 0.0)
  ranges = {}
  segments = count = None
  for section, defaults in _SPACE_SECTIONS.items():
    given = raw.get(section, {})
    if not isinstance(given, dict):
      raise ValueError(f"[{section}] must be a table")
    reject_unknown_keys(given, sorted(defaults), f"unknown {{keys}} in [{section}]; {{hint}}")
    for key, default in defaults.items():
      value = given.get(key, default)
      if key == "segments":
        segments = _number(f"[{section}] ", key, value, 1, integer=True)
      elif key == "count":
        count = _number(f"[{section}] ", key, value, 1, integer=True)
      else:
        ranges[key] = families._range(section, key, value)
  for key in ("v_des", "length", "width"):
    if ranges[key][0] <= 0:
      raise ValueError(f"{_where(key)} {key} must be > 0, got {list(ranges[key])}")
  if ranges["gap"][0] < 0:
    raise ValueError(f"[obstacles] gap must be >= 0, got {list(ranges['gap'])}")
  acc = families._overrides(ACCParams(), raw.get("acc", {}), "acc")
  sim = families._overrides(SimParams(), raw.get("sim", {}), "sim")
  relax = families._overrides(RelaxParams(), raw.get("relax", {}), "relax")
  rate = max(abs(r) for r in ranges["rate"]) * acc.ddelta_max
  if rate > sim.plant_steer_rate + 1e-9:
    raise ValueError(
      f"[steering] rate up to {rate:.4g} rad/s exceeds the plant's steering rate "
      f"plant_steer_rate = {sim.plant_steer_rate:.4g} rad/s (rate is in units of ddelta_max = "
      f"{acc.ddelta_max:.4g} rad/s)"
    )
  if ranges["v_des"][1] > acc.v_max:
    raise ValueError(
      f"[speed] v_des up to {ranges['v_des'][1]:g} m/s exceeds ACCParams.v_max = {acc.v_max:g}"
    )
  search = _parse_search(raw.get("search", {}))
  return Space(
    name=top["name"],
    description=top["description"],
    duration=float(duration),
    vehicle=top["vehicle"],
    start_gap=float(start_gap),
    acc=acc,
    sim=sim,
    segments=segments,
    ranges=ranges,
    count=count,
    relax=relax,
    search=search,
    text=text,
  )


def _where(key):
  return "[speed]" if key == "v_des" else "[obstacles]"


def _parse_search(table) -> SearchConfig:
  if not isinstance(table, dict):
    raise ValueError("[search] must be a table")
  fields = {f.name: f.default for f in dataclasses.fields(SearchConfig)}
  reject_unknown_keys(table, list(fields), "unknown {keys} in [search]; {hint}")
  out = {}
  for key, value in table.items():
    default = fields[key]
    if key == "method":
      if value not in METHODS:
        raise ValueError(f"[search] method must be one of {list(METHODS)}, got {value!r}")
    elif isinstance(default, bool):
      if not isinstance(value, bool):
        raise ValueError(f"[search] {key} must be true or false, got {value!r}")
    elif isinstance(default, int):
      low = 0 if key in ("seed", "refine", "gradient_steps") else 1
      _number("[search] ", key, value, low, integer=True)
    else:
      _number("[search] ", key, value, 0.0)
      value = float(value)
    out[key] = value
  config = SearchConfig(**out)
  if not 0 < config.elite_fraction <= 1:
    raise ValueError(f"[search] elite_fraction must be in (0, 1], got {config.elite_fraction!r}")
  if not 0 < config.smoothing <= 1:
    raise ValueError(f"[search] smoothing must be in (0, 1], got {config.smoothing!r}")
  if config.elite_fraction * config.population < 1:
    raise ValueError(
      f"[search] elite_fraction x population = {config.elite_fraction * config.population:g}: "
      "keep at least one elite"
    )
  return config


def load_space(path: PathLike) -> Space:
  """Reads a falsification config (``parse_space``); a missing file is ``FileNotFoundError``."""
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"falsification config {path} does not exist")
  return parse_space(path.read_text(), source=str(path))


# --- the closed loop of one candidate ---------------------------------------------------------


def scene(space: Space, x: Float[Array, " D"]) -> dict:
  """The scenario of physical inputs ``x`` (``Space.names``): the entries ``initial``,
  ``obstacles``, ``vehicle``, ``sim``, ``operator`` that ``tuning.closed_loop`` takes.

  The car starts at the origin heading +x at ``v_des``, the boxes' nearest points at least
  ``v_des * horizon + ellipse semi-major axis + start_gap`` ahead (the families' safe start)
  plus each box's ``gap``; floats take ``x``'s dtype.
  """
  veh = space.vehicle_params
  s, k = space.segments, space.count
  rates, v_des = x[:s], x[s]
  box = x[s + 1 :].reshape(k, len(_BOX_KEYS))
  gap, lateral, yaw, length, width = (box[:, i] for i in range(len(_BOX_KEYS)))
  semi_major, _ = collision.ellipse_semi_axes(veh, space.acc)
  start = v_des * space.acc.horizon + semi_major + space.start_gap
  centre = start + gap + 0.5 * jnp.hypot(length, width)
  boxes = jnp.stack([centre, lateral, yaw, length, width], axis=-1)
  op = operator.Operator(
    kind=jnp.int32(operator.RATES),
    v_des=v_des,
    rate_limit=jnp.asarray(space.sim.plant_steer_rate, x.dtype),
    steer_rates=rates,
    segment_time=jnp.asarray(space.duration / s, x.dtype),
  )
  return dict(
    initial=State(v=v_des),
    obstacles=Obstacles(boxes=boxes, valid=jnp.ones(k, bool)),
    vehicle=veh,
    sim=space.sim,
    operator=op,
  )


_signed_distance = relaxed.finite_grads(metrics.box_signed_distance)


def clearance(rec: simulation.Record, sc: dict) -> Float[Array, " T"]:
  """(T,) signed body-obstacle clearance at each plant sample [m]: the smallest
  ``metrics.box_signed_distance`` between the body rectangle and a valid box (below zero: the
  penetration depth of a contact)."""
  body = metrics.body_box(rec.x, rec.y, rec.theta, sc["vehicle"])[:, None, :]
  obstacles = sc["obstacles"]
  d = _signed_distance(body, obstacles.boxes[None])
  return jnp.min(jnp.where(obstacles.valid[None], d, jnp.inf), axis=-1)


def _params(space: Space, dtype) -> ACCParams:
  return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype), space.acc)


def run_objective(
  space: Space, u: Float[Array, " D"], relax: RelaxParams | None = None
) -> tuple[Array, simulation.Record, dict]:
  """(objective (), the run's Record, its scenario) of unit-cube point ``u``: the minimum over
  the run of ``clearance`` [m], with the exact filter (``relax=None``) or the relaxed one."""
  sc = scene(space, space.inputs(u))
  rec = tuning.closed_loop(_params(space, u.dtype), sc, space.duration, relax)
  return jnp.min(clearance(rec, sc)), rec, sc


class Evaluation(NamedTuple):
  """The exact filter's verdict on a batch of B candidates (each field (B,)).

  Attributes:
    objective: minimum signed clearance over the run [m] (< 0: contact).
    collision: the exact body-box overlap test found a contact (``closed_loop_metrics``).
    collision_time: its first plant sample's time [s] (NaN if none).
    fail_safe_count: controller steps with the fail-safe stop.
  """

  objective: Array
  collision: Array
  collision_time: Array
  fail_safe_count: Array


def _evaluate_one(space: Space, u):
  value, rec, sc = run_objective(space, u)
  m = metrics.closed_loop_metrics(rec, sc["obstacles"], sc["vehicle"], sc["operator"].v_des)
  return Evaluation(value, m["collision"], m["collision_time"], m["fail_safe_count"])


_EVALUATORS: dict = {}


def evaluator(space: Space) -> Callable[[Array], Evaluation]:
  """A jitted ``u (B, D) -> Evaluation`` with the exact filter (one ``vmap``); cached per space."""
  key = ("exact", _identity(space))
  if key not in _EVALUATORS:
    _EVALUATORS[key] = jax.jit(jax.vmap(lambda u: _evaluate_one(space, u)))
  return _EVALUATORS[key]


def relaxed_objective(space: Space, u: Float[Array, " D"]) -> Array:
  """() the relaxed closed loop's objective of ``u`` (``space.relax``; the gradient path)."""
  relax = jax.tree_util.tree_map(lambda v: jnp.asarray(v, u.dtype), space.relax)
  return run_objective(space, u, relax)[0]


def relaxed_value_and_grad(space: Space) -> Callable[[Array], tuple[Array, Array]]:
  """A jitted ``u (B, D) -> (relaxed objectives (B,), d objective_b / d u_b (B, D))``."""
  key = ("relaxed", _identity(space))
  if key not in _EVALUATORS:
    one = jax.value_and_grad(lambda u: relaxed_objective(space, u))
    _EVALUATORS[key] = jax.jit(jax.vmap(one))
  return _EVALUATORS[key]


def _identity(space: Space) -> str:
  """What a space's compiled programs depend on (not its name, text or search settings)."""
  ranges = sorted(space.ranges.items())
  return repr((space.duration, space.vehicle, space.start_gap, space.acc, space.sim)) + repr(
    (space.segments, space.count, ranges, space.relax)
  )


# --- the search -------------------------------------------------------------------------------


class SearchResult(NamedTuple):
  """What ``search`` found.

  Attributes:
    u: (C, D) the candidates kept (the best of each generation / step, each input once, best
      first by the exact objective), unit cube.
    evaluation: their ``Evaluation`` (exact filter), numpy arrays (C,).
    source: (C,) str, which stage proposed each (``"cem"``, ``"gradient"``, ``"random"``).
    history: per generation / gradient step: stage, index, best exact objective so far, closed
      loops and controller steps run so far, elapsed seconds.
    steps_to_collision: controller steps run until the first generation / step that held a
      collision (the whole generation counted), None if none.
    steps: controller steps run in all.
  """

  u: np.ndarray
  evaluation: Evaluation
  source: np.ndarray
  history: list
  steps_to_collision: int | None
  steps: int


def search(
  space: Space,
  config: SearchConfig | None = None,
  log: Callable[[str], None] | None = None,
) -> SearchResult:
  """Searches ``space`` for the smallest clearance with ``config.method`` (module docstring).

  The generation loop runs on the host; each generation is one batched call. Every candidate
  is measured with the exact filter (``evaluator``); the gradient steps (relaxed loop) only
  propose.
  """
  config = space.search if config is None else config
  log = log or (lambda _: None)
  dim = len(space.names)
  exact = evaluator(space)
  rng = np.random.default_rng(config.seed)
  per_run = space.steps_per_run
  kept_u, kept_eval, kept_src, history = [], [], [], []
  counters = dict(runs=0, hit_at=None)
  start = time.perf_counter()
  best = [math.inf]

  def measure(u, stage, index):
    ev = jax.device_get(exact(jnp.asarray(u, jnp.float32)))
    ev = Evaluation(*(np.asarray(f) for f in ev))
    counters["runs"] += len(u)
    i = int(np.argmin(ev.objective))
    # The batch's best, once: the CEM carries its best into the next generation (row 0).
    if not any(np.array_equal(u[i], k) for k in kept_u):
      kept_u.append(np.asarray(u[i]))
      kept_eval.append(Evaluation(*(f[i] for f in ev)))
      kept_src.append(stage)
    best[0] = min(best[0], float(ev.objective[i]))
    if counters["hit_at"] is None and bool(ev.collision.any()):
      counters["hit_at"] = counters["runs"] * per_run
    row = dict(
      stage=stage,
      index=index,
      best=best[0],
      batch_best=float(ev.objective[i]),
      runs=counters["runs"],
      steps=counters["runs"] * per_run,
      elapsed=time.perf_counter() - start,
    )
    history.append(row)
    log(
      f"{stage} {index:3d}: best clearance {row['batch_best']:+.4f} m (so far {best[0]:+.4f}), "
      f"{row['runs']} closed loops, {row['elapsed']:.1f} s"
    )
    return ev

  def done():
    return config.stop_at_collision and counters["hit_at"] is not None

  pop = config.population
  if config.method == "random":
    for g in range(config.generations):
      measure(rng.uniform(size=(pop, dim)), "random", g)
      if done():
        break
  elif config.method in ("cem", "cem+gradient"):
    n_elite = max(1, int(config.elite_fraction * pop))
    mean, std = np.full(dim, 0.5), np.full(dim, 0.5)
    u = rng.uniform(size=(pop, dim))  # the first generation is a Monte-Carlo sample
    elite_u = None
    for g in range(config.generations):
      if g > 0:
        u = np.clip(mean + std * rng.standard_normal((pop, dim)), 0.0, 1.0)
        u[0] = elite_u[0]  # the best so far stays in the population
      ev = measure(u, "cem", g)
      order = np.argsort(ev.objective, kind="stable")
      elite_u = u[order[:n_elite]]
      a = config.smoothing
      mean = a * elite_u.mean(axis=0) + (1 - a) * mean
      std = np.maximum(a * elite_u.std(axis=0) + (1 - a) * std, config.min_std)
      if done():
        break
  if config.method in ("gradient", "cem+gradient") and config.refine and not done():
    if config.method == "gradient":
      u0 = rng.uniform(size=(config.refine, dim))
    else:
      order = np.argsort([e.objective for e in kept_eval], kind="stable")
      picked = [kept_u[i] for i in order[: config.refine]]
      u0 = np.stack(picked + [picked[0]] * (config.refine - len(picked)))
    _refine(space, config, u0, measure, done)
  order = np.argsort([float(e.objective) for e in kept_eval], kind="stable")
  evaluation = Evaluation(
    *(np.array([getattr(kept_eval[i], f) for i in order]) for f in Evaluation._fields)
  )
  return SearchResult(
    u=np.stack([kept_u[i] for i in order]),
    evaluation=evaluation,
    source=np.array([kept_src[i] for i in order]),
    history=history,
    steps_to_collision=counters["hit_at"],
    steps=counters["runs"] * per_run,
  )


def _refine(space, config, u0, measure, done):
  """Adam steps on the relaxed objective from ``u0`` (R, D), projected onto the unit cube; each
  iterate measured with the exact filter. A relaxed run costs about 3 exact ones (forward and
  backward); the steps counted are the exact runs."""
  grad_fn = relaxed_value_and_grad(space)
  opt = optax.adam(config.learning_rate)
  u = jnp.asarray(u0, jnp.float32)
  state = opt.init(u)
  for step in range(config.gradient_steps):
    _, grads = grad_fn(u)
    grads = jnp.where(jnp.isfinite(grads), grads, 0.0)
    updates, state = opt.update(grads, state, u)
    u = jnp.clip(optax.apply_updates(u, updates), 0.0, 1.0)
    measure(np.asarray(u), "gradient", step)
    if done():
      return


# --- confirmation, results, replay ------------------------------------------------------------


class Confirmation(NamedTuple):
  """An input re-run with the exact filter (float32, as the sweeps run).

  Attributes:
    objective: () minimum signed clearance [m].
    collision: () the exact body-box overlap test found a contact.
    collision_time: () its first sample's time [s] (NaN if none).
    record: the run's Record (numpy).
    scenario: the run's scenario.
    clearance: (T,) the signed clearance over time [m].
  """

  objective: float
  collision: bool
  collision_time: float
  record: simulation.Record
  scenario: dict
  clearance: np.ndarray


_CONFIRMERS: dict = {}


def confirm(space: Space, inputs: Float[Array, " D"]) -> Confirmation:
  """Re-runs physical inputs ``inputs`` (``Space.names``) with the exact filter and the exact
  collision check, in a program of its own (not the search's batched one)."""
  key = _identity(space)
  if key not in _CONFIRMERS:

    def one(x):
      sc = scene(space, x)
      rec = tuning.closed_loop(_params(space, x.dtype), sc, space.duration)
      m = metrics.closed_loop_metrics(rec, sc["obstacles"], sc["vehicle"], sc["operator"].v_des)
      return rec, sc, clearance(rec, sc), m["collision"], m["collision_time"]

    _CONFIRMERS[key] = jax.jit(one)
  rec, sc, clear, hit, when = _CONFIRMERS[key](jnp.asarray(inputs, jnp.float32))
  clear = np.asarray(clear)
  return Confirmation(
    objective=float(clear.min()),
    collision=bool(hit),
    collision_time=float(when),
    record=jax.tree_util.tree_map(np.asarray, rec),
    scenario=sc,
    clearance=clear,
  )


#: Parquet ``format`` tag of a falsification folder's candidates file.
CANDIDATES_FORMAT = "jax-acc/falsify-candidates"


def run_falsify(
  space: Space,
  out_dir: PathLike,
  config: SearchConfig | None = None,
  keep: int = 20,
  log: Callable[[str], None] | None = None,
) -> dict:
  """Searches ``space``, confirms the ``keep`` best candidates with ``confirm`` and writes
  ``out_dir``: ``falsify.toml`` (the config as given), ``candidates.parquet`` (one row per kept
  candidate, best first: ``rank``, ``source``, ``objective`` and ``collision`` of the search,
  ``confirmed_objective``, ``confirmed_collision``, ``collision_time``, the physical inputs by
  name and ``u_<name>``), ``history.json`` and ``summary.json``.

  Returns:
    the summary dict (also in ``summary.json``).
  """
  import pyarrow as pa
  import pyarrow.parquet as pq

  config = space.search if config is None else config
  out = Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  (out / "falsify.toml").write_text(space.text)
  t0 = time.perf_counter()
  result = search(space, config, log)
  search_s = time.perf_counter() - t0
  rows = []
  for rank in range(min(keep, len(result.u))):
    u = result.u[rank]
    x = np.asarray(space.inputs(jnp.asarray(u, jnp.float32)))
    c = confirm(space, x)
    row = dict(
      rank=rank,
      source=str(result.source[rank]),
      objective=float(result.evaluation.objective[rank]),
      collision=bool(result.evaluation.collision[rank]),
      confirmed_objective=c.objective,
      confirmed_collision=c.collision,
      collision_time=c.collision_time,
    )
    row.update({name: float(v) for name, v in zip(space.names, x)})
    row.update({f"u_{name}": float(v) for name, v in zip(space.names, u)})
    rows.append(row)
  meta = {"jax_acc.format": CANDIDATES_FORMAT, "jax_acc.config": space.text}
  table = pa.Table.from_pylist(rows).replace_schema_metadata(meta)
  pq.write_table(table, out / "candidates.parquet")
  (out / "history.json").write_text(json.dumps(result.history, indent=1))
  best = rows[0]
  summary = dict(
    name=space.name,
    method=config.method,
    seed=config.seed,
    closed_loops=result.steps // space.steps_per_run,
    controller_steps=result.steps,
    steps_to_collision=result.steps_to_collision,
    search_s=search_s,
    steps_per_s=result.steps / search_s if search_s > 0 else float("nan"),
    best_clearance=best["confirmed_objective"],
    collision=best["confirmed_collision"],
    counterexamples=sum(r["confirmed_collision"] for r in rows),
    best_inputs={name: best[name] for name in space.names},
  )
  (out / "summary.json").write_text(json.dumps(summary, indent=1))
  return summary


def load_candidates(out_dir: PathLike) -> tuple[Space, list[dict]]:
  """(the folder's Space, its candidate rows, best first)."""
  import pyarrow.parquet as pq

  out = Path(out_dir)
  path = out / "candidates.parquet"
  if not path.is_file():
    raise FileNotFoundError(f"{path} does not exist: not a jax-acc falsify folder")
  space = parse_space((out / "falsify.toml").read_text(), source=str(out / "falsify.toml"))
  return space, pq.read_table(path).to_pylist()


def replay(out_dir: PathLike, rank: int = 0) -> Confirmation:
  """Re-runs candidate ``rank`` of a falsification folder with the exact filter."""
  space, rows = load_candidates(out_dir)
  if not 0 <= rank < len(rows):
    raise ValueError(f"rank {rank} is not in 0..{len(rows) - 1}")
  row = rows[rank]
  return confirm(space, np.array([row[name] for name in space.names], np.float32))
