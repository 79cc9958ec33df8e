"""Scenario families: seeded, reproducible generators of closed-loop scenarios.

A family is a small TOML file under ``sweeps/`` (``load_family``); ``scenario(family, index)``
turns it into one scenario, a pure JAX function of the family's seed and the scenario's index
(``jax.random.fold_in``), so scenario ``i`` is the same whatever the chunk size, the device
count or the order of evaluation. Under ``jax.vmap`` over indices it generates a whole chunk on
the devices, with no host loop.

What one scenario draws (ranges from the family; obstacle sizes, lateral offsets and the start
gap are given for the passenger car and scaled by ``vehicle length / passenger length`` for the
rc car; speeds, times, path curvature and the field's length, which follow from the speed, are
not scaled):

* vehicle: uniformly one of ``vehicles`` (``"passenger"``, ``"rc_car"``);
* operator: a behaviour uniformly from ``operator.behaviours`` (``jax_acc.sim.operator``:
  ``track`` a straight or curved reference, ``random`` steering, ``swerve`` toward an obstacle),
  desired speed ``v_des``, steering-rate limit ``rate_scale * ACCParams.ddelta_max`` (at most 1:
  inside the tree's steering envelope), reference curvature ``path_curvature`` [1/m], the random
  steering's amplitude (``random_amplitude * delta_max``), frequencies and phases, the swerve's
  start (``swerve_time``) and target (a valid obstacle's centre);
* start: on the reference at the origin, heading +x, at ``start_speed * v_des``;
* obstacles: ``count`` boxes with ``length``, ``width`` and ``yaw`` (relative to the path
  tangent) placed along the reference: arc length uniform over ``field`` seconds of driving at
  ``v_des`` beyond a safe start distance, lateral offset ``lateral``. The safe start distance
  keeps every box beyond the tree's reach at t = 0: its nearest point is at least
  ``start_speed * v_des * horizon + ellipse semi-major axis + start_gap`` ahead along the path;
* link: ``latency`` [s];
* faults (``jax_acc.sim.faults``): latency spikes, dropouts, sensor noise, perception misses, each
  with a level range and a start time uniform over ``[1 s, duration / 2]``.

A range is ``[low, high]`` (uniform; ``low == high`` fixes the value); ``count`` draws integers
``low..high`` inclusive.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp

from jax_acc.core import collision
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, VehicleParams, reject_unknown_keys
from jax_acc.sim import operator
from jax_acc.sim.controllers import NAMES as CONTROLLER_NAMES
from jax_acc.sim.faults import Faults
from jax_acc.sim.params import MPCParams, SimParams

__all__ = ["Family", "load_family", "parse_family", "scenario", "LABELS", "VEHICLES"]

VEHICLES = ("passenger", "rc_car")
CONTROLLERS = CONTROLLER_NAMES  # the names simulate accepts (one list, in sim.controllers)

# Every key a family file may hold, with its default; ranges are [low, high].
_TOP = dict(
  name=None,
  description="",
  seed=0,
  scenarios=1000,
  chunk_size=512,
  microbatch=128,
  duration=10.0,
  controllers=["acc", "none"],
  vehicles=["passenger"],
  capacity=8,
  acc_params=None,
)
_SECTIONS = {
  "operator": dict(
    behaviours=["track"],
    v_des=[1.0, 10.0],
    rate_scale=[1.0, 1.0],
    path_curvature=[0.0, 0.0],
    random_amplitude=[0.2, 1.0],
    swerve_time=[1.0, 3.0],
    start_speed=[1.0, 1.0],
  ),
  "obstacles": dict(
    count=[4, 8],
    length=[1.0, 4.0],
    width=[1.0, 3.0],
    yaw=[-0.8, 0.8],
    lateral=[-4.0, 4.0],
    field=[0.8, 0.8],
    start_gap=[2.0, 2.0],
  ),
  "link": dict(latency=[0.0, 0.0]),
  "faults": dict(
    spike_latency=[0.0, 0.0],
    spike_duration=[0.0, 0.0],
    drop_duration=[0.0, 0.0],
    speed_noise=[0.0, 0.0],
    accel_noise=[0.0, 0.0],
    miss_prob=[0.0, 0.0],
    miss_duration=[0.0, 0.0],
  ),
}
_ACC_SECTION = "acc"  # overrides of ACCParams fields
_SIM_SECTION = "sim"  # overrides of SimParams fields

#: Per-scenario labels written beside the metrics (the family's drawn parameters).
LABELS = (
  "vehicle",
  "behaviour",
  "v_des",
  "rate_scale",
  "path_curvature",
  "latency",
  "n_obstacles",
  "density",
  "spike_latency",
  "drop_duration",
  "speed_noise",
  "accel_noise",
  "miss_prob",
  "miss_duration",
)


@dataclasses.dataclass(frozen=True)
class Family:
  """A parsed, validated family file. ``text`` is the file as read; ``digest`` its identity."""

  name: str
  description: str
  seed: int
  scenarios: int
  chunk_size: int
  microbatch: int
  duration: float
  controllers: tuple
  vehicles: tuple
  capacity: int
  acc: ACCParams
  sim: SimParams
  ranges: dict  # section -> key -> (low, high) or tuple of names
  text: str

  @property
  def digest(self) -> str:
    """Identity of what the chunks hold: the file text, the filter's parameters and the chunk
    size (the scenario count may change between runs: chunk ``c`` stays the same scenarios)."""
    blob = json.dumps(
      [self.text, _describe(self.acc), self.chunk_size, self.microbatch],
      sort_keys=True,
      default=repr,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]

  @property
  def program_digest(self) -> str:
    """Identity of the compiled programs of this family (per controller): every field a
    scenario or its closed loop depends on, not the name, the scenario count, the chunk size,
    the controller list or the text (so an in-memory ``replace`` of, say, ``duration`` is a new
    program, and more scenarios of the same family are not)."""
    blob = json.dumps(
      [
        self.seed,
        self.microbatch,
        self.duration,
        self.vehicles,
        self.capacity,
        _describe(self.acc),
        _describe(self.sim),
        self.ranges,
      ],
      sort_keys=True,
      default=repr,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]

  def replace(self, **changes) -> Family:
    return dataclasses.replace(self, **changes)

  @property
  def behaviours(self) -> tuple:
    return tuple(self.ranges["operator"]["behaviours"])


def _range(section, key, value) -> tuple[float, float]:
  if (
    not isinstance(value, list)
    or len(value) != 2
    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
  ):
    raise ValueError(f"[{section}] {key} must be a [low, high] pair of numbers, got {value!r}")
  low, high = float(value[0]), float(value[1])
  if not (math.isfinite(low) and math.isfinite(high) and low <= high):
    raise ValueError(f"[{section}] {key} must have finite low <= high, got {value!r}")
  return low, high


def _choices(key, value, allowed) -> tuple:
  if not isinstance(value, list) or not value or any(v not in allowed for v in value):
    raise ValueError(f"{key} must be a non-empty list drawn from {list(allowed)}, got {value!r}")
  return tuple(value)


def parse_family(
  text: str,
  base_dir: Path | None = None,
  source: str | None = None,
  acc: ACCParams | None = None,
) -> Family:
  """Parses and validates a family's TOML text.

  ``acc``, if given, is the filter's parameters instead of those the text names (its
  ``acc_params`` file is then not read and its ``[acc]`` table only checked): how a sweep folder
  is replayed with the parameters its ``meta.json`` recorded (``--params`` may have replaced the
  file's, and the parameter file is not kept in the folder).

  Errors are ``ValueError`` (``FileNotFoundError`` for a missing ``acc_params`` file) with a
  one-line message naming the offending key, prefixed with ``source`` (the file's name) if given.
  """
  try:
    return _parse_family(text, base_dir, acc)
  except (ValueError, FileNotFoundError) as err:
    if source is None:
      raise
    raise type(err)(f"{source}: {err}") from None


def _parse_family(text: str, base_dir: Path | None, given_acc: ACCParams | None = None) -> Family:
  try:
    raw = tomllib.loads(text)
  except tomllib.TOMLDecodeError as err:
    raise ValueError(f"not valid TOML: {err}") from None
  known = set(_TOP) | set(_SECTIONS) | {_ACC_SECTION, _SIM_SECTION}
  reject_unknown_keys(raw, sorted(known), "unknown {keys} at the top level; {hint}")
  top = {k: raw.get(k, v) for k, v in _TOP.items()}
  if not isinstance(top["name"], str) or not top["name"]:
    raise ValueError('a family needs a name = "..." at the top level')
  for key in ("seed", "scenarios", "chunk_size", "microbatch", "capacity"):
    if (
      not isinstance(top[key], int)
      or isinstance(top[key], bool)
      or top[key] < (0 if key == "seed" else 1)
    ):
      raise ValueError(f"{key} must be an integer >= {0 if key == 'seed' else 1}, got {top[key]!r}")
  duration = top["duration"]
  if (
    isinstance(duration, bool)
    or not isinstance(duration, (int, float))
    or not 0.1 <= duration <= 600
  ):
    raise ValueError(f"duration must be a number of seconds in [0.1, 600], got {duration!r}")
  if not isinstance(top["description"], str):
    raise ValueError(f"description must be a string, got {top['description']!r}")
  if top["acc_params"] is not None and not isinstance(top["acc_params"], str):
    raise ValueError(f"acc_params must be a file name (a string), got {top['acc_params']!r}")
  ranges = {}
  for section, defaults in _SECTIONS.items():
    given = raw.get(section, {})
    if not isinstance(given, dict):
      raise ValueError(f"[{section}] must be a table")
    reject_unknown_keys(given, sorted(defaults), f"unknown {{keys}} in [{section}]; {{hint}}")
    ranges[section] = {}
    for key, default in defaults.items():
      value = given.get(key, default)
      if key == "behaviours":
        ranges[section][key] = _choices("[operator] behaviours", value, operator.KINDS)
      else:
        ranges[section][key] = _range(section, key, value)
  count = ranges["obstacles"]["count"]
  if (
    count[0] < 0
    or count[1] > top["capacity"]
    or count[0] != int(count[0])
    or count[1] != int(count[1])
  ):
    raise ValueError(
      f"[obstacles] count must be integers within 0..capacity "
      f"({top['capacity']}), got {list(count)}"
    )
  for section, key, low in (
    ("operator", "v_des", 0.0),
    ("link", "latency", 0.0),
    ("obstacles", "length", 0.0),
    ("obstacles", "width", 0.0),
    ("obstacles", "field", 0.0),
  ):
    if ranges[section][key][0] < low:
      raise ValueError(f"[{section}] {key} must be >= {low:g}, got {list(ranges[section][key])}")
  for key, (low, _) in ranges["faults"].items():
    if low < 0:
      raise ValueError(f"[faults] {key} must be >= 0, got {list(ranges['faults'][key])}")
  if ranges["faults"]["miss_prob"][1] > 1:
    raise ValueError(
      f"[faults] miss_prob must be within [0, 1], got {list(ranges['faults']['miss_prob'])}"
    )
  acc = ACCParams()
  if top["acc_params"] is not None and given_acc is None:
    from jax_acc.core.params import load_acc_params

    path = Path(top["acc_params"])
    if base_dir is not None and not path.is_absolute():
      path = base_dir / path
    try:
      acc = load_acc_params(path)
    except FileNotFoundError as err:
      raise FileNotFoundError(f"acc_params: {err}") from None
    except OSError as err:
      raise ValueError(f"acc_params: {err}") from None
  acc = _overrides(acc, raw.get(_ACC_SECTION, {}), _ACC_SECTION)
  if given_acc is not None:
    acc = given_acc
  sim = _overrides(SimParams(), raw.get(_SIM_SECTION, {}), _SIM_SECTION)
  max_latency = ranges["link"]["latency"][1] + ranges["faults"]["spike_latency"][1]
  if max_latency > sim.max_latency_steps * operator.OPERATOR_DT + 1e-9:
    raise ValueError(
      f"latency + spike_latency up to {max_latency} s exceeds the link buffer "
      f"({sim.max_latency_steps * operator.OPERATOR_DT} s); raise "
      f"[sim] max_latency_steps"
    )
  return Family(
    name=top["name"],
    description=top["description"],
    seed=top["seed"],
    scenarios=top["scenarios"],
    chunk_size=top["chunk_size"],
    microbatch=top["microbatch"],
    duration=float(duration),
    controllers=_choices("controllers", top["controllers"], CONTROLLERS),
    vehicles=_choices("vehicles", top["vehicles"], VEHICLES),
    capacity=top["capacity"],
    acc=acc,
    sim=sim,
    ranges=ranges,
    text=text,
  )


def _describe(params) -> dict:
  return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}


def _overrides(params, table, section):
  """``params`` with the fields of ``table`` replaced, each of its default's type (a number for a
  float field, an integer for an int field, a string for a str field)."""
  if not isinstance(table, dict):
    raise ValueError(f"[{section}] must be a table")
  fields = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
  reject_unknown_keys(table, sorted(fields), f"unknown {{keys}} in [{section}]; {{hint}}")
  for key, value in table.items():
    default = fields[key]
    if isinstance(default, bool):
      ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
      ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
      ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
      want = "a finite number"
    elif isinstance(default, str):
      ok, want = isinstance(value, str), "a string"
    else:
      ok, want = True, ""
    if not ok:
      raise ValueError(f"[{section}] {key} must be {want}, got {value!r}")
  try:
    return params.replace(**table)
  except ValueError as err:
    raise ValueError(f"[{section}] {err}") from None


def load_family(path: str | os.PathLike) -> Family:
  """Reads a family file (``sweeps/*.toml``); ``acc_params`` paths are relative to it.

  Raises:
    FileNotFoundError: no such file (or its ``acc_params`` file is missing).
    IsADirectoryError: ``path`` is a folder.
    ValueError: anything wrong inside, in one line naming the file and the key.
  """
  path = Path(path)
  if path.is_dir():
    raise IsADirectoryError(f"family file {str(path)!r} is a folder, not a file")
  if not path.is_file():
    raise FileNotFoundError(f"family file {str(path)!r} does not exist")
  try:
    text = path.read_text()
  except UnicodeDecodeError:
    raise ValueError(f"{path}: not a text file (a TOML family file expected)") from None
  return parse_family(text, base_dir=path.parent, source=str(path))


def _uniform(key, bounds, shape=()):
  low, high = bounds
  return jax.random.uniform(key, shape, minval=low, maxval=high)


def _arc_point(s, d, kappa):
  """World point at arc length ``s`` and left offset ``d`` of the reference arc; its tangent."""
  phi = kappa * s
  x = s * jnp.sinc(phi / jnp.pi)
  y = s * 0.5 * phi * jnp.sinc(phi / (2.0 * jnp.pi)) ** 2
  return x - d * jnp.sin(phi), y + d * jnp.cos(phi), phi


def _pick(mask_index, tree_a, tree_b):
  return jax.tree_util.tree_map(lambda a, b: jnp.where(mask_index, b, a), tree_a, tree_b)


def scenario(family: Family, index: int | jax.Array) -> dict:
  """Scenario ``index`` of ``family`` (a pure function of the family's seed and the index).

  Returns:
    dict with ``initial`` (State), ``obstacles`` (Obstacles, capacity ``family.capacity``),
    ``vehicle`` (VehicleParams), ``mpc`` (MPCParams of that vehicle), ``sim`` (SimParams),
    ``operator`` (Operator), ``faults`` (Faults), ``labels`` (dict of () arrays, ``LABELS``).
  """
  r = family.ranges
  keys = iter(jax.random.split(jax.random.fold_in(jax.random.PRNGKey(family.seed), index), 32))
  passenger = VehicleParams.passenger()
  presets = [VehicleParams.preset(name) for name in family.vehicles]
  vehicle_choice = jax.random.randint(next(keys), (), 0, len(presets))
  veh, mpc_params = presets[0], MPCParams.preset(family.vehicles[0])
  vehicle_id = jnp.int32(VEHICLES.index(family.vehicles[0]))
  for i, name in enumerate(family.vehicles[1:], start=1):
    veh = _pick(vehicle_choice == i, veh, presets[i])
    mpc_params = _pick(vehicle_choice == i, mpc_params, MPCParams.preset(name))
    vehicle_id = jnp.where(vehicle_choice == i, VEHICLES.index(name), vehicle_id)
  scale = veh.length / passenger.length

  ro = r["operator"]
  v_des = _uniform(next(keys), ro["v_des"])
  v0 = v_des * _uniform(next(keys), ro["start_speed"])
  behaviour_ids = jnp.array([operator.KINDS[b] for b in ro["behaviours"]])
  kind = behaviour_ids[jax.random.randint(next(keys), (), 0, len(behaviour_ids))]
  rate_scale = _uniform(next(keys), ro["rate_scale"])
  kappa = _uniform(next(keys), ro["path_curvature"])

  ob = r["obstacles"]
  k = family.capacity
  n = jax.random.randint(next(keys), (), int(ob["count"][0]), int(ob["count"][1]) + 1)
  length = _uniform(next(keys), ob["length"], (k,)) * scale
  width = _uniform(next(keys), ob["width"], (k,)) * scale
  yaw = _uniform(next(keys), ob["yaw"], (k,))
  lateral = _uniform(next(keys), ob["lateral"], (k,)) * scale
  field = _uniform(next(keys), ob["field"]) * v_des * family.duration
  semi_major, _ = collision.ellipse_semi_axes(veh, family.acc)
  start = v0 * family.acc.horizon + semi_major + _uniform(next(keys), ob["start_gap"]) * scale
  half_diag = 0.5 * jnp.hypot(length, width)
  s = start + half_diag + jax.random.uniform(next(keys), (k,)) * field
  bx, by, phi = _arc_point(s, lateral, kappa)
  valid = jnp.arange(k) < n
  boxes = jnp.where(valid[:, None], jnp.stack([bx, by, phi + yaw, length, width], -1), 0.0)
  obstacles = Obstacles(boxes=boxes, valid=valid)
  target = boxes[jax.random.randint(next(keys), (), 0, jnp.maximum(n, 1)), :2]

  op = operator.Operator(
    kind=kind,
    v_des=v_des,
    rate_limit=rate_scale * family.acc.ddelta_max,
    path_curvature=kappa,
    random_amplitude=_uniform(next(keys), ro["random_amplitude"]) * veh.delta_max,
    random_weights=jax.random.uniform(next(keys), (3,)),
    random_freqs=jax.random.uniform(next(keys), (3,), minval=0.2, maxval=1.0),
    random_phases=jax.random.uniform(next(keys), (3,), maxval=2.0 * jnp.pi),
    swerve_time=_uniform(next(keys), ro["swerve_time"]),
    swerve_target=target,
  )

  rl, rf = r["link"], r["faults"]
  latency = _uniform(next(keys), rl["latency"])
  late = (1.0, max(1.0, 0.5 * family.duration))
  fl = Faults(
    spike_time=_uniform(next(keys), late),
    spike_duration=_uniform(next(keys), rf["spike_duration"]),
    spike_latency=_uniform(next(keys), rf["spike_latency"]),
    drop_time=_uniform(next(keys), late),
    drop_duration=_uniform(next(keys), rf["drop_duration"]),
    speed_noise=_uniform(next(keys), rf["speed_noise"]),
    accel_noise=_uniform(next(keys), rf["accel_noise"]),
    miss_prob=_uniform(next(keys), rf["miss_prob"]),
    miss_time=_uniform(next(keys), late),
    miss_duration=_uniform(next(keys), rf["miss_duration"]),
    key=next(keys),
  )
  sim = family.sim.replace(
    latency=latency, operator_lookahead=family.sim.operator_lookahead * scale
  )
  labels = dict(
    vehicle=vehicle_id,
    behaviour=kind,
    v_des=v_des,
    rate_scale=rate_scale,
    path_curvature=kappa,
    latency=latency,
    n_obstacles=n,
    density=n / jnp.maximum(field, 1e-6),
    spike_latency=fl.spike_latency,
    drop_duration=fl.drop_duration,
    speed_noise=fl.speed_noise,
    accel_noise=fl.accel_noise,
    miss_prob=fl.miss_prob,
    miss_duration=fl.miss_duration,
  )
  return dict(
    initial=State(v=v0),
    obstacles=obstacles,
    vehicle=veh,
    mpc=mpc_params,
    sim=sim,
    operator=op,
    faults=fl,
    labels=labels,
  )
