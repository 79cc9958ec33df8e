"""Recordings for the viewer's timeline: a closed-loop run of a scenario, a run on a recorded
CommonRoad scenario, or a sweep's worst cases.

A ``Recording`` holds a ``jax_acc.sim.loop.simulate`` Record (numpy arrays at the plant's
100 Hz) with what it was run with. ``state_at`` gives the filter's inputs at an instant, from
which the viewer recomputes the filter output (tree, profiles) that the record does not keep.
Where the run's world is moving road users (a ``jax_acc.sim.traffic.Trajectory``), ``told_at``
gives what the filter was told of them at that instant (``traffic.observe``, as in the loop) and
``traffic_frame`` what the viewer draws of them then (their true boxes and the prediction).

Sweep playback needs ``jax_acc.studies.sweep`` (``load_results``, ``replay``); without it
``worst_cases`` raises ``SweepUnavailable`` naming what is missing. A falsification folder
(``jax-acc falsify CONFIG --out DIR``: ``results_kind`` tells) plays its confirmed
counterexamples (``counterexamples``, ``falsify_recording``: ``jax_acc.studies.falsify.replay``).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core import prediction
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.params import ACCParams, VehicleParams
from jax_acc.core.typing import ArrayLike, Float, PathLike
from jax_acc.sim import loop as simulation
from jax_acc.sim import operator, recorded, scenarios, traffic
from jax_acc.sim.params import MPCParams, SimParams
from jax_acc.sim.traffic import Trajectory
from jax_acc.viz import scene

__all__ = [
  "Recording",
  "SweepUnavailable",
  "GHOST_FRACTIONS",
  "closed_loop",
  "recorded_loop",
  "state_at",
  "time_at",
  "told_at",
  "traffic_frame",
  "index_at",
  "trail",
  "worst_cases",
  "case_label",
  "sweep_recording",
  "results_kind",
  "counterexamples",
  "counterexample_label",
  "falsify_recording",
]


@dataclasses.dataclass(frozen=True)
class Recording:
  """One closed-loop run.

  Attributes:
    label: what it is, for the viewer's status line.
    record: ``simulate``'s Record of (T,) numpy arrays (t, x, y, theta, delta, v, a, v_cmd,
      delta_cmd, v_des, delta_op, v_des_link, fail_safe, s_safe, gate).
    boxes: (K, 5) obstacles ``[x, y, yaw, length, width]``.
    vehicle: the vehicle it was run with.
    params: the filter's parameters it was run with.
    controller: ``"acc"``, ``"mpc"`` or ``"none"``.
    reference: (P, 2) the operator's reference polyline, or None where the operator follows
      none (random steering).
    traffic: the moving road users' truth the run was driven among (then ``boxes`` is (0, 5)),
      or None for static obstacles.
    prediction: what the filter was told of ``traffic`` (``SimParams.prediction``).
    lanes: the road's lane centre lines, each (L_i, 2), drawn under the scene.
  """

  label: str
  record: simulation.Record
  boxes: np.ndarray
  vehicle: VehicleParams
  params: ACCParams
  controller: str
  reference: np.ndarray | None = None
  traffic: Trajectory | None = None
  prediction: str = SimParams().prediction
  lanes: tuple[np.ndarray, ...] = ()

  @property
  def duration(self) -> float:
    return float(self.record.t[-1])


class SweepUnavailable(RuntimeError):
  """``--results`` playback needs ``jax_acc.studies.sweep`` with ``load_results`` and ``replay``."""


_RUNS = {}


def _run(controller: str, duration: float):
  """The jitted closed loop for a controller and duration (static), compiled once each (and
  once more for a world of moving road users or another operator)."""
  key = (controller, duration)
  if key not in _RUNS:
    _RUNS[key] = jax.jit(
      lambda init, obs, veh, params, sim, mpc_params, op=None: simulation.simulate(
        init, obs, veh, params, sim, controller, duration, mpc_params, operator_model=op
      )
    )
  return _RUNS[key]


def closed_loop(
  scenario: str = "paper",
  controller: str = "acc",
  *,
  params: ACCParams | None = None,
  vehicle: VehicleParams | None = None,
  boxes: ArrayLike | None = None,
  duration: float | None = None,
) -> Recording:
  """Runs ``simulate`` for a scenario of ``jax_acc.sim.scenarios`` (the paper's by default).

  Args:
    scenario: ``"paper"`` or ``"rc"``.
    controller: ``"acc"``, ``"mpc"`` or ``"none"``.
    params, vehicle, boxes: override the scenario's (defaults: ``ACCParams()``, its vehicle and
      boxes (K, 5)); the MPC takes the preset weights of the vehicle.
    duration: simulated seconds (default: the scenario's).
  """
  sc = scenarios.get(scenario)
  params = ACCParams() if params is None else params
  vehicle = sc.vehicle if vehicle is None else vehicle
  boxes = np.asarray(sc.boxes if boxes is None else boxes, float).reshape(-1, 5)
  mpc_params = MPCParams.rc_car() if vehicle == VehicleParams.rc_car() else sc.mpc
  duration = float(sc.duration if duration is None else duration)
  obs = Obstacles.from_boxes(boxes, capacity=max(sc.capacity, len(boxes)))
  rec = _run(controller, duration)(State(v=sc.v0), obs, vehicle, params, sc.sim, mpc_params)
  record = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(rec))
  return Recording(
    f"{sc.name} scenario, {controller}, {duration:g} s",
    record,
    boxes,
    vehicle,
    params,
    controller,
    scene.reference_path(boxes),
  )


def recorded_loop(
  scenario: recorded.RecordedScenario | PathLike,
  controller: str = "acc",
  *,
  params: ACCParams | None = None,
  vehicle: VehicleParams | None = None,
) -> Recording:
  """Runs ``simulate`` on a recorded CommonRoad scenario as ``jax_acc.sim.recorded.lane_run``
  sets it up (``benchmarks/recorded_figure.py``'s run): the ego from the planning problem's
  start, the operator on the ego lane's centre line at the recorded start speed (both capped at
  ``v_max``), the run ending with the recording.

  Args:
    scenario: from ``recorded.read_scenario``, or the file to read.
    controller: ``"acc"``, ``"mpc"`` or ``"none"`` (the MPC treats the road users as standing).
    params, vehicle: default ``ACCParams()`` and the passenger car.
  """
  rec_sc = scenario if isinstance(scenario, recorded.RecordedScenario) else None
  rec_sc = recorded.read_scenario(scenario) if rec_sc is None else rec_sc
  params = ACCParams() if params is None else params
  vehicle = VehicleParams.passenger() if vehicle is None else vehicle
  sim = SimParams()
  setup = recorded.lane_run(rec_sc, float(params.v_max), sim.operator_steer_rate)
  sim = SimParams(operator_v_des=setup.v_des)
  mpc_params = MPCParams.rc_car() if vehicle == VehicleParams.rc_car() else MPCParams()
  run = _run(controller, setup.duration)
  rec = run(setup.initial, setup.world, vehicle, params, sim, mpc_params, setup.operator_model)
  record = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(rec))
  return Recording(
    f"{rec_sc.name} (recorded, {rec_sc.source.name}), {controller}, {setup.duration:g} s",
    record,
    np.zeros((0, 5)),
    vehicle,
    params,
    controller,
    np.asarray(rec_sc.lane, float),
    setup.world,
    sim.prediction,
    rec_sc.lanelets,
  )


def index_at(rec: Recording, t: float) -> int:
  """Index of the recorded sample nearest to time ``t`` [s], clipped to the run."""
  times = rec.record.t
  return int(np.clip(np.searchsorted(times, t - 0.5 * simulation.PLANT_DT), 0, len(times) - 1))


def state_at(rec: Recording, t: float) -> tuple[State, float]:
  """The filter's inputs at time ``t``: (State, v_des).

  ``a`` is the plant's realised acceleration (the run's a_0, the previous plan's a_1, is not
  recorded); ``v_des`` is what the operator sent.
  """
  k = index_at(rec, t)
  state = jax.tree_util.tree_map(float, rec.record.state(k))
  return state, float(rec.record.v_des[k])


def time_at(rec: Recording, t: float) -> float:
  """The time [s] of the recorded sample shown at ``t`` (``index_at``): the instant whose
  road users and told obstacles go with the recorded state."""
  return float(rec.record.t[index_at(rec, t)])


@functools.partial(jax.jit, static_argnums=2)
def _told(world: Trajectory, t, kind: str) -> Obstacles:
  return traffic.observe(world, t, kind)


def told_at(world: Trajectory, t: float, kind: str = SimParams().prediction) -> Obstacles:
  """What the filter is told of the road users at time ``t`` [s]: ``traffic.observe`` with the
  prediction ``kind``, the closed loop's own (one compiled program per world shape)."""
  return _told(world, jnp.asarray(t, world.boxes.dtype), kind)


