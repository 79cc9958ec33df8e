"""Summaries of sweep results: rates with Wilson intervals, per controller and per bin, and plots.

Outcome of a run (exclusive, in this order): ``collision`` (the body touched an obstacle),
``stopped`` (came to a standstill without a collision), ``slowed`` (the controller held the
speed command below the operator's desired speed at some point, ``override_share > 0``),
``free`` (none of these). ``fail_safe`` counts runs with at least one fail-safe step.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jax_acc.core.filter import FAIL_SAFE_CAUSES
from jax_acc.core.params import ACCParams
from jax_acc.sim.params import SimParams

if TYPE_CHECKING:
  from jax_acc.studies.families import Family

__all__ = [
  "wilson_interval",
  "outcome",
  "summarise",
  "comfortable_start",
  "START_COMFORT_TOL",
  "binned_rates",
  "glossary",
  "exceedances",
  "write_summary",
  "per_recording",
  "recording_table",
  "start_clear",
  "BINNED",
  "BIN_UNITS",
]

OUTCOMES = ("collision", "stopped", "slowed", "free")
#: Family parameters the summary bins by (where they vary within a sweep).
BINNED = (
  "latency",
  "v_des",
  "density",
  "n_road_users",
  "prediction_error",
  "behaviour",
  "vehicle",
  "rate_scale",
  "spike_latency",
  "drop_duration",
  "speed_noise",
  "accel_noise",
  "miss_prob",
  "miss_duration",
)
_CATEGORICAL = ("behaviour", "vehicle")


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
  """(low, high) Wilson score interval of a binomial rate (95 % for the default ``z``).

  ``trials = 0`` gives ``(0, 1)``.
  """
  if trials == 0:
    return 0.0, 1.0
  p = successes / trials
  denom = 1.0 + z * z / trials
  centre = (p + z * z / (2 * trials)) / denom
  half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def outcome(row: dict) -> str:
  """The run's outcome (see the module docstring)."""
  if row["collision"]:
    return "collision"
  if row["stopped"]:
    return "stopped"
  if row["override_share"] > 0:
    return "slowed"
  return "free"


def _rate(rows, predicate):
  k = sum(1 for r in rows if predicate(r))
  lo, hi = wilson_interval(k, len(rows))
  return dict(count=k, n=len(rows), rate=k / len(rows) if rows else float("nan"), low=lo, high=hi)


def _finite(values):
  v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
  return v


def _mean_and_error(values, name):
  """``{name_mean, name_se}`` of the finite values (nan when there are none / fewer than 2)."""
  v = _finite(values)
  mean = float(np.mean(v)) if v.size else float("nan")
  se = float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")
  return {f"{name}_mean": mean, f"{name}_se": se}


#: A run starts within the comfort limits when the ACC's plan from its start state brakes at
#: most ``-a_min`` plus this [m/s^2] (``start_plan_decel``; a margin for the interior-point
#: solution, which meets a soft bound only to its tolerance).
START_COMFORT_TOL = 0.05


def comfortable_start(row: dict, acc: ACCParams) -> bool:
  """Whether the run's scene starts within the filter's comfort limits: the ACC's plan from
  the start state brakes no harder than ``a_min`` (``start_plan_decel``; False where the row
  has none, as rows of older sweeps)."""
  value = row.get("start_plan_decel")
  return value is not None and float(value) <= -float(acc.a_min) + START_COMFORT_TOL


