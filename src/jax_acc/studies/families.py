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
* road users (``[traffic]``, none by default): ``count`` of them, each of a kind drawn
  uniformly from ``kinds`` (``ROAD_USERS``): ``lead`` (a car along the reference's direction),
  ``oncoming`` (against it), ``crossing`` (a pedestrian walking across toward the reference),
  ``turning`` (a car on a circle of yaw rate ``yaw_rate``): these keep their speed and yaw rate,
  so the filter's constant speed and yaw rate prediction is exact; ``braking`` (a lead that
  brakes to a stop at ``decel`` from ``change_time``), ``starting`` (a pedestrian who stands
  until ``change_time``, then crosses), ``cutting_in`` (a car that changes ``lane_change`` [m]
  toward the reference over ``lane_change_time`` [s] from ``change_time``): the prediction is
  wrong after the change (the ``prediction_error`` label measures how wrong). Cars 4.5 x 1.8 m
  at ``speed``, pedestrians 0.6 x 0.6 m at ``walk_speed``, placed like the static boxes at a
  lateral offset ``lateral``, beyond the safe start distance by as much as they can travel in
  one horizon, over ``field`` seconds of driving at ``v_des``. With road users the scenario's
  world is a ``jax_acc.sim.traffic.Trajectory`` (the static boxes standing in it), rendered over
  the run at 50 ms; the filter is told ``SimParams.prediction`` of it (``[sim] prediction``);
* link: ``latency`` [s];
* faults (``jax_acc.sim.faults``): latency spikes, dropouts, sensor noise, perception misses, each
  with a level range and a start time uniform over ``[1 s, duration / 2]``.

A range is ``[low, high]`` (uniform; ``low == high`` fixes the value); ``count`` draws integers
``low..high`` inclusive.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp

from jax_acc.core import collision, prediction
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, VehicleParams, reject_unknown_keys
from jax_acc.sim import operator, traffic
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
  "traffic": dict(
    kinds=["lead"],
    count=[0, 0],
    speed=[2.0, 10.0],
    walk_speed=[0.8, 1.8],
    lateral=[-4.0, 4.0],
    field=[0.2, 1.0],
    yaw_rate=[-0.2, 0.2],
    change_time=[1.0, 5.0],
    decel=[2.0, 8.0],
    lane_change=[2.0, 4.0],
    lane_change_time=[1.5, 3.0],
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
#: Road users a family's ``[traffic]`` section can draw (module docstring); the first four
#: move as the filter's constant speed and yaw rate prediction says, the last three change
#: their motion at ``change_time`` (a prediction error).
ROAD_USERS = ("lead", "oncoming", "crossing", "turning", "braking", "starting", "cutting_in")
_CAR = (4.5, 1.8)  # length, width of a road user's car [m] (passenger scale)
_PEDESTRIAN = (0.6, 0.6)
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
  "n_road_users",
  "prediction_error",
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
      elif key == "kinds":
        ranges[section][key] = _choices("[traffic] kinds", value, ROAD_USERS)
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
  users = ranges["traffic"]["count"]
  if users[0] < 0 or users[0] != int(users[0]) or users[1] != int(users[1]):
    raise ValueError(f"[traffic] count must be integers >= 0, got {list(users)}")
  for key in ("speed", "walk_speed", "field", "change_time", "decel", "lane_change_time"):
    low = 1e-3 if key in ("decel", "lane_change_time") else 0.0
    if ranges["traffic"][key][0] < low:
      raise ValueError(f"[traffic] {key} must be >= {low:g}, got {list(ranges['traffic'][key])}")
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
  base_key = jax.random.fold_in(jax.random.PRNGKey(family.seed), index)
  keys = iter(jax.random.split(base_key, 32))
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
  # Road users draw from their own keys, so that a family without them keeps its scenarios.
  world, n_users, prediction_error = _traffic(
    family, jax.random.fold_in(base_key, 1), obstacles, start, v_des, kappa, scale
  )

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
    n_road_users=n_users,
    prediction_error=prediction_error,
    spike_latency=fl.spike_latency,
    drop_duration=fl.drop_duration,
    speed_noise=fl.speed_noise,
    accel_noise=fl.accel_noise,
    miss_prob=fl.miss_prob,
    miss_duration=fl.miss_duration,
  )
  return dict(
    initial=State(v=v0),
    obstacles=world,
    vehicle=veh,
    mpc=mpc_params,
    sim=sim,
    operator=op,
    faults=fl,
    labels=labels,
  )


