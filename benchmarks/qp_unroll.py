"""A/B of the QP's stage-scan unrolling (``velocity_qp.SCAN_UNROLL``), interleaved in one process.

    .venv/bin/python benchmarks/qp_unroll.py --unroll 1 2 4 --batch 512 --rounds 5

Times ``jit(vmap(compute_command))`` on random scenes (tests/helpers/scene_helpers.random_scenes)
for each unroll factor, the factors interleaved round by round so that background load hits them
alike; prints compile time, median scenes/s per factor, the ratio to the first factor, and the
largest difference of ``v_cmd`` from it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from helpers.scene_helpers import random_scenes  # noqa: E402

import jax_acc  # noqa: E402
from jax_acc.core import velocity_qp


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--unroll", type=int, nargs="+", default=[1, 2, 4])
  parser.add_argument("--batch", type=int, default=512)
  parser.add_argument("--rounds", type=int, default=5)
  args = parser.parse_args(argv)
  # The unroll factor only affects the JAX version of the QP.
  veh, params = jax_acc.VehicleParams.passenger(), jax_acc.ACCParams(qp_solver="jax")
  state, v_des, obs = random_scenes(args.batch, seed=3)
  fns, compile_s, outs = {}, {}, {}
  for u in args.unroll:
    velocity_qp.SCAN_UNROLL = u  # read while tracing
    fn = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))
    t0 = time.perf_counter()
    outs[u] = np.asarray(jax.block_until_ready(fn(state, v_des, obs, veh, params)).v_cmd)
    compile_s[u] = time.perf_counter() - t0
    fns[u] = fn
  velocity_qp.SCAN_UNROLL = 1
  times = {u: [] for u in args.unroll}
  for _ in range(args.rounds):
    for u in args.unroll:
      t0 = time.perf_counter()
      jax.block_until_ready(fns[u](state, v_des, obs, veh, params))
      times[u].append(time.perf_counter() - t0)
  first = args.unroll[0]
  base = args.batch / np.median(times[first])
  print(
    f"B = {args.batch}, {args.rounds} rounds, {jax.device_count()} device(s), "
    f"{os.cpu_count()} cores"
  )
  print("| unroll | compile + first call s | scenes/s (median) | ratio | max abs v_cmd diff |")
  print("|---|---|---|---|---|")
  for u in args.unroll:
    rate = args.batch / np.median(times[u])
    print(
      f"| {u} | {compile_s[u]:.1f} | {rate:,.0f} | {rate / base:.2f}x | "
      f"{np.max(np.abs(outs[u] - outs[first])):.2e} |"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
