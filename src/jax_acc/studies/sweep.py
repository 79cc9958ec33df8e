"""Monte-Carlo sweeps: every scenario of a family, closed loop, per controller, in chunks.

``run_sweep(family, out_dir, ...)`` evaluates scenarios ``0 .. family.scenarios - 1`` for each
of the family's controllers in chunks of ``family.chunk_size``. One chunk is one call of a
jitted, ``vmap``-ped function of the scenario indices: it generates the scenarios
(``jax_acc.studies.families.scenario``), runs the closed loops (``jax_acc.sim.loop.simulate``) and
reduces each run to its metrics (``jax_acc.sim.metrics.closed_loop_metrics``) on the devices, so
memory stays bounded by the chunk, however many scenarios are asked for. The chunk's index
array is sharded over all local devices (``jax.sharding``, one mesh axis ``"scenario"``): on a
CPU, ask for several devices with ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (or
``jax-acc sweep --cpu-devices N``); on a GPU nothing changes. Chunk ``c`` always holds scenarios
``c * chunk_size ..``; on each device it is computed as a ``lax.map`` over microbatches of
``family.microbatch`` scenarios (padded, padding dropped), so results are bit-identical across
chunk sizes and device counts.

Several processes (docs/sweeps.md, Several machines): call ``jax.distributed.initialize()`` in
every process before ``run_sweep``, writing to a shared folder; each process then runs its
share of the chunks (chunk ``c`` belongs to process ``c % process_count``; ``hosts`` overrides
it). Process 0 prepares the folder before the others start and writes the results and the
summary once every process has written its share (barriers of ``jax.experimental.multihost_utils``).
Chunks are independent and their files are named by chunk, so processes never write the same
file; a rerun redoes only the chunks a killed process left. ``jax-acc sweep --distributed``
does this (tested with two processes against one, byte for byte). The sharded path within a
process is tested on 4 CPU devices.

Files in ``out_dir`` (a sweep writes nothing else, and nothing outside it):

* ``family.toml``: the family file as given; ``meta.json``: its digest, the ACCParams used
  (the family's, or ``jax-acc sweep --params``), the package versions and the devices used.
* ``chunks/<controller>-<chunk>.parquet``: one row per scenario (``scenario_id``,
  ``controller``, the drawn labels of ``families.LABELS``, the metrics of
  ``metrics.closed_loop_metrics``, ``start_v_cmd``, ``start_plan_decel`` (how hard the ACC's plan
  brakes from the start) and ``objective``, the tuning objective of
  ``jax_acc.studies.tuning``), written to a temporary name and renamed when complete, so a file
  under its final name is always whole.
* ``results.parquet``: all rows, scenario order within each controller: typed columns
  (``schema``; each field's unit and meaning in its metadata, ``COLUMN_INFO``), the family's
  text and ``meta.json`` in the file's metadata (docs/sweep-data.md); ``results.csv``: the
  same rows as CSV, only on request (``write_csv``, ``jax-acc sweep --csv``).
* ``summary.md``, ``summary.json``, ``rates.png``, ``clearance.png``: rates with Wilson 95 %
  intervals per controller and per parameter bin (``jax_acc.studies.report``).

Resume: rerunning with the same ``out_dir`` skips every chunk whose file is complete and
removes temporary files left by a killed run. A folder made with another family (its digest
in ``meta.json`` differs) is refused with a message naming both; results of two families are
never mixed.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core import filter as filter_
from jax_acc.core.params import ACCParams
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics, traffic
from jax_acc.studies import families, tuning
from jax_acc.studies.families import Family
from jax_acc.studies.params import TuneObjective

if TYPE_CHECKING:
  import pyarrow as pa

__all__ = [
  "run_sweep",
  "chunk_function",
  "evaluate",
  "load_results",
  "results_file",
  "replay",
  "closed_loop",
  "start_plan_decel",
  "COLUMNS",
  "COLUMN_INFO",
  "schema",
  "FamilyMismatch",
]

METRICS = (
  "collision",
  "collision_time",
  "collision_moving",
  "collision_front",
  "collision_standing",
  "min_clearance",
  "stopped",
  "stop_time",
  "stop_distance",
  "distance",
  "mean_speed_ratio",
  "override_share",
  "peak_decel",
  "peak_jerk",
  "fail_safe_count",
  "fail_safe_no_room",
  "fail_safe_qp",
  "fail_safe_non_finite",
  "fail_safe_reversing",
  "plan_peak_decel",
  "plan_peak_jerk",
  "fail_safe_peak_decel",
  "fail_safe_peak_jerk",
  "start_v_cmd",
  "start_plan_decel",
  "objective",
)
COLUMNS = ("scenario_id", "controller") + families.LABELS + METRICS
_CATEGORIES = dict(
  vehicle=families.VEHICLES, behaviour={v: k for k, v in families.BEHAVIOURS.items()}
)

#: The data dictionary of a sweep's rows: column -> (type, unit, meaning). The type is the
#: Parquet/Arrow column's (``bool``, ``int32``, ``float64`` or ``string``); floats hold the
#: float32 values the devices computed, exactly; ``NaN`` marks a value that is undefined for
#: the run (no collision, no standstill, no obstacle). docs/sweep-data.md is this table.
COLUMN_INFO = {
  "scenario_id": (
    "int32",
    "",
    "index of the scenario in its family (a pure function of the family's seed and this index)",
  ),
  "controller": (
    "string",
    "",
    "acc (the safety filter), mpc (the MPC baseline) or none (the operator's commands passed through)",
  ),
  "vehicle": ("string", "", "vehicle preset: passenger or rc_car"),
  "behaviour": (
    "string",
    "",
    "operator: track (follows the reference path), random (random steering), swerve (steers toward an obstacle), lane (follows a lane's centre line), weave (follows it shifted sideways by a sinusoid) or lane_swerve (follows it, then leaves it sideways)",
  ),
  "v_des": ("float64", "m/s", "the operator's desired speed"),
  "rate_scale": (
    "float64",
    "1",
    "the operator's steering-rate limit as a multiple of ACCParams.ddelta_max (above 1: faster than the tree's steering envelope)",
  ),
  "path_curvature": ("float64", "1/m", "curvature of the reference path (positive: to the left)"),
  "latency": ("float64", "s", "delay of the link from the operator to the vehicle"),
  "n_obstacles": ("int32", "", "number of obstacles"),
  "density": ("float64", "1/m", "obstacles per metre of the path stretch that holds them"),
  "n_road_users": ("int32", "", "number of moving road users ([traffic] section; 0 without)"),
  "prediction_error": (
    "float64",
    "m",
    "largest distance, over the road users that change their motion, between where the filter's prediction one control period before the change puts them one horizon later and where they are (0: every prediction is exact)",
  ),
  "spike_latency": ("float64", "s", "extra link delay during the latency spike"),
  "drop_duration": ("float64", "s", "length of the command dropout (commands sent then are lost)"),
  "speed_noise": ("float64", "m/s", "standard deviation of the noise on the measured speed"),
  "accel_noise": (
    "float64",
    "m/s^2",
    "standard deviation of the noise on the measured acceleration",
  ),
  "miss_prob": (
    "float64",
    "1",
    "probability that perception misses an obstacle at a controller step",
  ),
  "miss_duration": ("float64", "s", "length of the perception blackout (every obstacle missed)"),
  "recording": (
    "int32",
    "",
    "index of the recording the run is on, in the order of the family's [recorded] scenarios (their names in meta.json's recordings); -1: not on a recording",
  ),
  "run_duration": (
    "float64",
    "s",
    "how long the run is measured: the family's duration, or for a run on a recording the recording's end less start_time (in whole 50 ms periods) where that is shorter; every metric covers only t <= run_duration",
  ),
  "start_offset": (
    "float64",
    "m",
    "how far along the ego lane's centre line the start was moved from the planning problem's (0: not on a recording)",
  ),
  "start_time": (
    "float64",
    "s",
    "how far into the recording the run starts (0: not on a recording)",
  ),
  "lane_shift": (
    "float64",
    "m",
    "how far the operator's path leaves the lane's centre line: the weave's amplitude or the lane_swerve's sideways shift (0: on the centre line, or not on a recording)",
  ),
  "start_clear": (
    "bool",
    "",
    "the ACC's first command from the start is not the fail-safe stop and its plan brakes at most as hard as the plant can (-SimParams.plant_a_min; always true off recordings, whose starts are placed beyond the tree's reach); runs on a recording where none of [recorded] start_tries starts was clear are false, and the summary leaves them out",
  ),
  "collision": (
    "bool",
    "",
    "the body rectangle overlapped a true obstacle rectangle at some 10 ms plant step",
  ),
  "collision_time": ("float64", "s", "time of the first collision (NaN: none)"),
  "collision_moving": (
    "bool",
    "",
    f"a collision at a plant step where the ego moved (speed >= {metrics.STOP_SPEED:g} m/s): what the filter must prevent",
  ),
  "collision_front": (
    "bool",
    "",
    "a contact with an obstacle that began while the ego moved, the obstacle's centre ahead of the body's centre along its heading: the ego drove into it (a road user that ran into its back or side from behind, and on through it, is not counted)",
  ),
  "collision_standing": (
    "bool",
    "",
    f"a collision that began at a plant step where the ego stood (speed < {metrics.STOP_SPEED:g} m/s): hit while standing by a road user",
  ),
  "min_clearance": (
    "float64",
    "m",
    "smallest distance between the body and an obstacle over the run (0: contact; NaN: no obstacles)",
  ),
  "stopped": ("bool", "", f"the speed fell below {metrics.STOP_SPEED:g} m/s at some plant step"),
  "stop_time": ("float64", "s", "time of the first standstill (NaN: none)"),
  "stop_distance": ("float64", "m", "path length driven until the first standstill (NaN: none)"),
  "distance": ("float64", "m", "path length driven over the run"),
  "mean_speed_ratio": ("float64", "1", "mean speed over the run divided by v_des"),
  "override_share": (
    "float64",
    "1",
    f"share of plant steps whose speed command was more than {metrics.OVERRIDE_TOL:g} m/s below the desired speed the vehicle received",
  ),
  "peak_decel": (
    "float64",
    "m/s^2",
    "largest deceleration of the 50 ms mean accelerations (negative: the run never braked)",
  ),
  "peak_jerk": ("float64", "m/s^3", "largest change of the 50 ms mean acceleration per 50 ms"),
  "fail_safe_count": (
    "int32",
    "",
    "controller steps (50 ms each) that commanded the fail-safe stop",
  ),
  "fail_safe_no_room": (
    "int32",
    "",
    "fail-safe steps because the safe progress was below ACCParams.s_safe_min",
  ),
  "fail_safe_qp": (
    "int32",
    "",
    "fail-safe steps because the velocity QP ran and did not converge within its budget",
  ),
  "fail_safe_non_finite": (
    "int32",
    "",
    "fail-safe steps because an input, a parameter or the envelope was not finite",
  ),
  "fail_safe_reversing": (
    "int32",
    "",
    "fail-safe steps because the car reversed faster than ACCParams.v_min",
  ),
  "plan_peak_decel": (
    "float64",
    "m/s^2",
    "peak_decel over the controller periods that followed the plan (no fail-safe); 0 if none",
  ),
  "plan_peak_jerk": (
    "float64",
    "m/s^3",
    "peak_jerk over pairs of periods that both followed the plan; 0 if none",
  ),
  "fail_safe_peak_decel": (
    "float64",
    "m/s^2",
    "peak_decel over the fail-safe periods; 0 if none",
  ),
  "fail_safe_peak_jerk": (
    "float64",
    "m/s^3",
    "peak_jerk over pairs of periods of which one was a fail-safe period; 0 if none",
  ),
  "start_v_cmd": ("float64", "m/s", "speed command of the controller's first step"),
  "start_plan_decel": (
    "float64",
    "m/s^2",
    "hardest braking of the ACC's plan from the start state (the family's ACCParams, the "
    "operator's desired speed): max over stages 1..N of -a_n; above -a_min the scene starts "
    "outside the filter's comfort limits; NaN where that step is a fail-safe stop",
  ),
  "objective": (
    "float64",
    "1",
    "closed-loop cost that jax-acc tune minimises (default weights; lower is better); NaN for runs on a recording",
  ),
}
#: Parquet ``format`` tag of the files' metadata (``jax_acc.format``), and its version.
ROWS_FORMAT = "jax-acc/sweep-rows"
ROWS_VERSION = 5


def schema(metadata: dict[str, str] | None = None) -> pa.Schema:
  """The rows' ``pyarrow.Schema``: each field's ``unit`` and ``description`` in its metadata,
  ``metadata`` (str -> str) as the schema's (the file's) metadata."""
  import pyarrow as pa

  types = dict(bool=pa.bool_(), int32=pa.int32(), float64=pa.float64(), string=pa.string())
  fields = [
    pa.field(name, types[t], nullable=False, metadata={"unit": unit, "description": meaning})
    for name, (t, unit, meaning) in ((c, COLUMN_INFO[c]) for c in COLUMNS)
  ]
  return pa.schema(fields, metadata=metadata)


class FamilyMismatch(RuntimeError):
  """The output folder holds results of another family."""


def _scenario_run(family: Family, controller: str, index):
  """(scenario ``index`` of ``family``, its closed-loop Record under ``controller``)."""
  sc = families.scenario(family, index)
  return sc, closed_loop(family, controller, sc)


def closed_loop(family: Family, controller: str, sc: dict):
  """The closed-loop Record of scenario ``sc`` (``families.scenario``) under ``controller``, with
  ``family``'s ACCParams and duration."""
  return simulation.simulate(
    sc["initial"],
    sc["obstacles"],
    sc["vehicle"],
    family.acc,
    sc["sim"],
    controller,
    family.duration,
    sc["mpc"],
    sc["operator"],
    sc["faults"],
    perception_model=sc.get("perception"),  # a [perception] family's pipeline, else None
  )


