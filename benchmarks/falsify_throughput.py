"""Closed-loop throughput of the falsification's populations (issue 19, point 7): controller
steps per second of ``falsify.evaluator`` (the exact filter, one jitted ``vmap`` per
population), compilation excluded (one warm-up call per population size), with the machine's
load before and after.

    .venv/bin/python benchmarks/falsify_throughput.py falsify/in_envelope.toml --populations 256 1024 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.studies import falsify


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("config")
  parser.add_argument("--populations", type=int, nargs="+", default=[256, 1024])
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  space = falsify.load_space(args.config)
  run = falsify.evaluator(space)
  rng = np.random.default_rng(0)
  out = dict(config=args.config, devices=jax.device_count(), load_before=os.getloadavg(), rows=[])
  for pop in args.populations:
    u = jnp.asarray(rng.uniform(size=(pop, len(space.names))), jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(run(u))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
      u = jnp.asarray(rng.uniform(size=(pop, len(space.names))), jnp.float32)
      t0 = time.perf_counter()
      jax.block_until_ready(run(u))
      times.append(time.perf_counter() - t0)
    steps = pop * space.steps_per_run
    row = dict(
      population=pop,
      first_call_s=compile_s,
      median_s=float(np.median(times)),
      steps_per_s=steps / float(np.median(times)),
      closed_loops_per_s=pop / float(np.median(times)),
    )
    out["rows"].append(row)
    print(json.dumps(row), flush=True)
  out["load_after"] = os.getloadavg()
  print(json.dumps(out, indent=1))


if __name__ == "__main__":
  main()
