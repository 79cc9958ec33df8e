"""A family's scenes, run with other ACCParams than the ones that placed them.

A family places its first obstacle beyond the tree's reach of its own ACCParams (the start
distance grows with ``horizon``, ``jax_acc.studies.families``), so sweeping a family whose
``[acc]`` table changes the horizon sweeps other scenes. This script keeps the scenes of the
family as given and runs the closed loops (and the ``start_plan_decel`` label) with the family's
ACCParams changed by ``--set FIELD=VALUE``; the output folder is a normal sweep folder (rows,
summary, plots), but ``jax-acc sweep`` cannot resume or replay it (its meta.json holds the
changed parameters, its family file the original ones).

  .venv/bin/python benchmarks/sweep_other_filter.py FAMILY.toml --out DIR --set horizon=4.0 \
    --set n_steps=80
"""

from __future__ import annotations

import argparse
import dataclasses

from jax_acc.core.params import ACCParams
from jax_acc.studies import families, sweep


def parse_setting(text: str) -> tuple[str, object]:
  """``FIELD=VALUE`` -> (field, value of the field's type)."""
  name, _, value = text.partition("=")
  fields = {f.name: f for f in dataclasses.fields(ACCParams)}
  if name not in fields:
    raise argparse.ArgumentTypeError(f"{name!r} is not an ACCParams field")
  kind = type(getattr(ACCParams(), name))
  return name, kind(value)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  ap.add_argument("family")
  ap.add_argument("--out", required=True)
  ap.add_argument("--set", type=parse_setting, action="append", default=[], dest="settings")
  args = ap.parse_args()
  fam = families.load_family(args.family)
  scene_acc = fam.acc
  run_acc = fam.acc.replace(**dict(args.settings))

  def scenario_run(family, controller, index):
    sc = families.scenario(family.replace(acc=scene_acc), index)
    return sc, sweep.closed_loop(family, controller, sc)

  sweep._scenario_run = scenario_run  # the sweep's one hook: which scenes, which filter
  sweep.run_sweep(fam.replace(acc=run_acc), args.out)


if __name__ == "__main__":
  main()