def summarise(rows: list[dict], acc: ACCParams | None = None) -> dict[str, dict]:
  """{controller: {rates..., metrics...}} over all rows; ``acc`` (default ``ACCParams()``)
  sets the comfort limit of ``comfortable_start``."""
  acc = ACCParams() if acc is None else acc
  out = {}
  for ctrl in dict.fromkeys(r["controller"] for r in rows):
    sub = [r for r in rows if r["controller"] == ctrl]
    entry = {name: _rate(sub, lambda r, n=name: outcome(r) == n) for name in OUTCOMES}
    entry["fail_safe"] = _rate(sub, lambda r: r["fail_safe_count"] > 0)
    # Contacts by the ego's speed (rows of sweeps older than these columns: counted as none).
    entry["collision_moving"] = _rate(sub, lambda r: bool(r.get("collision_moving")))
    entry["collision_standing"] = _rate(sub, lambda r: bool(r.get("collision_standing")))
    entry["collision_front"] = _rate(sub, lambda r: bool(r.get("collision_front")))
    # By cause (rows of sweeps older than the cause columns have none: counted as 0).
    entry["fail_safe_causes"] = {
      name: _rate(sub, lambda r, n=name: (r.get(f"fail_safe_{n}") or 0) > 0)
      for name in FAIL_SAFE_CAUSES
    }
    entry["comfortable_start"] = _rate(sub, lambda r: comfortable_start(r, acc))
    calm = [r for r in sub if comfortable_start(r, acc)]
    p95 = lambda key, runs=sub: (
      float(np.percentile(v, 95)) if (v := _finite(r.get(key) for r in runs)).size else float("nan")
    )
    clear = _finite(r["min_clearance"] for r in sub)
    entry["metrics"] = dict(
      n=len(sub),
      min_clearance_p5=float(np.percentile(clear, 5)) if clear.size else float("nan"),
      min_clearance_median=float(np.median(clear)) if clear.size else float("nan"),
      mean_speed_ratio=float(np.mean(_finite(r["mean_speed_ratio"] for r in sub))),
      override_share=float(np.mean(_finite(r["override_share"] for r in sub))),
      peak_decel_p95=p95("peak_decel"),
      peak_jerk_p95=p95("peak_jerk"),
      plan_peak_decel_p95=p95("plan_peak_decel"),
      plan_peak_jerk_p95=p95("plan_peak_jerk"),
      fail_safe_peak_decel_p95=p95("fail_safe_peak_decel"),
      fail_safe_peak_jerk_p95=p95("fail_safe_peak_jerk"),
      comfortable_start_peak_decel_p95=p95("peak_decel", calm),
      comfortable_start_peak_jerk_p95=p95("peak_jerk", calm),
      stop_time_median=float(np.median(_finite(r["stop_time"] for r in sub)))
      if _finite(r["stop_time"] for r in sub).size
      else float("nan"),
      **_mean_and_error([r.get("objective") for r in sub], "objective"),
    )
    out[ctrl] = entry
  return out


def binned_rates(rows: list[dict], key: str, bins: int = 5) -> list[dict]:
  """Collision and stop rates per controller in bins of ``key``.

  Numeric keys get ``bins`` bins at the quantiles of the observed values (equal counts, so
  that sparse tails do not make empty or one-run bins); categorical ones a bin per value.
  Returns ``[]`` when the key does not vary or some rows lack it (rows of older sweeps).

  Returns:
    list of dicts ``{bin, low, high, controller, collision, collision_moving, stopped}``, the
    last three rate dicts.
  """
  values = [r.get(key) for r in rows]
  if len(set(values)) <= 1 or None in values:  # constant, or a column older rows lack
    return []
  out = []
  if key in _CATEGORICAL:
    groups = [(v, v, v) for v in sorted(set(values))]
    member = lambda r, g: r[key] == g[0]
  else:
    edges = np.unique(np.quantile(np.asarray(values, float), np.linspace(0.0, 1.0, bins + 1)))
    groups = [
      (f"{edges[i]:.3g}-{edges[i + 1]:.3g}", edges[i], edges[i + 1]) for i in range(len(edges) - 1)
    ]
    member = lambda r, g: (g[1] <= r[key] < g[2]) or (g[2] == edges[-1] and r[key] == g[2])
  for ctrl in dict.fromkeys(r["controller"] for r in rows):
    for g in groups:
      sub = [r for r in rows if r["controller"] == ctrl and member(r, g)]
      if not sub:
        continue
      out.append(
        dict(
          bin=g[0],
          low=g[1],
          high=g[2],
          controller=ctrl,
          collision=_rate(sub, lambda r: r["collision"]),
          collision_moving=_rate(sub, lambda r: bool(r.get("collision_moving"))),
          stopped=_rate(sub, lambda r: outcome(r) == "stopped"),
        )
      )
  return out


def start_clear(row: dict) -> bool:
  """Whether the run's start was clear (``start_clear``; rows of older sweeps: True)."""
  return bool(row.get("start_clear", True))


