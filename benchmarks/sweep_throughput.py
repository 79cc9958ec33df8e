"""Closed-loop sweep throughput: controller steps per second, per controller and device count.

Runs one chunk of a family (default ``sweeps/in_envelope.toml``) through the sweep's own
chunk function (generation, closed loop, metrics: what ``jax-acc sweep`` times) after a warm-up
call, and reports closed-loop controller steps/s (scenarios x controller steps per run /
wall time of the fastest of ``--repeats`` calls on new scenarios). For comparison it times, in the same process, the open-loop filter alone
(``jit(vmap(compute_command))``, cold QP start) on the same batch size. The 1-vs-N device
scaling runs this script again in a subprocess with
``--xla_force_host_platform_device_count=N``.

    .venv/bin/python benchmarks/sweep_throughput.py --batch 256 --duration 4 --devices 1 2

On the recorded-traffic family (``--family sweeps/recorded_traffic.toml --out
benchmarks/results/recorded_throughput.json``) each run is simulated for the family's duration
and measured up to its recording's end; ``steps_in_recordings_per_s`` counts only the controller
steps within the recordings (``run_duration``).

``--qp-solver auto jax`` times the ACC once per QP implementation (``ACCParams.qp_solver``: the
fused CPU kernel, the JAX version) in the same process.

Prints a markdown table and writes benchmarks/results/sweep_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load():
  with open("/proc/loadavg") as fh:
    return float(fh.read().split()[0])


def measure(args):
  import jax
  import jax.numpy as jnp
  import numpy as np

  import jax_acc
  from jax_acc.studies import families, sweep

  family = families.load_family(args.family)
  family = family.replace(chunk_size=args.batch)
  text = family.text.replace(f"duration = {family.duration}", f"duration = {args.duration}")
  n_dev = len(jax.local_devices())
  # Every device gets whole microbatches of the batch (at most the family's microbatch, or
  # --microbatch).
  micro = min(args.microbatch or family.microbatch, args.batch // n_dev)
  if micro < 1 or args.batch % (micro * n_dev):
    raise SystemExit(f"--batch {args.batch} must split into microbatches on {n_dev} devices")
  family = families.parse_family(text, base_dir=Path(args.family).parent).replace(
    chunk_size=args.batch, microbatch=micro
  )
  steps = int(round(args.duration / 0.05))
  rows = []
  runs = [(c, s) for c in args.controllers for s in (args.qp_solver if c == "acc" else [None])]
  for ctrl, solver in runs:
    fam = family if solver is None else family.replace(acc=family.acc.replace(qp_solver=solver))
    fn = sweep.chunk_function(fam, ctrl)
    idx = np.arange(args.batch, dtype=np.int32)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(idx))
    compile_s = time.perf_counter() - t0
    load = _load()
    times, within = [], []
    for r in range(1, args.repeats + 1):  # new scenarios each call; the best call is reported
      t0 = time.perf_counter()
      out = jax.block_until_ready(fn(idx + r * args.batch))
      times.append(time.perf_counter() - t0)
      within.append(float(np.sum(np.round(np.asarray(out["run_duration"]) / 0.05))))
    run_s = min(times)
    best = int(np.argmin(times))
    label = ctrl if solver is None else f"{ctrl} (qp_solver={solver})"
    rows.append(
      dict(
        controller=label,
        devices=n_dev,
        batch=args.batch,
        microbatch=micro,
        duration=args.duration,
        compile_s=compile_s,
        run_s=run_s,
        steps_per_s=args.batch * steps / run_s,
        steps_in_recordings_per_s=within[best] / run_s if "recorded" in family.ranges else None,
        load_before=load,
      )
    )
  if "acc" in args.controllers and n_dev == 1 and "recorded" not in family.ranges:
    # Open-loop filter on the same batch, the paper scene shifted per scene (cold QP start).
    from jax_acc.sim import scenarios

    veh, params = jax_acc.VehicleParams.passenger(), family.acc
    obs = jax_acc.Obstacles.from_boxes(scenarios.PAPER_BOXES, capacity=family.capacity)
    b = args.batch
    state = jax_acc.State(
      x=jnp.linspace(0.0, 60.0, b),
      y=jnp.zeros(b),
      theta=jnp.zeros(b),
      delta=jnp.zeros(b),
      v=jnp.full(b, 5.0),
      a=jnp.zeros(b),
    )
    fn = jax.jit(jax.vmap(lambda s: jax_acc.compute_command(s, 5.0, obs, veh, params).v_cmd))
    jax.block_until_ready(fn(state))
    reps = 20
    t0 = time.perf_counter()
    for _ in range(reps):
      jax.block_until_ready(fn(state))
    run_s = (time.perf_counter() - t0) / reps
    rows.append(
      dict(
        controller="filter only (open loop)",
        devices=1,
        batch=b,
        duration=None,
        compile_s=None,
        run_s=run_s,
        steps_per_s=b / run_s,
        load_before=_load(),
      )
    )
  return rows


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--family", default=str(ROOT / "sweeps" / "in_envelope.toml"))
  parser.add_argument("--batch", type=int, default=256)
  parser.add_argument("--duration", type=float, default=4.0)
  parser.add_argument("--controllers", nargs="+", default=["acc", "none"])
  parser.add_argument("--repeats", type=int, default=3, help="timed calls; the fastest counts")
  parser.add_argument("--devices", type=int, nargs="+", default=[1, 2])
  parser.add_argument("--qp-solver", nargs="+", default=["auto"], choices=["auto", "kernel", "jax"])
  parser.add_argument(
    "--microbatch", type=int, default=0, help="microbatch per device (default: the family's)"
  )
  parser.add_argument(
    "--out", default=str(ROOT / "benchmarks" / "results" / "sweep_throughput.json")
  )
  parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.child:
    print(json.dumps(measure(args)))
    return
  rows = []
  for n in args.devices:
    flags = os.environ.get("XLA_FLAGS", "")  # kept: e.g. a compiler setting to compare
    env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count={n}")
    cmd = [
      sys.executable,
      __file__,
      "--child",
      "--family",
      args.family,
      "--batch",
      str(args.batch),
      "--duration",
      str(args.duration),
      "--controllers",
      *args.controllers,
      "--qp-solver",
      *args.qp_solver,
      "--microbatch",
      str(args.microbatch),
      "--repeats",
      str(args.repeats),
    ]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    rows += json.loads(out.strip().splitlines()[-1])
  print(
    "| controller | devices | batch | microbatch | sim s | compile s | run s | "
    "controller steps/s | within the recordings | load before |"
  )
  print("|---|---|---|---|---|---|---|---|---|---|")
  for r in rows:
    inside = r.get("steps_in_recordings_per_s")
    print(
      f"| {r['controller']} | {r['devices']} | {r['batch']} | {r.get('microbatch', '-')} | "
      f"{r['duration'] or '-'} | "
      f"{r['compile_s'] and round(r['compile_s'], 1) or '-'} | {r['run_s']:.3f} | "
      f"{r['steps_per_s']:,.0f} | {'-' if inside is None else f'{inside:,.0f}'} | "
      f"{r['load_before']:.2f} |"
    )
  out = Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
  main()