#: The ghosts' times as fractions of the filter's horizon ``ACCParams.horizon``.
GHOST_FRACTIONS = (0.25, 0.5, 0.75, 1.0)


@functools.partial(jax.jit, static_argnums=5)
def _frame(world, t, progress, v, params, kind):
  told = traffic.observe(world, t, kind)
  times = params.horizon * jnp.asarray(GHOST_FRACTIONS, world.boxes.dtype)
  predicted = jax.vmap(lambda tau: prediction.boxes_at(told, tau))(times)
  moving = prediction.moving(told)
  if moving is None:
    moving = jnp.zeros(told.valid.shape, bool)
  ahead = world.at(t + times)
  swept = prediction.tree_boxes(told, progress, v, params)
  return told.boxes, told.valid, moving, times, predicted, ahead.boxes, ahead.valid, swept


def traffic_frame(
  world: Trajectory,
  t: float,
  progress: Float[ArrayLike, " stages"],
  v: float,
  params: ACCParams,
  kind: str = SimParams().prediction,
) -> scene.TrafficFrame:
  """The road users at time ``t`` [s] and the filter's prediction of them (``scene.TrafficFrame``):
  ghosts at ``GHOST_FRACTIONS`` of the horizon ahead, the true boxes then, and the per-stage
  rectangles the tree of ``progress`` (N+1,) [m] at speed ``v`` [m/s] is checked against.

  Args:
    world: the run's road users.
    kind: the prediction the filter is told (``SimParams.prediction``).
  """
  dtype = world.boxes.dtype
  out = _frame(
    world,
    jnp.asarray(t, dtype),
    jnp.asarray(progress, dtype),
    jnp.asarray(v, dtype),
    params,
    kind,
  )
  return scene.TrafficFrame(*(np.asarray(x) for x in out))