def start_plan_decel(sc: dict, acc: ACCParams) -> jax.Array:
  """() How hard the ACC's plan must brake from a scenario's start [m/s^2]: the largest
  ``-a_n``, stages 1..N, of ``compute_command`` at the initial state with the operator's
  desired speed and ``acc``; NaN where that step is a fail-safe stop.

  A scene label, the same for every controller: a family that starts the car at its desired
  speed can start it faster than the filter admits (the tree reaches only about ``v T_H / 2``
  and the plan keeps ``v_n^2 kappa_n <= a_lat_max`` along the critical curvature), and then the
  plan brakes beyond ``a_min`` from the first step whatever happens later. Comfort figures of
  such runs measure the start, not the filter's stops; the summary gives them over the runs
  that start within ``a_min`` too (``jax_acc.studies.report``).
  """
  seen = traffic.told(sc["obstacles"], 0.0, sc["sim"].prediction)
  out = filter_.compute_command(sc["initial"], sc["operator"].v_des, seen, sc["vehicle"], acc)
  return jnp.where(out.fail_safe, jnp.nan, jnp.max(-out.acceleration[1:]))


def _one_run(family: Family, controller: str, index):
  """Labels and metrics of scenario ``index`` under ``controller`` (a dict of () arrays)."""
  sc, rec = _scenario_run(family, controller, index)
  # A run on a recording is measured up to the recording's end (the loop runs on to the
  # family's duration, the filter told no road users there: nothing of it is counted).
  on_recording = "recorded" in family.ranges
  until = sc["labels"]["run_duration"] if on_recording else None
  out = metrics.closed_loop_metrics(
    rec, sc["obstacles"], sc["vehicle"], sc["operator"].v_des, until=until
  )
  out["start_v_cmd"] = rec.v_cmd[0]
  out["start_plan_decel"] = start_plan_decel(sc, family.acc)
  # The closed-loop cost that `jax-acc tune` minimises (default weights), from the exact run;
  # NaN on a recording (the objective is defined over the whole run, which the recording ends).
  cost = tuning.objective(rec, sc, TuneObjective())["total"]
  out["objective"] = jnp.full_like(cost, jnp.nan) if on_recording else cost
  return dict(sc["labels"], **out)


