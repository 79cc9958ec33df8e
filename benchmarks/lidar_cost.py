"""Cost of the lidar pipeline: per controller step, and the closed loop fed by it against the one
fed the true boxes, in the same run (issue 18, point 7).

  .venv/bin/python benchmarks/lidar_cost.py [--scenarios 128] [--family sweeps/lidar_in_envelope.toml]

Scenarios of the family (both vehicles, 1,080 beams), batched by ``vmap`` on the CPU devices of
one process: (1) ``pipeline.step`` alone (scan, clusters, memory) on the scenarios' start states;
(2) the ACC's closed loop with and without the ``perception_model``, the same scenes, steps/s
counted in controller steps; and fed the true boxes padded with empty slots to the memory's
capacity (the filter's cost of the slots the memory tells it, without the pipeline). Times are the best of 3 after a warm-up call (compile excluded).
Writes ``benchmarks/results/lidar_cost.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jax_acc.core.datatypes import State
from jax_acc.sim import loop, pipeline
from jax_acc.studies import families, sweep


def _best(fn, *args, repeats=3):
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return min(times)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--family", default="sweeps/lidar_in_envelope.toml")
  ap.add_argument("--scenarios", type=int, default=128)
  ap.add_argument("--out", default="benchmarks/results/lidar_cost.json")
  args = ap.parse_args()
  fam = families.load_family(args.family)
  n = args.scenarios
  scenes = jax.jit(jax.vmap(lambda i: families.scenario(fam, i)))(jnp.arange(n, dtype=jnp.int32))

  def one_step(sc):
    held = pipeline.start(sc["perception"], sc["initial"])
    told, _ = pipeline.step(
      sc["perception"], held, sc["obstacles"], State(v=sc["initial"].v), 0.0, 0
    )
    return told.boxes

  step = jax.jit(jax.vmap(one_step))
  t_step = _best(step, scenes)

  slots = scenes["perception"].memory.capacity  # the boxes the memory tells the filter

  def run(sc, fed):
    if fed == "box_padded":  # the true boxes in as many slots as the memory tells
      ob = sc["obstacles"]
      pad = slots - ob.boxes.shape[0]
      boxes = jnp.concatenate([ob.boxes, jnp.tile(ob.boxes[:1], (pad, 1))])
      valid = jnp.concatenate([ob.valid, jnp.zeros((pad,), bool)])
      sc = dict(sc, obstacles=dataclasses.replace(ob, boxes=boxes, valid=valid))
    if fed != "lidar":
      sc = dict(sc, perception=None)
    return sweep.closed_loop(fam, "acc", sc).v

  periods = round(fam.duration / loop.CONTROLLER_DT)
  t_lidar = _best(jax.jit(jax.vmap(lambda sc: run(sc, "lidar"))), scenes, repeats=1)
  t_box = _best(jax.jit(jax.vmap(lambda sc: run(sc, "box"))), scenes, repeats=1)
  t_padded = _best(jax.jit(jax.vmap(lambda sc: run(sc, "box_padded"))), scenes, repeats=1)
  out = dict(
    family=fam.name,
    scenarios=n,
    devices=str(jax.devices()[0].platform),
    pipeline_us_per_scenario_step=1e6 * t_step / n,
    box_steps_per_s=n * periods / t_box,
    lidar_steps_per_s=n * periods / t_lidar,
    ratio=t_box / t_lidar,
    memory_slots=slots,
    box_padded_steps_per_s=n * periods / t_padded,
    ratio_padded=t_padded / t_lidar,
  )
  print(json.dumps(out, indent=1))
  Path(args.out).parent.mkdir(parents=True, exist_ok=True)
  Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
  main()
