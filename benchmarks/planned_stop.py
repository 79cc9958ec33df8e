"""The end of an approach, with the paper's plan and with ``ACCParams.stop_margin`` and
``progress_memory``: speed, acceleration (50 ms means) and ``s_safe`` over the last seconds
before standstill, and a table of the run's figures by phase.

The scene is the one of tests/sim/test_planned_stop.py: the passenger car at 5 m/s on a straight
road toward a box across the lane. Each variant is ``MARGIN`` or ``MARGIN:MEMORY`` (memory
``none``, the default, or ``travel``). Writes a figure (default docs/planned_stop.png) and
prints a markdown table.

  .venv/bin/python benchmarks/planned_stop.py --variants 0 0.3 0.3:travel --out docs/planned_stop.png
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import jax_acc
from jax_acc.core.datatypes import Obstacles, State
from jax_acc.sim import loop as simulation
from jax_acc.sim import metrics
from jax_acc.sim.params import SimParams

BOX = np.array([[40.0, 0.0, 0.0, 2.0, 4.0]])  # across the lane, its face at 39 m
VEH = jax_acc.VehicleParams.passenger()


def parse_variant(text):
  """``"0.3"`` or ``"0.3:travel"`` -> (margin, memory)."""
  margin, _, memory = text.partition(":")
  return float(margin), memory or "none"


def label(margin, memory):
  if margin == 0 and memory == "none":
    return "paper (stop_margin 0)"
  name = f"stop_margin {margin:g} m"
  return name if memory == "none" else f"{name}, progress_memory {memory}"


def run(variants, speed=5.0, duration=12.0):
  """{(margin, memory): (record of numpy arrays, metrics dict)}; one compiled program per
  memory (the margin is a traced leaf)."""
  obstacles = Obstacles.from_boxes(BOX, capacity=2)
  sim = SimParams(operator_v_des=speed)
  program = jax.jit(
    lambda p: simulation.simulate(State(v=speed), obstacles, VEH, p, sim, "acc", duration)
  )
  out = {}
  for m, memory in variants:
    rec = program(jax_acc.ACCParams(stop_margin=m, progress_memory=memory))
    figures = metrics.closed_loop_metrics(rec, obstacles, VEH, speed)
    out[(m, memory)] = (
      jax.tree_util.tree_map(np.asarray, rec),
      {k: float(v) for k, v in figures.items()},
    )
  return out


def plot(results, path, before=3.0, after=1.0):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
  colours = ("tab:orange", "tab:blue", "tab:green", "tab:purple")
  for ((margin, memory), (rec, figures)), colour in zip(results.items(), colours):
    stop = figures["stop_time"] if np.isfinite(figures["stop_time"]) else rec.t[-1]
    t5 = rec.t[4::5] - stop
    keep = (t5 >= -before) & (t5 <= after)
    a_mean = rec.a.reshape(-1, 5).mean(axis=1)
    fail = rec.fail_safe[4::5]
    name = label(margin, memory)
    series = (rec.v[4::5], a_mean, rec.s_safe[4::5])
    for ax, y in zip(axes, series):
      ax.plot(t5[keep], y[keep], color=colour, label=name)
      ax.scatter(t5[keep & fail], y[keep & fail], color=colour, marker="x", s=18)
  axes[0].set_ylabel("speed [m/s]")
  axes[1].set_ylabel("acceleration,\n50 ms mean [m/s²]")
  axes[1].axhline(-3.5, color="grey", lw=0.8, ls="--")
  axes[1].text(-before, -3.4, "a_min", color="grey", fontsize=8)
  axes[2].set_ylabel("s_safe [m]")
  axes[2].axhline(0.1, color="grey", lw=0.8, ls="--")
  axes[2].text(-before, 0.13, "s_safe_min", color="grey", fontsize=8)
  axes[2].set_xlabel("time from the first standstill [s]   (x: fail-safe step)")
  axes[0].legend()
  axes[0].set_title("Straight approach at 5 m/s to a box across the lane")
  fig.tight_layout()
  fig.savefig(path, dpi=110)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--variants", nargs="+", default=["0", "0.3", "0.3:travel"])
  parser.add_argument("--out", default="docs/planned_stop.png")
  args = parser.parse_args(argv)
  results = run([parse_variant(v) for v in args.variants])
  plot(results, args.out)
  keys = (
    "stop_time",
    "stop_distance",
    "fail_safe_count",
    "fail_safe_no_room",
    "fail_safe_qp",
    "plan_peak_decel",
    "plan_peak_jerk",
    "fail_safe_peak_decel",
    "fail_safe_peak_jerk",
    "min_clearance",
  )
  print("| stop_margin [m] | progress_memory | " + " | ".join(keys) + " |")
  print("|---" * (len(keys) + 2) + "|")
  for (margin, memory), (_, figures) in results.items():
    row = " | ".join(f"{figures[k]:.3g}" for k in keys)
    print(f"| {margin:g} | {memory} | {row} |")
  print(f"\nfigure: {args.out}")


if __name__ == "__main__":
  main()
