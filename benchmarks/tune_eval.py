"""Held-out evaluation of tuned ACCParams against the defaults, with the exact filter.

    .venv/bin/python benchmarks/tune_eval.py sweeps/tuned_default.json

Both parameter sets run the same scenarios (``jax_acc.sim.loop.simulate`` vmapped, sharded over the
CPU's cores): the tuning config's held-out scenarios (its family, duration and seed), and
longer runs of ``sweeps/tune_heldout_long.toml``. Prints the objective's terms, collisions and
fail-safe steps per set, and the paired difference.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jax_acc.core.params import ACCParams, load_acc_params
from jax_acc.studies import families, tuning


def _row(name, ev):
  terms = " | ".join(f"{np.mean(ev[k]):.4f}" for k in tuning.TERMS)
  return (
    f"| {name} | {terms} | {int(np.sum(ev['collision']))}/{len(ev['total'])} | "
    f"{np.mean(ev['fail_safe_steps']):.2f} |"
  )


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("params", help="tuned ACCParams file")
  parser.add_argument("--config", default="sweeps/tune_default.toml")
  parser.add_argument("--long", default="sweeps/tune_heldout_long.toml")
  parser.add_argument("--long-scenarios", type=int, default=256)
  args = parser.parse_args(argv)
  config, family, _ = tuning.load_config(args.config)
  tuned = load_acc_params(args.params)
  sets = [("held-out", family, config.held_out_seed, config.held_out_scenarios)]
  long = families.load_family(args.long)
  sets.append((f"long ({long.name})", long, long.seed, args.long_scenarios))
  print(f"{len(jax.local_devices())} devices; objective weights {config.objective}")
  for label, fam, seed, count in sets:
    batch = tuning.scenarios(fam, seed, count)
    run = tuning.sharded_evaluate(fam.duration, config.objective)
    out = {}
    for name, params in (("default", ACCParams()), ("tuned", tuned)):
      params = jax.tree_util.tree_map(lambda x: np.float32(x), params)
      out[name] = {k: np.asarray(v) for k, v in run(params, batch).items()}
    print(
      f"\n{label}: {count} scenarios of {fam.name}, seed {seed}, {fam.duration:g} s, exact filter"
    )
    print("| parameters | " + " | ".join(tuning.TERMS) + " | collisions | fail-safe steps |")
    print("|---" * (len(tuning.TERMS) + 3) + "|")
    for name in ("default", "tuned"):
      print(_row(name, out[name]))
    diff = out["tuned"]["total"] - out["default"]["total"]
    print(
      f"paired difference tuned - default: {diff.mean():+.4f} (standard error "
      f"{diff.std(ddof=1) / np.sqrt(len(diff)):.4f}); tuned better on "
      f"{100 * np.mean(diff < 0):.1f} %, worse on {100 * np.mean(diff > 0):.1f} %"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
