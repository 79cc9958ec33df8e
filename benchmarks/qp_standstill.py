"""The velocity QP near standstill: does it converge, over a grid of (v0, a0, bound, v_des)?

The grid is every combination of the speeds, accelerations, progress bounds and desired speeds
given (straight road: zero curvature), solved with ``plan_velocity`` at each iteration budget
of ``--iters`` (float32, the default solver). It prints the converged share overall, among the
problems whose bound is at least the braking distance at ``a_min`` (``v0^2 / (2 |a_min|)``),
and per value of each grid axis; and the first failures with their violations and gaps.

    .venv/bin/python benchmarks/qp_standstill.py
    .venv/bin/python benchmarks/qp_standstill.py --v0 0 0.05 0.1 0.25 --a0 -1 -0.3 0 0.3 \\
        --bound 0 0.005 0.01 0.02 0.05 --iters 25 60

docs/method.md ("The planned stop") quotes both grids.
"""

from __future__ import annotations

import argparse
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc.core import filter as filter_lib
from jax_acc.core import velocity_qp
from jax_acc.core.datatypes import State
from jax_acc.core.params import ACCParams


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--v0", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.35, 0.5])
  parser.add_argument("--a0", type=float, nargs="+", default=[-2.0, -1.0, -0.3, 0.0])
  parser.add_argument(
    "--bound", type=float, nargs="+", default=[0.005, 0.01, 0.02, 0.03, 0.05, 0.1]
  )
  parser.add_argument("--v-des", type=float, nargs="+", default=[1.0, 5.0, 10.0])
  parser.add_argument("--iters", type=int, nargs="+", default=[25, 50, 100])
  args = parser.parse_args()
  axes = {"v0": args.v0, "a0": args.a0, "bound": args.bound, "v_des": args.v_des}
  grid = np.array(list(itertools.product(*axes.values())), np.float32)
  v0, a0, bound, v_des = (jnp.asarray(c) for c in grid.T)
  for iters in args.iters:
    params = ACCParams(qp_iters=iters)
    kappa = jnp.zeros((params.n_steps + 1,), jnp.float32)
    plan = jax.jit(
      jax.vmap(lambda v, a, b, d: filter_lib.plan_velocity(State(v=v, a=a), d, b, kappa, params))
    )(v0, a0, bound, v_des)
    ok = np.asarray(plan.converged)
    room = grid[:, 2] >= grid[:, 0] ** 2 / (2 * abs(params.a_min))
    print(
      f"{iters} iterations: {ok.mean():.1%} of {ok.size} converge; "
      f"{ok[room].mean():.1%} of the {room.sum()} with a bound >= v0^2/(2|a_min|), "
      f"{ok[~room].mean() if (~room).any() else float('nan'):.1%} of the others"
    )
    for k, name in enumerate(axes):
      shares = {
        float(v): round(float(ok[grid[:, k] == np.float32(v)].mean()), 2) for v in axes[name]
      }
      print(f"  by {name}: {shares}")
    gap = velocity_qp.N_ROWS * params.n_steps * np.asarray(plan.solution.mu)
    for i in np.nonzero(~ok)[0][:8]:
      v, a, b, d = (float(x) for x in grid[i])
      print(
        f"  failed: v0={v:.2f} a0={a:.1f} bound={b:.3f} v_des={d:.0f}  progress violation "
        f"{float(plan.violation_progress[i]):.4f}, speed {float(plan.violation_speed[i]):.4f}, "
        f"gap {gap[i]:.3g}, cost {float(plan.objective[i]):.3g}"
      )


if __name__ == "__main__":
  main()