def per_recording(rows: list[dict], names: tuple[str, ...]) -> list[dict]:
  """Per recording and controller, over the runs whose start was clear (``start_clear``): the
  rates of collision while moving, drove into (``collision_front``) and hit while standing,
  any fail-safe, the clearance's 5th percentile and median [m], the mean of ``v / v_des``,
  the median run length [s] and prediction error [m], and how many runs were left out.

  Returns:
    list of dicts ``{recording, name, controller, n, left_out, collision_moving,
    collision_front, collision_standing, fail_safe (rate dicts), min_clearance_p5,
    min_clearance_median, mean_speed_ratio, run_duration_median, prediction_error_median}``.
  """
  out = []
  for index, name in enumerate(names):
    for ctrl in dict.fromkeys(r["controller"] for r in rows):
      mine = [r for r in rows if r["controller"] == ctrl and r.get("recording") == index]
      sub = [r for r in mine if start_clear(r)]
      clear = _finite(r["min_clearance"] for r in sub)
      median = lambda key: (
        float(np.median(v)) if (v := _finite(r[key] for r in sub)).size else float("nan")
      )
      out.append(
        dict(
          recording=index,
          name=name,
          controller=ctrl,
          n=len(sub),
          left_out=len(mine) - len(sub),
          collision_moving=_rate(sub, lambda r: bool(r["collision_moving"])),
          collision_front=_rate(sub, lambda r: bool(r.get("collision_front"))),
          collision_standing=_rate(sub, lambda r: bool(r["collision_standing"])),
          fail_safe=_rate(sub, lambda r: r["fail_safe_count"] > 0),
          min_clearance_p5=float(np.percentile(clear, 5)) if clear.size else float("nan"),
          min_clearance_median=float(np.median(clear)) if clear.size else float("nan"),
          mean_speed_ratio=float(np.mean(_finite(r["mean_speed_ratio"] for r in sub)))
          if sub
          else float("nan"),
          run_duration_median=median("run_duration"),
          prediction_error_median=median("prediction_error"),
        )
      )
  return out