_COMPILED = {}
_COMPILED_SIZES = set()  # (chunk function, padded size) compiled in this process


def chunk_function(
  family: Family, controller: str, devices: Sequence[jax.Device] | None = None
) -> Callable[[np.ndarray], dict[str, jax.Array]]:
  """A jitted function ``indices (B,) int32 -> dict of (B,) arrays`` sharded over ``devices``.

  ``B`` must be a multiple of ``family.microbatch`` times the device count (``evaluate`` pads).
  Each device runs its share as a ``lax.map`` over microbatches of ``family.microbatch``
  scenarios, each a ``vmap``: every scenario is computed by the same compiled microbatch
  program whatever the chunk size or device count, so results are bit-identical across both
  (XLA's vectorisation of reductions depends on the batch shape; a fixed shape fixes it).
  Functions are cached per ``family.program_digest``, controller and devices, so a resumed,
  repeated or extended sweep in one process compiles once.
  """
  devices = list(jax.local_devices() if devices is None else devices)
  key = (family.program_digest, controller, tuple(d.id for d in devices))
  if key not in _COMPILED:
    _COMPILED[key] = _chunk_function(family, controller, devices)
  return _COMPILED[key]


def _chunk_function(family: Family, controller: str, devices):
  mesh = jax.sharding.Mesh(np.array(devices), ("scenario",))
  spec = jax.sharding.PartitionSpec("scenario")
  micro = family.microbatch

  def local(indices):  # this device's (b,) indices, b % micro == 0
    batches = indices.reshape(-1, micro)
    out = jax.lax.map(jax.vmap(lambda i: _one_run(family, controller, i)), batches)
    return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

  # check_vma=False: the loops inside (QP iterations, closed loop) start from device-invariant
  # constants, which the varying-axes check would ask to be cast; every value is per device.
  return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))


