"""Accuracy of the velocity QP against Clarabel, per iteration budget and instance kind.

    .venv/bin/python benchmarks/qp_accuracy.py [--count 400] [--qp-solver kernel jax]

Uses the instance generator and the exact reference of the tests
(tests/helpers/qp_instances.py, tests/helpers/reference_qp.py): the same number of instances of
each of its kinds (``KINDS``: free road, the terminal speed, each soft bound's slack, the
acceleration bounds reached, the progress and lateral bounds, emergency stops).
Prints, per implementation (``ACCParams.qp_solver``: the CPU kernel and the JAX version) and
``qp_iters``, the share of instances with |v_cmd - exact| <= 0.05 m/s,
|a_cmd - exact| <= 0.1 m/s^2, objective within 0.1% (or 1e-3), the share flagged unconverged
(fail-safe) and the worst errors.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

from helpers.qp_instances import KINDS, make_instances, solve_batch  # noqa: E402
from helpers.reference_qp import solve_reference  # noqa: E402

import jax_acc  # noqa: E402


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--count", type=int, default=400)
  parser.add_argument("--seed", type=int, default=11)
  parser.add_argument("--iters", type=int, nargs="+", default=[10, 15, 20, 25, 30])
  parser.add_argument(
    "--qp-solver", nargs="+", default=["kernel", "jax"], choices=["auto", "kernel", "jax"]
  )
  args = parser.parse_args()
  params = jax_acc.ACCParams()
  instances = make_instances(args.count, seed=args.seed)
  refs = [
    solve_reference(d["v0"], d["a0"], d["v_des"], d["s_safe"], d["kappa"], params)
    for d in instances
  ]
  rv = np.array([r["v"][1] for r in refs])
  ra = np.array([r["a"][1] for r in refs])
  ro = np.array([r["objective"] for r in refs])
  kinds = np.array([d["kind"] for d in instances])
  print(
    f"{args.count} instances ({', '.join(KINDS)}), float32, default qp_iters = {params.qp_iters}"
  )
  print(
    "| qp_solver | qp_iters | kind | v within 0.05 | a within 0.1 | objective within 0.1% "
    "| flagged | max dv (unflagged) |"
  )
  print("|---|---|---|---|---|---|---|---|")
  for solver, iters in ((s, i) for s in args.qp_solver for i in args.iters):
    out = solve_batch(instances, params.replace(qp_iters=iters, qp_solver=solver))
    v1, a1, cost = out["v1"], out["a1"], out["cost"]
    vp, vs = out["viol_progress"], out["viol_speed"]
    flagged = (vp > params.qp_tol_progress) | (vs > params.qp_tol_speed)
    err_o = np.abs(cost - ro)
    for kind in ("all",) + KINDS:
      m = np.ones_like(flagged) if kind == "all" else kinds == kind
      dv, da = np.abs(v1 - rv)[m], np.abs(a1 - ra)[m]
      ok_o = ((err_o <= 1e-3 * np.abs(ro)) | (err_o <= 1e-3))[m]
      unflagged = ~flagged[m]
      worst = dv[unflagged].max() if unflagged.any() else float("nan")
      print(
        f"| {solver} | {iters} | {kind} | {np.mean(dv <= 0.05):.3f} | {np.mean(da <= 0.1):.3f} | "
        f"{np.mean(ok_o):.3f} | {np.mean(flagged[m]):.3f} | {worst:.3g} |"
      )


if __name__ == "__main__":
  main()
