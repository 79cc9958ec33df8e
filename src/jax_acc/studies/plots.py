"""Figures like the paper's: closed-loop comparison (its Fig. 3) and a one-instant snapshot
(its Fig. 2). matplotlib with the Agg backend; every function writes one PNG."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

from jax_acc.core import collision

__all__ = ["plot_runs", "plot_snapshot"]

_COLOURS = {"acc": "tab:blue", "mpc": "tab:orange", "none": "tab:grey"}


def _draw_boxes(ax, boxes, label=True, **style):
  for k, (x, y, yaw, length, width) in enumerate(np.asarray(boxes)):
    corner = np.array([x, y]) + np.array(
      [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    ) @ np.array([-length / 2, -width / 2])
    ax.add_patch(
      Rectangle(
        corner,
        length,
        width,
        angle=math.degrees(yaw),
        **({"facecolor": "tab:red", "alpha": 0.35} | style),
      )
    )
    if label:
      ax.annotate(str(k + 1), (x, y), ha="center", va="center", fontsize=8)


def plot_runs(runs: dict, boxes, path, title="closed loop"):
  """xy trajectories with obstacles and the reference; speed and steering over time.

  Args:
    runs: controller name -> ``simulate``'s Record (numpy arrays).
    boxes: (K, 5) valid obstacles.
  """
  fig = plt.figure(figsize=(10, 8), constrained_layout=True)
  grid = fig.add_gridspec(3, 1, height_ratios=[1.2, 1, 1])
  ax = fig.add_subplot(grid[0])
  _draw_boxes(ax, boxes)
  x_end = max(float(np.max(r.x)) for r in runs.values())
  ax.plot(
    [0, max(x_end, float(np.max(np.asarray(boxes)[:, 0])) + 5)],
    [0, 0],
    "k--",
    lw=0.8,
    label="operator reference",
  )
  order = sorted(runs, key=lambda n: n != "none")  # pass-through underneath
  for name in order:
    rec = runs[name]
    ax.plot(rec.x, rec.y, color=_COLOURS.get(name), label=name, lw=1.5)
    ax.plot(rec.x[-1:], rec.y[-1:], "o", color=_COLOURS.get(name), ms=4)
  ax.set_aspect("equal")
  ax.set_ylim(-8, 8)
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
  ax.set_title(title)
  ax.legend(loc="upper right", fontsize=8)
  ax_v = fig.add_subplot(grid[1])
  ax_d = fig.add_subplot(grid[2], sharex=ax_v)
  for name, rec in runs.items():
    c = _COLOURS.get(name)
    ax_v.plot(rec.t, rec.v, color=c, label=f"{name} actual")
    ax_v.plot(rec.t, rec.v_des, color=c, ls=":", label=f"{name} desired")
    ax_d.plot(rec.t, np.degrees(rec.delta), color=c, label=f"{name} actual")
    ax_d.plot(rec.t, np.degrees(rec.delta_op), color=c, ls=":", label=f"{name} operator")
  ax_v.set_ylabel("speed [m/s]")
  ax_d.set_ylabel("steering [deg]")
  ax_d.set_xlabel("t [s]")
  ax_v.legend(fontsize=7, ncol=3)
  ax_d.legend(fontsize=7, ncol=3)
  fig.savefig(path, dpi=110)
  plt.close(fig)


def plot_snapshot(out, state, v_des, boxes, veh, params, path, title="filter snapshot"):
  """The tree with safe and unsafe states, the ego ellipse at the first colliding state; speeds
  and steering over progress with v_des, s_safe and the optimised profile; the acceleration
  diagram with its limits.

  Args:
    out: FilterOutput of one scene (numpy-convertible).
    state: the State it was computed for.
    boxes: (K, 5) valid obstacles.
  """
  tree = np.asarray(out.tree)
  hits = np.asarray(out.collision)
  fig = plt.figure(figsize=(10, 10), constrained_layout=True)
  grid = fig.add_gridspec(3, 2, height_ratios=[1.3, 1, 1])
  ax = fig.add_subplot(grid[0, :])
  _draw_boxes(ax, boxes)
  for m in range(tree.shape[0]):
    ax.plot(tree[m, :, 0], tree[m, :, 1], color="0.7", lw=0.6, zorder=1)
  safe = ~hits
  ax.scatter(tree[..., 0][safe], tree[..., 1][safe], s=4, color="tab:green", label="safe", zorder=2)
  ax.scatter(tree[..., 0][hits], tree[..., 1][hits], s=6, color="tab:red", label="unsafe", zorder=2)
  a, b = (float(v) for v in collision.ellipse_semi_axes(veh, params))
  first = [(m, int(np.argmax(hits[m]))) for m in range(hits.shape[0]) if hits[m].any()]
  if first:
    m, n = min(first, key=lambda mn: mn[1])
    x, y, th = tree[m, n, :3]
    ax.add_patch(
      Ellipse(
        (x, y),
        2 * a,
        2 * b,
        angle=math.degrees(th),
        fill=False,
        color="tab:red",
        lw=1.2,
        label="ego ellipse at first collision",
      )
    )
  ax.add_patch(
    Ellipse(
      (float(state.x), float(state.y)),
      2 * a,
      2 * b,
      angle=math.degrees(float(state.theta)),
      fill=False,
      color="k",
      lw=1.0,
      label="ego ellipse now",
    )
  )
  span = np.ptp(tree[..., 0]) + 2 * a
  ax.set_xlim(float(state.x) - a - 1, float(state.x) + max(span, 10))
  ax.set_aspect("equal")
  ax.set_title(
    f"{title}: v = {float(state.v):.2f} m/s, v_cmd = {float(out.v_cmd):.2f} m/s, "
    f"s_safe = {float(out.s_safe):.2f} m" + (" (fail-safe)" if out.fail_safe else "")
  )
  ax.legend(loc="upper left", fontsize=7)

  progress_tree = np.concatenate(
    [[0.0], np.cumsum(np.hypot(np.diff(tree[0, :, 0]), np.diff(tree[0, :, 1])))]
  )
  ax_v = fig.add_subplot(grid[1, :])
  ax_v.plot(progress_tree, tree[0, :, 4], color="0.5", label="tree speed")
  ax_v.plot(
    np.asarray(out.progress),
    np.asarray(out.velocity),
    color="tab:blue",
    lw=2,
    label="optimised profile",
  )
  ax_v.axhline(float(v_des), color="k", ls=":", label="v_des")
  ax_v.axvline(float(out.s_safe), color="tab:red", ls="--", label="s_safe")
  ax_v.set_xlabel("progress [m]")
  ax_v.set_ylabel("speed [m/s]")
  ax_v.legend(fontsize=7)
  ax_d = fig.add_subplot(grid[2, 0])
  for m in range(tree.shape[0]):
    ax_d.plot(progress_tree, np.degrees(tree[m, :, 3]), color="0.7", lw=0.6)
  kappa = np.asarray(out.kappa_crit)
  delta_crit = np.degrees(
    np.arctan(np.tan(np.arcsin(np.clip(kappa * veh.lr, -1, 1))) * (veh.lf + veh.lr) / veh.lr)
  )
  ax_d.plot(progress_tree, delta_crit, color="tab:red", lw=1.5, label="critical")
  ax_d.set_xlabel("progress [m]")
  ax_d.set_ylabel("steering [deg]")
  ax_d.legend(fontsize=7)
  ax_g = fig.add_subplot(grid[2, 1])
  a_long = np.asarray(out.acceleration)
  a_lat = kappa * np.asarray(out.velocity) ** 2
  ax_g.plot(a_lat, a_long, "o-", ms=2, color="tab:blue", label="plan")
  ax_g.plot(a_lat[:1], a_long[:1], "ks", label="now")
  ax_g.axhline(float(params.a_min), color="tab:red", ls="--", lw=0.8)
  ax_g.axhline(float(params.a_max), color="tab:red", ls="--", lw=0.8, label="a limits (soft)")
  for sgn in (-1, 1):
    ax_g.axvline(sgn * float(params.a_lat_max), color="tab:purple", ls="--", lw=0.8)
  ax_g.set_xlabel("lateral acceleration [m/s^2]")
  ax_g.set_ylabel("longitudinal acceleration [m/s^2]")
  ax_g.legend(fontsize=7)
  fig.savefig(path, dpi=110)
  plt.close(fig)