def padded_size(family: Family, n: int, n_devices: int) -> int:
  """``n`` rounded up to whole microbatches on every device."""
  unit = family.microbatch * n_devices
  return int(math.ceil(n / unit) * unit)


def evaluate(
  family: Family,
  controller: str,
  indices: Sequence[int] | np.ndarray,
  devices: Sequence[jax.Device] | None = None,
  fn: Callable[[np.ndarray], dict[str, jax.Array]] | None = None,
  size: int | None = None,
) -> dict[str, np.ndarray]:
  """Rows (dict of numpy arrays, one entry per index) for scenario ``indices`` of ``family``.

  The indices are padded (with the last one) to whole microbatches on every device, or to
  ``size`` if given; the padding rows are dropped.
  """
  indices = np.asarray(indices, np.int32)
  devices = list(jax.local_devices() if devices is None else devices)
  least = padded_size(family, len(indices), len(devices))
  if size is not None and size < least:
    raise ValueError(f"size {size} holds fewer than the {least} padded indices")
  size = least if size is None else size
  padded = np.concatenate([indices, np.full(size - len(indices), indices[-1], np.int32)])
  fn = chunk_function(family, controller, devices) if fn is None else fn
  out = jax.device_get(fn(padded))
  rows = {k: np.asarray(v)[: len(indices)] for k, v in out.items()}
  rows["scenario_id"] = indices
  rows["controller"] = np.array([controller] * len(indices))
  return rows


