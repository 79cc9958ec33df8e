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
  with a level range and a start time uniform over ``[1 s, duration / 2]``;
* perception (a ``[perception]`` section; none by default: the filter is told the true boxes):
  the filter is fed only through the lidar pipeline (``jax_acc.sim.pipeline``): each vehicle's
  preset (``Pipeline.preset``) with ``memory`` (true: the obstacle memory; false: each frame's
  detections, the paper's), ``hold_time`` [s] (the memory's, default the preset's) and
  ``n_beams`` (every vehicle's beam count over its own field of view, 0: the preset's; needed
  where the family's vehicles' presets differ, one compiled program holding one count). The
  scans draw from the scenario's own key; the perception misses of ``[faults]`` apply to the
  detections. Static boxes only (no ``[traffic]``, no ``[recorded]``).

A range is ``[low, high]`` (uniform; ``low == high`` fixes the value); ``count`` draws integers
``low..high`` inclusive.

Recorded traffic (a ``[recorded]`` section; it replaces ``[obstacles]`` and ``[traffic]``, and
``[operator]`` keeps only ``v_des``, ``rate_scale`` and ``swerve_time``):

* recordings: ``scenarios``, CommonRoad files (paths relative to the repository; default every
  ``data/commonroad/*.xml``, in name order), read with ``jax_acc.sim.recorded.read_scenario`` at
  the family's ``capacity`` and stacked (``recorded.stack_recordings``: padded to one length,
  each read exactly as unpadded up to its end). Scenario ``i`` is on recording
  ``i % n_recordings`` (label ``recording``; the names in ``Family.recording_names`` and a
  sweep's ``meta.json``), so every recording gets equal runs. The road users follow their
  recording (the truth); the filter is told each one's box, speed and yaw rate at every
  controller step (``[sim] prediction``, default the constant speed and yaw rate prediction
  from them: the real prediction error, label ``prediction_error``: its largest miss over the
  run's instants, one horizon ahead);
* start: the planning problem's state moved ``start_offset`` [m] along the ego lane's centre
  line (``recorded.lane_start``: it keeps its lateral offset and heading error to the lane)
  and ``start_time`` [s] into the recording (the world is the recording shifted by it), at the
  speed ``min(recorded speed, v_des)`` (``recorded.start_speeds``); ``v_des`` at most
  ``ACCParams.v_max`` (checked at load time: the ZAM tutorial's 22 m/s start, above it, was
  rear-ended while braking). A start must be clear: of ``start_tries`` candidates
  (``start_tries - 1`` drawn, then the planning problem's own start) the first from which the
  ACC's first command is not the fail-safe stop (no road user within the tree's reach or
  predicted through the ego's place within the horizon) and its plan brakes at most as hard as
  the plant can (``-SimParams.plant_a_min``) is taken: the filter's guarantee is inductive,
  and holds from a state where a stop within ``s_safe`` can be driven; where none is, the
  planning problem's start is run and labelled ``start_clear = False``, and the summary leaves
  the run out of every table (a contact from such a start is not the filter's failure);
* operator (kind ``LANE`` always, pure pursuit of a path): ``behaviours`` from
  ``RECORDED_BEHAVIOURS``: ``lane`` (the ego lane's centre line through its successors),
  ``weave`` (the centre line shifted sideways by ``A sin(2 pi s / wavelength + phase)``, ``A``
  from ``weave``, the wavelength from ``weave_length`` [m]), ``lane_swerve`` (the centre line,
  then, from about ``swerve_time`` after the start at ``v_des``, a shift of ``swerve_shift`` [m]
  to the left or right over 1 s of driving, a smooth step); label ``lane_shift`` (``A`` or the
  shift); steering-rate limit ``rate_scale * ACCParams.ddelta_max``;
* length: the loop runs the family's ``duration`` (static, one compiled program for every
  recording); the run ends with its recording: ``run_duration`` = the recording's end less
  ``start_time``, down to whole 50 ms periods, at most ``duration``, and every metric covers
  only ``t <= run_duration`` (``metrics.closed_loop_metrics(until=...)``). After it the
  recording holds no truth: the filter is told no road users there, and nothing of it is
  counted; the tuning objective (defined over the whole run) is NaN;
* link and faults as above.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core import collision, prediction
from jax_acc.core import filter as filter_
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, VehicleParams, reject_unknown_keys
from jax_acc.sim import operator, recorded, traffic
from jax_acc.sim.controllers import NAMES as CONTROLLER_NAMES
from jax_acc.sim.faults import Faults
from jax_acc.sim.params import LidarParams, MPCParams, SimParams
from jax_acc.sim.pipeline import Pipeline

__all__ = [
  "Family",
  "load_family",
  "parse_family",
  "scenario",
  "recordings",
  "LABELS",
  "VEHICLES",
  "BEHAVIOURS",
  "RECORDED_BEHAVIOURS",
]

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
#: The ``[recorded]`` section (module docstring): it replaces ``[obstacles]`` and ``[traffic]``.
_RECORDED = dict(
  scenarios=None,  # paths relative to the repository; None: every data/commonroad/*.xml
  behaviours=["lane"],
  start_offset=[0.0, 0.0],
  start_time=[0.0, 0.0],
  weave=[0.5, 1.5],
  weave_length=[20.0, 60.0],
  swerve_shift=[2.5, 4.0],
  start_tries=4,
)
#: What the operator of a run on a recording does (every one steers by ``operator.LANE``).
RECORDED_BEHAVIOURS = ("lane", "weave", "lane_swerve")
#: The ``behaviour`` label's values: the operator kinds, then the recorded families' own.
BEHAVIOURS = {
  **operator.KINDS,
  "weave": len(operator.KINDS),
  "lane_swerve": len(operator.KINDS) + 1,
}
#: [operator] keys a recorded family does not use (its start, path and steering are the lane's).
_NOT_RECORDED = ("behaviours", "path_curvature", "random_amplitude", "start_speed")
#: Arc length of the ego lane kept beyond the farthest start, on top of ``v_max * duration`` [m].
_LANE_MARGIN = 100.0

#: Road users a family's ``[traffic]`` section can draw (module docstring); the first four
#: move as the filter's constant speed and yaw rate prediction says, the last three change
#: their motion at ``change_time`` (a prediction error).
ROAD_USERS = ("lead", "oncoming", "crossing", "turning", "braking", "starting", "cutting_in")
_CAR = (4.5, 1.8)  # length, width of a road user's car [m] (passenger scale)
_PEDESTRIAN = (0.6, 0.6)
_ACC_SECTION = "acc"  # overrides of ACCParams fields
_SIM_SECTION = "sim"  # overrides of SimParams fields
#: The ``[perception]`` section (module docstring), with its defaults.
_PERCEPTION = dict(memory=True, hold_time=None, n_beams=0)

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
  "recording",
  "run_duration",
  "start_offset",
  "start_time",
  "lane_shift",
  "start_clear",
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
    identity = [self.text, _describe(self.acc), self.chunk_size, self.microbatch]
    if "recorded" in self.ranges:  # the recordings' contents too (a family without keeps its)
      identity.append(self.ranges["recorded"]["digests"])
    blob = json.dumps(identity, sort_keys=True, default=repr)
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
    if "recorded" in self.ranges:
      return tuple(self.ranges["recorded"]["behaviours"])
    return tuple(self.ranges["operator"]["behaviours"])

  @property
  def recording_names(self) -> tuple[str, ...]:
    """The recordings of a ``[recorded]`` family (file stems), in ``recording`` label order;
    () for other families."""
    if "recorded" not in self.ranges:
      return ()
    return tuple(Path(p).stem for p in self.ranges["recorded"]["scenarios"])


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
  known = set(_TOP) | set(_SECTIONS) | {_ACC_SECTION, _SIM_SECTION, "recorded", "perception"}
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
  if "recorded" in raw:
    ranges["recorded"] = _parse_recorded(raw, ranges, acc, top)
  if "perception" in raw:
    ranges["perception"] = _parse_perception(raw, ranges, top)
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


def _parse_perception(raw: dict, ranges: dict, top: dict) -> dict:
  """The ``[perception]`` section, checked: memory (bool), hold_time (None or >= 0 s), n_beams
  (0 or >= 2, one count for every vehicle)."""
  given = raw["perception"]
  if not isinstance(given, dict):
    raise ValueError("[perception] must be a table")
  reject_unknown_keys(given, sorted(_PERCEPTION), "unknown {keys} in [perception]; {hint}")
  out = {**_PERCEPTION, **given}
  if not isinstance(out["memory"], bool):
    raise ValueError(f"[perception] memory must be true or false, got {out['memory']!r}")
  hold = out["hold_time"]
  if hold is not None and (
    isinstance(hold, bool) or not isinstance(hold, (int, float)) or not 0 <= hold < math.inf
  ):
    raise ValueError(f"[perception] hold_time must be a number of seconds >= 0, got {hold!r}")
  beams = out["n_beams"]
  if isinstance(beams, bool) or not isinstance(beams, int) or beams == 1 or beams < 0:
    raise ValueError(f"[perception] n_beams must be 0 (the presets') or an int >= 2, got {beams!r}")
  counts = {name: LidarParams.preset(name).n_beams for name in top["vehicles"]}
  if beams == 0 and len(set(counts.values())) > 1:
    raise ValueError(
      f"[perception] the vehicles' lidars have {counts} beams; one program holds one count: "
      "set [perception] n_beams"
    )
  if "recorded" in raw or ranges["traffic"]["count"][1] > 0:
    raise ValueError("[perception] scans static boxes only: no [traffic] road users, no [recorded]")
  return dict(memory=out["memory"], hold_time=None if hold is None else float(hold), n_beams=beams)


def _pipeline(family: Family, vehicle_id, key):
  """The scenario's ``Pipeline`` (``[perception]``), its vehicle's preset picked by
  ``vehicle_id`` (the ``vehicle`` label), its scans drawing from ``key``; None without the
  section."""
  rp = family.ranges.get("perception")
  if rp is None:
    return None

  def preset(name):
    pipe = Pipeline.preset(name, memory=rp["memory"])
    if rp["n_beams"]:
      pipe = pipe.replace(lidar=pipe.lidar.replace(n_beams=rp["n_beams"]))
    if rp["memory"] and rp["hold_time"] is not None:
      pipe = pipe.replace(memory=pipe.memory.replace(hold_time=rp["hold_time"]))
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), pipe)

  pipe = preset(family.vehicles[0])
  for name in family.vehicles[1:]:
    pipe = _pick(vehicle_id == VEHICLES.index(name), pipe, preset(name))
  return pipe.replace(key=key)


def _parse_recorded(raw: dict, ranges: dict, acc: ACCParams, top: dict) -> dict:
  """The ``[recorded]`` section, validated, with each file's sha256 (the recordings read once
  here, so that a bad file or too small a ``capacity`` is a one-line error at load time)."""
  given = raw["recorded"]
  if not isinstance(given, dict):
    raise ValueError("[recorded] must be a table")
  reject_unknown_keys(given, sorted(_RECORDED), "unknown {keys} in [recorded]; {hint}")
  for section in ("obstacles", "traffic"):
    if section in raw:
      raise ValueError(
        f"a [recorded] family takes its road users from the recordings: remove [{section}]"
      )
  unused = [k for k in _NOT_RECORDED if k in raw.get("operator", {})]
  if unused:
    raise ValueError(
      f"[operator] {unused[0]} does not apply to a [recorded] family (its operator follows "
      "the ego lane: [recorded] behaviours)"
    )
  out = {}
  files = given.get("scenarios")
  if files is None:
    files = sorted(
      str(p.relative_to(recorded.DATA.parents[1])) for p in recorded.DATA.glob("*.xml")
    )
  if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
    raise ValueError(f"[recorded] scenarios must be a non-empty list of file names, got {files!r}")
  paths = [_recording_path(f) for f in files]
  stems = [p.stem for p in paths]
  if len(set(stems)) != len(stems):
    raise ValueError(f"[recorded] scenarios names a recording twice: {files}")
  out["scenarios"] = tuple(files)
  out["digests"] = tuple(hashlib.sha256(p.read_bytes()).hexdigest()[:16] for p in paths)
  out["behaviours"] = _choices(
    "[recorded] behaviours", given.get("behaviours", _RECORDED["behaviours"]), RECORDED_BEHAVIOURS
  )
  for key in ("start_offset", "start_time", "weave", "weave_length", "swerve_shift"):
    out[key] = _range("recorded", key, given.get(key, _RECORDED[key]))
  for key, low in (
    ("start_time", 0.0),
    ("weave", 0.0),
    ("weave_length", 1.0),
    ("swerve_shift", 0.0),
  ):
    if out[key][0] < low:
      raise ValueError(f"[recorded] {key} must be >= {low:g}, got {list(out[key])}")
  tries = given.get("start_tries", _RECORDED["start_tries"])
  if not isinstance(tries, int) or isinstance(tries, bool) or not 1 <= tries <= 16:
    raise ValueError(f"[recorded] start_tries must be an integer in 1..16, got {tries!r}")
  out["start_tries"] = tries
  v_high = ranges["operator"]["v_des"][1]
  if v_high > acc.v_max:
    raise ValueError(
      f"[operator] v_des up to {v_high:g} m/s exceeds ACCParams.v_max = {acc.v_max:g} m/s: a run "
      "on a recording asks for at most the filter's speed limit"
    )
  names, stack = _stack(out["scenarios"], top["capacity"], _lane_ahead(out, acc, top))
  shortest = float(np.min(np.asarray(stack.end_time)))
  if out["start_time"][1] > shortest - 1.0 + 1e-9:
    raise ValueError(
      f"[recorded] start_time up to {out['start_time'][1]:g} s leaves less than 1 s of the "
      f"shortest recording ({shortest:.2f} s)"
    )
  return out


def _lane_ahead(rec: dict, acc, top) -> float:
  return rec["start_offset"][1] + float(acc.v_max) * float(top["duration"]) + _LANE_MARGIN


def _recording_path(name: str) -> Path:
  path = Path(name)
  if not path.is_absolute():
    path = recorded.DATA.parents[1] / path
  if not path.is_file():
    raise FileNotFoundError(
      f"[recorded] scenarios: {name!r} does not exist (paths are relative to the repository, "
      f"{recorded.DATA.parents[1]})"
    )
  return path


@functools.lru_cache(maxsize=8)
def _stack(files: tuple, capacity: int, ahead: float):
  """(names, ``recorded.RecordingStack``) of the recordings ``files``; read once per process."""
  quiet = logging.getLogger("commonroad")  # its reader warns about every old-format lanelet
  level = quiet.level
  quiet.setLevel(logging.ERROR)
  try:
    scenes = []
    for f in files:
      try:
        scenes.append(recorded.read_scenario(_recording_path(f), capacity=capacity))
      except ValueError as err:
        raise ValueError(
          f"[recorded] {err} (raise capacity)" if "capacity" in str(err) else f"[recorded] {err}"
        ) from None
  finally:
    quiet.setLevel(level)
  names = tuple(Path(f).stem for f in files)
  return names, recorded.stack_recordings(scenes, ahead=ahead)


def recordings(family: Family) -> tuple[tuple[str, ...], recorded.RecordingStack]:
  """(names, stacked recordings) of a ``[recorded]`` family, in ``recording`` label order."""
  rec = family.ranges["recorded"]
  return _stack(rec["scenarios"], family.capacity, _lane_ahead(rec, family.acc, _top_of(family)))


def _top_of(family: Family) -> dict:
  return dict(duration=family.duration, capacity=family.capacity)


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
    ``operator`` (Operator), ``faults`` (Faults), ``perception`` (the ``Pipeline`` of a
    ``[perception]`` family, else None), ``labels`` (dict of () arrays, ``LABELS``).
  """
  if "recorded" in family.ranges:
    return _recorded_scenario(family, index)
  r = family.ranges
  base_key = jax.random.fold_in(jax.random.PRNGKey(family.seed), index)
  keys = iter(jax.random.split(base_key, 32))
  veh, mpc_params, vehicle_id, scale = _vehicle(family, next(keys))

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

  latency, fl, sim = _link_and_faults(family, keys, scale)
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
    **_no_recording_labels(family),
  )
  return dict(
    initial=State(v=v0),
    obstacles=world,
    vehicle=veh,
    mpc=mpc_params,
    sim=sim,
    operator=op,
    faults=fl,
    # The scans draw from their own key, so that a family without them keeps its scenarios.
    perception=_pipeline(family, vehicle_id, jax.random.fold_in(base_key, 2)),
    labels=labels,
  )


def _no_recording_labels(family):
  """The recorded-traffic labels of a scenario that is not on a recording."""
  return dict(
    recording=jnp.int32(-1),
    run_duration=jnp.float32(family.duration),
    start_offset=jnp.float32(0.0),
    start_time=jnp.float32(0.0),
    lane_shift=jnp.float32(0.0),
    start_clear=jnp.bool_(True),
  )


def _vehicle(family: Family, key):
  """(VehicleParams, MPCParams, vehicle label, length scale to the passenger car) drawn
  uniformly from the family's ``vehicles``."""
  passenger = VehicleParams.passenger()
  presets = [VehicleParams.preset(name) for name in family.vehicles]
  vehicle_choice = jax.random.randint(key, (), 0, len(presets))
  veh, mpc_params = presets[0], MPCParams.preset(family.vehicles[0])
  vehicle_id = jnp.int32(VEHICLES.index(family.vehicles[0]))
  for i, name in enumerate(family.vehicles[1:], start=1):
    veh = _pick(vehicle_choice == i, veh, presets[i])
    mpc_params = _pick(vehicle_choice == i, mpc_params, MPCParams.preset(name))
    vehicle_id = jnp.where(vehicle_choice == i, VEHICLES.index(name), vehicle_id)
  return veh, mpc_params, vehicle_id, veh.length / passenger.length


def _link_and_faults(family: Family, keys, scale):
  """(latency [s], Faults, SimParams) drawn from ``[link]`` and ``[faults]`` with the next
  keys of the iterator ``keys``: the family's SimParams with that latency and the operator's
  lookahead scaled by the vehicle's ``scale``."""
  rl, rf = family.ranges["link"], family.ranges["faults"]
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
  return latency, fl, sim


def _recorded_scenario(family: Family, index) -> dict:
  """Scenario ``index`` of a ``[recorded]`` family (module docstring, "Recorded traffic")."""
  r, rr = family.ranges, family.ranges["recorded"]
  names, stack = recordings(family)
  base_key = jax.random.fold_in(jax.random.PRNGKey(family.seed), index)
  keys = iter(jax.random.split(base_key, 32))
  veh, mpc_params, vehicle_id, scale = _vehicle(family, next(keys))
  rec = jnp.asarray(index, jnp.int32) % len(names)
  take = lambda tree: jax.tree_util.tree_map(lambda x: x[rec], tree)
  truth, initial = take(stack.traffic), take(stack.initial)
  lane, arc, normal = stack.lane[rec], stack.lane_arc[rec], stack.lane_normal[rec]
  start_arc, end_time = stack.start_arc[rec], stack.end_time[rec]

  ro = r["operator"]
  v_des, v0 = recorded.start_speeds(initial.v, _uniform(next(keys), ro["v_des"]), family.acc.v_max)
  ids = jnp.array([BEHAVIOURS[b] for b in rr["behaviours"]])
  behaviour = ids[jax.random.randint(next(keys), (), 0, len(ids))]
  rate_scale = _uniform(next(keys), ro["rate_scale"])

  # Start candidates (offset along the lane, time into the recording): start_tries - 1 drawn,
  # then the planning problem's own start (0, 0). The first whose start the ACC can leave
  # without a fail-safe stop (no road user within the tree's reach, none predicted to come
  # through the ego's place within the horizon) with a plan the plant can follow (braking at
  # most -plant_a_min) is taken; none clear: the planning problem's, labelled
  # start_clear = False.
  tries = rr["start_tries"]
  drawn = jnp.arange(tries) < tries - 1
  wanted = jnp.where(drawn, _uniform(next(keys), rr["start_offset"], (tries,)), 0.0)
  times = jnp.where(drawn, _uniform(next(keys), rr["start_time"], (tries,)), 0.0)
  offsets = jnp.clip(start_arc + wanted, arc[0], arc[-1]) - start_arc
  shifted = lambda t_s: dataclasses.replace(truth, t0=truth.t0 - t_s)
  starts = jax.vmap(
    lambda off: recorded.lane_start(initial, lane, arc, start_arc, off).replace(v=v0)
  )(offsets)

  def clear(start, t_s):
    seen = traffic.told(shifted(t_s), 0.0, family.sim.prediction)
    out = filter_.compute_command(start, v_des, seen, veh, family.acc)
    return ~out.fail_safe & (jnp.max(-out.acceleration[1:]) <= -family.sim.plant_a_min)

  ok = jax.vmap(clear)(starts, times)
  j = jnp.where(ok.any(), jnp.argmax(ok), tries - 1)
  offset, t_s = offsets[j], times[j]
  start = jax.tree_util.tree_map(lambda x: x[j], starts)
  world = shifted(t_s)
  run = jnp.minimum(recorded.run_length(end_time, t_s), family.duration)

  # The operator's path: the lane's centre line, weaving about it, or leaving it sideways.
  amplitude = _uniform(next(keys), rr["weave"])
  wavelength = _uniform(next(keys), rr["weave_length"])
  phase = jax.random.uniform(next(keys), (), maxval=2.0 * jnp.pi)
  side = jnp.where(jax.random.bernoulli(next(keys)), 1.0, -1.0)
  shift = side * _uniform(next(keys), rr["swerve_shift"])
  swerve_time = _uniform(next(keys), ro["swerve_time"])
  s0 = start_arc + offset
  ramp = jnp.maximum(v_des * _SWERVE_SECONDS, _SWERVE_MIN)
  u = jnp.clip((arc - s0 - v_des * swerve_time) / ramp, 0.0, 1.0)
  weaving, swerving = behaviour == BEHAVIOURS["weave"], behaviour == BEHAVIOURS["lane_swerve"]
  aside = jnp.where(
    weaving,
    amplitude * jnp.sin(2.0 * jnp.pi * (arc - s0) / wavelength + phase),
    jnp.where(swerving, shift * u * u * (3.0 - 2.0 * u), 0.0),
  )
  zero = jnp.zeros((), lane.dtype)
  op = operator.Operator(
    kind=jnp.int32(operator.LANE),
    v_des=v_des,
    rate_limit=rate_scale * family.acc.ddelta_max,
    path_curvature=zero,
    random_amplitude=zero,
    random_weights=jnp.array([1.0, 0.0, 0.0]),
    random_freqs=jnp.ones(3),
    random_phases=jnp.zeros(3),
    swerve_time=jnp.full((), 1e9, lane.dtype),  # the swerve is in the path
    swerve_target=jnp.zeros(2),
    lane=lane + aside[:, None] * normal,
  )
  latency, fl, sim = _link_and_faults(family, keys, scale)
  labels = dict(
    vehicle=vehicle_id,
    behaviour=behaviour,
    v_des=v_des,
    rate_scale=rate_scale,
    path_curvature=zero,
    latency=latency,
    n_obstacles=stack.n_static[rec],
    density=zero,
    n_road_users=stack.n_dynamic[rec],
    prediction_error=_recorded_prediction_error(world, run, family.acc.horizon, family.duration),
    spike_latency=fl.spike_latency,
    drop_duration=fl.drop_duration,
    speed_noise=fl.speed_noise,
    accel_noise=fl.accel_noise,
    miss_prob=fl.miss_prob,
    miss_duration=fl.miss_duration,
    recording=rec,
    run_duration=run,
    start_offset=offset,
    start_time=t_s,
    lane_shift=jnp.where(weaving, amplitude, jnp.where(swerving, jnp.abs(shift), 0.0)),
    start_clear=ok.any(),
  )
  return dict(
    initial=start,
    obstacles=world,
    vehicle=veh,
    mpc=mpc_params,
    sim=sim,
    operator=op,
    faults=fl,
    labels=labels,
  )


#: A swerve off the lane takes this long at the desired speed [s], and at least this far [m].
_SWERVE_SECONDS, _SWERVE_MIN = 1.0, 3.0


def _recorded_prediction_error(world, run, horizon, duration):
  """[m] The recording's real prediction error over a run: the largest distance, over the
  controller instants ``t`` with ``t + horizon`` within the run and the road users recorded at
  both, between where the constant speed and yaw rate prediction made at ``t`` puts a road
  user's centre at ``t + horizon`` and where the recording has it."""
  t = jnp.arange(int(round(duration / 0.05))) * 0.05
  now, later = world.at(t), world.at(t + horizon)
  motion = traffic.ctrv_motion(now.boxes, now.speed, now.yaw_rate)
  ahead = prediction.predict_boxes(now.boxes, motion, jnp.full(t.shape, horizon, t.dtype))
  error = jnp.hypot(ahead[..., 0] - later.boxes[..., 0], ahead[..., 1] - later.boxes[..., 1])
  counted = now.valid & later.valid & (t + horizon <= run + 1e-6)[:, None]
  return jnp.max(jnp.where(counted, error, 0.0), initial=0.0)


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