def recording_table(table: list[dict]) -> list[str]:
  """``per_recording``'s result as markdown lines (the table of docs/sweeps.md)."""
  lines = [
    "| recording | controller | runs (left out) | collision while moving | drove into "
    "| hit while standing | min clearance p5 / median [m] | mean v / v_des | any fail-safe "
    "| run [s], median | prediction error [m], median |",
    "|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  pct = lambda rate: f"{100 * rate['rate']:.1f} %" if rate["n"] else "–"
  for b in table:
    lines.append(
      f"| {b['name']} | {b['controller']} | {b['n']} ({b['left_out']}) | "
      + (_fmt_rate(b["collision_moving"]) if b["n"] else "–")
      + f" | {pct(b['collision_front'])} | {pct(b['collision_standing'])} | "
      f"{b['min_clearance_p5']:.2f} / {b['min_clearance_median']:.2f} | "
      f"{b['mean_speed_ratio']:.2f} | {pct(b['fail_safe'])} | {b['run_duration_median']:.2f} | "
      f"{b['prediction_error_median']:.1f} |"
    )
  return lines


def _fmt_rate(rate) -> str:
  return f"{100 * rate['rate']:.2f} % [{100 * rate['low']:.2f}, {100 * rate['high']:.2f}]"


#: Unit of each binned parameter in the per-bin tables' ``bin`` column (``low-high``).
BIN_UNITS = dict(
  latency="s",
  v_des="m/s",
  density="obstacles per m of path",
  n_road_users="road users",
  prediction_error="m",
  behaviour="",
  vehicle="",
  rate_scale="x ACCParams.ddelta_max",
  spike_latency="s",
  drop_duration="s",
  speed_noise="m/s",
  accel_noise="m/s^2",
  miss_prob="per obstacle and controller step",
  miss_duration="s",
)


def glossary(acc: ACCParams | None = None, sim: SimParams | None = None) -> list[str]:
  """The summary's opening lines: what each outcome, column and bin means, with units."""
  from jax_acc.sim import metrics

  acc = ACCParams() if acc is None else acc
  sim = SimParams() if sim is None else sim
  return [
    "## How to read this",
    "",
    "Each run is one scenario of the family driven for the family's duration by one controller "
    "(`acc`: the safety filter; `mpc`: the MPC baseline; `none`: the operator's commands "
    "passed through unchanged). The plant steps every 10 ms, the controller every 50 ms.",
    "",
    "Outcomes (each run has exactly one, checked in this order):",
    "",
    "- **collision**: the vehicle's body rectangle overlapped an obstacle rectangle at some "
    "plant step (touching without overlap does not count).",
    f"- **stopped**: no collision, and the speed fell below {metrics.STOP_SPEED:g} m/s at some "
    "plant step (a standstill, however short).",
    "- **slowed**: neither, and the controller held the speed command more than "
    f"{metrics.OVERRIDE_TOL:g} m/s below the desired speed the vehicle received at some plant "
    "step (this includes acceleration held back by the filter's comfort limits).",
    "- **free**: none of these: the operator drove as commanded.",
    "- **any fail-safe** (not exclusive): at least one controller step commanded the fail-safe "
    "stop (speed command 0: no safe progress left, or the velocity QP failed).",
    "- **collision while moving** / **hit while standing** (not exclusive): a collision at a "
    f"plant step where the vehicle moved (at least {metrics.STOP_SPEED:g} m/s) / stood. The "
    "filter's claim among moving road users is passive safety: it never moves into contact; "
    "a road user that runs into the standing vehicle is counted apart.",
    "",
    "Rates are percentages of the controller's runs, with Wilson 95 % intervals in brackets.",
    "",
    "Columns of the second table (over the controller's runs):",
    "",
    "- **min clearance p5 / median [m]**: 5th percentile and median of each run's smallest "
    "distance between the body and an obstacle (0: contact; runs without obstacles left out).",
    "- **mean v / v_des**: mean of each run's mean speed divided by the operator's desired "
    "speed (1: never slower than asked).",
    "- **override share**: mean share of plant steps with the speed command held below the "
    f"desired speed (by more than {metrics.OVERRIDE_TOL:g} m/s).",
    "- **peak decel p95 [m/s^2]**: 95th percentile of each run's largest deceleration, of "
    "50 ms mean accelerations (the speed change per controller step).",
    "- **peak jerk p95 [m/s^3]**: 95th percentile of each run's largest change of that 50 ms "
    "mean acceleration, per 50 ms.",
    "- **median stop time [s]**: median time of the first standstill, over the runs that stopped.",
    "- **comfortable start**: the ACC's plan from the scene's start state (the operator's "
    "desired speed, before anything moves) brakes no harder than `ACCParams.a_min` "
    "(`start_plan_decel`). A car started faster than the filter admits (the tree reaches about "
    "`v T_H / 2`; the plan keeps `v^2 kappa <= a_lat_max` along the critical curvature) is "
    "braked beyond `a_min` from the first step, so its peaks measure the start, not the stops.",
    "- **tuning objective**: the closed-loop cost that `jax-acc tune` minimises, default "
    "weights (no unit; lower is better), mean ± standard error.",
    "",
    "Per-bin tables split the runs by a drawn parameter, in bins of about equal counts; a bin "
    "`low-high` is in the parameter's unit: "
    + ", ".join(f"{k} [{u}]" for k, u in BIN_UNITS.items() if u)
    + "; behaviour and vehicle bin by value.",
    "",
    f"Limits to compare with: `ACCParams.a_min` = {float(acc.a_min):g} m/s^2 and "
    f"`j_max` = {float(acc.j_max):g} m/s^3 are soft bounds of the filter's velocity QP, which "
    "plans beyond them (paying slack) when a harder stop is needed to stay within the safe "
    "progress; the fail-safe stop commands speed 0. The plant brakes at most at its clamp of "
    f"{-float(sim.plant_a_min):g} m/s^2 (`SimParams.plant_a_min`) and accelerates at most at "
    f"{float(sim.plant_a_max):g} m/s^2. `mpc` and `none` are not bound by ACCParams.",
  ]


def exceedances(
  rows: list[dict], summary: dict, acc: ACCParams | None = None, sim: SimParams | None = None
) -> list[str]:
  """Plain sentences for each ``acc`` figure of ``summary`` beyond a parameter, with the reason
  (counted from ``rows``: how many of the runs beyond it had a fail-safe step)."""
  acc = ACCParams() if acc is None else acc
  sim = SimParams() if sim is None else sim
  entry = summary.get("acc")
  if entry is None:
    return []
  runs = [r for r in rows if r["controller"] == "acc"]
  m = entry["metrics"]
  lines = []
  a_min, clamp, j_max = -float(acc.a_min), -float(sim.plant_a_min), float(acc.j_max)

  def split(beyond, rest):
    safe = sum(1 for r in beyond if r["fail_safe_count"] > 0)
    return (
      f"{len(beyond)} of the {len(runs)} acc runs go beyond it, {safe} of them with a "
      f"fail-safe step (speed command 0) and {len(beyond) - safe} without ({rest})"
    )

  decel = m["peak_decel_p95"]
  if np.isfinite(decel) and decel > a_min + 1e-3:
    beyond = [r for r in runs if r["peak_decel"] > a_min + 1e-3]
    clamped = sum(1 for r in beyond if r["peak_decel"] >= clamp - 0.05)
    lines.append(
      f"- acc: the peak deceleration's 95th percentile, {decel:.2f} m/s^2, exceeds "
      f"|ACCParams.a_min| = {a_min:g} m/s^2. a_min is a soft bound of the velocity QP: the "
      "filter brakes harder (paying slack) when the safe progress leaves no other way, and "
      "the fail-safe stop commands speed 0; either way the plant brakes at most at its clamp "
      f"of {clamp:g} m/s^2 (`SimParams.plant_a_min`), which {clamped} runs reached. "
      + split(beyond, "braking planned beyond the soft bound")
      + "."
    )
  jerk = m["peak_jerk_p95"]
  if np.isfinite(jerk) and jerk > j_max + 1e-3:
    beyond = [r for r in runs if r["peak_jerk"] > j_max + 1e-3]
    lines.append(
      f"- acc: the peak jerk's 95th percentile, {jerk:.1f} m/s^3, exceeds ACCParams.j_max = "
      f"{j_max:g} m/s^3, a soft bound of the velocity QP as well: the plan's first change of "
      "acceleration, a fail-safe stop and the plant's clamp each change the acceleration "
      "within one controller step. " + split(beyond, "the plan's or the clamp's changes") + "."
    )
  return lines


def _markdown(rows, summary, binned, title, acc=None, sim=None, header=(), recordings=None):
  lines = [f"# Sweep {title}", "", *header, *glossary(acc, sim), "", "## Results", ""]
  notes = exceedances(rows, summary, acc, sim)
  if notes:
    lines += ["Figures beyond a parameter:", "", *notes, ""]
  lines += [
    "| controller | runs | collision | stopped | slowed | free | any fail-safe "
    "| collision while moving | hit while standing |",
    "|---|---|---|---|---|---|---|---|---|",
  ]
  for ctrl, e in summary.items():
    lines.append(
      f"| {ctrl} | {e['metrics']['n']} | "
      + " | ".join(
        _fmt_rate(e[k]) for k in OUTCOMES + ("fail_safe", "collision_moving", "collision_standing")
      )
      + " |"
    )
  lines += [
    "",
    "| controller | min clearance p5 / median [m] | mean v / v_des | override share "
    "| peak decel p95 [m/s^2] | peak jerk p95 [m/s^3] | median stop time [s] "
    "| tuning objective (mean ± s.e.) |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for ctrl, e in summary.items():
    m = e["metrics"]
    lines.append(
      f"| {ctrl} | {m['min_clearance_p5']:.3f} / {m['min_clearance_median']:.3f} | "
      f"{m['mean_speed_ratio']:.3f} | {m['override_share']:.3f} | "
      f"{m['peak_decel_p95']:.2f} | {m['peak_jerk_p95']:.1f} | "
      f"{m['stop_time_median']:.2f} | "
      f"{m['objective_mean']:.4f} ± {m['objective_se']:.4f} |"
    )
  if "acc" in summary:
    e, m = summary["acc"], summary["acc"]["metrics"]
    causes = e["fail_safe_causes"]
    lines += [
      "",
      "acc runs with a fail-safe step, by cause (a run may have several; "
      "`jax_acc.core.filter.FAIL_SAFE_CAUSES`), and the comfort figures of the phases "
      "(p95 over runs of the peak over the periods that followed the plan / that were "
      "fail-safe stops; 0 for a run without such periods), and the share of runs that start "
      "within the comfort limits (the plan from the start state brakes no harder than `a_min`) "
      "with the whole runs' peaks over those runs:",
      "",
      "| " + " | ".join(f"fail-safe: {n}" for n in causes) + " | plan decel p95 [m/s^2] "
      "| plan jerk p95 [m/s^3] | fail-safe decel p95 [m/s^2] | fail-safe jerk p95 [m/s^3] "
      "| comfortable start | its peak decel / jerk p95 |",
      "|" + "---|" * (len(causes) + 6),
      "| "
      + " | ".join(_fmt_rate(r) for r in causes.values())
      + f" | {m['plan_peak_decel_p95']:.2f} | {m['plan_peak_jerk_p95']:.1f} | "
      f"{m['fail_safe_peak_decel_p95']:.2f} | {m['fail_safe_peak_jerk_p95']:.1f} | "
      f"{_fmt_rate(e['comfortable_start'])} | {m['comfortable_start_peak_decel_p95']:.2f} / "
      f"{m['comfortable_start_peak_jerk_p95']:.1f} |",
    ]
  if recordings:
    lines += [
      "",
      "### by recording",
      "",
      "Over the runs whose start was clear; in brackets the runs left out (`start_clear` "
      "false). **drove into**: a contact begun while moving with an obstacle whose centre lay "
      "ahead of the body's centre (`collision_front`); the rest of the moving collisions are "
      "road users that ran into the ego's back or side while it moved. Rates of the "
      "controller's runs on the recording; collision while moving with its Wilson 95 % "
      "interval.",
      "",
      *recording_table(recordings),
    ]
  for key, table in binned.items():
    if not table:
      continue
    unit = BIN_UNITS.get(key, "")
    lines += [
      "",
      f"### by {key}" + (f" [{unit}]" if unit else ""),
      "",
      "| bin | controller | runs | collision | collision while moving | stopped |",
      "|---|---|---|---|---|---|",
    ]
    for b in table:
      lines.append(
        f"| {b['bin']} | {b['controller']} | {b['collision']['n']} | "
        f"{_fmt_rate(b['collision'])} | {_fmt_rate(b['collision_moving'])} | "
        f"{_fmt_rate(b['stopped'])} |"
      )
  return "\n".join(lines) + "\n"


_COLOURS = {"acc": "tab:blue", "mpc": "tab:green", "none": "tab:orange"}
_AXIS_LABELS = {
  "latency": "latency [s]",
  "v_des": "desired speed [m/s]",
  "density": "obstacle density [obstacles per m of path]",
}


def _plot(rows, binned, out_dir: Path, title: str) -> list[str]:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  keys = [k for k in ("latency", "v_des", "density") if binned.get(k)]
  files = []
  if keys:
    # One row per rate (collision, stop), one column per binned parameter; within a panel each
    # controller's points sit slightly apart along x, so that equal rates (0 % for both, say)
    # stay visible side by side instead of one line hiding the other.
    fig, axes = plt.subplots(
      2,
      len(keys),
      figsize=(4.8 * len(keys), 6.8),
      squeeze=False,
      sharex="col",
      constrained_layout=True,
    )
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    markers = dict(zip(controllers, ("o", "s", "^", "D")))
    for col, key in enumerate(keys):
      width = np.median([b["high"] - b["low"] for b in binned[key]])
      for row, (what, name) in enumerate((("collision", "collision"), ("stopped", "stop"))):
        ax = axes[row][col]
        for k, ctrl in enumerate(controllers):
          table = [b for b in binned[key] if b["controller"] == ctrl]
          shift = (k - 0.5 * (len(controllers) - 1)) * 0.08 * width
          mid = np.array([0.5 * (b["low"] + b["high"]) for b in table]) + shift
          rate = np.array([b[what]["rate"] for b in table])
          err = np.clip(
            np.array(
              [
                [b[what]["rate"] - b[what]["low"] for b in table],
                [b[what]["high"] - b[what]["rate"] for b in table],
              ]
            ),
            0,
            1,
          )
          ax.errorbar(
            mid,
            100 * rate,
            yerr=100 * err,
            color=_COLOURS.get(ctrl),
            ls=("-", "--", ":", "-.")[k % 4],
            marker=markers[ctrl],
            ms=6,
            capsize=3,
            lw=1.4,
            zorder=3 + k,
            label=ctrl,
          )
        ax.set_ylabel(f"{name} rate [%]")
        ax.set_ylim(-4, 104)
        ax.grid(alpha=0.3)
        if row == 1:
          ax.set_xlabel(_AXIS_LABELS[key] + ", bin centres")
    axes[0][0].legend(title="controller", fontsize=8)
    fig.suptitle(f"{title}: collision and stop rates per bin (bars: Wilson 95 % intervals)")
    fig.savefig(out_dir / "rates.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    files.append("rates.png")
  fig, ax = plt.subplots(figsize=(6.5, 4.0), constrained_layout=True)
  every = _finite(r["min_clearance"] for r in rows)
  top = float(np.percentile(every, 90)) if every.size else 1.0
  top = top if top > 0 else 1.0
  for ls, ctrl in zip(("-", "--", ":"), dict.fromkeys(r["controller"] for r in rows)):
    clear = _finite(r["min_clearance"] for r in rows if r["controller"] == ctrl)
    if clear.size:
      ax.hist(
        np.minimum(clear, top),
        bins=40,
        range=(0.0, top),
        histtype="step",
        lw=1.5,
        ls=ls,
        color=_COLOURS.get(ctrl),
        label=f"{ctrl} ({clear.size} runs, {int(np.sum(clear <= 0))} at 0: contact)",
      )
  ax.set_xlabel(f"smallest body-obstacle distance over the run [m] (last bin: >= {top:.2g} m)")
  ax.set_ylabel("runs (log scale)")
  ax.set_yscale("log")
  ax.legend(fontsize=8)
  ax.set_title(f"{title}: clearance")
  fig.savefig(out_dir / "clearance.png", dpi=110, bbox_inches="tight")
  plt.close(fig)
  files.append("clearance.png")
  return files


def write_summary(
  rows: list[dict],
  out_dir: str | os.PathLike,
  title: str = "sweep",
  family: Family | None = None,
) -> str:
  """Writes ``summary.md``, ``summary.json``, ``rates.png`` and ``clearance.png``; returns the
  markdown text.

  ``summary.md`` opens with a glossary of the outcomes, the columns and the bins' units and
  names each ``acc`` figure that exceeds a parameter, with the reason. ``family`` (a
  ``jax_acc.studies.families.Family``) supplies the parameters compared with and a line that
  names the family; without it the defaults.
  """
  out_dir = Path(out_dir)
  every = rows
  rows = [r for r in every if start_clear(r)]
  summary = summarise(rows, family.acc if family is not None else None)
  binned = {key: binned_rates(rows, key) for key in BINNED}
  names = family.recording_names if family is not None else ()
  recordings = per_recording(every, names) if names else None
  acc = sim = None
  header = []
  if family is not None:
    acc, sim = family.acc, family.sim
    header = [
      f"Family `{family.name}`"
      + (f" ({family.description})" if family.description else "")
      + f": {family.scenarios} scenarios x {', '.join(family.controllers)}, "
      f"{family.duration:g} s each"
      + (", each run ended with its recording (`run_duration`)." if names else "."),
      "",
    ]
  if len(rows) < len(every):
    header += [
      f"{len(every) - len(rows)} of the {len(every)} runs are left out of every table: their "
      "start was not clear (`start_clear` false: the ACC's first command from it is the "
      "fail-safe stop, a road user within the tree's reach or predicted through the ego's "
      "place, or its first plan brakes harder than the plant can), so what follows is not "
      "the filter's doing.",
      "",
    ]
  text = _markdown(rows, summary, binned, title, acc, sim, header, recordings)
  (out_dir / "summary.md").write_text(text)
  extra = dict(per_recording=recordings) if recordings else {}
  (out_dir / "summary.json").write_text(
    json.dumps(dict(summary=summary, binned=binned, **extra), indent=1, default=float)
  )
  _plot(rows, binned, out_dir, title)
  return text