def _format(name, value):
  if isinstance(value, (np.bool_, bool)):
    return str(bool(value))
  if isinstance(value, (np.integer, int)) or isinstance(value, str):
    return str(value)
  return repr(float(value))


def _table(rows, metadata: dict):
  """``rows`` (``evaluate``'s dict of arrays) as a ``pyarrow.Table`` of ``schema``."""
  import pyarrow as pa

  sch = schema(metadata)
  arrays = []
  for name in COLUMNS:
    values = rows[name]
    if name in _CATEGORIES:
      values = [_CATEGORIES[name][int(v)] for v in values]
    elif name == "controller":
      values = [str(v) for v in values]
    arrays.append(pa.array(values, type=sch.field(name).type))
  return pa.Table.from_arrays(arrays, schema=sch)


def _write_table(path: Path, table) -> None:
  """Writes ``table`` to ``path`` through a temporary name, so a file under its final name is
  always whole."""
  import pyarrow.parquet as pq

  tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
  with open(tmp, "wb") as fh:
    pq.write_table(table, fh)
    fh.flush()
    os.fsync(fh.fileno())
  os.replace(tmp, path)


def _write_csv(path: Path, table) -> None:
  """``table`` as CSV (header ``COLUMNS``; bools ``True``/``False``, floats in ``repr``)."""
  tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
  columns = [table.column(c).to_pylist() for c in COLUMNS]
  with open(tmp, "w", newline="") as fh:
    writer = csv.writer(fh)
    writer.writerow(COLUMNS)
    for row in zip(*columns):
      writer.writerow([_format(c, v) for c, v in zip(COLUMNS, row)])
  os.replace(tmp, path)


def _chunk_complete(path: Path, expected: int) -> bool:
  import pyarrow as pa
  import pyarrow.parquet as pq

  if not path.is_file():
    return False
  try:
    meta = pq.read_metadata(path)
    arrow = meta.schema.to_arrow_schema()
  except (OSError, pa.ArrowException):
    return False
  return meta.num_rows == expected and arrow.equals(schema(), check_metadata=False)


