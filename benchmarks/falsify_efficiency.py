"""Closed-loop steps until the first collision: the CEM against Monte-Carlo sampling of the same
space (issue 19, point 5), median over seeds.

    .venv/bin/python benchmarks/falsify_efficiency.py falsify/planted_narrow_tree.toml --seeds 10
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from jax_acc.studies import falsify


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("config")
  parser.add_argument("--seeds", type=int, default=10)
  parser.add_argument("--budget", type=int, default=40, help="generations / batches at most")
  args = parser.parse_args()
  space = falsify.load_space(args.config)
  out = {}
  for method in ("cem", "random"):
    steps = []
    for seed in range(args.seeds):
      config = space.search.replace(
        method=method, seed=seed, generations=args.budget, stop_at_collision=True
      )
      result = falsify.search(space, config)
      steps.append(result.steps_to_collision)
      print(method, seed, result.steps_to_collision, flush=True)
    found = [s for s in steps if s is not None]
    out[method] = dict(
      steps=steps,
      found=len(found),
      median=float(np.median([s if s is not None else np.inf for s in steps])),
    )
  out["budget_steps"] = args.budget * space.search.population * space.steps_per_run
  print(json.dumps(out, indent=1))


if __name__ == "__main__":
  main()
