"""Summaries of sweep results: rates with Wilson intervals, per controller and per bin, and plots.

Outcome of a run (exclusive, in this order): ``collision`` (the body touched an obstacle),
``stopped`` (came to a standstill without a collision), ``slowed`` (the controller held the
speed command below the operator's desired speed at some point, ``override_share > 0``),
``free`` (none of these). ``fail_safe`` counts runs with at least one fail-safe step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["wilson_interval", "outcome", "summarise", "binned_rates", "write_summary", "BINNED"]

OUTCOMES = ("collision", "stopped", "slowed", "free")
#: Family parameters the summary bins by (where they vary within a sweep).
BINNED = (
  "latency",
  "v_des",
  "density",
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


def wilson_interval(successes: int, trials: int, z: float = 1.959964):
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


def outcome(row) -> str:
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


def summarise(rows):
  """{controller: {rates..., metrics...}} over all rows."""
  out = {}
  for ctrl in dict.fromkeys(r["controller"] for r in rows):
    sub = [r for r in rows if r["controller"] == ctrl]
    entry = {name: _rate(sub, lambda r, n=name: outcome(r) == n) for name in OUTCOMES}
    entry["fail_safe"] = _rate(sub, lambda r: r["fail_safe_count"] > 0)
    clear = _finite(r["min_clearance"] for r in sub)
    entry["metrics"] = dict(
      n=len(sub),
      min_clearance_p5=float(np.percentile(clear, 5)) if clear.size else float("nan"),
      min_clearance_median=float(np.median(clear)) if clear.size else float("nan"),
      mean_speed_ratio=float(np.mean(_finite(r["mean_speed_ratio"] for r in sub))),
      override_share=float(np.mean(_finite(r["override_share"] for r in sub))),
      peak_decel_p95=float(np.percentile(_finite(r["peak_decel"] for r in sub), 95)),
      peak_jerk_p95=float(np.percentile(_finite(r["peak_jerk"] for r in sub), 95)),
      stop_time_median=float(np.median(_finite(r["stop_time"] for r in sub)))
      if _finite(r["stop_time"] for r in sub).size
      else float("nan"),
      **_mean_and_error([r.get("objective") for r in sub], "objective"),
    )
    out[ctrl] = entry
  return out


def binned_rates(rows, key: str, bins: int = 5):
  """Collision and stop rates per controller in bins of ``key``.

  Numeric keys get ``bins`` bins at the quantiles of the observed values (equal counts, so
  that sparse tails do not make empty or one-run bins); categorical ones a bin per value.
  Returns ``[]`` when the key does not vary.

  Returns:
    list of dicts ``{bin, low, high, controller, collision: rate dict, stopped: rate dict}``.
  """
  values = [r[key] for r in rows]
  if len(set(values)) <= 1:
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
          stopped=_rate(sub, lambda r: outcome(r) == "stopped"),
        )
      )
  return out


def _fmt_rate(rate):
  return f"{100 * rate['rate']:.2f} % [{100 * rate['low']:.2f}, {100 * rate['high']:.2f}]"


def _markdown(summary, binned, title):
  lines = [
    f"# Sweep {title}",
    "",
    "Rates with Wilson 95 % intervals (outcomes are exclusive: collision, else stopped, "
    "else slowed, else free).",
    "",
    "| controller | runs | collision | stopped | slowed | free | any fail-safe |",
    "|---|---|---|---|---|---|---|",
  ]
  for ctrl, e in summary.items():
    lines.append(
      f"| {ctrl} | {e['metrics']['n']} | "
      + " | ".join(_fmt_rate(e[k]) for k in OUTCOMES + ("fail_safe",))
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
  for key, table in binned.items():
    if not table:
      continue
    lines += [
      "",
      f"## by {key}",
      "",
      "| bin | controller | runs | collision | stopped |",
      "|---|---|---|---|---|",
    ]
    for b in table:
      lines.append(
        f"| {b['bin']} | {b['controller']} | {b['collision']['n']} | "
        f"{_fmt_rate(b['collision'])} | {_fmt_rate(b['stopped'])} |"
      )
  return "\n".join(lines) + "\n"


def _plot(rows, binned, out_dir: Path, title: str):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  keys = [k for k in ("latency", "v_des", "density") if binned.get(k)]
  files = []
  if keys:
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
      for ctrl in dict.fromkeys(b["controller"] for b in binned[key]):
        table = [b for b in binned[key] if b["controller"] == ctrl]
        mid = [0.5 * (b["low"] + b["high"]) for b in table]
        for what, style in (("collision", "-o"), ("stopped", "--s")):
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
            mid, 100 * rate, yerr=100 * err, fmt=style, capsize=3, ms=4, label=f"{ctrl} {what}"
          )
      ax.set_xlabel(
        {
          "latency": "latency [s]",
          "v_des": "desired speed [m/s]",
          "density": "obstacle density [1/m]",
        }[key]
      )
      ax.set_ylabel("rate [%] (Wilson 95 %)")
      ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{title}: collision and stop rates")
    fig.tight_layout()
    fig.savefig(out_dir / "rates.png", dpi=110)
    plt.close(fig)
    files.append("rates.png")
  fig, ax = plt.subplots(figsize=(5.5, 3.6))
  every = _finite(r["min_clearance"] for r in rows)
  top = float(np.percentile(every, 90)) if every.size else 1.0
  for ctrl in dict.fromkeys(r["controller"] for r in rows):
    clear = _finite(r["min_clearance"] for r in rows if r["controller"] == ctrl)
    if clear.size:
      ax.hist(
        np.minimum(clear, top),
        bins=40,
        range=(0.0, top),
        histtype="step",
        label=f"{ctrl} ({clear.size} runs)",
      )
  ax.set_xlabel(
    f"minimum body-obstacle clearance over the run [m] (0: contact; last bin: >= {top:.2g})"
  )
  ax.set_ylabel("runs")
  ax.set_yscale("log")
  ax.legend(fontsize=8)
  ax.set_title(f"{title}: clearance")
  fig.tight_layout()
  fig.savefig(out_dir / "clearance.png", dpi=110)
  plt.close(fig)
  files.append("clearance.png")
  return files


def write_summary(rows, out_dir, title: str = "sweep"):
  """Writes ``summary.md``, ``summary.json``, ``rates.png`` and ``clearance.png``; returns the
  markdown text."""
  out_dir = Path(out_dir)
  summary = summarise(rows)
  binned = {key: binned_rates(rows, key) for key in BINNED}
  text = _markdown(summary, binned, title)
  (out_dir / "summary.md").write_text(text)
  (out_dir / "summary.json").write_text(
    json.dumps(dict(summary=summary, binned=binned), indent=1, default=float)
  )
  _plot(rows, binned, out_dir, title)
  return text