def _git_commit():
  """The source tree's commit (with ``-dirty`` for local changes), or ``None`` outside git."""
  here = Path(__file__).resolve().parent
  try:
    out = subprocess.run(
      ["git", "describe", "--always", "--dirty", "--abbrev=12"],
      cwd=here,
      capture_output=True,
      text=True,
      timeout=10,
    )
  except (OSError, subprocess.SubprocessError):
    return None
  return out.stdout.strip() or None


def _meta(family: Family, devices):
  import jaxlib

  from jax_acc._version import __version__

  return dict(
    family=family.name,
    digest=family.digest,
    commit=_git_commit(),
    scenarios=family.scenarios,
    chunk_size=family.chunk_size,
    controllers=list(family.controllers),
    acc_params=families._describe(family.acc),
    versions=dict(
      jax_acc=__version__,
      jax=jax.__version__,
      jaxlib=jaxlib.__version__,
      numpy=np.__version__,
      python=platform.python_version(),
    ),
    devices=[str(d) for d in devices],
    processes=jax.process_count(),
    platform=devices[0].platform,
    **({"recordings": list(family.recording_names)} if family.recording_names else {}),
    started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
  )


def _check_family(family: Family, out_dir: Path) -> bool:
  """Whether ``out_dir`` holds a ``meta.json``; raises ``FamilyMismatch`` if it is another
  family's."""
  meta_path = out_dir / "meta.json"
  if not meta_path.exists():
    return False
  old = json.loads(meta_path.read_text())
  if old.get("digest") != family.digest:
    raise FamilyMismatch(
      f"{out_dir} holds results of family {old.get('family')!r} (digest "
      f"{old.get('digest')}), not of this family {family.name!r} (digest {family.digest}): "
      f"the family file, its ACCParams (--params) or the chunk size changed since that "
      f"run. Use another --out folder, or delete {out_dir} to start over."
    )
  return True


def _prepare(family: Family, out_dir: Path, devices):
  out_dir.mkdir(parents=True, exist_ok=True)
  (out_dir / "chunks").mkdir(exist_ok=True)
  meta_path = out_dir / "meta.json"
  if not _check_family(family, out_dir):
    (out_dir / "family.toml").write_text(family.text)
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_meta(family, devices), indent=1))
    os.replace(tmp, meta_path)
  for stale in [*(out_dir / "chunks").glob("*.tmp-*"), *out_dir.glob("*.tmp-*")]:
    stale.unlink()


def _distributed() -> bool:
  """Whether this process is one of several of ``jax.distributed.initialize``."""
  return jax.process_count() > 1


def _barrier(name: str) -> None:
  """Waits until every process of ``jax.distributed`` reaches the barrier ``name``."""
  from jax.experimental import multihost_utils

  multihost_utils.sync_global_devices(f"jax_acc.sweep.{name}")


def _chunks(family: Family):
  size = family.chunk_size
  return [
    np.arange(c * size, min((c + 1) * size, family.scenarios), dtype=np.int32)
    for c in range(int(math.ceil(family.scenarios / size)))
  ]


def _file_metadata(family: Family, out_dir: Path, **extra) -> dict:
  """The Parquet files' metadata (str -> str): the format, the family and, for the results
  file, ``meta.json`` and the family file's text."""
  out = {
    "jax_acc.format": ROWS_FORMAT,
    "jax_acc.version": str(ROWS_VERSION),
    "jax_acc.family": family.name,
    "jax_acc.digest": family.digest,
  }
  out.update({f"jax_acc.{k}": v for k, v in extra.items()})
  return out