def _traffic(family, key, obstacles, start, v_des, kappa, scale):
  """The scenario's world with its road users (``[traffic]``): (``obstacles`` unchanged, 0, 0)
  without them, else (a ``traffic.Trajectory`` of the static boxes and the road users, their
  count, the prediction error label [m])."""
  rt = family.ranges["traffic"]
  kt = int(rt["count"][1])
  if kt == 0:
    return obstacles, jnp.int32(0), jnp.zeros((), obstacles.boxes.dtype)
  keys = iter(jax.random.split(key, 16))
  ids = jnp.array([ROAD_USERS.index(k) for k in rt["kinds"]])
  kind = ids[jax.random.randint(next(keys), (kt,), 0, len(ids))]
  is_ = lambda name: kind == ROAD_USERS.index(name)
  m = jax.random.randint(next(keys), (), int(rt["count"][0]), kt + 1)
  valid = jnp.arange(kt) < m
  walker = is_("crossing") | is_("starting")
  speed = jnp.where(walker, _uniform(next(keys), rt["walk_speed"], (kt,)),
                    _uniform(next(keys), rt["speed"], (kt,)))  # fmt: skip
  length = jnp.where(walker, _PEDESTRIAN[0], _CAR[0]) * scale
  width = jnp.where(walker, _PEDESTRIAN[1], _CAR[1]) * scale
  lateral = _uniform(next(keys), rt["lateral"], (kt,)) * scale
  toward = jnp.where(lateral >= 0.0, -1.0, 1.0)  # the side of the reference the user is not on
  # Placed as the static boxes are, and as much further as the user can come in one horizon.
  field = _uniform(next(keys), rt["field"]) * v_des * family.duration
  reach = speed * family.acc.horizon + 0.5 * jnp.hypot(length, width)
  s = start + reach + jax.random.uniform(next(keys), (kt,)) * field
  x, y, phi = _arc_point(s, lateral, kappa)
  yaw = phi + jnp.where(is_("oncoming"), jnp.pi, 0.0) + jnp.where(walker, toward * jnp.pi / 2, 0.0)
  t_c = _uniform(next(keys), rt["change_time"], (kt,))
  decel = _uniform(next(keys), rt["decel"], (kt,))
  shift = _uniform(next(keys), rt["lane_change"], (kt,)) * scale
  span = _uniform(next(keys), rt["lane_change_time"], (kt,))
  turn = _uniform(next(keys), rt["yaw_rate"], (kt,))
  lane_rate = toward * traffic.lane_change_rate(shift, jnp.maximum(speed, 1e-3), span)
  never = jnp.full((kt,), traffic.NEVER)
  zero, one = jnp.zeros((kt,)), jnp.ones((kt,))
  pick = lambda default, **by_kind: functools.reduce(
    lambda acc, item: jnp.where(is_(item[0])[:, None], item[1], acc),
    by_kind.items(),
    default,
  )
  stack = lambda *columns: jnp.stack(columns, axis=-1)
  phase_time = pick(
    stack(never, never, never),
    turning=stack(zero, never, never),
    braking=stack(t_c, never, never),
    starting=stack(t_c, never, never),
    cutting_in=stack(t_c, t_c + 0.5 * span, t_c + span),
  )
  phase_speed = pick(stack(speed, speed, speed), braking=stack(zero, zero, zero))
  phase_accel = pick(stack(one, one, one), braking=stack(decel, one, one),
                     starting=stack(traffic.WALK_ACCEL * one, one, one))  # fmt: skip
  phase_yaw_rate = pick(
    stack(zero, zero, zero),
    turning=stack(turn, zero, zero),
    cutting_in=stack(lane_rate, -lane_rate, zero),
  )
  k = obstacles.boxes.shape[0]
  static = lambda fill: jnp.full((k, 3), fill, obstacles.boxes.dtype)
  script = traffic.Script(
    boxes=jnp.concatenate([obstacles.boxes, jnp.stack([x, y, yaw, length, width], -1)]),
    valid=jnp.concatenate([obstacles.valid, valid]),
    speed=jnp.concatenate([jnp.zeros((k,)), jnp.where(is_("starting"), 0.0, speed)]),
    phase_time=jnp.concatenate([static(traffic.NEVER), phase_time]),
    phase_speed=jnp.concatenate([static(0.0), phase_speed]),
    phase_accel=jnp.concatenate([static(1.0), phase_accel]),
    phase_yaw_rate=jnp.concatenate([static(0.0), phase_yaw_rate]),
  )
  world = traffic.render(script, family.duration)
  # The prediction error: how far the prediction made one control period before a user
  # changes its motion is from where it is one horizon later (centres, largest over users).
  changes = (is_("braking") | is_("starting") | is_("cutting_in")) & valid
  changes = changes & (t_c < family.duration)
  before = jnp.maximum(t_c - 0.05, 0.0)
  rows = jnp.arange(kt)
  now = world.at(before)  # (kt, K, ...): each user's own row at its own time
  own = lambda x: x[rows, k + rows]
  motion = traffic.ctrv_motion(own(now.boxes), own(now.speed), own(now.yaw_rate))
  horizon = family.acc.horizon
  predicted = prediction.predict_boxes(own(now.boxes), motion, jnp.asarray(horizon + 0.05))
  truth = own(world.at(before + horizon + 0.05).boxes)
  error = jnp.hypot(predicted[:, 0] - truth[:, 0], predicted[:, 1] - truth[:, 1])
  return world, m, jnp.max(jnp.where(changes, error, 0.0), initial=0.0)
