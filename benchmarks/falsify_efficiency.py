"""Closed-loop steps until the first collision: the CEM against Monte-Carlo sampling of the same
space (issue 19, point 5), median over seeds.

Each method runs at most its budget of generations (Monte-Carlo: batches of the same population,
uniform over the same unit cube), stopping at the first generation that holds a collision of the
exact filter; the whole generation counts. A seed that finds none within its budget counts as
infinitely many steps, so a median beyond the budget is a lower bound.

    .venv/bin/python benchmarks/falsify_efficiency.py falsify/planted_rare.toml --seeds 10 --budget 40 --mc-budget 80
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from jax_acc.studies import falsify


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("config")
  parser.add_argument("--seeds", type=int, default=10)
  parser.add_argument("--budget", type=int, default=40, help="CEM generations at most")
  parser.add_argument(
    "--mc-budget", type=int, default=None, help="Monte-Carlo batches at most (default: --budget)"
  )
  parser.add_argument("--population", type=int, help="per generation (default: the config's)")
  parser.add_argument("--methods", nargs="+", default=["cem", "random"])
  parser.add_argument("--out", help="also write the figures to this JSON file")
  args = parser.parse_args()
  space = falsify.load_space(args.config)
  if args.population:
    space = space.replace(search=space.search.replace(population=args.population))
  per_generation = space.search.population * space.steps_per_run
  budgets = dict(cem=args.budget, random=args.budget if args.mc_budget is None else args.mc_budget)
  out = dict(config=args.config, population=space.search.population, load_before=os.getloadavg())
  for method in args.methods:
    steps, seconds, run_steps = [], 0.0, 0
    for seed in range(args.seeds):
      config = space.search.replace(
        method=method, seed=seed, generations=budgets[method], stop_at_collision=True
      )
      t0 = time.perf_counter()
      result = falsify.search(space, config)
      seconds += time.perf_counter() - t0
      run_steps += result.steps
      steps.append(result.steps_to_collision)
      print(
        method, seed, result.steps_to_collision, f"{time.perf_counter() - t0:.1f} s", flush=True
      )
    found = [s for s in steps if s is not None]
    out[method] = dict(
      steps=steps,
      found=len(found),
      median=float(np.median([s if s is not None else np.inf for s in steps])),
      budget_generations=budgets[method],
      budget_steps=budgets[method] * per_generation,
      seconds=seconds,
      steps_per_s=run_steps / seconds,
    )
  out["load_after"] = os.getloadavg()
  print(json.dumps(out, indent=1))
  if args.out:
    with open(args.out, "w") as f:
      json.dump(out, f, indent=1)


if __name__ == "__main__":
  main()