def run_sweep(
  family: Family,
  out_dir: str | os.PathLike,
  devices: Sequence[jax.Device] | None = None,
  progress: bool = True,
  hosts: tuple[int, int] | None = None,
  summary: bool = True,
  stop_after: int | None = None,
  evaluate_chunks: bool = True,
  write_csv: bool = False,
) -> Path | None:
  """Runs (or resumes) a sweep; returns the path of ``results.parquet`` (``None`` if unfinished).

  Args:
    family: the scenario family (``families.load_family``).
    out_dir: output folder (created; resumed if it holds this family's chunks). The sweep
      writes nothing outside it.
    devices: local devices to shard over (default: all).
    progress: show a progress bar (scenarios/s, ETA, what runs now) on stderr.
    hosts: ``(index, count)``: this host's share of the chunks, chunk ``c`` where
      ``c % count == index`` (default: ``(jax.process_index(), jax.process_count())``, all
      chunks without ``jax.distributed``). Under ``jax.distributed`` (several processes) the
      processes meet at barriers: process 0 prepares the folder before any starts, and
      collects the rows and writes the summary once every process has written its share.
    summary: write ``results.parquet``, the summaries and the plots when every chunk is done.
    stop_after: evaluate at most this many chunks, then return (for tests of resumption).
    evaluate_chunks: ``False`` only collects finished chunks and writes the summary (another
      host's share, say); it returns ``None`` while chunks are missing.
    write_csv: also write the rows as ``results.csv``.
  """
  from tqdm import tqdm

  out_dir = Path(out_dir)
  devices = list(jax.local_devices() if devices is None else devices)
  # Under jax.distributed every process runs this: process 0 writes the folder's files and
  # removes a killed run's temporary files, then all start (the others only check the family).
  distributed = _distributed()
  lead = not distributed or jax.process_index() == 0
  if hosts is None:
    hosts = (jax.process_index(), jax.process_count())
  if lead:
    _prepare(family, out_dir, devices)
  else:
    _check_family(family, out_dir)
  if distributed:
    _barrier("prepared")
    _check_family(family, out_dir)
  fam = family
  chunks = _chunks(fam)
  jobs = [
    (ctrl, c, idx)
    for ctrl in fam.controllers
    for c, idx in enumerate(chunks)
    if c % hosts[1] == hosts[0]
  ]
  path = lambda ctrl, c: out_dir / "chunks" / f"{ctrl}-{c:05d}.parquet"
  todo = [job for job in jobs if not _chunk_complete(path(job[0], job[1]), len(job[2]))]
  if not evaluate_chunks:
    todo = []
  done = sum(len(j[2]) for j in jobs) - sum(len(j[2]) for j in todo)
  bar = tqdm(
    total=sum(len(j[2]) for j in jobs),
    initial=done,
    unit="scenario",
    disable=not progress,
    desc=f"{fam.name}",
    smoothing=0.1,
  )
  evaluated = 0
  # Every chunk, the last one too, runs at the first chunk's size: one compiled program per
  # sweep (a short last chunk would compile a second one, far longer than its padding runs).
  size = padded_size(fam, len(chunks[0]), len(devices))
  try:
    for ctrl, c, idx in todo:
      if stop_after is not None and evaluated >= stop_after:
        return None
      where = f"{ctrl} chunk {c + 1}/{len(chunks)}"
      fn = chunk_function(fam, ctrl, devices)
      if (fn, size) not in _COMPILED_SIZES:
        # Compiled here rather than at the first call, so that the label says what takes time.
        bar.set_postfix_str(f"{where}: compiling")
        fn.lower(np.zeros(size, np.int32)).compile()
        _COMPILED_SIZES.add((fn, size))
      bar.set_postfix_str(f"{where}: running")
      rows = evaluate(fam, ctrl, idx, devices, fn, size)
      meta = _file_metadata(fam, out_dir, controller=ctrl, chunk=str(c))
      _write_table(path(ctrl, c), _table(rows, meta))
      evaluated += 1
      bar.update(len(idx))
    bar.set_postfix_str("done" if evaluate_chunks else "")
  finally:
    bar.close()
  if distributed:
    # Every process's share is written; process 0 collects the rows and writes the summary,
    # the others wait for it and return the same path.
    _barrier("evaluated")
    if lead:
      _collect(fam, out_dir, chunks, path, summary, write_csv)
    _barrier("collected")
    return out_dir / "results.parquet" if _complete(fam, chunks, path) else None
  return _collect(fam, out_dir, chunks, path, summary, write_csv)


def _complete(fam: Family, chunks, path) -> bool:
  return all(
    _chunk_complete(path(ctrl, c), len(idx))
    for ctrl in fam.controllers
    for c, idx in enumerate(chunks)
  )


def _collect(fam: Family, out_dir: Path, chunks, path, summary: bool, write_csv: bool):
  """Writes ``results.parquet`` (and the summaries) if every chunk is done; its path, or None."""
  if not _complete(fam, chunks, path):
    return None
  import pyarrow as pa
  import pyarrow.parquet as pq

  meta = _file_metadata(
    fam, out_dir, meta=(out_dir / "meta.json").read_text(), family_toml=fam.text
  )
  tables = [pq.read_table(path(ctrl, c)) for ctrl in fam.controllers for c in range(len(chunks))]
  table = pa.concat_tables(tables).replace_schema_metadata(schema(meta).metadata)
  results = out_dir / "results.parquet"
  _write_table(results, table)
  if write_csv:
    _write_csv(out_dir / "results.csv", table)
  if summary:
    from jax_acc.studies import report

    report.write_summary(load_results(out_dir), out_dir, title=fam.name, family=fam)
  return results


