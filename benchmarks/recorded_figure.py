"""One recorded CommonRoad scenario with the ACC's closed loop: the scene at one instant (the
lane, the road users now and where the filter's prediction puts them over the horizon, the
ego's tree with its unsafe states) and the speeds over the run.

The ego starts at the planning problem's state, the operator (kind ``lane``) follows the ego
lane's centre line at the recorded start speed (at most ``ACCParams.v_max``), and the run ends
with the recording. Prints the run's contact and speed figures.

  .venv/bin/python benchmarks/recorded_figure.py data/commonroad/USA_US101-3_3_T-1.xml --at 1.5 --out docs/recorded_us101.png
"""

from __future__ import annotations

import argparse
import math

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

import jax_acc  # noqa: E402
from jax_acc.core import collision, prediction  # noqa: E402
from jax_acc.sim import loop, metrics, recorded, traffic  # noqa: E402
from jax_acc.sim.params import SimParams  # noqa: E402
from jax_acc.studies.plots import draw_boxes  # noqa: E402

VEH = jax_acc.VehicleParams.passenger()
PARAMS = jax_acc.ACCParams()


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("scenario")
  ap.add_argument("--at", type=float, default=1.5, help="the instant of the scene panel [s]")
  ap.add_argument("--out", default="docs/recorded_scenario.png")
  args = ap.parse_args(argv)
  rec_sc = recorded.read_scenario(args.scenario)
  setup = recorded.lane_run(rec_sc, float(PARAMS.v_max), SimParams().operator_steer_rate)
  world, duration, v_des = setup.world, setup.duration, setup.v_des
  sim = SimParams(operator_v_des=v_des)
  run = jax.jit(
    lambda w: loop.simulate(
      setup.initial, w, VEH, PARAMS, sim, "acc", duration, operator_model=setup.operator_model
    )
  )
  rec = jax.tree_util.tree_map(np.asarray, run(world))
  m = {k: float(v) for k, v in jax.jit(metrics.closed_loop_metrics)(rec, world, VEH, v_des).items()}
  i = int(np.argmin(np.abs(rec.t - args.at)))
  state = rec.state(i)
  told = traffic.observe(world, jnp.float32(rec.t[i]))
  out = jax_acc.compute_command(state, rec.v_des_link[i], told, VEH, PARAMS)

  fig, (ax, ax_v) = plt.subplots(1, 2, figsize=(14, 6), gridspec_kw=dict(width_ratios=[1.6, 1]))
  ax.plot(*rec_sc.lane.T, color="0.6", lw=1, ls="--", label="ego lane (centre line)")
  ax.plot(rec.x, rec.y, color="tab:blue", lw=1, label="ego path")
  valid = np.asarray(told.valid)
  for tau in (0.5, 1.0, 1.5, 2.0):
    ahead = np.asarray(prediction.boxes_at(told, jnp.float32(tau)))
    draw_boxes(ax, ahead[valid], label=False, facecolor="tab:orange", alpha=0.12)
  draw_boxes(ax, np.asarray(told.boxes)[valid], label=False, facecolor="tab:red", alpha=0.5)
  tree, hits = np.asarray(out.tree), np.asarray(out.collision)
  ax.scatter(tree[..., 0][~hits], tree[..., 1][~hits], s=3, color="tab:green", label="tree: safe")
  ax.scatter(tree[..., 0][hits], tree[..., 1][hits], s=4, color="tab:red", label="tree: unsafe")
  a, b = (float(v) for v in collision.ellipse_semi_axes(VEH, PARAMS))
  ax.add_patch(
    Ellipse(
      (float(state.x), float(state.y)), 2 * a, 2 * b, angle=math.degrees(float(state.theta)),
      fill=False, color="k", label="ego ellipse",
    )
  )  # fmt: skip
  ax.plot([], [], "s", color="tab:red", alpha=0.5, label="road users now")
  ax.plot([], [], "s", color="tab:orange", alpha=0.3, label="their prediction, 0.5-2 s")
  r = 35.0
  ax.set_xlim(float(state.x) - r, float(state.x) + r)
  ax.set_ylim(float(state.y) - 0.6 * r, float(state.y) + 0.6 * r)
  ax.set_aspect("equal")
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
  ax.set_title(
    f"{rec_sc.name} at t = {rec.t[i]:.2f} s: v = {float(state.v):.2f} m/s, "
    f"s_safe = {float(out.s_safe):.2f} m" + (" (fail-safe)" if bool(out.fail_safe) else "")
  )
  ax.legend(loc="upper left", fontsize=7)
  ax_v.plot(rec.t, rec.v, color="tab:blue", label="speed")
  ax_v.plot(rec.t, rec.v_cmd, color="tab:blue", ls=":", label="ACC command")
  ax_v.plot(rec.t, rec.v_des_link, color="k", ls="--", label="desired (operator)")
  ax_v.plot(rec.t, rec.s_safe, color="tab:green", label="s_safe [m]")
  ax_v.axvline(rec.t[i], color="0.6", lw=0.8)
  ax_v.set_xlabel("t [s] (the recording ends the run)")
  ax_v.set_ylabel("m/s, m")
  ax_v.set_title("the ACC's run")
  ax_v.legend(fontsize=7)
  fig.savefig(args.out, dpi=100, bbox_inches="tight")
  print(
    f"{rec_sc.name}: {duration:.2f} s, v_des {v_des:.2f} m/s; collision while moving "
    f"{bool(m['collision_moving'])}, hit while standing {bool(m['collision_standing'])}, "
    f"min clearance {m['min_clearance']:.2f} m, mean v / v_des {m['mean_speed_ratio']:.2f}, "
    f"fail-safe steps {int(m['fail_safe_count'])}; wrote {args.out}"
  )


if __name__ == "__main__":
  main()
