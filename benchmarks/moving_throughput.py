"""Filter throughput with moving obstacles against the static filter, in one run.

At B scenes (default 10,000; the random scenes of benchmarks/throughput.py: 1-8 boxes of 8
slots), sharded over the two CPU cores, the sweep variant of the filter (``compute_command``
returning v_cmd, a_cmd, s_safe, fail_safe) in three settings, compiled first, then timed in
interleaved rounds (so a change of background load hits all alike):

* ``static``: the boxes as static obstacles, the defaults (the CPU collision kernel and the QP
  kernel where they build);
* ``static_jax``: the same with ``collision_solver = "jax"`` (the JAX collision search);
* ``moving``: every box with a predicted motion (speed 0-10 m/s along or across its length, half
  of them turning at up to 0.5 rad/s): swept rectangles per stage, tested exactly, the defaults
  (the collision kernel, which takes one rectangle per stage and slot);
* ``moving_jax``: the same with the JAX collision search.

The ratios come from this run only. The issue's target is ``moving >= 0.6 x static``. The run
also checks, untimed, that a motion of zeros on the same scenes gives the static setting's
outputs bit for bit (``zero_motion_identical_to_static`` in the results).

Run (from the repository root)::

    .venv/bin/python benchmarks/moving_throughput.py            # ~3 min on 2 idle cores
    .venv/bin/python benchmarks/moving_throughput.py --batch 2000 --reps 3   # smoke run

It prints a markdown table and writes benchmarks/results/moving_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import throughput as tp  # noqa: E402  (the benchmarks folder is not a package)


def add_motion(sc, seed):
  """The scenes' boxes with a random motion: (B, K, 2) velocities [m/s], (B, K) yaw rates."""
  rng = np.random.default_rng(seed)
  n, k = sc["valid"].shape
  speed = rng.uniform(0.0, 10.0, (n, k))
  along = rng.uniform(size=(n, k)) < 0.5
  heading = np.where(along, sc["boxes"][..., 2], rng.uniform(-math.pi, math.pi, (n, k)))
  velocity = np.stack([speed * np.cos(heading), speed * np.sin(heading)], -1)
  rate = np.where(rng.uniform(size=(n, k)) < 0.5, rng.uniform(-0.5, 0.5, (n, k)), 0.0)
  return velocity.astype(np.float32), rate.astype(np.float32)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--batch", type=int, default=10_000)
  ap.add_argument("--reps", type=int, default=7, help="timed rounds (after one warm-up call)")
  ap.add_argument("--out", type=Path, default=tp.RESULTS / "moving_throughput.json")
  args = ap.parse_args(argv)
  jax, import_s = tp._import_jax()
  import jax_acc
  from jax_acc.core.datatypes import ObstacleMotion

  sc = tp.make_scenes(args.batch, seed=0)
  velocity, rate = add_motion(sc, seed=1)
  state, v_des, obs = tp._to_pytrees(sc)
  moving = jax_acc.Obstacles(obs.boxes, obs.valid, ObstacleMotion(velocity, rate))
  veh = jax_acc.VehicleParams.passenger()
  put = lambda tree: jax.device_put(tree, tp._placement(jax, args.batch))

  def sweep_fn(params):
    def fn(state, v_des, obs):
      out = jax.vmap(lambda s, v, o: jax_acc.compute_command(s, v, o, veh, params))(
        state, v_des, obs
      )
      return out.v_cmd, out.a_cmd, out.s_safe, out.fail_safe

    return fn

  settings = {
    "static": (jax_acc.ACCParams(), obs),
    "static_jax": (jax_acc.ACCParams(collision_solver="jax"), obs),
    "moving": (jax_acc.ACCParams(), moving),
    "moving_jax": (jax_acc.ACCParams(collision_solver="jax"), moving),
  }
  calls, compile_s, fail_safe = {}, {}, {}
  for name, (params, world) in settings.items():
    inputs = (put(state), put(v_des), put(world))
    compiled, compile_s[name] = tp._compile(jax, sweep_fn(params), inputs)
    first = compiled(*inputs)
    jax.block_until_ready(first)
    fail_safe[name] = float(np.mean(np.asarray(first[3])))
    calls[name] = lambda c=compiled, i=inputs: c(*i)
  # Zero motion on the same scenes: the static outputs bit for bit (not timed).
  still = jax_acc.Obstacles(
    obs.boxes, obs.valid, ObstacleMotion(np.zeros_like(velocity), np.zeros_like(rate))
  )
  zero_inputs = (put(state), put(v_des), put(still))
  zero_fn, _ = tp._compile(jax, sweep_fn(jax_acc.ACCParams()), zero_inputs)
  static_inputs = (put(state), put(v_des), put(obs))
  static_fn, _ = tp._compile(jax, sweep_fn(jax_acc.ACCParams()), static_inputs)
  zero_identical = all(
    np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    for a, b in zip(zero_fn(*zero_inputs), static_fn(*static_inputs))
  )
  timed = tp._interleaved(jax, calls, args.reps)
  rate_of = {k: args.batch / v["median_s"] for k, v in timed.items()}
  report = dict(
    command="python benchmarks/moving_throughput.py " + " ".join(argv or sys.argv[1:]),
    machine=dict(cpu=tp._cpu_model(), python=platform.python_version(), jax=jax.__version__),
    batch=args.batch,
    reps=args.reps,
    import_s=import_s,
    compile_s=compile_s,
    fail_safe_share=fail_safe,
    scenes_per_s=rate_of,
    foreign_cores={k: v["foreign_cores"] for k, v in timed.items()},
    ratio_moving_over_static=rate_of["moving"] / rate_of["static"],
    ratio_moving_over_static_jax=rate_of["moving"] / rate_of["static_jax"],
    ratio_moving_over_moving_jax=rate_of["moving"] / rate_of["moving_jax"],
    zero_motion_identical_to_static=zero_identical,
    date=time.strftime("%Y-%m-%d %H:%M:%S"),
  )
  args.out.parent.mkdir(parents=True, exist_ok=True)
  args.out.write_text(json.dumps(report, indent=2) + "\n")
  print(
    f"B = {args.batch}, 2 CPU devices, {args.reps} interleaved rounds ({report['machine']['cpu']})"
  )
  print("| setting | scenes/s | compile [s] | fail-safe share | foreign cores |")
  print("|---|---|---|---|---|")
  for name in settings:
    print(
      f"| {name} | {rate_of[name]:,.0f} | {compile_s[name]:.1f} | {fail_safe[name]:.3f} | "
      f"{report['foreign_cores'][name]:.2f} |"
    )
  print(
    f"moving / static = {report['ratio_moving_over_static']:.2f}, "
    f"moving / static_jax = {report['ratio_moving_over_static_jax']:.2f}, "
    f"moving / moving_jax = {report['ratio_moving_over_moving_jax']:.2f} (target >= 0.6 x static)"
  )
  print(f"zero motion gives the static outputs bit for bit: {zero_identical}")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
