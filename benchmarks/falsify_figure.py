"""One counterexample of a falsification folder (``jax-acc falsify CONFIG --out DIR``), replayed
with the exact filter (``falsify.replay``): the driven path with the body at the contact, the
filter's tree at the critical instant, and the clearance over time.

The critical instant is the last sample before the contact from which a full brake at
``a_min`` (jerk ignored) would still have stopped the car short of the contact point along its
path: after it the contact could not be avoided. The tree is the filter's output there
(``compute_command`` on the recorded state, as the viewer recomputes it).

  .venv/bin/jax-acc falsify falsify/planted_narrow_tree.toml --out runs/planted
  .venv/bin/python benchmarks/falsify_figure.py runs/planted --out docs/falsify_counterexample.png
"""

from __future__ import annotations

import argparse
import math

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

import jax_acc  # noqa: E402
from jax_acc.core import collision  # noqa: E402
from jax_acc.sim import metrics  # noqa: E402
from jax_acc.studies import falsify  # noqa: E402
from jax_acc.studies.plots import draw_boxes  # noqa: E402


def critical_index(rec, hit: int, a_min: float) -> int:
  """The last sample before ``hit`` whose braking distance v^2 / (2 |a_min|) is at most the
  path length left to the contact (0 if none)."""
  step = np.hypot(np.diff(rec.x[: hit + 1]), np.diff(rec.y[: hit + 1]))
  left = np.concatenate([np.cumsum(step[::-1])[::-1], [0.0]])  # path length to the contact
  can_stop = rec.v[: hit + 1] ** 2 / (2 * abs(a_min)) <= left
  return int(np.flatnonzero(can_stop)[-1]) if can_stop.any() else 0


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("results", help="a jax-acc falsify --out folder")
  ap.add_argument("--rank", type=int, default=0, help="the candidate (0: the best)")
  ap.add_argument("--out", default="docs/falsify_counterexample.png")
  args = ap.parse_args(argv)
  space, rows = falsify.load_candidates(args.results)
  c = falsify.replay(args.results, args.rank)
  rec, veh, params = c.record, space.vehicle_params, space.acc
  boxes = np.asarray(c.scenario["obstacles"].boxes)
  hit = int(np.argmax(c.clearance < 0)) if c.collision else int(np.argmin(c.clearance))
  i = critical_index(rec, hit, params.a_min)
  state = jax.tree_util.tree_map(float, rec.state(i))
  obs = jax_acc.Obstacles.from_boxes(boxes, capacity=len(boxes))
  out = jax.jit(jax_acc.compute_command)(state, float(rec.v_des[i]), obs, veh, params)
  tree, unsafe = np.asarray(out.tree), np.asarray(out.collision)

  fig, (ax_p, ax_t, ax_c) = plt.subplots(
    1, 3, figsize=(17, 5.2), gridspec_kw=dict(width_ratios=[1.25, 1.1, 1])
  )
  for ax in (ax_p, ax_t):
    draw_boxes(ax, boxes, label=False, facecolor="tab:red", alpha=0.5)
    ax.plot(rec.x[: hit + 1], rec.y[: hit + 1], color="tab:blue", lw=1.2, label="driven path")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
  every = np.arange(0, hit, 50)
  bodies = np.asarray(metrics.body_box(rec.x[every], rec.y[every], rec.theta[every], veh))
  draw_boxes(ax_p, bodies, label=False, facecolor="none", edgecolor="0.5", alpha=1.0, lw=0.6)
  at_hit = np.asarray(metrics.body_box(rec.x[hit], rec.y[hit], rec.theta[hit], veh))[None]
  draw_boxes(ax_p, at_hit, label=False, facecolor="tab:blue", alpha=0.35)
  ax_p.plot(rec.x[i], rec.y[i], "ko", ms=4, label=f"critical instant, t = {rec.t[i]:.2f} s")
  ax_p.plot([], [], "s", color="tab:red", alpha=0.5, label="box")
  ax_p.plot([], [], "s", color="tab:blue", alpha=0.35, label=f"body at t = {rec.t[hit]:.2f} s")
  ax_p.plot([], [], "s", mfc="none", mec="0.5", label="body every 0.5 s")
  ax_p.set_title(
    f"{space.name}, rank {args.rank}: "
    + (f"contact at {c.collision_time:.2f} s" if c.collision else "no contact")
    + f", min clearance {c.objective:+.3f} m",
    fontsize=10,
  )
  ax_p.set_ylim(min(-4.0, float(rec.y.min()) - 3), max(4.0, float(rec.y.max()) + 3))
  ax_p.legend(fontsize=7, loc="best")

  ax_t.scatter(tree[..., 0][~unsafe], tree[..., 1][~unsafe], s=4, color="tab:green",
               label="tree: safe")  # fmt: skip
  ax_t.scatter(tree[..., 0][unsafe], tree[..., 1][unsafe], s=5, color="tab:red",
               label="tree: colliding")  # fmt: skip
  a, b = (float(v) for v in collision.ellipse_semi_axes(veh, params))
  ax_t.add_patch(
    Ellipse((state.x, state.y), 2 * a, 2 * b, angle=math.degrees(state.theta), fill=False,
            color="k", label="ego ellipse")
  )  # fmt: skip
  ax_t.plot(rec.x[i : hit + 1], rec.y[i : hit + 1], color="tab:blue", lw=2, ls=":",
            label="path after it")  # fmt: skip
  draw_boxes(ax_t, at_hit, label=False, facecolor="none", edgecolor="tab:blue", alpha=1.0)
  ax_t.plot([], [], "s", mfc="none", mec="tab:blue", label=f"body at t = {rec.t[hit]:.2f} s")
  span = np.concatenate([tree[..., :2].reshape(-1, 2), boxes[:, :2], [[state.x, state.y]]])
  lo, hi = span.min(axis=0) - 2.0, span.max(axis=0) + 2.0
  ax_t.set_xlim(lo[0], hi[0])
  ax_t.set_ylim(lo[1], hi[1])
  ax_t.set_title(
    f"tree at t = {rec.t[i]:.2f} s (M = {params.n_branches}, envelope "
    f"{params.ddelta_max:.2f} rad/s): s_safe = {float(out.s_safe):.2f} m, v = {state.v:.2f} m/s",
    fontsize=9,
  )
  ax_t.legend(fontsize=7, loc="lower left")

  ax_c.plot(rec.t, c.clearance, color="tab:blue", label="body-box clearance [m]")
  ax_c.axhline(0.0, color="k", lw=0.8)
  ax_c.axvline(rec.t[i], color="0.5", ls="--", lw=0.8, label="critical instant")
  ax_c.plot(rec.t, rec.v, color="tab:orange", lw=0.9, label="speed [m/s]")
  ax_c.plot(rec.t, np.degrees(rec.delta) / 10, color="tab:purple", lw=0.9,
            label="steering angle [10 deg]")  # fmt: skip
  ax_c.set_ylim(min(-0.5, c.objective - 0.2), max(8.0, float(rec.v.max()) + 1))
  ax_c.set_xlabel("t [s]")
  ax_c.set_title("clearance over the run (below 0: penetration depth; cut at 8 m)", fontsize=10)
  ax_c.legend(fontsize=7, loc="upper center")
  fig.tight_layout()
  fig.savefig(args.out, dpi=100, bbox_inches="tight")
  inputs = ", ".join(f"{n} = {rows[args.rank][n]:.4g}" for n in space.names)
  print(
    f"{space.name} rank {args.rank}: collision {c.collision} at {c.collision_time:.2f} s, "
    f"min clearance {c.objective:+.4f} m; critical instant {rec.t[i]:.2f} s (v = {state.v:.2f} "
    f"m/s, s_safe = {float(out.s_safe):.2f} m, {int(unsafe.any(axis=1).sum())} of "
    f"{params.n_branches} branches colliding); inputs {inputs}; wrote {args.out}"
  )


if __name__ == "__main__":
  main()