def results_file(out_dir: str | os.PathLike) -> Path | None:
  """The results table of a finished sweep in ``out_dir``: ``results.parquet``, or in a folder of
  an older jax-acc ``results.csv``; None where the sweep has not finished."""
  for name in ("results.parquet", "results.csv"):
    if (Path(out_dir) / name).is_file():
      return Path(out_dir) / name
  return None


def load_results(out_dir: str | os.PathLike) -> list[dict]:
  """All rows of a finished sweep as a list of dicts, scenario order within each controller.

  Reads ``results.parquet`` (or, in a folder of an older jax-acc, ``results.csv``): bools,
  ints, floats (NaN where undefined) and strings, as ``COLUMN_INFO`` types them.
  """
  out_dir = Path(out_dir)
  results = results_file(out_dir)
  if results is None:
    raise FileNotFoundError(
      f"{out_dir / 'results.parquet'} does not exist: the sweep has not finished "
      f"(rerun `jax-acc sweep` with --out {out_dir} to resume)"
    )
  if results.suffix == ".parquet":
    import pyarrow.parquet as pq

    return pq.read_table(results).to_pylist()
  rows = []
  with open(results, newline="") as fh:
    for raw in csv.DictReader(fh):
      row = {}
      for key, value in raw.items():
        kind = COLUMN_INFO.get(key, ("float64",))[0]
        if kind == "string":
          row[key] = value
        elif kind == "bool":
          row[key] = value == "True"
        elif kind == "int32":
          row[key] = int(value)
        else:
          row[key] = float(value)
      rows.append(row)
  return rows


_REPLAY_PROGRAMS: dict[tuple[str, str], Callable] = {}


def _replay_program(family: Family, controller: str) -> Callable:
  """One jitted function of the scenario index -> (scenario, record), made once per family
  program (``Family.program_digest``) and controller, so that replaying many rows of a sweep
  compiles once."""
  key = (family.program_digest, controller)
  if key not in _REPLAY_PROGRAMS:
    _REPLAY_PROGRAMS[key] = jax.jit(lambda i: _scenario_run(family, controller, i))
  return _REPLAY_PROGRAMS[key]


def replay(out_dir: str | os.PathLike, scenario_id: int, controller: str) -> dict:
  """Re-runs one scenario of a sweep folder and returns its full closed-loop record.

  The program is compiled once per folder's family and controller (later calls reuse it).

  Returns:
    dict with ``record`` (``simulate``'s Record of numpy arrays), ``boxes`` (K, 5) and
    ``valid`` (K,) numpy (at t = 0), ``traffic`` (the moving road users' Trajectory of numpy
    arrays, None in a static world), ``vehicle`` (VehicleParams), ``params`` (ACCParams), ``sim``,
    ``operator``, ``faults``, ``v_des`` and ``family``.
  """
  out_dir = Path(out_dir)
  if controller not in simulation.CONTROLLERS:
    raise ValueError(f"controller must be one of {simulation.CONTROLLERS}, got {controller!r}")
  # The parameters the run used (meta.json), not the file's: --params may have replaced them,
  # and an acc_params file the family names is not kept in the folder.
  meta = json.loads((out_dir / "meta.json").read_text())
  acc = ACCParams(**meta["acc_params"]) if "acc_params" in meta else None
  family = families.parse_family((out_dir / "family.toml").read_text(), base_dir=out_dir, acc=acc)
  sc, rec = _replay_program(family, controller)(jnp.int32(scenario_id))
  world = sc["obstacles"]
  start = traffic.told(world, 0.0, sc["sim"].prediction)
  valid = np.asarray(start.valid)
  return dict(
    record=jax.tree_util.tree_map(np.asarray, rec),
    boxes=np.asarray(start.boxes)[valid],
    valid=valid,
    traffic=jax.tree_util.tree_map(np.asarray, world)
    if isinstance(world, traffic.Trajectory)
    else None,
    vehicle=jax.tree_util.tree_map(float, sc["vehicle"]),
    params=family.acc,
    sim=sc["sim"],
    operator=sc["operator"],
    faults=sc["faults"],
    v_des=float(sc["operator"].v_des),
    family=family,
  )
