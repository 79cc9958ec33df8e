"""The safety-margin table (issue 19, point 4): deviations from the filter's assumptions, one at a
time from the shipped filter of a falsification config, each searched by the CEM within the same
budget; per row whether a collision was found (confirmed with the exact filter), the controller
steps until the first, and the best clearance found.

The deviations: the operator's steering rate beyond the tree's envelope ``ddelta_max`` up to the
plant's limit (``[steering] rate``, x ddelta_max), fewer tree branches M, the exact collision
test instead of the shipped point test, boxes smaller than the point test's spacing, two
together, and a narrower envelope with the operator still up to the plant's limit.

    .venv/bin/python benchmarks/falsify_margins.py falsify/in_envelope.toml --generations 16
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from jax_acc.studies import falsify

#: (family, deviation, the Space changes): acc fields, the steering rate bound, box sizes.
ROWS = (
  ("shipped", "none (M = 17, rate <= 1.0 x envelope, point test)", {}),
  ("steering rate", "rate <= 1.1 x envelope", dict(rate=1.1)),
  ("steering rate", "rate <= 1.25 x envelope", dict(rate=1.25)),
  ("steering rate", "rate <= 1.5 x envelope (the plant's 90 deg/s)", dict(rate=1.5)),
  ("branches", "M = 9", dict(n_branches=9)),
  ("branches", "M = 5", dict(n_branches=5)),
  ("branches", "M = 3", dict(n_branches=3)),
  ("collision test", "exact instead of point", dict(collision_test="exact")),
  ("collision test", "point test, boxes 0.05-0.3 m", dict(size=(0.05, 0.3))),
  (
    "collision test",
    "exact test, boxes 0.05-0.3 m",
    dict(size=(0.05, 0.3), collision_test="exact"),
  ),
  ("combined", "M = 3 and rate <= 1.5 x envelope", dict(n_branches=3, rate=1.5)),
  # A narrower envelope, the operator still up to the plant's limit: larger ratios.
  ("envelope", "envelope 30 deg/s, rate <= 3 x (90 deg/s)", dict(ddelta_max=30.0, rate=3.0)),
  ("envelope", "envelope 0.3 rad/s, rate <= 5 x (86 deg/s)", dict(ddelta_max=0.3, rate=5.0)),
  (
    "envelope",
    "M = 3, envelope 30 deg/s, rate <= 3 x (90 deg/s)",
    dict(n_branches=3, ddelta_max=30.0, rate=3.0),
  ),
)


def variant(space: falsify.Space, changes: dict) -> falsify.Space:
  """``space`` with one row's changes (``ddelta_max`` in deg/s, except 0.3: rad/s)."""
  acc = {k: v for k, v in changes.items() if k in ("n_branches", "collision_test")}
  if "ddelta_max" in changes:
    d = changes["ddelta_max"]
    acc["ddelta_max"] = d if d < 1.0 else math.radians(d)
  ranges = dict(space.ranges)
  if "rate" in changes:
    ranges["rate"] = (-changes["rate"], changes["rate"])
  if "size" in changes:
    ranges["length"] = ranges["width"] = changes["size"]
  return space.replace(acc=space.acc.replace(**acc), ranges=ranges)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("config")
  parser.add_argument("--generations", type=int, default=16, help="CEM generations (budget)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--rows", type=int, nargs="+", help="only these rows (0-based)")
  parser.add_argument("--out", help="also write the rows to this JSON file")
  args = parser.parse_args()
  base = falsify.load_space(args.config)
  config = base.search.replace(
    method="cem", seed=args.seed, generations=args.generations, stop_at_collision=True
  )
  budget = args.generations * config.population * base.steps_per_run
  print(f"load before {os.getloadavg()}; budget {budget:,} controller steps per row", flush=True)
  rows, start = [], time.perf_counter()
  chosen = [ROWS[i] for i in args.rows] if args.rows else ROWS
  for family, deviation, changes in chosen:
    space = variant(base, changes)
    t0 = time.perf_counter()
    result = falsify.search(space, config)
    x = np.asarray(space.inputs(result.u[0].astype(np.float32)))
    c = falsify.confirm(space, x)
    rows.append(
      dict(
        family=family,
        deviation=deviation,
        collision=c.collision,
        steps_to_collision=result.steps_to_collision,
        steps=result.steps,
        best_clearance=c.objective,
        inputs={n: float(v) for n, v in zip(space.names, x)},
        seconds=time.perf_counter() - t0,
      )
    )
    print(json.dumps(rows[-1]), flush=True)
  print(f"\n{time.perf_counter() - start:.0f} s in all; load after {os.getloadavg()}\n")
  print(
    "| family | deviation | collision within the budget | steps to the first | best clearance |"
  )
  print("|---|---|---|---|---|")
  for r in rows:
    first = "-" if r["steps_to_collision"] is None else f"{r['steps_to_collision']:,}"
    found = "yes" if r["collision"] else "none"
    print(
      f"| {r['family']} | {r['deviation']} | {found} | {first} | {r['best_clearance']:+.3f} m |"
    )
  if args.out:
    with open(args.out, "w") as f:
      json.dump(dict(budget_steps=budget, rows=rows), f, indent=1)


if __name__ == "__main__":
  main()