def trail(rec: Recording, t: float) -> np.ndarray:
  """(k+1, 2) driven CoM path up to time ``t``, starting at the first sample."""
  k = index_at(rec, t)
  return np.stack([rec.record.x[: k + 1], rec.record.y[: k + 1]], axis=1)


def _sweep():
  try:
    module = importlib.import_module("jax_acc.studies.sweep")
  except ImportError as err:
    raise SweepUnavailable(
      "--results playback needs jax_acc.studies.sweep (load_results, replay), which this checkout "
      f"does not have: {err}"
    ) from err
  missing = [n for n in ("load_results", "replay") if not hasattr(module, n)]
  if missing:
    raise SweepUnavailable(f"jax_acc.studies.sweep lacks {', '.join(missing)}, needed by --results")
  return module


def worst_cases(out_dir: PathLike, count: int = 20) -> list[dict]:
  """The ``count`` worst rows of a sweep's results: collisions first, then least clearance;
  runs whose start was not clear (``start_clear`` false: recorded traffic) are left out, as
  the sweep's summary leaves them out.

  Raises:
    SweepUnavailable: ``jax_acc.studies.sweep`` is missing.
  """
  rows = [r for r in _sweep().load_results(out_dir) if bool(r.get("start_clear", True))]
  key = lambda r: (not bool(r.get("collision", False)), float(r.get("min_clearance", np.inf)))
  return sorted(rows, key=key)[:count]


def case_label(row: dict) -> str:
  """One line naming a sweep row: scenario id, controller, collision, least clearance."""
  hit = "collision" if row.get("collision") else "no collision"
  return (
    f"{row['scenario_id']} · {row['controller']} · {hit} · min clearance "
    f"{float(row.get('min_clearance', np.nan)):.2f} m"
  )


