"""The ``jax-acc`` command line.

``jax-acc`` (or ``jax-acc step``) computes and prints one filter step for the paper scenario's
start (or a state given by flags), with compile time and latency after compilation.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _step(args) -> int:
  import jax

  import jax_acc
  from jax_acc import scenarios

  veh = jax_acc.VehicleParams.preset(args.vehicle)
  params = jax_acc.ACCParams(collision_test=args.collision_test)
  obs = jax_acc.Obstacles.from_boxes(scenarios.PAPER_BOXES, capacity=8)
  state = jax_acc.State(x=args.x, y=args.y, theta=args.theta, delta=args.delta, v=args.v,
                        a=args.a)
  step = jax.jit(jax_acc.compute_command)
  start = time.perf_counter()
  out = jax.block_until_ready(step(state, args.v_des, obs, veh, params))
  compile_s = time.perf_counter() - start
  times = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(step(state, args.v_des, obs, veh, params))
    times.append(time.perf_counter() - t0)
  print(f"jax-acc {jax_acc.__version__} · jax {jax.__version__} on {jax.devices()[0].platform}")
  print(f"scene: paper scenario (5 obstacles), {args.vehicle}, collision test "
        f"{args.collision_test}; state x={args.x} y={args.y} theta={args.theta} "
        f"delta={args.delta} v={args.v} a={args.a}, v_des={args.v_des}")
  print(f"  v_cmd        {float(out.v_cmd):8.4f} m/s")
  print(f"  a_cmd        {float(out.a_cmd):8.4f} m/s^2")
  print(f"  s_safe       {float(out.s_safe):8.4f} m   (best branch "
        f"{float(out.tree.shape[1] and out.safe_progress.max()):.4f} m)")
  print(f"  fail_safe    {bool(out.fail_safe)}   qp_converged {bool(out.qp_converged)}   "
        f"colliding branches {int(np.asarray(out.collision).any(axis=1).sum())}/"
        f"{out.collision.shape[0]}")
  print(f"  plan         stops at s = {float(out.progress[-1]):.3f} m, v_N = "
        f"{float(out.velocity[-1]):.2e} m/s, objective {float(out.objective):.4g}")
  print(f"  timing       compile {compile_s:.2f} s, latency after compilation "
        f"{1e3 * float(np.median(times)):.3f} ms (median of {args.repeats})")
  return 0


def main(argv=None) -> int:
  from jax_acc import ACCParams, scenarios
  from jax_acc.params import COLLISION_TESTS

  parser = argparse.ArgumentParser(prog="jax-acc", description=__doc__.splitlines()[0])
  sub = parser.add_subparsers(dest="command")
  step = sub.add_parser("step", help="one filter step (default command)")
  for p in (parser, step):
    p.add_argument("--x", type=float, default=0.0, help="CoM x [m] (default 0)")
    p.add_argument("--y", type=float, default=0.0, help="CoM y [m] (default 0)")
    p.add_argument("--theta", type=float, default=0.0, help="heading [rad]")
    p.add_argument("--delta", type=float, default=0.0, help="steering angle [rad]")
    p.add_argument("--v", type=float, default=scenarios.PAPER_START_SPEED, help="speed [m/s]")
    p.add_argument("--a", type=float, default=0.0, help="acceleration [m/s^2]")
    p.add_argument("--v-des", type=float, default=scenarios.PAPER_START_SPEED,
                   help="desired speed [m/s]")
    p.add_argument("--vehicle", choices=("passenger", "rc_car"), default="passenger")
    p.add_argument("--collision-test", choices=COLLISION_TESTS,
                   default=ACCParams().collision_test)
    p.add_argument("--repeats", type=int, default=200, help="timed calls after compilation")
  args = parser.parse_args(argv)
  if args.repeats < 1:
    parser.error("--repeats must be >= 1")
  return _step(args)


if __name__ == "__main__":
  sys.exit(main())
