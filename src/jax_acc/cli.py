"""The ``jax-acc`` command line: ``step`` (the default), ``simulate``, ``sweep``, ``tune``, ``view``.

``jax-acc --help`` and ``jax-acc COMMAND --help`` say what each command does and writes; the
help texts are plain text (they are printed as written). What a person meets besides:

* A mistake in the command line or in an input file (a missing file, an unknown or mistyped
  key, with the close match suggested, a bad value, a bad combination of flags) prints one line,
  ``jax-acc: error: ...``, on stderr and exits with status 2; ``--debug`` prints the traceback
  first. Anything else is a bug and shows its traceback.
* A run writes only where it is told: ``sweep`` and ``tune`` inside their ``--out`` folder,
  ``simulate`` the files named by ``--plot`` and ``--snapshot``. A shipped parameter file (a
  tune config's ``save_params``) changes only with ``tune --save-params``. (The CPU kernels are
  compiled once into their build cache, ``jax_acc.kernels.build.cache_dir``.)
* Long runs (``sweep``, ``tune``, ``simulate``) show a progress bar on stderr saying what runs
  now (compiling, or running); ``--no-progress`` hides it.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

__all__ = ["main", "UserError"]

CONTROLLERS = ("acc", "mpc", "none")


class UserError(Exception):
  """A mistake in the command line or an input file: reported in one line, exit status 2."""

  def __init__(self, message: str, prog: str = "jax-acc"):
    super().__init__(message)
    self.prog = prog


# What the loaders raise for a bad input file (missing, a folder, unreadable, a bad key or value).
_INPUT_ERRORS = (ValueError, OSError)


@contextlib.contextmanager
def _user_input(source: str = "") -> Iterator[None]:
  """Turns the loaders' errors (a missing file, an unknown key, a bad value) into UserError,
  the message prefixed with ``source: `` unless it starts with it already."""
  try:
    yield
  except UserError:
    raise
  except _INPUT_ERRORS as err:
    text = _describe(err)
    if source and not text.startswith(source):
      text = f"{source}: {text}"
    raise UserError(text) from err


def _describe(err: BaseException) -> str:
  text = str(err)
  if isinstance(err, OSError) and err.filename is not None and err.strerror:
    text = f"{err.filename}: {err.strerror}"
  return text


def _one_line(text: str) -> str:
  return " ".join(text.split())


class _Parser(argparse.ArgumentParser):
  """argparse, but a usage error raises UserError (one line) instead of printing the usage."""

  def __init__(self, *args, **kwargs):
    kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
    super().__init__(*args, **kwargs)

  def error(self, message: str):
    raise UserError(f"{message} (see {self.prog} --help)", prog=self.prog)


# --- argument types ---------------------------------------------------------------------------


def _integer(low: int):
  def parse(text: str) -> int:
    try:
      value = int(text)
    except ValueError:
      raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
    if value < low:
      raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
    return value

  return parse


def _number(low: float | None = None, high: float | None = None, strict: bool = False):
  """A finite float within ``[low, high]`` (``(low, high]`` with ``strict``)."""

  def parse(text: str) -> float:
    try:
      value = float(text)
    except ValueError:
      value = float("nan")
    bad_low = low is not None and (value <= low if strict else value < low)
    if not np.isfinite(value) or bad_low or (high is not None and value > high):
      if low is not None and high is not None:
        want = f"a number in {'(' if strict else '['}{low:g}, {high:g}]"
      elif low is not None:
        want = f"a number {'>' if strict else '>='} {low:g}"
      else:
        want = "a finite number"
      raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
    return value

  return parse


def _output_file(path: str, flag: str) -> Path:
  """An image path for matplotlib: a format it writes, not a folder (the parent is created)."""
  import matplotlib

  matplotlib.use("Agg")
  from matplotlib.figure import Figure

  out = Path(path)
  if out.is_dir():
    raise UserError(f"{flag} {path} is a folder; give a file name such as {out / 'plot.png'}")
  formats = Figure().canvas.get_supported_filetypes()
  suffix = out.suffix.lstrip(".").lower()
  if suffix not in formats:
    raise UserError(
      f"{flag} {path}: name the image's format by its ending, one of "
      f"{', '.join('.' + f for f in sorted(formats))}"
    )
  if out.parent.exists() and not out.parent.is_dir():
    raise UserError(f"{flag} {path}: {out.parent} is not a folder")
  return out


def _out_dir(path: str) -> Path:
  out = Path(path)
  if out.exists() and not out.is_dir():
    raise UserError(f"--out {path} is a file, not a folder")
  import os

  for folder in (out, *out.parents):
    if folder.exists():
      if not folder.is_dir():
        raise UserError(f"--out {path}: {folder} is a file, not a folder")
      if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"--out {path}: {folder} is not writable")
      break
  return out


def _make_out(out: Path) -> None:
  """Creates the --out folder (after every check, so that a refused run leaves nothing)."""
  try:
    out.mkdir(parents=True, exist_ok=True)
  except OSError as err:
    raise UserError(f"--out {out}: cannot create it ({_describe(err)})") from err


# --- commands ---------------------------------------------------------------------------------


def _step(args: argparse.Namespace) -> int:
  import jax

  import jax_acc
  from jax_acc.sim import scenarios

  veh = jax_acc.VehicleParams.preset(args.vehicle)
  params = jax_acc.ACCParams(collision_test=args.collision_test)
  obs = jax_acc.Obstacles.from_boxes(scenarios.PAPER_BOXES, capacity=8)
  state = jax_acc.State(x=args.x, y=args.y, theta=args.theta, delta=args.delta, v=args.v, a=args.a)
  step = jax.jit(jax_acc.compute_command)
  start = time.perf_counter()
  out = jax.block_until_ready(step(state, args.v_des, obs, veh, params))
  compile_s = time.perf_counter() - start
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(step(state, args.v_des, obs, veh, params))
    times.append(time.perf_counter() - t0)
  print(f"jax-acc {jax_acc.__version__} · jax {jax.__version__} on {jax.devices()[0].platform}")
  print(
    f"scene: paper scenario (5 obstacles), {args.vehicle}, collision test "
    f"{args.collision_test}; state x={args.x} y={args.y} theta={args.theta} "
    f"delta={args.delta} v={args.v} a={args.a}, v_des={args.v_des}"
  )
  print(f"  v_cmd        {float(out.v_cmd):8.4f} m/s")
  print(f"  a_cmd        {float(out.a_cmd):8.4f} m/s^2")
  print(
    f"  s_safe       {float(out.s_safe):8.4f} m   (best branch "
    f"{float(out.tree.shape[1] and out.safe_progress.max()):.4f} m)"
  )
  print(
    f"  fail_safe    {bool(out.fail_safe)}   qp_converged {bool(out.qp_converged)}   "
    f"colliding branches {int(np.asarray(out.collision).any(axis=1).sum())}/"
    f"{out.collision.shape[0]}"
  )
  print(
    f"  plan         stops at s = {float(out.progress[-1]):.3f} m, v_N = "
    f"{float(out.velocity[-1]):.2e} m/s, objective {float(out.objective):.4g}"
  )
  print(
    f"  timing       compile {compile_s:.2f} s, latency after compilation "
    f"{1e3 * float(np.median(times)):.3f} ms (median of {args.repeats})"
  )
  return 0


def _load_params(path: str | None, flag: str = "--params"):
  """The ACCParams of a ``save_acc_params`` file (None without one); errors are UserErrors."""
  if not path:
    return None
  from jax_acc.core.params import load_acc_params

  with _user_input(flag):
    return load_acc_params(path)


def _simulate(args: argparse.Namespace) -> int:
  import jax
  from tqdm import tqdm

  import jax_acc
  from jax_acc.sim import loop as simulation
  from jax_acc.sim import operator, scenarios
  from jax_acc.studies import plots

  plot = _output_file(args.plot, "--plot") if args.plot else None
  snapshot = _output_file(args.snapshot, "--snapshot") if args.snapshot else None
  sc = scenarios.get(args.scenario)
  buffer = sc.sim.max_latency_steps * operator.OPERATOR_DT
  if args.latency > buffer + 1e-9:
    raise UserError(
      f"--latency {args.latency:g} s exceeds the link's buffer of {buffer:g} s "
      f"(SimParams.max_latency_steps = {sc.sim.max_latency_steps} steps of 20 ms)"
    )
  duration = args.duration or sc.duration
  if args.snapshot and args.snapshot_time > duration:
    raise UserError(
      f"--snapshot-time {args.snapshot_time:g} s is after the run's end ({duration:g} s)"
    )
  sim = sc.sim.replace(latency=args.latency, accel_feedback=args.accel_feedback)
  params = _load_params(args.params) or jax_acc.ACCParams()
  if args.params:
    print(f"ACCParams from {args.params}")
  if args.collision_test is not None:
    params = params.replace(collision_test=args.collision_test)
  obs = jax_acc.Obstacles.from_boxes(sc.boxes, capacity=sc.capacity)
  init = jax_acc.State(v=sc.v0)
  controllers = list(dict.fromkeys(args.controller))
  runs = {}
  print(
    f"scenario {sc.name}: {len(sc.boxes)} obstacles, operator at {sim.operator_v_des} m/s "
    f"along y = 0, latency {sim.latency * 1e3:.0f} ms, {duration:g} s"
  )
  print(
    "| controller | collision | stop x [m] | min speed near each obstacle [m/s] | "
    "compile s | run s | per controller step [us] |"
  )
  print("|---|---|---|---|---|---|---|")
  bar = tqdm(
    total=len(controllers),
    unit="controller",
    desc=f"simulate {sc.name}",
    disable=args.no_progress,
    file=sys.stderr,
  )
  try:
    for name in controllers:
      run = jax.jit(
        lambda i, o, c=name: simulation.simulate(i, o, sc.vehicle, params, sim, c, duration, sc.mpc)
      )
      bar.set_postfix_str(f"{name}: compiling")
      t0 = time.perf_counter()
      jax.block_until_ready(run(init, obs))
      compile_s = time.perf_counter() - t0
      bar.set_postfix_str(f"{name}: running")
      t0 = time.perf_counter()
      rec = plots.record_arrays(jax.block_until_ready(run(init, obs)))
      run_s = time.perf_counter() - t0
      hit = plots.first_collisions({name: rec}, sc.boxes, sc.vehicle).get(name)
      stopped = rec.v < 1e-3
      x_stop = f"{rec.x[np.argmax(stopped)]:.2f}" if stopped.any() else "-"
      near = []
      for ox in sc.boxes[:, 0]:
        m = (rec.x > ox - 0.4 * sc.v0 * 4) & (rec.x < ox + 0.4 * sc.v0)
        near.append(f"{rec.v[m].min():.2f}" if m.any() else "-")
      steps = len(rec.t) // 5
      collided = (
        f"yes, at x = {rec.x[hit]:.2f} m, t = {rec.t[hit]:.2f} s" if hit is not None else "no"
      )
      bar.write(
        f"| {name} | {collided} | {x_stop} | {' / '.join(near)} | {compile_s:.1f} | "
        f"{run_s:.2f} | {1e6 * run_s / steps:.0f} |",
        file=sys.stdout,
      )
      runs[name] = rec
      bar.update(1)
    bar.set_postfix_str("done")
  finally:
    bar.close()
  if plot:
    plots.plot_runs(runs, sc.boxes, plot, title=f"{sc.name} scenario", vehicle=sc.vehicle)
    print(f"saved {plot}")
  if snapshot:
    rec = runs.get("acc") or next(iter(runs.values()))
    k = min(int(round(args.snapshot_time / simulation.PLANT_DT)), len(rec.t) - 1)
    state = jax.tree_util.tree_map(float, rec.state(k))
    out = jax.jit(jax_acc.compute_command)(state, sim.operator_v_des, obs, sc.vehicle, params)
    plots.plot_snapshot(
      out,
      state,
      sim.operator_v_des,
      sc.boxes,
      sc.vehicle,
      params,
      snapshot,
      title=f"{sc.name}, t = {rec.t[k]:.2f} s",
    )
    print(f"saved {snapshot}")
  return 0


def _sweep(args: argparse.Namespace) -> int:
  import jax

  from jax_acc.studies import families, sweep

  out = _out_dir(args.out)
  with _user_input():
    family = families.load_family(args.config)
  changes = {
    k: v
    for k, v in (("scenarios", args.scenarios), ("chunk_size", args.chunk_size))
    if v is not None
  }
  if args.controllers:
    changes["controllers"] = tuple(dict.fromkeys(args.controllers))
  if args.params:
    changes["acc"] = _load_params(args.params)
  family = family.replace(**changes)
  hosts = (0, 1)
  cluster = dict(
    coordinator_address=args.coordinator,
    num_processes=args.num_processes,
    process_id=args.process_id,
  )
  if args.distributed or any(v is not None for v in cluster.values()):
    try:
      jax.distributed.initialize(**cluster)
    except (ValueError, RuntimeError) as err:
      raise UserError(
        f"--distributed: jax.distributed.initialize() failed ({_one_line(str(err))}); "
        "give --coordinator, --num-processes and --process-id, or run where JAX detects "
        "them (SLURM, Open MPI; docs/sweeps.md, Several machines)"
      ) from err
    hosts = (jax.process_index(), jax.process_count())
  devices = jax.local_devices()
  _make_out(out)
  if args.params:
    print(f"ACCParams from {args.params}")
  print(
    f"family {family.name}: {family.scenarios} scenarios x {list(family.controllers)}, "
    f"{family.duration:g} s each, chunks of {family.chunk_size}, on {len(devices)} "
    f"{devices[0].platform} device(s) -> {out}",
    flush=True,
  )
  t0 = time.perf_counter()
  try:
    results = sweep.run_sweep(
      family,
      out,
      progress=not args.no_progress,
      hosts=hosts,
      evaluate_chunks=not args.summary_only,
      write_csv=args.csv,
    )
  except sweep.FamilyMismatch as err:
    raise UserError(str(err)) from err
  except KeyboardInterrupt:
    print(f"\ninterrupted: finished chunks are kept in {out}; rerun to resume", file=sys.stderr)
    raise
  if results is None:
    print(
      f"chunks are still missing in {out} (other hosts' share, or --summary-only "
      f"before the sweep finished); rerun to complete it"
    )
    return 1
  print(f"done in {time.perf_counter() - t0:.1f} s: {results}")
  if args.csv:
    print(f"the same rows as CSV: {out / 'results.csv'}")
  text = (out / "summary.md").read_text()
  print(text[text.find("## Results") :] if "## Results" in text else text)
  print(f"(the outcomes, columns and units are explained at the top of {out / 'summary.md'})")
  return 0


def _check_tune_types(path: Path) -> None:
  """Checks a tune config's values' types before ``tuning.load_config`` reads it, so that a
  wrong type is reported in one line naming the key (rather than failing in the run)."""
  import dataclasses
  import tomllib

  from jax_acc.studies.params import TuneConfig

  try:
    raw = tomllib.loads(Path(path).read_text())
  except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
    return  # tuning.load_config names the problem

  def kind(value) -> str:
    if isinstance(value, bool):
      return "true or false"
    if isinstance(value, int):
      return "an integer"
    if isinstance(value, float):
      return "a number"
    if isinstance(value, str):
      return "a string"
    if isinstance(value, tuple):
      return "a list"
    return "a table"

  def ok(value, want: str) -> bool:
    return {
      "true or false": isinstance(value, bool),
      "an integer": isinstance(value, int) and not isinstance(value, bool),
      "a number": isinstance(value, (int, float)) and not isinstance(value, bool),
      "a string": isinstance(value, str),
      "a list": isinstance(value, list),
      "a table": isinstance(value, dict),
    }[want]

  defaults = {f.name: getattr(TuneConfig(), f.name) for f in dataclasses.fields(TuneConfig)}
  for key, value in raw.items():
    if key in ("bounds", "optimizer_args"):
      want = "a table"
    elif key in defaults:
      want = kind(defaults[key])
    else:
      continue  # unknown keys: load_config names them
    if not ok(value, want):
      raise UserError(f"{path}: {key} must be {want}, got {value!r}")
    if key == "fields" and not all(isinstance(v, str) for v in value):
      raise UserError(f"{path}: fields must be a list of ACCParams field names, got {value!r}")
    if key in ("relax", "objective"):
      for name, v in value.items():
        if not ok(v, "a number"):
          raise UserError(f"{path}: [{key}] {name} must be a number, got {v!r}")


def _check_tune_config(config, path: Path, n_devices: int) -> None:
  """The values of a loaded tune config that ``tuning.tune`` would trip over, as UserErrors."""
  import optax

  from jax_acc.core.params import ACCParams
  from jax_acc.studies import tuning

  for name, low in (
    ("train_seed", 0),
    ("held_out_seed", 0),
    ("train_scenarios", 1),
    ("held_out_scenarios", 1),
    ("steps", 0),
    ("eval_every", 1),
    ("grad_qp_iters", 0),
  ):
    if getattr(config, name) < low:
      raise UserError(f"{path}: {name} must be an integer >= {low}, got {getattr(config, name)}")
  if not (np.isfinite(config.learning_rate) and config.learning_rate > 0):
    raise UserError(f"{path}: learning_rate must be > 0, got {config.learning_rate}")
  if not (np.isfinite(config.clip_norm) and config.clip_norm >= 0):
    raise UserError(f"{path}: clip_norm must be >= 0 (0: no clipping), got {config.clip_norm}")
  for name in ("train_scenarios", "held_out_scenarios"):
    count = getattr(config, name)
    if count % n_devices:
      raise UserError(
        f"{path}: {name} = {count} is not a multiple of the {n_devices} devices; change it "
        f"or split the CPU otherwise (--cpu-devices N)"
      )
  with _user_input(str(path)):
    para = tuning.Parametrisation.make(config.fields, dict(config.bounds))
    para.to_unconstrained(ACCParams())
  try:
    getattr(optax, config.optimizer)(config.learning_rate, **dict(config.optimizer_args))
  except TypeError as err:
    raise UserError(f"{path}: optimizer_args do not suit optax.{config.optimizer}: {err}") from err


_FROM_CONFIG = object()  # --save-params without a path: the config's save_params


def _tune(args: argparse.Namespace) -> int:
  import json

  import jax
  from tqdm import tqdm

  from jax_acc.core.params import save_acc_params
  from jax_acc.studies import tuning

  out = _out_dir(args.out)
  plot = _output_file(args.plot, "--plot") if args.plot else out / "learning_curve.png"
  _check_tune_types(Path(args.config))
  with _user_input(args.config):
    config, family, path = tuning.load_config(args.config)
  if args.steps is not None:
    config = config.replace(steps=args.steps)
  n_devices = len(jax.local_devices())
  _check_tune_config(config, path, n_devices)
  shipped = path.parent / config.save_params if config.save_params else None
  if args.save_params is _FROM_CONFIG:
    if shipped is None:
      raise UserError(f"--save-params without a file name needs save_params in {path}")
    target = shipped
  else:
    target = Path(args.save_params) if args.save_params else None
  if target is not None and (target.is_dir() or target.suffix != ".json"):
    raise UserError(f"--save-params {target}: name a .json file")
  _make_out(out)
  print(
    f"jax-acc tune {path}: family {family.name} ({family.duration:g} s runs), "
    f"{config.train_scenarios} training / {config.held_out_scenarios} held-out scenarios, "
    f"{config.optimizer} lr {config.learning_rate}, {config.steps} steps, "
    f"{n_devices} devices; tuning {', '.join(config.fields)} -> {out}",
    flush=True,
  )
  bar = tqdm(
    total=config.steps,
    unit="step",
    desc=f"tune {path.stem}",
    disable=args.no_progress,
    file=sys.stderr,
  )
  bar.set_postfix_str("compiling the held-out evaluation")

  def log(message: str) -> None:
    if message.startswith("held-out exact objective of the base"):
      bar.set_postfix_str("compiling the gradient" if config.steps else "final evaluation")
    elif message.startswith("step "):
      bar.update(1)
      bar.set_postfix_str("running" if bar.n < config.steps else "final evaluation")
    elif message.startswith("tuned:"):
      bar.set_postfix_str("done")
    bar.write(message, file=sys.stdout)

  try:
    result = tuning.tune(config, family, log=log)
  finally:
    bar.close()
  note = (
    f"jax-acc tune {path} ({config.steps} steps, {config.train_scenarios} training "
    f"scenarios of family {family.name}, seed {config.train_seed})"
  )
  save_acc_params(out / "acc_params.json", result["params"], note=note)
  saved = [out / "acc_params.json"]
  if target is not None:
    save_acc_params(target, result["params"], note=note)
    saved.append(target)
  summary = tuning.summarise(result, config)
  (out / "history.json").write_text(json.dumps(result["history"], indent=1))
  (out / "summary.json").write_text(json.dumps(summary, indent=1))
  tuning.plot_learning_curve(result["history"], plot, title=f"jax-acc tune {path.name}")
  print(tuning.format_summary(summary))
  print(
    f"saved {', '.join(str(p) for p in saved)}, {out / 'history.json'}, "
    f"{out / 'summary.json'}, {plot}"
  )
  if target is None and shipped is not None:
    print(
      f"{shipped} (the config's save_params) is unchanged; pass --save-params to replace it "
      f"with this result"
    )
  return 0


def _falsify(args: argparse.Namespace) -> int:
  from tqdm import tqdm

  from jax_acc.studies import falsify

  out = _out_dir(args.out)
  with _user_input():
    space = falsify.load_space(args.config)
  if args.method is not None and args.method not in falsify.METHODS:
    raise UserError(f"--method must be one of {list(falsify.METHODS)}, got {args.method!r}")
  changes = {
    k: getattr(args, k) for k in ("method", "seed", "generations") if getattr(args, k) is not None
  }
  config = space.search.replace(**changes)
  _make_out(out)
  print(
    f"jax-acc falsify {args.config}: {config.method}, population {config.population}, "
    f"{config.generations} generations, {space.duration:g} s runs over {len(space.names)} "
    f"inputs -> {out}",
    flush=True,
  )
  total = config.generations * (config.method != "gradient") + config.gradient_steps * (
    "gradient" in config.method
  )
  bar = tqdm(total=total, unit="gen", desc=f"falsify {space.name}", disable=args.no_progress,
             file=sys.stderr)  # fmt: skip
  bar.set_postfix_str("compiling")

  def log(message: str) -> None:
    bar.update(1)
    bar.set_postfix_str("running")
    bar.write(message, file=sys.stdout)

  try:
    summary = falsify.run_falsify(space, out, config, log=log)
  finally:
    bar.close()
  verdict = (
    f"COLLISION confirmed with the exact filter ({summary['counterexamples']} counterexamples)"
    if summary["collision"]
    else "no collision found"
  )
  print(
    f"{verdict}; best clearance {summary['best_clearance']:+.4f} m after "
    f"{summary['closed_loops']} closed loops ({summary['controller_steps']} controller steps, "
    f"{summary['steps_per_s']:.0f} steps/s incl. compile); inputs "
    + ", ".join(f"{k} = {v:.4g}" for k, v in summary["best_inputs"].items())
  )
  print(f"wrote {out / 'candidates.parquet'}, {out / 'history.json'}, {out / 'summary.json'}")
  return 0


def _check_host(host: str) -> None:
  """``host`` is an address this machine can serve on (the viewer's server would otherwise try
  port after port forever; a port in use it skips by itself)."""
  import socket

  try:
    infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
      probe.bind(address)
  except OSError as err:
    raise UserError(f"--host {host}: cannot serve on it ({_describe(err)})") from err


def _view_scenario(scenario: str) -> None:
  """``--scenario`` is a built-in scene or a readable CommonRoad scenario file (read once here,
  so that a bad file is a one-line error before the server starts)."""
  if scenario in ("paper", "rc"):
    return
  path = Path(scenario)
  if not path.exists() and path.suffix.lower() != ".xml":
    raise UserError(f"--scenario {scenario}: expected paper, rc or a CommonRoad scenario .xml file")
  if path.is_dir():
    raise UserError(f"--scenario {scenario} is a folder, not a CommonRoad scenario file")
  import logging

  from jax_acc.sim import recorded

  # commonroad-io logs a warning per deprecated element of older files (hundreds for some).
  logging.getLogger("commonroad").setLevel(logging.ERROR)
  with _user_input(f"--scenario {scenario}"):
    recorded.read_scenario(path)


def _view(args: argparse.Namespace) -> int:
  _view_scenario(args.scenario)
  if args.results is not None:
    results = Path(args.results)
    if not results.is_dir():
      raise UserError(f"--results {args.results}: no such folder")
    from jax_acc.studies import sweep

    falsified = (results / "candidates.parquet").is_file() and (results / "falsify.toml").is_file()
    if not falsified and sweep.results_file(results) is None:
      raise UserError(
        f"--results {args.results} holds no finished sweep (no results.parquet) and no "
        f"falsification (no candidates.parquet); run or resume a sweep with jax-acc sweep CONFIG "
        f"--out {args.results}, or search with jax-acc falsify CONFIG --out {args.results}"
      )
  _check_host(args.host)
  from jax_acc import viz

  return viz.main(
    port=args.port,
    host=args.host,
    scenario=args.scenario,
    controller=args.controller,
    results=args.results,
  )


# --- the parser -------------------------------------------------------------------------------


def _set_cpu_devices(argv: Sequence[str]) -> None:
  """Sets the CPU device count before JAX starts (XLA reads its flags once).

  ``jax-acc sweep`` and ``tune`` split the CPU into one XLA device per core unless
  ``--cpu-devices N`` or ``XLA_FLAGS`` says otherwise: the closed loop's many small sequential
  kernels use one core per device, so one device per core is what uses the machine, and
  results are bit-identical across device counts.
  """
  import os

  argv = list(argv)
  value = None
  for i, arg in enumerate(argv):
    if arg.startswith("--cpu-devices="):
      value = arg.split("=", 1)[1]
    elif arg == "--cpu-devices" and i + 1 < len(argv):
      value = argv[i + 1]
  flags = os.environ.get("XLA_FLAGS", "")
  if value is None and ("sweep" in argv or "tune" in argv) and "device_count" not in flags:
    value = os.cpu_count() or 1
  if value is not None and str(value).isdigit() and int(value) >= 1:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(value)}"


def _para(*paragraphs: str) -> str:
  """Help text: each paragraph filled to 78 columns (argparse prints descriptions as given)."""
  import textwrap

  fill = lambda p: p if p.startswith("example") else textwrap.fill(p, 78, break_on_hyphens=False)
  return "\n\n".join(fill(p) for p in paragraphs)


_DESCRIPTION = _para(
  "jax-acc: a speed-overriding safety filter for teleoperated cars (the steering "
  "action-aware ACC), in JAX. Without a command, jax-acc runs step."
)

_EPILOG = _para(
  "Errors in the command line or an input file print one line and exit with status 2; "
  "--debug prints the traceback too. A run writes only where it is told: sweep and tune "
  "inside their --out folder, simulate the files named by --plot and --snapshot (the CPU "
  "kernels are compiled once into a build cache, $JAX_ACC_CACHE_DIR, by default "
  "~/.cache/jax_acc). jax-acc COMMAND --help tells more.",
)

_SWEEP_EPILOG = _para(
  "Writes into OUT, and nowhere else: family.toml and meta.json (what ran, with versions); "
  "chunks/*.parquet, one file per finished chunk (a rerun with the same OUT resumes); "
  "results.parquet, one row per scenario and controller, typed columns with their units "
  "(docs/sweep-data.md); results.csv with --csv; summary.md (a glossary, then the rates "
  "with Wilson 95 % intervals), summary.json, rates.png and clearance.png.",
  "example: jax-acc sweep sweeps/default.toml --out runs/default",
)

_TUNE_EPILOG = _para(
  "Writes into OUT, and nowhere else: acc_params.json (the tuned ACCParams, for simulate "
  "--params, sweep --params and a family's acc_params), history.json, summary.json and "
  "learning_curve.png (or the --plot file). A shipped parameter file, such as the config's "
  "save_params (sweeps/tuned_default.json for sweeps/tune_default.toml), changes only with "
  "--save-params.",
  "example: jax-acc tune sweeps/tune_default.toml --out runs/tune_default",
)

_SIMULATE_EPILOG = _para(
  "Prints a table, one row per controller: the collision if any, where the car stopped, the "
  "least speed near each obstacle, compile and run times. Writes only the files named by "
  "--plot and --snapshot.",
  "example: jax-acc simulate --plot docs/paper_closed_loop.png --snapshot docs/paper_snapshot.png",
)


def _parser() -> tuple[_Parser, dict]:
  from jax_acc.core.params import COLLISION_TESTS, ACCParams
  from jax_acc.sim import scenarios

  common = _Parser(add_help=False)
  common.add_argument(
    "--debug", action="store_true", help="on an error, print the traceback as well"
  )
  parser = _Parser(prog="jax-acc", description=_DESCRIPTION, epilog=_EPILOG, parents=[common])
  sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
  step = sub.add_parser(
    "step",
    parents=[common],
    help="one filter step of the paper scenario (the default command)",
    description=_para(
      "Computes and prints one filter step for the paper scenario's start, or the state "
      "given by the flags, with the compile time and the latency after compilation."
    ),
  )
  for p in (parser, step):
    finite = _number()
    p.add_argument("--x", type=finite, default=0.0, help="centre-of-mass x [m] (default 0)")
    p.add_argument("--y", type=finite, default=0.0, help="centre-of-mass y [m] (default 0)")
    p.add_argument("--theta", type=finite, default=0.0, help="heading [rad] (default 0)")
    p.add_argument("--delta", type=finite, default=0.0, help="steering angle [rad] (default 0)")
    p.add_argument(
      "--v",
      type=finite,
      default=scenarios.PAPER_START_SPEED,
      help=f"speed [m/s] (default {scenarios.PAPER_START_SPEED:g})",
    )
    p.add_argument("--a", type=finite, default=0.0, help="acceleration [m/s^2] (default 0)")
    p.add_argument(
      "--v-des",
      type=finite,
      default=scenarios.PAPER_START_SPEED,
      help=f"the operator's desired speed [m/s] (default {scenarios.PAPER_START_SPEED:g})",
    )
    p.add_argument(
      "--vehicle",
      choices=("passenger", "rc_car"),
      default="passenger",
      help="vehicle preset (default passenger)",
    )
    p.add_argument(
      "--collision-test",
      choices=COLLISION_TESTS,
      default=ACCParams().collision_test,
      help=f"collision test of the tree (default {ACCParams().collision_test})",
    )
    p.add_argument(
      "--repeats",
      type=_integer(1),
      default=200,
      help="timed calls after compilation (default 200)",
    )
  simulate = sub.add_parser(
    "simulate",
    parents=[common],
    help="closed-loop runs of a scenario per controller, with figures",
    description=_para(
      "Runs the closed loop of a scenario (the paper's five obstacles, or the rc car's "
      "course) once per controller: acc (the safety filter), mpc (the MPC baseline), none "
      "(the operator's commands passed through)."
    ),
    epilog=_SIMULATE_EPILOG,
  )
  simulate.add_argument(
    "--scenario", choices=("paper", "rc"), default="paper", help="scenario (default paper)"
  )
  simulate.add_argument(
    "--controller",
    nargs="+",
    choices=CONTROLLERS,
    default=list(CONTROLLERS),
    help="controllers to run (default: all three)",
  )
  simulate.add_argument(
    "--duration",
    type=_number(0.0, 600.0, strict=True),
    default=None,
    metavar="SECONDS",
    help="simulated seconds (default: the scenario's)",
  )
  simulate.add_argument(
    "--latency",
    type=_number(0.0),
    default=0.0,
    metavar="SECONDS",
    help="delay of the operator's commands [s] (default 0; at most the link's buffer, 0.5 s)",
  )
  simulate.add_argument(
    "--accel-feedback",
    choices=("plan", "measured"),
    default="plan",
    help="the filter's initial acceleration: the previous plan's or the measured one "
    "(default plan)",
  )
  simulate.add_argument(
    "--collision-test",
    choices=COLLISION_TESTS,
    default=None,
    help=f"collision test (default: the parameters', {ACCParams().collision_test} unless "
    "--params says otherwise)",
  )
  simulate.add_argument(
    "--params",
    metavar="FILE",
    help="ACCParams JSON file, such as the acc_params.json of jax-acc tune (default: the defaults)",
  )
  simulate.add_argument("--plot", metavar="PNG", help="write the closed-loop figure here")
  simulate.add_argument(
    "--snapshot", metavar="PNG", help="write a figure of one filter step of the acc run here"
  )
  simulate.add_argument(
    "--snapshot-time",
    type=_number(0.0),
    default=8.0,
    metavar="SECONDS",
    help="time of that step in the acc run [s] (default 8)",
  )
  simulate.add_argument("--no-progress", action="store_true", help="no progress bar")
  sweep = sub.add_parser(
    "sweep",
    parents=[common],
    help="Monte-Carlo closed-loop sweep of a scenario family",
    description=_para(
      "Runs every scenario of a family (a sweeps/*.toml file) in closed loop for each of "
      "its controllers, in chunks, and summarises the outcomes."
    ),
    epilog=_SWEEP_EPILOG,
  )
  sweep.add_argument("config", help="family file (sweeps/*.toml)")
  sweep.add_argument(
    "--out", required=True, help="output folder (created; resumed if it holds this sweep)"
  )
  sweep.add_argument(
    "--scenarios", type=_integer(1), metavar="N", help="number of scenarios (default: the family's)"
  )
  sweep.add_argument(
    "--chunk-size",
    type=_integer(1),
    metavar="N",
    help="scenarios per chunk (default: the family's)",
  )
  sweep.add_argument(
    "--params",
    metavar="FILE",
    help="ACCParams JSON file (such as the acc_params.json of jax-acc tune) replacing the "
    "family's acc_params; part of what the output folder holds (meta.json)",
  )
  sweep.add_argument(
    "--controllers",
    nargs="+",
    choices=CONTROLLERS,
    help="controllers to run (default: the family's)",
  )
  sweep.add_argument("--csv", action="store_true", help="also write the rows as results.csv")
  sweep.add_argument(
    "--cpu-devices",
    type=_integer(1),
    default=None,
    metavar="N",
    help="split the CPU into N XLA devices (sets XLA_FLAGS; default: one per core)",
  )
  sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
  sweep.add_argument(
    "--distributed",
    action="store_true",
    help="several hosts: call jax.distributed.initialize() and run this host's share of "
    "the chunks (chunk c on host c modulo the host count), into a shared OUT",
  )
  sweep.add_argument(
    "--coordinator",
    metavar="HOST:PORT",
    help="with --distributed: process 0's address (default: $JAX_COORDINATOR_ADDRESS, "
    "or detected under SLURM / Open MPI)",
  )
  sweep.add_argument(
    "--num-processes",
    type=_integer(1),
    metavar="N",
    help="with --distributed: how many processes run the sweep (default: detected)",
  )
  sweep.add_argument(
    "--process-id",
    type=_integer(0),
    metavar="I",
    help="with --distributed: this process's index, 0 .. N-1 (default: detected)",
  )
  sweep.add_argument(
    "--summary-only",
    action="store_true",
    help="evaluate nothing; write results.parquet and the summary if every chunk is done",
  )
  tune = sub.add_parser(
    "tune",
    parents=[common],
    help="gradient tuning of ACCParams on a scenario family",
    description=_para(
      "Tunes the filter's parameters (ACCParams) by gradient descent through the relaxed "
      "closed loop on a family's training scenarios, and evaluates them with the exact "
      "filter on held-out scenarios."
    ),
    epilog=_TUNE_EPILOG,
  )
  tune.add_argument("config", help="tune config (sweeps/tune_*.toml)")
  tune.add_argument("--out", required=True, help="output folder (created)")
  tune.add_argument("--steps", type=_integer(0), help="optimiser steps (default: the config's)")
  tune.add_argument(
    "--save-params",
    nargs="?",
    const=_FROM_CONFIG,
    metavar="JSON",
    help="also write the tuned ACCParams to JSON; without JSON, to the config's save_params "
    "(replacing a shipped file such as sweeps/tuned_default.json)",
  )
  tune.add_argument(
    "--plot", metavar="PNG", help="learning-curve figure (default OUT/learning_curve.png)"
  )
  tune.add_argument(
    "--cpu-devices",
    type=_integer(1),
    default=None,
    metavar="N",
    help="split the CPU into N XLA devices (default: one per core)",
  )
  tune.add_argument("--no-progress", action="store_true", help="no progress bar")
  fals = sub.add_parser(
    "falsify",
    parents=[common],
    help="search for the inputs and scenes that break the filter",
    description=_para(
      "Searches a falsification config's space (steering-rate sequence, desired speed, "
      "boxes) for the smallest body-obstacle clearance: the cross-entropy method over batched "
      "closed loops, gradient steps through the relaxed loop, or both; every candidate is "
      "measured and the best confirmed with the exact filter."
    ),
    epilog=_para(
      "Writes into OUT, and nowhere else: falsify.toml, candidates.parquet (the best "
      "candidates, replayable), history.json, summary.json.",
      "example: jax-acc falsify falsify/planted_narrow_tree.toml --out runs/planted",
    ),
  )
  fals.add_argument("config", help="falsification config (falsify/*.toml)")
  fals.add_argument("--out", required=True, help="output folder (created)")
  fals.add_argument(
    "--method", help="cem, gradient, cem+gradient or random (default: the config's)"
  )
  fals.add_argument("--seed", type=_integer(0), help="search seed (default: the config's)")
  fals.add_argument("--generations", type=_integer(1), help="generations (default: the config's)")
  fals.add_argument("--no-progress", action="store_true", help="no progress bar")
  view = sub.add_parser(
    "view",
    parents=[common],
    help="browser viewer of the trajectory tree",
    description=_para(
      "Serves the interactive viewer on HOST:PORT and prints its URL: the trajectory tree, "
      "the safe progress and the speed plan over a closed-loop run, or over a sweep's worst "
      "cases (--results). Writes nothing."
    ),
  )
  view.add_argument(
    "--port", type=_integer(1), default=8080, help="port to serve on (default 8080)"
  )
  view.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
  view.add_argument(
    "--scenario",
    default="paper",
    metavar="paper|rc|FILE.xml",
    help="scene: the paper's, the rc car's, or a CommonRoad scenario file (its recorded road "
    "users, the ego lane's operator; default paper)",
  )
  view.add_argument(
    "--controller",
    choices=CONTROLLERS,
    default="acc",
    help="controller of the closed-loop playback (default acc)",
  )
  view.add_argument(
    "--results",
    metavar="DIR",
    help="play the worst cases of the sweep in DIR (its --out), or the confirmed "
    "counterexamples of a jax-acc falsify folder",
  )
  subparsers = dict(step=step, simulate=simulate, sweep=sweep, tune=tune, falsify=fals, view=view)
  return parser, subparsers


def _parse(argv: Sequence[str]) -> argparse.Namespace:
  from jax_acc.core.params import close_match_hint

  parser, subparsers = _parser()
  args, extra = parser.parse_known_args(argv)
  if extra:
    owner = subparsers.get(args.command, parser)
    options = [o for action in owner._actions for o in action.option_strings]
    flags = [e.split("=", 1)[0] for e in extra if e.startswith("-")]
    hint = close_match_hint(flags, options) if flags else ""
    raise UserError(
      f"unrecognized argument{'s' if len(extra) > 1 else ''}: {' '.join(extra)}"
      + (f"; {hint}" if hint else "")
      + f" (see {owner.prog} --help)",
      prog=owner.prog,
    )
  if args.command == "view" and args.port > 65535:
    subparsers["view"].error(f"argument --port: expected a port in 1..65535, got {args.port}")
  return args


def main(argv: Sequence[str] | None = None) -> int:
  """Runs ``jax-acc`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
  argv = list(sys.argv[1:] if argv is None else argv)
  debug = "--debug" in argv
  try:
    _set_cpu_devices(argv)
    args = _parse(argv)
    command = {
      "simulate": _simulate,
      "sweep": _sweep,
      "tune": _tune,
      "falsify": _falsify,
      "view": _view,
    }.get(args.command, _step)
    return command(args)
  except UserError as err:
    if debug:
      traceback.print_exc()
    print(f"{err.prog}: error: {_one_line(str(err))}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    if debug:
      traceback.print_exc()
    print("jax-acc: interrupted", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())
