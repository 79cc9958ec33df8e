"""The ``jax-acc`` command line.

``jax-acc`` (or ``jax-acc step``) computes and prints one filter step for the paper scenario's
start (or a state given by flags), with compile time and latency after compilation.
``jax-acc simulate`` runs closed loops of a scenario for several controllers, prints what
happened and saves figures like the paper's. ``jax-acc view`` starts the browser viewer
(``viz/``) on localhost and prints its URL. ``jax-acc tune CONFIG --out DIR`` tunes ACCParams
by gradient on a scenario family (``jax_acc.studies.tuning``) and saves them for ``simulate --params``,
``sweep --params`` and sweep families' ``acc_params``. ``jax-acc sweep CONFIG --out DIR`` runs a
Monte-Carlo sweep of a scenario family (``jax_acc.studies.sweep``).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _step(args) -> int:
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


def _simulate(args) -> int:
  import jax

  import jax_acc
  from jax_acc.sim import loop as simulation
  from jax_acc.sim import metrics, scenarios
  from jax_acc.studies import plots

  sc = scenarios.get(args.scenario)
  sim = sc.sim.replace(latency=args.latency, accel_feedback=args.accel_feedback)
  params = jax_acc.ACCParams()
  if args.params:
    from jax_acc.core.params import load_acc_params

    params = load_acc_params(args.params)
    print(f"ACCParams from {args.params}")
  if args.collision_test is not None:
    params = params.replace(collision_test=args.collision_test)
  obs = jax_acc.Obstacles.from_boxes(sc.boxes, capacity=sc.capacity)
  init = jax_acc.State(v=sc.v0)
  duration = args.duration or sc.duration
  runs = {}
  print(
    f"scenario {sc.name}: {len(sc.boxes)} obstacles, operator at {sim.operator_v_des} m/s "
    f"along y = 0, latency {sim.latency * 1e3:.0f} ms, {duration:.0f} s"
  )
  print(
    "| controller | collision | stop x [m] | min speed near each obstacle [m/s] | "
    "compile s | run s | per controller step [us] |"
  )
  print("|---|---|---|---|---|---|---|")
  for name in args.controller:
    run = jax.jit(
      lambda i, o, c=name: simulation.simulate(i, o, sc.vehicle, params, sim, c, duration, sc.mpc)
    )
    t0 = time.perf_counter()
    jax.block_until_ready(run(init, obs))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(run(init, obs)))
    run_s = time.perf_counter() - t0
    hit = np.asarray(
      metrics.body_collisions(rec.x, rec.y, rec.theta, obs.boxes, obs.valid, sc.vehicle)
    )
    stopped = rec.v < 1e-3
    x_stop = f"{rec.x[np.argmax(stopped)]:.2f}" if stopped.any() else "-"
    near = []
    for ox in sc.boxes[:, 0]:
      m = (rec.x > ox - 0.4 * sc.v0 * 4) & (rec.x < ox + 0.4 * sc.v0)
      near.append(f"{rec.v[m].min():.2f}" if m.any() else "-")
    steps = len(rec.t) // 5
    collided = f"yes, at x = {rec.x[np.argmax(hit)]:.2f}" if hit.any() else "no"
    print(
      f"| {name} | {collided} | {x_stop} | {' / '.join(near)} | {compile_s:.1f} | "
      f"{run_s:.2f} | {1e6 * run_s / steps:.0f} |"
    )
    runs[name] = rec
  if args.plot:
    plots.plot_runs(runs, sc.boxes, args.plot, title=f"{sc.name} scenario")
    print(f"saved {args.plot}")
  if args.snapshot:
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
      args.snapshot,
      title=f"{sc.name}, t = {rec.t[k]:.2f} s",
    )
    print(f"saved {args.snapshot}")
  return 0


def _sweep(args) -> int:
  import jax

  from jax_acc.studies import families, sweep

  family = families.load_family(args.config)
  changes = {
    k: v
    for k, v in (("scenarios", args.scenarios), ("chunk_size", args.chunk_size))
    if v is not None
  }
  if args.controllers:
    changes["controllers"] = tuple(args.controllers)
  if args.params:
    from jax_acc.core.params import load_acc_params

    changes["acc"] = load_acc_params(args.params)
  family = family.replace(**changes)
  hosts = (0, 1)
  if args.distributed:
    jax.distributed.initialize()
    hosts = (jax.process_index(), jax.process_count())
  devices = jax.local_devices()
  if args.params:
    print(f"ACCParams from {args.params}")
  print(
    f"family {family.name}: {family.scenarios} scenarios x {list(family.controllers)}, "
    f"{family.duration:g} s each, chunks of {family.chunk_size}, on {len(devices)} "
    f"{devices[0].platform} device(s) -> {args.out}",
    flush=True,
  )
  t0 = time.perf_counter()
  try:
    results = sweep.run_sweep(
      family,
      args.out,
      progress=not args.no_progress,
      hosts=hosts,
      evaluate_chunks=not args.summary_only,
    )
  except sweep.FamilyMismatch as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  if results is None:
    print(
      f"chunks are still missing in {args.out} (other hosts' share, or --summary-only "
      f"before the sweep finished); rerun to complete it"
    )
    return 1
  print(f"done in {time.perf_counter() - t0:.1f} s: {results}")
  print((results.parent / "summary.md").read_text())
  return 0


def _tune(args) -> int:
  import json
  from pathlib import Path

  import jax

  from jax_acc.core.params import save_acc_params
  from jax_acc.studies import tuning

  config, family, path = tuning.load_config(args.config)
  if args.steps is not None:
    config = config.replace(steps=args.steps)
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  print(
    f"jax-acc tune {path}: family {family.name} ({family.duration:g} s runs), "
    f"{config.train_scenarios} training / {config.held_out_scenarios} held-out scenarios, "
    f"{config.optimizer} lr {config.learning_rate}, {config.steps} steps, "
    f"{len(jax.local_devices())} devices; tuning {', '.join(config.fields)}"
  )
  result = tuning.tune(config, family)
  note = (
    f"jax-acc tune {path} ({config.steps} steps, {config.train_scenarios} training "
    f"scenarios of family {family.name}, seed {config.train_seed})"
  )
  save_acc_params(out / "acc_params.json", result["params"], note=note)
  saved = [out / "acc_params.json"]
  if config.save_params:
    target = path.parent / config.save_params
    save_acc_params(target, result["params"], note=note)
    saved.append(target)
  summary = tuning.summarise(result, config)
  (out / "history.json").write_text(json.dumps(result["history"], indent=1))
  (out / "summary.json").write_text(json.dumps(summary, indent=1))
  plot = Path(args.plot) if args.plot else out / "learning_curve.png"
  tuning.plot_learning_curve(result["history"], plot, title=f"jax-acc tune {path.name}")
  print(tuning.format_summary(summary))
  print(
    f"saved {', '.join(str(p) for p in saved)}, {out / 'history.json'}, "
    f"{out / 'summary.json'}, {plot}"
  )
  return 0


def _set_cpu_devices(argv):
  """Sets the CPU device count before JAX starts (XLA reads its flags once).

  ``jax-acc sweep`` splits the CPU into one XLA device per core unless ``--cpu-devices N`` or
  ``XLA_FLAGS`` says otherwise: the closed loop's many small sequential kernels use one core
  per device, so one device per core is what uses the machine (measured 2.5x on 2 cores,
  README), and results are bit-identical across device counts.
  """
  import os

  argv = list(sys.argv[1:] if argv is None else argv)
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


def main(argv=None) -> int:
  _set_cpu_devices(argv)
  from jax_acc.core.params import COLLISION_TESTS, ACCParams
  from jax_acc.sim import scenarios

  parser = argparse.ArgumentParser(prog="jax-acc", description=__doc__.splitlines()[0])
  sub = parser.add_subparsers(dest="command")
  step = sub.add_parser("step", help="one filter step (default command)")
  for p in (parser, step):
    p.add_argument("--x", type=float, default=0.0, help="CoM x [m] (default 0)")
    p.add_argument("--y", type=float, default=0.0, help="CoM y [m] (default 0)")
    p.add_argument("--theta", type=float, default=0.0, help="heading [rad]")
    p.add_argument("--delta", type=float, default=0.0, help="steering angle [rad]")
    p.add_argument("--v", type=float, default=scenarios.PAPER_START_SPEED, help="speed [m/s]")
    p.add_argument("--a", type=float, default=0.0, help="acceleration [m/s^2]")
    p.add_argument(
      "--v-des", type=float, default=scenarios.PAPER_START_SPEED, help="desired speed [m/s]"
    )
    p.add_argument("--vehicle", choices=("passenger", "rc_car"), default="passenger")
    p.add_argument("--collision-test", choices=COLLISION_TESTS, default=ACCParams().collision_test)
    p.add_argument("--repeats", type=int, default=200, help="timed calls after compilation")
  simulate = sub.add_parser("simulate", help="closed-loop runs of a scenario, with figures")
  simulate.add_argument("--scenario", choices=("paper", "rc"), default="paper")
  simulate.add_argument(
    "--controller", nargs="+", choices=("acc", "mpc", "none"), default=["acc", "mpc", "none"]
  )
  simulate.add_argument(
    "--duration", type=float, default=None, help="simulated seconds (default: the scenario's)"
  )
  simulate.add_argument("--latency", type=float, default=0.0, help="command delay [s]")
  simulate.add_argument("--accel-feedback", choices=("plan", "measured"), default="plan")
  simulate.add_argument(
    "--collision-test",
    choices=COLLISION_TESTS,
    default=None,
    help=f"collision test (default: the parameters', {ACCParams().collision_test!r} by default)",
  )
  simulate.add_argument(
    "--params",
    metavar="FILE",
    help="ACCParams JSON file (jax_acc.core.params.save_acc_params, e.g. the "
    "output of jax-acc tune); default: the defaults",
  )
  simulate.add_argument("--plot", help="save the closed-loop figure (PNG) here")
  simulate.add_argument("--snapshot", help="save a one-instant filter figure (PNG) here")
  simulate.add_argument(
    "--snapshot-time", type=float, default=8.0, help="time of the snapshot in the ACC run [s]"
  )
  sweep = sub.add_parser("sweep", help="Monte-Carlo closed-loop sweep of a scenario family")
  sweep.add_argument("config", help="family file (sweeps/*.toml)")
  sweep.add_argument("--out", required=True, help="output folder (resumed if it exists)")
  sweep.add_argument("--scenarios", type=int, help="override the family's scenario count")
  sweep.add_argument("--chunk-size", type=int, help="override the family's chunk size")
  sweep.add_argument(
    "--params",
    metavar="FILE",
    help="ACCParams JSON file (e.g. the output of jax-acc tune) replacing the "
    "family's acc_params; part of the folder's identity (meta.json)",
  )
  sweep.add_argument(
    "--controllers",
    nargs="+",
    choices=("acc", "mpc", "none"),
    help="override the family's controllers",
  )
  sweep.add_argument(
    "--cpu-devices",
    type=int,
    default=None,
    help="split the CPU into N XLA devices (sets XLA_FLAGS; default: one per core)",
  )
  sweep.add_argument("--no-progress", action="store_true", help="no progress bar")
  sweep.add_argument(
    "--distributed",
    action="store_true",
    help="multi-host: jax.distributed.initialize() and run this host's share "
    "of the chunks (chunk c on host c %% process_count)",
  )
  sweep.add_argument(
    "--summary-only",
    action="store_true",
    help="evaluate nothing; write results.csv and the summary if every chunk is done",
  )
  tune = sub.add_parser("tune", help="gradient tuning of ACCParams on a scenario family")
  tune.add_argument("config", help="tune config (sweeps/tune_*.toml)")
  tune.add_argument("--out", required=True, help="output folder (tuned params, history, plot)")
  tune.add_argument("--steps", type=int, help="override the config's optimiser steps")
  tune.add_argument("--plot", help="learning-curve PNG (default OUT/learning_curve.png)")
  tune.add_argument(
    "--cpu-devices",
    type=int,
    default=None,
    help="split the CPU into N XLA devices (default: one per core)",
  )
  view = sub.add_parser("view", help="interactive browser viewer of the trajectory tree (viz/)")
  view.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080)")
  view.add_argument("--host", default="127.0.0.1", help="address to serve on (default localhost)")
  view.add_argument("--scenario", choices=("paper", "rc"), default="paper")
  view.add_argument(
    "--controller",
    choices=("acc", "mpc", "none"),
    default="acc",
    help="controller of the closed-loop playback",
  )
  view.add_argument("--results", metavar="DIR", help="play a sweep's worst cases from DIR")
  args = parser.parse_args(argv)
  if args.command == "view":
    from jax_acc import viz

    return viz.main(
      port=args.port,
      host=args.host,
      scenario=args.scenario,
      controller=args.controller,
      results=args.results,
    )
  if args.command == "sweep":
    for name in ("scenarios", "chunk_size", "cpu_devices"):
      if getattr(args, name) is not None and getattr(args, name) < 1:
        parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return _sweep(args)
  if args.command == "simulate":
    return _simulate(args)
  if args.command == "tune":
    if args.steps is not None and args.steps < 0:
      parser.error("--steps must be >= 0")
    return _tune(args)
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  return _step(args)


if __name__ == "__main__":
  sys.exit(main())
