"""Per-step cost of the two controllers on the paper scenario, measured in one run.

    .venv/bin/python benchmarks/controller_step.py

Takes the states of the ACC's closed-loop run of the paper scenario (every controller instant),
then times, for the ACC filter (``compute_command``) and the MPC baseline (``mpc_command``):
the single-scene latency after compilation (median over the run's states, one call each) and
the batched throughput of ``jit(vmap(.))`` over all those states at once. Both run cold (no warm
start) on the same states, so the ratio compares like with like.
"""

from __future__ import annotations

import time

import jax
import numpy as np

import jax_acc
from jax_acc.sim import loop as simulation
from jax_acc.sim import mpc, scenarios


def _median_latency(fn, states, v_des, obs, extra):
  times = []
  for k in range(len(states.v)):
    st = jax.tree_util.tree_map(lambda x: x[k], states)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(st, v_des, obs, *extra))
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def main():
  sc = scenarios.paper()
  params = jax_acc.ACCParams()
  obs = jax_acc.Obstacles.from_boxes(sc.boxes, capacity=sc.capacity)
  rec = jax.jit(
    lambda i: simulation.simulate(i, obs, sc.vehicle, params, sc.sim, "acc", sc.duration)
  )(jax_acc.State(v=sc.v0))
  idx = np.arange(0, rec.t.shape[0], 5)[:200]  # controller instants, first 10 s
  states = rec.state(idx)
  v_des = np.float32(sc.sim.operator_v_des)
  acc_one = jax.jit(lambda s, vd, o: jax_acc.compute_command(s, vd, o, sc.vehicle, params).v_cmd)
  mpc_one = jax.jit(lambda s, vd, o, d: mpc.mpc_command(s, vd, d, o, sc.vehicle, sc.mpc).v_cmd)
  rows = []
  for name, one, extra in (("acc", acc_one, ()), ("mpc", mpc_one, (np.float32(0.0),))):
    st0 = jax.tree_util.tree_map(lambda x: x[0], states)
    t0 = time.perf_counter()
    jax.block_until_ready(one(st0, v_des, obs, *extra))
    compile_s = time.perf_counter() - t0
    latency = _median_latency(one, states, v_des, obs, extra)
    axes = (0, None, None) + (None,) * len(extra)
    batched = jax.jit(jax.vmap(one, in_axes=axes))
    jax.block_until_ready(batched(states, v_des, obs, *extra))
    t0 = time.perf_counter()
    jax.block_until_ready(batched(states, v_des, obs, *extra))
    rate = len(idx) / (time.perf_counter() - t0)
    rows.append((name, compile_s, latency, rate))
  print(
    f"paper scenario, {len(idx)} controller instants of the ACC run, jax {jax.__version__}, "
    f"{jax.devices()[0].platform}"
  )
  print(
    f"| controller | compile s | single-step latency (median) | batched steps/s (B = {len(idx)}) |"
  )
  print("|---|---|---|---|")
  for name, compile_s, latency, rate in rows:
    print(f"| {name} | {compile_s:.1f} | {latency * 1e3:.2f} ms | {rate:,.0f} |")
  print(f"MPC / ACC latency ratio: {rows[1][2] / rows[0][2]:.1f}x")


if __name__ == "__main__":
  main()