def sweep_recording(out_dir: PathLike, row: dict) -> Recording:
  """Replays one row of a sweep (``jax_acc.studies.sweep.replay``) as a Recording: with its
  moving road users and what the filter was told of them, and, on recorded traffic, only up to
  the row's ``run_duration`` (after it the recording holds no truth)."""
  run = _sweep().replay(out_dir, row["scenario_id"], row["controller"])
  record = jax.tree_util.tree_map(np.asarray, run["record"])
  end = float(row.get("run_duration", np.nan))
  if np.isfinite(end):
    keep = record.t <= end + 1e-6
    record = jax.tree_util.tree_map(lambda x: x[keep], record)
  world = run.get("traffic")
  op = run.get("operator")
  lane = None if op is None else np.asarray(op.lane, float)
  on_lane = op is not None and int(np.asarray(op.kind)) == operator.LANE
  return Recording(
    f"sweep case {case_label(row)}",
    record,
    np.zeros((0, 5)) if world is not None else np.asarray(run["boxes"], float),
    run["vehicle"],
    run["params"],
    str(row["controller"]),
    lane if on_lane else _operator_reference(op, record),
    world,
    run["sim"].prediction,
  )


def _operator_reference(op, record):
  """The reference polyline of a ``jax_acc.sim.operator.Operator`` (tracking and swerving operators
  follow an arc from the origin; random steering follows none), as long as the run went."""
  if op is None:
    return scene.reference_arc(0.0, float(np.max(record.x)) + 10.0)
  if int(np.asarray(op.kind)) == operator.RANDOM:
    return None
  length = float(np.sum(np.hypot(np.diff(record.x), np.diff(record.y)))) + 10.0
  return scene.reference_arc(float(np.asarray(op.path_curvature)), length)


# --- falsification folders (jax-acc falsify CONFIG --out DIR) ---------------------------------


def _falsify():
  return importlib.import_module("jax_acc.studies.falsify")


def results_kind(out_dir: PathLike) -> str:
  """``"falsify"`` where ``out_dir`` holds a falsification's ``candidates.parquet`` and
  ``falsify.toml``, else ``"sweep"``."""
  out = Path(out_dir)
  falsified = (out / "candidates.parquet").is_file() and (out / "falsify.toml").is_file()
  return "falsify" if falsified else "sweep"


def counterexamples(out_dir: PathLike, count: int = 20) -> list[dict]:
  """The candidates of a falsification folder that the exact filter confirmed as collisions
  (``confirmed_collision``), deepest penetration first; where it holds none, its best candidates
  (least confirmed clearance first), so that an in-envelope search shows its closest call. A
  candidate with the same inputs as one listed before (the CEM carries its best from generation
  to generation, and each generation's best is kept) is listed once."""
  space, rows = _falsify().load_candidates(out_dir)
  hits = [r for r in rows if bool(r["confirmed_collision"])]
  seen, out = set(), []
  for r in sorted(hits or rows, key=lambda r: float(r["confirmed_objective"])):
    inputs = tuple(r[name] for name in space.names)
    if inputs not in seen:
      seen.add(inputs)
      out.append(r)
  return out[:count]


def counterexample_label(row: dict) -> str:
  """One line naming a falsification candidate: rank, stage, collision time, clearance."""
  when = float(row.get("collision_time", np.nan))
  hit = f"collision at {when:.2f} s" if row.get("confirmed_collision") else "no collision"
  return (
    f"rank {row['rank']} · {row['source']} · {hit} · min clearance "
    f"{float(row['confirmed_objective']):+.3f} m"
  )


def falsify_recording(out_dir: PathLike, row: dict) -> Recording:
  """Replays candidate ``row["rank"]`` of a falsification folder with the exact filter
  (``jax_acc.studies.falsify.replay``) as a Recording: its box, the space's vehicle and filter
  parameters (``[acc]`` overrides included); the operator steers open loop (no reference)."""
  module = _falsify()
  space, _ = module.load_candidates(out_dir)
  run = module.replay(out_dir, int(row["rank"]))
  record = jax.tree_util.tree_map(np.asarray, run.record)
  return Recording(
    f"falsification {space.name}: {counterexample_label(row)}",
    record,
    np.asarray(run.scenario["obstacles"].boxes, float).reshape(-1, 5),
    space.vehicle_params,
    space.acc,
    "acc",
  )
