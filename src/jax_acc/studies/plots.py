"""Figures like the paper's: closed-loop comparison (its Fig. 3) and a one-instant snapshot
(its Fig. 2). matplotlib with the Agg backend; every function writes one PNG."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse, Rectangle  # noqa: E402

from jax_acc.core import collision

if TYPE_CHECKING:
  from jax_acc.core.datatypes import FilterOutput, State
  from jax_acc.core.params import ACCParams, VehicleParams
  from jax_acc.sim.loop import Record

__all__ = ["plot_runs", "plot_snapshot", "first_collisions", "record_arrays", "draw_boxes"]

_COLOURS = {"acc": "tab:blue", "mpc": "tab:green", "none": "tab:orange"}
_STYLES = {"acc": "-", "mpc": "-.", "none": "--"}


def draw_boxes(ax, boxes, label=True, **style):
  """Draws boxes (K, 5) ``[x, y, yaw, length, width]`` on a matplotlib axes as rectangles
  (default red, translucent; ``style`` overrides), numbered where ``label``."""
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


def record_arrays(rec: Record) -> Record:
  """``simulate``'s Record with every field a numpy array (plotting indexes it on the host)."""
  return jax.tree_util.tree_map(np.asarray, rec)


def first_collisions(
  runs: dict[str, Record], boxes: np.ndarray, vehicle: VehicleParams
) -> dict[str, int]:
  """``{controller: plant-step index of the first body-obstacle overlap}`` for the runs of
  ``runs`` that collide (``jax_acc.sim.metrics.body_collisions``)."""
  from jax_acc.sim import metrics

  boxes = np.asarray(boxes, np.float32)
  valid = np.ones(len(boxes), bool)
  out = {}
  for name, rec in runs.items():
    rec = record_arrays(rec)
    hit = np.asarray(metrics.body_collisions(rec.x, rec.y, rec.theta, boxes, valid, vehicle))
    if hit.any():
      out[name] = int(np.argmax(hit))
  return out


def plot_runs(
  runs: dict[str, Record],
  boxes: np.ndarray,
  path: str | os.PathLike,
  title: str = "closed loop",
  vehicle: VehicleParams | None = None,
) -> None:
  """xy trajectories with obstacles and the reference; speed and steering over time.

  Each controller has its colour and line style; with ``vehicle`` (VehicleParams) given, a run
  that collides is marked at its first contact: the body's outline and a cross in the xy
  plot, a vertical line and a cross in the speed and steering plots, and the time in the legend.

  Args:
    runs: controller name -> ``simulate``'s Record.
    boxes: (K, 5) valid obstacles.
    path: the PNG to write.
    vehicle: the runs' VehicleParams, to find and draw collisions (none marked without it).
  """
  from jax_acc.sim import metrics

  runs = {name: record_arrays(rec) for name, rec in runs.items()}
  hits = first_collisions(runs, boxes, vehicle) if vehicle is not None else {}
  scale = float(vehicle.length) if vehicle is not None else 1.0  # margins in vehicle lengths
  fig = plt.figure(figsize=(10, 8.5), constrained_layout=True)
  grid = fig.add_gridspec(3, 1, height_ratios=[1.0, 1, 1])
  ax = fig.add_subplot(grid[0])
  draw_boxes(ax, boxes)
  x_end = max(float(np.max(r.x)) for r in runs.values())
  ax.plot(
    [0, max(x_end, float(np.max(np.asarray(boxes)[:, 0])) + 5)],
    [0, 0],
    color="k",
    ls=":",
    lw=0.8,
    label="operator reference",
    zorder=1,
  )
  label = lambda name: (
    name + (f" (collides at t = {runs[name].t[hits[name]]:.2f} s)" if name in hits else "")
  )
  # Drawn in the order given, each on top of the ones before: a dashed or dash-dotted line
  # lets the line beneath show through its gaps where two runs drive the same path.
  for z, (name, rec) in enumerate(runs.items()):
    c, ls = _COLOURS.get(name), _STYLES.get(name, "-")
    ax.plot(rec.x, rec.y, color=c, ls=ls, label=label(name), lw=1.6, zorder=2 + z)
    ax.plot(rec.x[-1:], rec.y[-1:], "o", color=c, ms=4, zorder=2 + z)
  for name, k in hits.items():
    rec = runs[name]
    body = np.asarray(metrics.body_box(rec.x[k], rec.y[k], rec.theta[k], vehicle))
    draw_boxes(
      ax,
      body[None],
      label=False,
      facecolor="none",
      edgecolor="tab:red",
      alpha=1.0,
      lw=1.5,
      zorder=10,
    )
    ax.plot(rec.x[k], rec.y[k], "x", color="tab:red", ms=9, mew=2, zorder=11)
    ax.annotate(
      f"{name}: collision",
      (rec.x[k], rec.y[k]),
      xytext=(0, 14),
      textcoords="offset points",
      ha="center",
      fontsize=8,
      color="tab:red",
    )
  ax.set_aspect("equal")
  b = np.asarray(boxes)
  reach = max(
    float(np.max(np.abs(b[:, 1]) + 0.5 * np.hypot(b[:, 3], b[:, 4]))) if len(b) else 0.0,
    max(float(np.max(np.abs(r.y))) for r in runs.values()),
  )
  ax.set_ylim(-1.1 * reach - 0.2 * scale, 1.1 * reach + 0.2 * scale)
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
  ax.set_title(title)
  # Below the axes: inside, it would hide obstacles.
  ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.6), fontsize=8, ncol=len(runs) + 1)
  ax_v = fig.add_subplot(grid[1])
  ax_d = fig.add_subplot(grid[2], sharex=ax_v)
  first = next(iter(runs.values()))
  # Thin and on top: a run at the desired speed (none's) shows around it.
  ax_v.plot(first.t, first.v_des, color="k", ls=":", lw=0.8, label="operator's desired", zorder=20)
  for z, (name, rec) in enumerate(runs.items()):
    c, ls = _COLOURS.get(name), _STYLES.get(name, "-")
    ax_v.plot(rec.t, rec.v, color=c, ls=ls, lw=2.0, label=label(name), zorder=2 + z)
    ax_d.plot(rec.t, np.degrees(rec.delta), color=c, ls=ls, lw=1.6, label=f"{name}", zorder=2 + z)
    ax_d.plot(
      rec.t,
      np.degrees(rec.delta_op),
      color=c,
      ls=":",
      lw=1.0,
      label=f"{name}: operator's",
      zorder=2 + z,
    )
  for name, k in hits.items():
    rec = runs[name]
    for a, y in ((ax_v, rec.v[k]), (ax_d, np.degrees(rec.delta[k]))):
      a.axvline(rec.t[k], color="tab:red", lw=0.8, ls="--", zorder=1)
      a.plot(rec.t[k], y, "x", color="tab:red", ms=9, mew=2, zorder=30)
  ax_v.set_ylabel("speed [m/s]")
  ax_d.set_ylabel("steering angle [deg]")
  ax_d.set_xlabel("t [s]")
  ax_v.legend(fontsize=7, ncol=2)
  ax_d.legend(fontsize=7, ncol=3)
  Path(path).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)


def plot_snapshot(
  out: FilterOutput,
  state: State,
  v_des: float,
  boxes: np.ndarray,
  veh: VehicleParams,
  params: ACCParams,
  path: str | os.PathLike,
  title: str = "filter snapshot",
) -> None:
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
  draw_boxes(ax, boxes)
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
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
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
  Path(path).parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  plt.close(fig)
