"""The batched filter under plain ``jax.jit`` on a batch sharded over 2 CPU devices, against one
device: does the batch stay sharded through the kernels' custom calls?

``jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))`` at B = 10,000 of
the throughput scenes (``benchmarks/throughput.py``'s ``make_scenes``), the default ACCParams
(both CPU kernels), compiled twice: for inputs on one device, and for inputs placed with a
``NamedSharding`` splitting the batch over a 2-device mesh (``--xla_force_host_platform_device
_count=2``), no ``shard_map``: XLA's partitioner alone. Three variants: ``full`` (the whole
``FilterOutput``, the tree and collision matrix written by the first-collision kernel),
``full_xla_tree`` (the same outputs, the tree and matrix built by XLA beside the kernel, as
before) and ``sweep`` (v_cmd, a_cmd, s_safe, fail_safe); the run also gives each full variant's
speed against the sweep outputs' on the same placement (``ratio_full_over_sweep``). Every program is compiled
first, then timed in interleaved rounds (one call each per round, median). The run also reports
whether the sharded program's HLO holds an all-gather, where its outputs lie, and whether its
outputs equal one device's on each half of the batch, bit for bit (XLA's float32 round-off may
depend on a call's batch size, so the whole batch on one device is compared within tolerance:
the largest difference of v_cmd is printed). Load: the run samples /proc/stat (``foreign
cores``, other processes' use of the machine while it timed).

Run (from the repository root; about 1 min)::

    .venv/bin/python benchmarks/sharded_throughput.py            # B = 10,000, 7 rounds
    .venv/bin/python benchmarks/sharded_throughput.py --batch 2000 --rounds 3

It prints a markdown table and writes benchmarks/results/sharded_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
os.environ["XLA_FLAGS"] = (
  os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
).strip()

import throughput  # noqa: E402  (the scenes, the load meter, interleaved timing)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--batch", type=int, default=10_000)
  ap.add_argument("--rounds", type=int, default=7)
  ap.add_argument("--out", type=Path, default=HERE / "results" / "sharded_throughput.json")
  args = ap.parse_args(argv)

  import jax
  from jax.sharding import Mesh, NamedSharding, PartitionSpec

  import jax_acc

  assert len(jax.devices()) == 2, jax.devices()
  jax.config.update("jax_enable_compilation_cache", False)
  veh, params = jax_acc.VehicleParams(), jax_acc.ACCParams()
  batched = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  from jax_acc.kernels import first_collision

  def xla_tree(s, vd, o):
    """The full outputs with the tree and the collision matrix from XLA (``tree.build_tree``,
    ``collision.collision_matrix``), as before the kernel wrote them: its second handler
    reported unavailable while tracing."""
    load, first_collision.FULL_KERNEL.load = first_collision.FULL_KERNEL.load, lambda: (False, "")
    try:
      return batched(s, vd, o, veh, params)
    finally:
      first_collision.FULL_KERNEL.load = load

  variants = dict(
    full=lambda s, vd, o: batched(s, vd, o, veh, params),
    full_xla_tree=xla_tree,
    sweep=lambda s, vd, o: (lambda out: (out.v_cmd, out.a_cmd, out.s_safe, out.fail_safe))(
      batched(s, vd, o, veh, params)
    ),
  )
  sc = throughput.make_scenes(args.batch, 0)
  scenes = throughput._to_pytrees(sc)
  mesh = Mesh(np.array(jax.devices()), ("batch",))
  places = dict(one=jax.devices()[0], two=NamedSharding(mesh, PartitionSpec("batch")))
  inputs = {k: jax.device_put(scenes, p) for k, p in places.items()}
  compiled, compile_s, checks = {}, {}, {}
  for variant, fn in variants.items():
    for place in places:
      t0 = time.perf_counter()
      compiled[variant, place] = jax.jit(fn).lower(*inputs[place]).compile()
      compile_s[f"{variant}/{place}"] = time.perf_counter() - t0
    hlo = compiled[variant, "two"].as_text()
    out_two = compiled[variant, "two"](*inputs["two"])
    out_one = compiled[variant, "one"](*inputs["one"])
    leaves_two = jax.tree_util.tree_leaves(out_two)
    half = args.batch // 2
    halves = [
      jax.jit(fn)(*jax.device_put(throughput._to_pytrees(sc, lo, lo + half), jax.devices()[0]))
      for lo in (0, half)
    ]
    cat = [
      np.concatenate([np.asarray(a), np.asarray(b)])
      for a, b in zip(*map(jax.tree_util.tree_leaves, halves))
    ]
    v_two = np.asarray(leaves_two[0])
    checks[variant] = dict(
      all_gather_in_hlo="all-gather" in hlo,
      collectives_in_hlo=sorted(
        {op for op in ("all-gather", "all-reduce", "all-to-all", "collective-permute") if op in hlo}
      ),
      outputs_sharded=all(
        getattr(x.sharding, "spec", None) == PartitionSpec("batch") for x in leaves_two
      ),
      equal_to_halves_on_one_device=all(
        np.array_equal(np.asarray(a), b, equal_nan=True) for a, b in zip(leaves_two, cat)
      ),
      v_cmd_max_diff_to_one_device=float(
        np.max(np.abs(v_two - np.asarray(jax.tree_util.tree_leaves(out_one)[0])))
      ),
    )
    del out_two, out_one, halves
  calls = {
    f"{v}/{p}": (lambda c=compiled[v, p], a=inputs[p]: c(*a)) for v in variants for p in places
  }
  for call in calls.values():
    jax.block_until_ready(call())  # a first call each, untimed
  timed = throughput._interleaved(jax, calls, args.rounds)
  rate = {k: args.batch / t["median_s"] for k, t in timed.items()}
  commit = subprocess.run(
    ["git", "describe", "--always", "--dirty", "--abbrev=7"],
    cwd=HERE,
    capture_output=True,
    text=True,
  ).stdout.strip()
  result = dict(
    batch=args.batch,
    rounds=args.rounds,
    commit=commit,
    machine=dict(
      cpu=platform.processor() or platform.machine(),
      cores=os.cpu_count(),
      python=platform.python_version(),
      jax=jax.__version__,
    ),
    scenes_per_s=rate,
    ratio_two_over_one={v: rate[f"{v}/two"] / rate[f"{v}/one"] for v in variants},
    ratio_full_over_sweep={
      f"{v}/{p}": rate[f"{v}/{p}"] / rate[f"sweep/{p}"]
      for v in ("full", "full_xla_tree")
      for p in places
    },
    compile_s=compile_s,
    timings=timed,
    checks=checks,
  )
  args.out.parent.mkdir(parents=True, exist_ok=True)
  args.out.write_text(json.dumps(result, indent=1))
  print(f"B = {args.batch:,}, {args.rounds} interleaved rounds, at {commit}")
  print(
    "| variant | 1 device [scenes/s] | 2 devices, jit on sharded inputs [scenes/s] | ratio |"
    " all-gather in HLO | outputs sharded | = halves on 1 device | foreign cores |"
  )
  print("|---|---|---|---|---|---|---|---|")
  for v in variants:
    c = checks[v]
    foreign = max(timed[f"{v}/{p}"]["foreign_cores"] for p in places)
    print(
      f"| {v} | {rate[f'{v}/one']:,.0f} | {rate[f'{v}/two']:,.0f} | "
      f"{result['ratio_two_over_one'][v]:.2f} | {c['all_gather_in_hlo']} | "
      f"{c['outputs_sharded']} | {c['equal_to_halves_on_one_device']} | {foreign:.2f} |"
    )
  for v in ("full", "full_xla_tree"):
    ratio = result["ratio_full_over_sweep"]
    print(f"{v} / sweep outputs: {ratio[f'{v}/one']:.2f} on 1 device, {ratio[f'{v}/two']:.2f} on 2")
  print(
    f"v_cmd, 2 devices vs the whole batch on 1: max |diff| "
    f"{max(c['v_cmd_max_diff_to_one_device'] for c in checks.values()):.2e} m/s"
  )
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
