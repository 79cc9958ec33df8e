"""Throughput benchmark of the jax_acc safety filter on CPU, against a sequential numpy + Clarabel peer.

What it measures (every number comes from this one run; ratios use numbers of this run only):

1. Batched throughput of ``jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None,
   None)))`` at B = 1, 100, 1000, 10000, 100000 random scenes (M = 17, N = 40, 8 obstacle slots),
   the batch sharded over the two CPU cores (``--xla_force_host_platform_device_count=2``, a 1-D
   mesh splitting the batch axis, ``jax.shard_map`` over it; B = 1 runs unsharded on one device).
   The QP runs in its default implementation (``ACCParams.qp_solver = "auto"``: the fused CPU
   kernel of ``jax_acc.kernels.qp``); ``--qp-solver jax`` measures the JAX version. B = 100000
   runs as 50 calls of 2000 (per-call throughput peaks near 1000-2000 scenes; the outputs of all
   chunks stay alive until the pass ends; XLA's buffer estimate for one unchunked call is reported
   too, compiled but not run) and is timed as one pass after the cold pass. Two variants:
   ``full`` returns the whole ``FilterOutput`` (incl. the (M, N+1, 5) tree), ``sweep`` jits a wrapper
   returning only (v_cmd, a_cmd, s_safe, fail_safe). Each (B, variant) runs in a fresh subprocess,
   so the cold start (trace + compile + first call) is honest and the peak RSS (``VmHWM`` of
   /proc/self/status) is that run's alone. Steady state is the median of several calls after the
   first one, each ended by ``jax.block_until_ready``.
2. The sequential peer, same outputs, one core: numpy (vectorised over branches, obstacles and test
   points, a Python loop over scenes) for tree + point-test collision check + safe progress +
   critical curvature, then Clarabel through its direct Python API (sparse QP built once,
   ``solver.update(q=, b=)`` per scene) on the soft-constrained QP of ``jax_acc.core.velocity_qp``'s
   docstring (exact discretisation, slacks with cost 50 t + 0.25 t^2, hard progress and speed
   bounds). The peer skips the QP when s_safe < s_safe_min (the command is the stop anyway).
3. Single-scene latency of ``jax.jit(compute_command)`` (median over 200 calls) and its compile time.
4. Closed-loop-like warm start at B = 10000: every scene advances one step along its plan (pose by
   the planned s_1 along the current course, v = v_1, a = a_1), and is solved cold and warm-started
   from ``velocity_qp.shift(out.solution)``; scenes/s of both and max |v_cmd(warm) - v_cmd(cold)|;
   the QP kernel's iteration counts on those scenes, cold and warm.
5. Accuracy at the benchmarked settings (``params.qp_iters`` as shipped): v_cmd / a_cmd of jax_acc
   (float32) against the peer (float64 numpy + Clarabel) on the same random scenes.
6. Where the time goes, at B = 10000 on 2 devices: (a) tree + collision + safe progress + critical
   curvature only, (a') the same returning the world-frame tree and collision matrix, (b) the QP only
   on precomputed problems (skipping those with s_safe < s_safe_min, as the filter does), (a)+(b) composed in one jit without the filter's input checks,
   (c) the whole filter with sweep outputs (with all outputs it is the
   table's B = 10000 row), and (c) on one device (scaling check); all compiled first, then timed in
   interleaved rounds; CPU time per scene is reported next to wall time. ``--trace`` also writes a
   jax.profiler trace of one sweep call to benchmarks/results/trace/ (not meant to be committed).

The random scenes: pose uniform in [-100, 100]^2 m x [-pi, pi); speed v, desired speed v_des uniform
in [0, 10] m/s; steering delta uniform in [-0.5, 0.5] rad; acceleration a uniform in [-2, 1.5]
m/s^2; 1-8 boxes (uniform count) centred at 0-30 m ahead and -6..6 m sideways in the vehicle frame,
uniform yaw, length and width uniform in [0.5, 4] m, padded to 8 slots.

Background load: the run samples /proc/stat around every measurement and reports how many cores
other processes kept busy meanwhile (``foreign cores``); numbers taken while that is well above 0
understate the filter.

Run (from the repository root)::

    .venv/bin/python benchmarks/throughput.py            # full run, ~8 min on 2 idle cores
    .venv/bin/python benchmarks/throughput.py --quick    # smoke run, ~1.5 min
    .venv/bin/python benchmarks/throughput.py --trace    # also save a profiler trace
    .venv/bin/python benchmarks/throughput.py --wait-quiet 60   # shared machine: before each
        # measurement wait up to 60 s for other processes to leave the cores idle

It prints a markdown table (as in benchmarks/README.md) and writes
benchmarks/results/throughput.json (``--quick`` writes throughput_quick.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
N_DEVICES = 2
CAPACITY = 8
MAX_CALL = 10_000  # larger batches are split into calls of CHUNK scenes
CHUNK = 2_000  # per-call throughput peaks around 1000-2000 scenes (500-1000 per device)


# ----------------------------------------------------------------------------------------------
# Machine and load helpers (no jax)
# ----------------------------------------------------------------------------------------------


def _status_kib(field):
  with open("/proc/self/status") as f:
    for line in f:
      if line.startswith(field + ":"):
        return int(line.split()[1])
  return -1


def _rss_mib():
  return _status_kib("VmRSS") / 1024.0


def _hwm_mib():
  return _status_kib("VmHWM") / 1024.0


def _cpu_model():
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or "unknown"


def _system_busy_s():
  """CPU-seconds spent busy by all CPUs since boot (from /proc/stat)."""
  with open("/proc/stat") as f:
    fields = [int(x) for x in f.readline().split()[1:]]
  user, nice, system, idle, iowait, irq, softirq = fields[:7]
  steal = fields[7] if len(fields) > 7 else 0
  return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _own_cpu_s():
  t = os.times()
  return t.user + t.system


class LoadMeter:
  """Wall time, own CPU time and other processes' CPU time over an interval."""

  def __enter__(self):
    self.t0, self.own0, self.sys0 = time.perf_counter(), _own_cpu_s(), _system_busy_s()
    return self

  def __exit__(self, *exc):
    self.wall = time.perf_counter() - self.t0
    own = _own_cpu_s() - self.own0
    busy = _system_busy_s() - self.sys0
    self.own_cores = own / max(self.wall, 1e-9)
    # /proc/stat ticks are coarse (10 ms): clamp the small negative noise.
    self.foreign_cores = max(busy - own, 0.0) / max(self.wall, 1e-9)
    return False

  def as_dict(self):
    return dict(wall_s=self.wall, own_cores=self.own_cores, foreign_cores=self.foreign_cores)


# ----------------------------------------------------------------------------------------------
# Random scenes (numpy only, deterministic in (n, seed))
# ----------------------------------------------------------------------------------------------


def make_scenes(n, seed):
  """n random scenes as float32 numpy arrays (see the module docstring)."""
  rng = np.random.default_rng(seed)
  x0 = rng.uniform(-100.0, 100.0, n)
  y0 = rng.uniform(-100.0, 100.0, n)
  th0 = rng.uniform(-math.pi, math.pi, n)
  v = rng.uniform(0.0, 10.0, n)
  v_des = rng.uniform(0.0, 10.0, n)
  delta = rng.uniform(-0.5, 0.5, n)
  a = rng.uniform(-2.0, 1.5, n)
  count = rng.integers(1, CAPACITY + 1, n)
  lon = rng.uniform(0.0, 30.0, (n, CAPACITY))
  lat = rng.uniform(-6.0, 6.0, (n, CAPACITY))
  yaw_local = rng.uniform(-math.pi, math.pi, (n, CAPACITY))
  length = rng.uniform(0.5, 4.0, (n, CAPACITY))
  width = rng.uniform(0.5, 4.0, (n, CAPACITY))
  c, s = np.cos(th0)[:, None], np.sin(th0)[:, None]
  boxes = np.stack(
    [
      x0[:, None] + c * lon - s * lat,
      y0[:, None] + s * lon + c * lat,
      np.angle(np.exp(1j * (th0[:, None] + yaw_local))),
      length,
      width,
    ],
    axis=-1,
  )
  valid = np.arange(CAPACITY)[None, :] < count[:, None]
  boxes[~valid] = (0.0, 0.0, 0.0, 1.0, 1.0)  # the padding of Obstacles.from_boxes
  f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)
  return dict(
    x=f32(x0),
    y=f32(y0),
    theta=f32(th0),
    delta=f32(delta),
    v=f32(v),
    a=f32(a),
    v_des=f32(v_des),
    boxes=f32(boxes),
    valid=valid,
  )


# ----------------------------------------------------------------------------------------------
# Workers (each runs in its own subprocess; jax is imported only there)
# ----------------------------------------------------------------------------------------------


def _import_jax():
  flag = f"--xla_force_host_platform_device_count={N_DEVICES}"
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
  os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
  t0 = time.perf_counter()
  import jax

  jax.config.update("jax_enable_compilation_cache", False)
  import jax_acc  # noqa: F401

  assert len(jax.devices()) == N_DEVICES, jax.devices()
  return jax, time.perf_counter() - t0


def _to_pytrees(sc, lo=0, hi=None):
  import jax_acc

  sl = slice(lo, hi)
  state = jax_acc.State(
    x=sc["x"][sl],
    y=sc["y"][sl],
    theta=sc["theta"][sl],
    delta=sc["delta"][sl],
    v=sc["v"][sl],
    a=sc["a"][sl],
  )
  obs = jax_acc.Obstacles(boxes=sc["boxes"][sl], valid=sc["valid"][sl])
  return state, sc["v_des"][sl], obs


def _acc_params(jax_acc):
  """The benchmarked ACCParams: the defaults, with ``--qp-solver`` (passed to the workers in
  the environment)."""
  return jax_acc.ACCParams(qp_solver=os.environ.get("JAX_ACC_BENCH_QP_SOLVER", "auto"))


def _placement(jax, batch):
  """Where a batch of this size goes: sharded over the devices, or device 0 for B = 1."""
  from jax.sharding import Mesh, NamedSharding, PartitionSpec

  if batch % N_DEVICES != 0:
    return jax.devices()[0]
  mesh = Mesh(np.array(jax.devices()), ("batch",))
  return NamedSharding(mesh, PartitionSpec("batch"))


def _memory_stats(compiled):
  try:
    m = compiled.memory_analysis()
    return dict(
      temp_mib=m.temp_size_in_bytes / 2**20,
      output_mib=m.output_size_in_bytes / 2**20,
      argument_mib=m.argument_size_in_bytes / 2**20,
      note="per device",
    )
  except Exception as e:  # memory_analysis is best effort on CPU
    return dict(error=repr(e))


def _compile(jax, fn, args):
  """AOT trace + lower + compile; returns (compiled, seconds).

  Arguments whose arrays are batch-sharded (``_placement``) go through ``jax.shard_map`` (the
  rest replicated): XLA's automatic partitioner cannot split the QP kernel's custom call and
  would gather the batch onto every device (see jax_acc/kernels/qp.py).
  """
  from jax.sharding import NamedSharding, PartitionSpec

  sharded = lambda x: isinstance(getattr(x, "sharding", None), NamedSharding)
  mesh = next((x.sharding.mesh for x in jax.tree_util.tree_leaves(args) if sharded(x)), None)
  if mesh is not None:

    def spec(arg):
      leaves = jax.tree_util.tree_leaves(arg)
      return PartitionSpec("batch") if leaves and all(map(sharded, leaves)) else PartitionSpec()

    fn = jax.shard_map(
      fn,
      mesh=mesh,
      in_specs=tuple(spec(a) for a in args),
      out_specs=PartitionSpec("batch"),
      check_vma=False,
    )
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  return compiled, time.perf_counter() - t0


def _time_calls(jax, call, reps):
  times = []
  with LoadMeter() as meter:
    for _ in range(reps):
      t0 = time.perf_counter()
      out = call()
      jax.block_until_ready(out)
      times.append(time.perf_counter() - t0)
      del out
  return times, meter


def _interleaved(jax, calls, reps):
  """Times several compiled calls in rounds (a, b, c, a, b, c, ...), so that a change of the
  background load hits all of them alike. Returns {name: dict(times_s, median_s, cpu_s_per_call,
  foreign_cores)}."""
  acc = {k: dict(times=[], cpu=0.0, foreign=0.0) for k in calls}
  for _ in range(reps):
    for name, call in calls.items():
      with LoadMeter() as m:
        out = call()
        jax.block_until_ready(out)
        del out
      a = acc[name]
      a["times"].append(m.wall)
      a["cpu"] += m.own_cores * m.wall
      a["foreign"] += m.foreign_cores * m.wall
  return {
    k: dict(
      times_s=a["times"],
      median_s=float(np.median(a["times"])),
      cpu_s_per_call=a["cpu"] / reps,
      own_cores=a["cpu"] / sum(a["times"]),
      foreign_cores=a["foreign"] / sum(a["times"]),
    )
    for k, a in acc.items()
  }


def _reps_for(seconds_per_call, target_s, lo, hi):
  return int(min(hi, max(lo, round(target_s / max(seconds_per_call, 1e-6)))))


def _variant_fn(variant):
  import jax

  import jax_acc

  batched = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  if variant == "full":
    return batched

  def sweep(state, v_des, obs, veh, params):
    out = batched(state, v_des, obs, veh, params)
    return out.v_cmd, out.a_cmd, out.s_safe, out.fail_safe

  return sweep


def worker_throughput(cfg):
  """One (B, variant) throughput measurement, in a fresh process."""
  jax, import_s = _import_jax()
  import jax_acc

  batch, variant = cfg["batch"], cfg["variant"]
  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  sc = make_scenes(batch, cfg["seed"])
  chunk = min(batch, cfg["chunk"])
  n_chunks = batch // chunk
  assert n_chunks * chunk == batch
  place = _placement(jax, chunk)
  chunks = [
    jax.device_put(_to_pytrees(sc, i * chunk, (i + 1) * chunk), place) for i in range(n_chunks)
  ]
  jax.block_until_ready(chunks)
  rss_before = _rss_mib()
  fn = _variant_fn(variant)
  t_cold0 = time.perf_counter()
  compiled, compile_s = _compile(jax, fn, (*chunks[0], veh, params))
  run_pass = lambda: [compiled(*c, veh, params) for c in chunks]
  t0 = time.perf_counter()
  jax.block_until_ready(run_pass())
  first_s = time.perf_counter() - t0
  cold_s = time.perf_counter() - t_cold0
  reps = _reps_for(first_s, cfg["target_s"], cfg["min_reps"], cfg["max_reps"])
  times, meter = _time_calls(jax, run_pass, reps)
  median = float(np.median(times))
  peak_rss = _hwm_mib()
  chunk_memory = _memory_stats(compiled)
  unchunked = None
  if cfg.get("probe_unchunked") and n_chunks > 1:
    # What one unchunked call would need (compile only, never run): XLA's buffer assignment.
    del compiled
    whole = jax.device_put(_to_pytrees(sc), _placement(jax, batch))
    c_whole, c_s = _compile(jax, fn, (*whole, veh, params))
    unchunked = dict(
      batch=batch,
      compile_s=c_s,
      xla_memory=_memory_stats(c_whole),
      peak_rss_after_compile_mib=_hwm_mib(),
    )
  return dict(
    kind="throughput",
    unchunked_probe=unchunked,
    batch=batch,
    variant=variant,
    chunk=chunk,
    n_chunks=n_chunks,
    devices=1 if not hasattr(place, "mesh") else N_DEVICES,
    qp_iters=params.qp_iters,
    import_s=import_s,
    compile_s=compile_s,
    first_call_s=first_s,
    cold_start_s=cold_s,
    times_s=times,
    median_s=median,
    scenes_per_s=batch / median,
    rss_before_compile_mib=rss_before,
    peak_rss_mib=peak_rss,
    xla_memory=chunk_memory,
    load=meter.as_dict(),
    jax_version=jax.__version__,
  )


def worker_latency(cfg):
  """Single-scene latency of jit(compute_command), one device."""
  jax, import_s = _import_jax()
  import jax_acc

  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  sc = make_scenes(cfg["calls"], cfg["seed"])
  scenes = [
    jax.device_put(_to_pytrees(sc, i, i + 1), jax.devices()[0]) for i in range(cfg["calls"])
  ]
  scenes = [jax.tree_util.tree_map(lambda x: x[0], s) for s in scenes]  # unbatched
  jax.block_until_ready(scenes)
  t0 = time.perf_counter()
  compiled, compile_s = _compile(jax, jax_acc.compute_command, (*scenes[0], veh, params))
  jax.block_until_ready(compiled(*scenes[0], veh, params))
  cold_s = time.perf_counter() - t0
  for s in scenes[:10]:  # warm-up
    jax.block_until_ready(compiled(*s, veh, params))
  times = []
  with LoadMeter() as meter:
    for s in scenes:
      t = time.perf_counter()
      jax.block_until_ready(compiled(*s, veh, params))
      times.append(time.perf_counter() - t)
  t = np.asarray(times)
  return dict(
    kind="latency",
    calls=len(times),
    compile_s=compile_s,
    cold_start_s=cold_s,
    qp_iters=params.qp_iters,
    median_ms=1e3 * float(np.median(t)),
    p10_ms=1e3 * float(np.percentile(t, 10)),
    p90_ms=1e3 * float(np.percentile(t, 90)),
    min_ms=1e3 * float(t.min()),
    peak_rss_mib=_hwm_mib(),
    load=meter.as_dict(),
  )


def worker_jax_outputs(cfg):
  """jax_acc outputs on the peer's scenes (for the agreement / accuracy check)."""
  jax, _ = _import_jax()
  import jax_acc

  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  sc = make_scenes(cfg["n"], cfg["seed"])
  args = jax.device_put(_to_pytrees(sc), _placement(jax, cfg["n"]))
  fn = jax.jit(jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None)))
  out = jax.device_get(fn(*args, veh, params))
  np.savez(
    cfg["npz"],
    v_cmd=out.v_cmd,
    a_cmd=out.a_cmd,
    s_safe=out.s_safe,
    fail_safe=out.fail_safe,
    qp_converged=out.qp_converged,
    kappa=out.kappa_crit,
    safe_progress=out.safe_progress,
    qp_violation=out.qp_violation,
  )
  return dict(kind="jax_outputs", n=cfg["n"], qp_iters=params.qp_iters)


def _step_along_plan(jax, states, out, veh):
  """Next control instant: the pose moves by the planned s_1 along the current course."""
  import jax.numpy as jnp

  from jax_acc.core import dynamics

  @jax.jit
  def step(states, s1, v1, a1):
    beta = dynamics.slip_angle(states.delta, veh)
    course = states.theta + beta
    return states.replace(
      x=states.x + s1 * jnp.cos(course),
      y=states.y + s1 * jnp.sin(course),
      theta=states.theta + s1 * jnp.sin(beta) / veh.lr,
      v=v1,
      a=a1,
    )

  return step(states, out["s1"], out["v1"], out["a1"])


def _qp_iterations(jax, jax_acc, params, veh, state, v_des, obs, warm=None):
  """Iterations the QP kernel takes per scene in the filter (its ``moved`` count), or None when
  the kernel is not in use: dict of the mean over solved scenes, the share that spends the whole
  budget, and the share skipped (s_safe < s_safe_min, no iteration)."""
  import jax.numpy as jnp

  from jax_acc.core import filter as acc_filter
  from jax_acc.core import velocity_qp
  from jax_acc.kernels import qp as qp_kernel

  if params.qp_solver == "jax" or not qp_kernel.available():
    return None
  n = params.n_steps

  def one(st, vd, ob, ws):
    inputs = acc_filter.prepare_inputs(st, vd, ob, params, ws)
    st, ws = inputs.state, inputs.warm_start
    env = acc_filter.safety_envelope(st, inputs.obstacles, veh, params)
    problem = velocity_qp.make_problem(st.v, st.a, inputs.v_des, env.s_safe, env.kappa_crit, params)
    skip = env.s_safe < params.s_safe_min
    jerk0 = jnp.zeros(n) if ws is None else ws.jerk
    duals0 = jnp.ones((velocity_qp.N_ROWS, n)) if ws is None else ws.duals
    budget = jnp.where(skip, 0, params.qp_iters).astype(jnp.int32)
    return qp_kernel.iterate(problem, params, jerk0, duals0, budget)[1], skip

  in_axes = (0, 0, 0, None if warm is None else 0)
  moved, skip = (
    np.asarray(x) for x in jax.jit(jax.vmap(one, in_axes=in_axes))(state, v_des, obs, warm)
  )
  solved = moved[~skip]
  return dict(
    mean=float(solved.mean()) if solved.size else 0.0,
    frac_full_budget=float(np.mean(solved >= params.qp_iters)) if solved.size else 0.0,
    frac_skipped=float(skip.mean()),
  )


def worker_warm(cfg):
  """Closed-loop-like warm start: step along the plan, re-solve cold and warm."""
  jax, _ = _import_jax()
  import jax_acc
  from jax_acc.core import velocity_qp

  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  batch = cfg["batch"]
  sc = make_scenes(batch, cfg["seed"])
  state0, v_des, obs = jax.device_put(_to_pytrees(sc), _placement(jax, batch))

  def pick(o):
    return dict(
      v_cmd=o.v_cmd,
      a_cmd=o.a_cmd,
      fail_safe=o.fail_safe,
      solution=o.solution,
      v1=o.velocity[:, 1],
      a1=o.acceleration[:, 1],
      s1=o.progress[:, 1],
    )

  cold_fn = lambda s, vd, ob, veh, p: pick(
    jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))(s, vd, ob, veh, p)
  )
  warm_fn = lambda s, vd, ob, veh, p, ws: pick(
    jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None, 0))(s, vd, ob, veh, p, ws)
  )
  cold, cold_compile_s = _compile(jax, cold_fn, (state0, v_des, obs, veh, params))
  out0 = jax.block_until_ready(cold(state0, v_des, obs, veh, params))
  state1 = _step_along_plan(jax, state0, out0, veh)
  ws = jax.jit(jax.vmap(velocity_qp.shift))(out0["solution"])
  warm, warm_compile_s = _compile(jax, warm_fn, (state1, v_des, obs, veh, params, ws))
  res_cold = jax.block_until_ready(cold(state1, v_des, obs, veh, params))
  res_warm = jax.block_until_ready(warm(state1, v_des, obs, veh, params, ws))
  timing = _interleaved(
    jax,
    dict(
      cold=lambda: cold(state1, v_des, obs, veh, params),
      warm=lambda: warm(state1, v_des, obs, veh, params, ws),
    ),
    cfg["reps"],
  )
  vc, vw = np.asarray(res_cold["v_cmd"]), np.asarray(res_warm["v_cmd"])
  ac, aw = np.asarray(res_cold["a_cmd"]), np.asarray(res_warm["a_cmd"])
  fc, fw = np.asarray(res_cold["fail_safe"]), np.asarray(res_warm["fail_safe"])
  dv = np.abs(vw - vc)
  iterations = dict(
    cold=_qp_iterations(jax, jax_acc, params, veh, state1, v_des, obs),
    warm=_qp_iterations(jax, jax_acc, params, veh, state1, v_des, obs, ws),
  )
  return dict(
    kind="warm",
    batch=batch,
    qp_iters=params.qp_iters,
    qp_iterations=iterations,
    cold_compile_s=cold_compile_s,
    warm_compile_s=warm_compile_s,
    cold_times_s=timing["cold"]["times_s"],
    warm_times_s=timing["warm"]["times_s"],
    cold_scenes_per_s=batch / timing["cold"]["median_s"],
    warm_scenes_per_s=batch / timing["warm"]["median_s"],
    max_abs_dv=float(dv.max()),
    frac_dv_gt_0p05=float(np.mean(dv > 0.05)),
    frac_dv_gt_1e_3=float(np.mean(dv > 1e-3)),
    max_abs_da=float(np.abs(aw - ac).max()),
    fail_safe_cold=int(fc.sum()),
    fail_safe_warm=int(fw.sum()),
    fail_safe_flips=int((fc != fw).sum()),
    max_abs_dv_both_ok=float(dv[~fc & ~fw].max()) if np.any(~fc & ~fw) else 0.0,
    load=dict(
      foreign_cores=float(np.mean([t["foreign_cores"] for t in timing.values()])),
      cold=timing["cold"],
      warm=timing["warm"],
    ),
    peak_rss_mib=_hwm_mib(),
  )


def worker_profile(cfg):
  """Where the time goes at one batch size: front end, QP, whole filter, 1 vs 2 devices."""
  jax, _ = _import_jax()
  import jax_acc
  from jax_acc.core import filter as acc_filter
  from jax_acc.core import tree, velocity_qp

  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  batch = cfg["batch"]
  sc = make_scenes(batch, cfg["seed"])
  place = _placement(jax, batch)
  args = jax.device_put(_to_pytrees(sc), place)

  def front_one(state, obs, world_tree):
    # The filter's steps 1-4 (no input sanitising).
    env = acc_filter.safety_envelope(state, obs, veh, params)
    front = (env.s_safe, env.safe_progress, env.kappa_crit)
    if world_tree:
      return front + (tree.to_world(env.states, state.x, state.y, state.theta), env.collision)
    return front

  front = lambda s, vd, ob, veh_, p: jax.vmap(lambda s1, o1: front_one(s1, o1, False))(s, ob)
  front_tree = lambda s, vd, ob, veh_, p: jax.vmap(lambda s1, o1: front_one(s1, o1, True))(s, ob)

  def composed_one(state, v_des, obs):
    # (a) then (b) in one executable: no input sanitising, objective or fail-safe logic.
    s_safe, _, kappa = front_one(state, obs, False)
    pr = velocity_qp.make_problem(state.v, state.a, v_des, s_safe, kappa, params)
    sol = velocity_qp.solve(pr, params)
    _, v, a = velocity_qp.rollout(sol.jerk, state.v, state.a, params)
    return v[1], a[1], s_safe

  composed = lambda s, vd, ob, veh_, p: jax.vmap(composed_one)(s, vd, ob)

  def qp_only(problem, p):
    def one(pr):
      sol = velocity_qp.solve(pr, p, skip=pr.s_safe < p.s_safe_min)  # as the filter runs it
      _, v, a = velocity_qp.rollout(sol.jerk, pr.v0, pr.a0, p)
      return sol, v[1], a[1]

    return jax.vmap(one)(problem)

  results, calls = {}, {}

  def prepare(name, fn, fargs):
    try:
      compiled, compile_s = _compile(jax, fn, fargs)
      jax.block_until_ready(compiled(*fargs))  # first call, untimed
      results[name] = dict(compile_s=compile_s)
      calls[name] = lambda: compiled(*fargs)
      return compiled
    except Exception as e:  # a profile stage must not sink the whole benchmark
      results[name] = dict(error=repr(e))
      return None

  full_args = (*args, veh, params)
  front_c = prepare("front", front, full_args)
  prepare("front_with_tree", front_tree, full_args)
  if front_c is not None:
    s_safe, _, kappa = front_c(*full_args)
    state, v_des, _ = args
    problem = jax.jit(jax.vmap(velocity_qp.make_problem, in_axes=(0, 0, 0, 0, 0, None)))(
      state.v, state.a, v_des, s_safe, kappa, params
    )
    problem = jax.block_until_ready(problem)
    prepare("qp_only", qp_only, (problem, params))
  prepare("front_plus_qp", composed, full_args)
  prepare("filter_sweep", _variant_fn("sweep"), full_args)
  if cfg.get("full_output", False):  # the table's B = 10000 row already measures it
    prepare("filter_full", _variant_fn("full"), full_args)
  if cfg.get("one_device", True) and batch % N_DEVICES == 0:
    args1 = jax.device_put(_to_pytrees(sc), jax.devices()[0])
    prepare("filter_sweep_1device", _variant_fn("sweep"), (*args1, veh, params))
  for name, t in _interleaved(jax, calls, cfg["reps"]).items():
    results[name].update(
      t,
      scenes_per_s=batch / t["median_s"],
      cpu_us_per_scene=1e6 * t["cpu_s_per_call"] / batch,
      load=dict(foreign_cores=t["foreign_cores"]),
    )
  trace_dir = None
  if cfg.get("trace"):
    trace_dir = str(RESULTS / "trace")
    with jax.profiler.trace(trace_dir):
      jax.block_until_ready(calls["filter_sweep"]())
  return dict(
    kind="profile",
    batch=batch,
    qp_iters=params.qp_iters,
    stages=results,
    trace_dir=trace_dir,
    peak_rss_mib=_hwm_mib(),
  )


# ----------------------------------------------------------------------------------------------
# The sequential peer: numpy front end + Clarabel QP, one scene at a time
# ----------------------------------------------------------------------------------------------


class ClarabelVelocityQP:
  """The velocity QP of jax_acc.core.velocity_qp's docstring, as a persistent Clarabel problem.

  Variables ``z = [j_0..j_{N-1}, s_1..s_N, v_1..v_N, a_1..a_N, t_au, t_al, t_ju, t_jl]`` (8N):
  jerk, states of stages 1..N (stage 0 is data), one slack per soft bound and stage. Equalities
  are the exact discretisation; inequalities the hard progress/speed bounds, the soft acceleration
  and jerk bounds minus their slacks, and the slacks' sign. P and A are built once; a scene only
  changes q (the v_des term) and b (v0, a0, s_safe, the speed bounds).
  """

  def __init__(self, p):
    import clarabel
    import scipy.sparse as sp

    self.clarabel = clarabel
    n = self.n = p.n_steps
    t = p.horizon / n
    self.t, self.t2, self.t3 = t, t * t / 2.0, t**3 / 6.0
    self.p = p
    self.J, self.S, self.V, self.A, self.T = 0, n, 2 * n, 3 * n, 4 * n
    nz = 8 * n
    diag = np.zeros(nz)
    diag[self.V] = 2.0 * p.w_vdes
    diag[self.V + n - 1] = 2.0 * p.w_vterm
    diag[self.T :] = 2.0 * p.w_slack_quad
    P = sp.diags(diag).tocsc()
    self.q0 = np.zeros(nz)
    self.q0[self.T :] = p.w_slack_lin
    # Equalities x_{n+1} - A x_n - B j_n = 0 (rows s, v, a per stage; stage-0 terms go to b).
    rows, cols, vals = [], [], []

    def put(r, c, v):
      rows.append(r)
      cols.append(c)
      vals.append(v)

    t, t2, t3 = self.t, self.t2, self.t3
    for k in range(n):
      rs, rv, ra = k, n + k, 2 * n + k
      put(rs, self.S + k, 1.0)
      put(rs, self.J + k, -t3)
      put(rv, self.V + k, 1.0)
      put(rv, self.J + k, -t2)
      put(ra, self.A + k, 1.0)
      put(ra, self.J + k, -t)
      if k > 0:
        put(rs, self.S + k - 1, -1.0)
        put(rs, self.V + k - 1, -t)
        put(rs, self.A + k - 1, -t2)
        put(rv, self.V + k - 1, -1.0)
        put(rv, self.A + k - 1, -t)
        put(ra, self.A + k - 1, -1.0)
    # Inequalities A z <= b: s <= s_safe, v <= vub, -v <= -v_min, a - t_au <= a_max,
    # -a - t_al <= -a_min, j - t_ju <= j_max, -j - t_jl <= j_max, -t <= 0.
    r0 = 3 * n
    blocks = [
      ((self.S, 1.0),),
      ((self.V, 1.0),),
      ((self.V, -1.0),),
      ((self.A, 1.0), (self.T, -1.0)),
      ((self.A, -1.0), (self.T + n, -1.0)),
      ((self.J, 1.0), (self.T + 2 * n, -1.0)),
      ((self.J, -1.0), (self.T + 3 * n, -1.0)),
    ]
    for b_i, terms in enumerate(blocks):
      for k in range(n):
        for col, val in terms:
          put(r0 + b_i * n + k, col + k, val)
    r0 += 7 * n
    for k in range(4 * n):
      put(r0 + k, self.T + k, -1.0)
    m = r0 + 4 * n
    A = sp.csc_matrix((vals, (rows, cols)), shape=(m, nz))
    self.b0 = np.zeros(m)
    o = 3 * n
    self.b0[o + 2 * n : o + 3 * n] = -p.v_min
    self.b0[o + 3 * n : o + 4 * n] = p.a_max
    self.b0[o + 4 * n : o + 5 * n] = -p.a_min
    self.b0[o + 5 * n : o + 7 * n] = p.j_max
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False  # required for data updates
    settings.max_threads = 1
    cones = [clarabel.ZeroConeT(3 * n), clarabel.NonnegativeConeT(11 * n)]
    b = self.b0.copy()
    b[o : o + n] = 1e3
    b[o + n : o + 2 * n] = p.v_max
    self.solver = clarabel.DefaultSolver(P, self.q0.copy(), A, b, cones, settings)
    self.ok_status = {str(clarabel.SolverStatus.Solved), str(clarabel.SolverStatus.AlmostSolved)}

  def solve(self, v0, a0, v_des, s_safe, v_upper):
    """Returns (ok, v_1, a_1, status string, iterations)."""
    n, t, t2 = self.n, self.t, self.t2
    q = self.q0.copy()
    q[self.V] = -2.0 * self.p.w_vdes * v_des
    b = self.b0.copy()
    b[0] = t * v0 + t2 * a0
    b[n] = v0 + t * a0
    b[2 * n] = a0
    o = 3 * n
    b[o : o + n] = s_safe
    b[o + n : o + 2 * n] = v_upper
    self.solver.update(q=q, b=b)
    sol = self.solver.solve()
    status = str(sol.status)
    x = sol.x
    return status in self.ok_status, x[self.V], x[self.A], status, sol.iterations


class NumpyFrontEnd:
  """Tree + point-test collision + safe progress + critical curvature of one scene, in numpy."""

  def __init__(self, veh, p):
    self.veh, self.p = veh, p
    n, m = p.n_steps, p.n_branches
    self.ts = p.horizon / n
    self.k = np.arange(n + 1, dtype=np.float64)
    self.rates = -p.ddelta_max + 2.0 * p.ddelta_max * np.arange(m) / (m - 1)
    self.ea = math.sqrt(2.0) * max(veh.front_overhang, veh.rear_overhang) + p.ellipse_margin
    self.eb = math.sqrt(2.0) * veh.width / 2.0 + p.ellipse_margin
    su, sw = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], indexing="ij")
    self.su, self.sw = su.ravel(), sw.ravel()  # the 9 test points

  def slip(self, delta):
    veh = self.veh
    return np.arctan(veh.lr * np.tan(delta) / (veh.lf + veh.lr))

  def __call__(self, x0, y0, th0, delta, v, boxes):
    """boxes: (k, 5) valid boxes, world frame. Returns (s_safe, per_branch (M,), kappa (N+1,))."""
    p, veh, ts = self.p, self.veh, self.ts
    d0 = min(max(delta, -veh.delta_max), veh.delta_max)
    # Tree (closed form of the forward-Euler recursion: constant rate, speed independent of steer).
    steer = np.clip(d0 + self.k * ts * self.rates[:, None], -veh.delta_max, veh.delta_max)
    v0 = max(v, p.v_tree_floor)
    speed = np.maximum(v0 - self.k * ts * v0 / p.horizon, 0.0)
    step = ts * speed[:-1]
    progress = np.concatenate([[0.0], np.cumsum(step)])
    beta = self.slip(steer[:, :-1])
    theta = np.zeros(steer.shape)
    np.cumsum(step * np.sin(beta) / veh.lr, axis=1, out=theta[:, 1:])
    course = theta[:, :-1] + beta
    xs = np.zeros(steer.shape)
    ys = np.zeros(steer.shape)
    np.cumsum(step * np.cos(course), axis=1, out=xs[:, 1:])
    np.cumsum(step * np.sin(course), axis=1, out=ys[:, 1:])
    # Boxes into the vehicle frame; drop the ones no tree state can reach (exact culling: a test
    # point inside an ellipse lies within progress_N + ea of the origin).
    c, s = math.cos(th0), math.sin(th0)
    dx, dy = boxes[:, 0] - x0, boxes[:, 1] - y0
    bx, by = c * dx + s * dy, -s * dx + c * dy
    half_diag = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    near = np.hypot(bx, by) - half_diag < progress[-1] + self.ea
    if np.any(near):
      yaw = boxes[near, 2] - th0
      cy, sy = np.cos(yaw), np.sin(yaw)
      hl, hw = 0.5 * boxes[near, 3], 0.5 * boxes[near, 4]
      px = (bx[near, None] + self.su * (hl * cy)[:, None] - self.sw * (hw * sy)[:, None]).ravel()
      py = (by[near, None] + self.su * (hl * sy)[:, None] + self.sw * (hw * cy)[:, None]).ravel()
      ct, st = np.cos(theta)[..., None], np.sin(theta)[..., None]
      ddx, ddy = px - xs[..., None], py - ys[..., None]  # (M, N+1, points)
      lon = (ct * ddx + st * ddy) * (1.0 / self.ea)
      lat = (ct * ddy - st * ddx) * (1.0 / self.eb)
      hits = np.any(lon * lon + lat * lat < 1.0, axis=-1)  # (M, N+1)
      any_hit = hits.any(axis=1)
      first = hits.argmax(axis=1)
      per_branch = np.where(
        any_hit, np.where(first > 0, progress[np.maximum(first - 1, 0)], 0.0), progress[-1]
      )
    else:
      per_branch = np.full(p.n_branches, progress[-1])
    s_safe = per_branch.min()
    rate = p.ddelta_max if delta > 0 else -p.ddelta_max
    crit = np.clip(d0 + self.k * ts * rate, -veh.delta_max, veh.delta_max)
    kappa = np.sin(self.slip(crit)) / veh.lr
    return s_safe, per_branch, kappa


def worker_peer(cfg):
  """The sequential peer on cfg['n'] scenes; one core."""
  import jax_acc  # only for the parameter defaults (params.py is the single source of truth)

  veh, params = jax_acc.VehicleParams.passenger(), _acc_params(jax_acc)
  pf = lambda x: float(x)
  p = type("P", (), {f: pf(getattr(params, f)) for f in params.float_fields()})()
  p.n_steps, p.n_branches = params.n_steps, params.n_branches
  v = type(
    "V",
    (),
    {
      f: pf(getattr(veh, f))
      for f in ("lf", "lr", "width", "front_overhang", "rear_overhang", "delta_max")
    },
  )()
  t0 = time.perf_counter()
  front = NumpyFrontEnd(v, p)
  qp = ClarabelVelocityQP(p)
  setup_s = time.perf_counter() - t0
  sc = make_scenes(cfg["n"], cfg["seed"])
  n = cfg["n"]
  f64 = {k: np.asarray(val, np.float64) for k, val in sc.items() if k != "valid"}
  out = {k: np.zeros(n) for k in ("v_cmd", "a_cmd", "s_safe")}
  out["fail_safe"] = np.zeros(n, bool)
  out["kappa"] = np.zeros((n, p.n_steps + 1))
  statuses, iters = [], []
  t_front = t_qp = 0.0
  # warm-up of both code paths (first-call overheads of numpy / clarabel), not timed
  front(0.0, 0.0, 0.0, 0.1, 5.0, f64["boxes"][0][sc["valid"][0]])
  qp.solve(5.0, 0.0, 5.0, 10.0, np.full(p.n_steps, p.v_max))
  with LoadMeter() as meter:
    for i in range(n):
      ta = time.perf_counter()
      boxes = f64["boxes"][i][sc["valid"][i]]
      s_safe, _, kappa = front(
        f64["x"][i], f64["y"][i], f64["theta"][i], f64["delta"][i], f64["v"][i], boxes
      )
      v_upper = np.minimum(p.v_max, np.sqrt(p.a_lat_max / np.maximum(np.abs(kappa[1:]), 1e-9)))
      tb = time.perf_counter()
      if s_safe < p.s_safe_min:
        ok, v1, a1, status, it = False, 0.0, 0.0, "skipped (s_safe < s_safe_min)", 0
      else:
        ok, v1, a1, status, it = qp.solve(
          f64["v"][i], f64["a"][i], f64["v_des"][i], s_safe, v_upper
        )
      tc = time.perf_counter()
      t_front += tb - ta
      t_qp += tc - tb
      out["fail_safe"][i] = (s_safe < p.s_safe_min) or not ok
      out["v_cmd"][i] = 0.0 if out["fail_safe"][i] else v1
      out["a_cmd"][i] = 0.0 if out["fail_safe"][i] else a1
      out["s_safe"][i] = s_safe
      out["kappa"][i] = kappa
      statuses.append(status)
      iters.append(it)
  np.savez(cfg["npz"], **out)
  total = t_front + t_qp
  solved = [k for k, s in zip(iters, statuses) if not s.startswith("skipped")]
  counts = {s: statuses.count(s) for s in sorted(set(statuses))}
  return dict(
    kind="peer",
    n=n,
    setup_s=setup_s,
    front_s=t_front,
    qp_s=t_qp,
    total_s=total,
    scenes_per_s=n / total,
    front_us_per_scene=1e6 * t_front / n,
    qp_us_per_solve=1e6 * t_qp / max(len(solved), 1),
    qp_solves=len(solved),
    clarabel_iters_mean=float(np.mean(solved)) if solved else 0.0,
    statuses=counts,
    load=meter.as_dict(),
  )


WORKERS = dict(
  throughput=worker_throughput,
  latency=worker_latency,
  jax_outputs=worker_jax_outputs,
  warm=worker_warm,
  profile=worker_profile,
  peer=worker_peer,
)


# ----------------------------------------------------------------------------------------------
# Orchestration
# ----------------------------------------------------------------------------------------------


def wait_quiet(max_wait_s, threshold=0.25, window_s=2.0):
  """Waits (up to max_wait_s) until other processes keep fewer than `threshold` cores busy.

  Returns (seconds waited, foreign cores in the last window). The orchestrator itself is idle
  while it samples, so all busy time in the window is foreign.
  """
  t0 = time.perf_counter()
  while True:
    with LoadMeter() as m:
      time.sleep(window_s)
    waited = time.perf_counter() - t0
    if m.foreign_cores < threshold or waited >= max_wait_s:
      return waited, m.foreign_cores


def run_worker(cfg, timeout_s, max_wait_s=0.0):
  """Runs one worker in a fresh interpreter; returns its result dict (or an error dict)."""
  waited, load_before = wait_quiet(max_wait_s) if max_wait_s > 0 else (0.0, None)
  with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
    result_path = f.name
  env = dict(os.environ)
  env.setdefault("PYTHONPATH", "")
  env["PYTHONPATH"] = f"{ROOT / 'src'}:{env['PYTHONPATH']}".rstrip(":")
  if cfg["kind"] == "peer":  # the peer is sequential: keep BLAS (unused at these sizes) on one core
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
  cmd = [
    sys.executable,
    str(Path(__file__).resolve()),
    "--worker",
    json.dumps(cfg),
    "--worker-out",
    result_path,
  ]
  t0 = time.perf_counter()
  try:
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
  except subprocess.TimeoutExpired:
    return dict(kind=cfg["kind"], error=f"timed out after {timeout_s} s", cfg=cfg)
  wall = time.perf_counter() - t0
  try:
    with open(result_path) as f:
      res = json.load(f)
  except (OSError, json.JSONDecodeError):
    tail = (proc.stderr or "")[-2000:]
    return dict(kind=cfg["kind"], error=f"worker failed (rc={proc.returncode}): {tail}", cfg=cfg)
  finally:
    try:
      os.unlink(result_path)
    except OSError:
      pass
  res["process_wall_s"] = wall
  res["waited_for_quiet_s"] = waited
  res["foreign_cores_before"] = load_before
  res["cfg"] = cfg
  return res


def foreign_load(res):
  """Mean background load (cores) seen by a worker's timed section, or None."""
  if res.get("kind") == "profile":
    vals = [r["foreign_cores"] for r in res.get("stages", {}).values() if "foreign_cores" in r]
    return float(np.mean(vals)) if vals else None
  return _get(res, "load", "foreign_cores")


def run_measured(cfg, timeout_s, wq, deadline, log):
  """run_worker, plus (with --wait-quiet) one rerun of a measurement taken under background load
  (> 0.3 cores), while the run is before its deadline; keeps the less loaded of the two."""
  res = run_worker(cfg, timeout_s, wq)
  load = foreign_load(res)
  if wq > 0 and load is not None and load > 0.3 and time.perf_counter() < deadline:
    log(f"  background load {load:.2f} cores: measuring again")
    again = run_worker(cfg, timeout_s, wq)
    load2 = foreign_load(again)
    if load2 is not None and load2 < load:
      again["discarded_attempt_foreign_cores"] = load
      return again
    res["discarded_attempt_foreign_cores"] = load2
  return res


def compare(peer_npz, jax_npz):
  pe, jx = np.load(peer_npz), np.load(jax_npz)
  dv = np.abs(pe["v_cmd"] - jx["v_cmd"])
  da = np.abs(pe["a_cmd"] - jx["a_cmd"])
  ds = np.abs(pe["s_safe"] - jx["s_safe"])
  dk = np.abs(pe["kappa"] - jx["kappa"])
  fs_p, fs_j = pe["fail_safe"].astype(bool), jx["fail_safe"].astype(bool)
  both = ~fs_p & ~fs_j
  worst = int(np.argmax(dv))
  return dict(
    n=int(dv.size),
    frac_v_within_0p05=float(np.mean(dv <= 0.05)),
    frac_a_within_0p1=float(np.mean(da <= 0.1)),
    max_abs_dv=float(dv.max()),
    max_abs_da=float(da.max()),
    worst_scene=worst,
    worst_scene_v=(float(pe["v_cmd"][worst]), float(jx["v_cmd"][worst])),
    frac_s_safe_within_1mm=float(np.mean(ds <= 1e-3)),
    max_abs_ds_safe=float(ds.max()),
    max_abs_dkappa=float(dk.max()),
    fail_safe_peer=int(fs_p.sum()),
    fail_safe_jax=int(fs_j.sum()),
    fail_safe_disagree=int((fs_p != fs_j).sum()),
    n_both_solved=int(both.sum()),
    frac_v_within_0p05_both_solved=float(np.mean(dv[both] <= 0.05)) if both.any() else 1.0,
    frac_a_within_0p1_both_solved=float(np.mean(da[both] <= 0.1)) if both.any() else 1.0,
    jax_qp_converged=int(jx["qp_converged"].sum()),
  )


def _fmt_rate(x):
  if x is None:
    return "n/a"
  return f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def _get(d, *keys, default=None):
  for k in keys:
    if not isinstance(d, dict) or k not in d:
      return default
    d = d[k]
  return d


def render(report):
  """The markdown summary."""
  m = report["machine"]
  peer = report.get("peer", {})
  peer_rate = peer.get("scenes_per_s")
  lines = []
  lines.append(
    f"Machine: {m['cpu_model']}, {m['cpu_count']} cores ({N_DEVICES} XLA CPU devices), "
    f"jax {m['jax']}, numpy {m['numpy']}, clarabel {m['clarabel']}, "
    f"Python {m['python']}; qp_iters = {report.get('qp_iters')}, qp_solver = {report.get('qp_solver', 'auto')}, M = 17, N = 40, "
    f"8 obstacle slots, float32"
    + (f"; GLIBC_TUNABLES={m['glibc_tunables']}" if m.get("glibc_tunables") else "")
    + "."
  )
  lines.append("")
  lines.append(
    "| B | scenes/s (full output) | scenes/s (sweep outputs) | compile s (full / sweep) "
    "| cold start s (full / sweep) | peak RSS MiB (full / sweep) "
    "| speed-up vs peer (full / sweep) | background load, cores (full / sweep) |"
  )
  lines.append("|---:|---:|---:|---:|---:|---:|---:|---:|")
  for b in report["batches"]:
    f = report["throughput"].get(f"{b}/full", {})
    s = report["throughput"].get(f"{b}/sweep", {})

    def pair(key, fmt):
      vals = [fmt(r[key]) if key in r else "err" for r in (f, s)]
      return " / ".join(vals)

    sp = lambda r: (
      f"{r['scenes_per_s'] / peer_rate:,.1f}x" if "scenes_per_s" in r and peer_rate else "n/a"
    )
    bg = lambda r: f"{_get(r, 'load', 'foreign_cores', default=float('nan')):.2f}"
    label = f"{b:,}" + (
      f" ({f['n_chunks']} x {f['chunk']:,})" if _get(f, "n_chunks", default=1) > 1 else ""
    )
    lines.append(
      f"| {label} | {_fmt_rate(f.get('scenes_per_s'))} | {_fmt_rate(s.get('scenes_per_s'))} "
      f"| {pair('compile_s', lambda x: f'{x:.1f}')} "
      f"| {pair('cold_start_s', lambda x: f'{x:.1f}')} "
      f"| {pair('peak_rss_mib', lambda x: f'{x:,.0f}')} | {sp(f)} / {sp(s)} "
      f"| {bg(f)} / {bg(s)} |"
    )
  lines.append("")
  for b in report["batches"]:
    f = report["throughput"].get(f"{b}/full", {})
    probe = f.get("unchunked_probe")
    if f.get("n_chunks", 1) > 1:
      msg = (
        f"- B = {b:,} ran as {f['n_chunks']} calls of {f['chunk']:,} scenes (one compiled "
        f"executable, all chunks dispatched before blocking, every chunk's outputs kept "
        f"until the pass ends); steady state = {len(f.get('times_s', []))} timed pass after "
        f"the cold pass."
      )
      mem = _get(probe, "xla_memory", default={})
      if "temp_mib" in mem:
        msg += (
          f" One unchunked call (compiled, not run) would need, by XLA's buffer assignment, "
          f"{N_DEVICES * mem['temp_mib'] / 1024:.1f} GiB of temporaries + "
          f"{N_DEVICES * mem['output_mib'] / 1024:.1f} GiB of outputs (full variant; "
          f"{N_DEVICES * f['xla_memory']['temp_mib'] / 1024:.2f} GiB temporaries per chunk)."
        )
      lines.append(msg)
  if peer_rate:
    lines.append(
      f"- Peer (numpy tree + point test + safe progress + curvature, Clarabel "
      f"{m['clarabel']} direct API per scene, one core, {peer['n']} scenes): "
      f"**{peer_rate:,.0f} scenes/s** ({1e3 / peer_rate:.2f} ms/scene: front end "
      f"{peer['front_us_per_scene']:.0f} us, QP {peer['qp_us_per_solve']:.0f} us per "
      f"solve over {peer['qp_solves']} solves, {peer['clarabel_iters_mean']:.1f} "
      f"Clarabel iterations on average; the rest skipped as s_safe < 0.1 m; background "
      f"load {_get(peer, 'load', 'foreign_cores', default=float('nan')):.2f} cores)."
    )
  else:
    lines.append(f"- Peer: failed ({peer.get('error', 'not run')})")
  lat = report.get("latency", {})
  if "median_ms" in lat:
    lines.append(
      f"- Single-scene latency, jit(compute_command), one device: median "
      f"{lat['median_ms']:.3f} ms (p10 {lat['p10_ms']:.3f}, p90 {lat['p90_ms']:.3f}) over "
      f"{lat['calls']} calls; compile {lat['compile_s']:.1f} s "
      f"(cold start {lat['cold_start_s']:.1f} s)."
    )
  else:
    lines.append(f"- Latency: failed ({lat.get('error')})")
  w = report.get("warm", {})
  if "warm_scenes_per_s" in w:
    lines.append(
      f"- Warm start (closed-loop-like step along the plan, B = {w['batch']:,}, 2 devices, "
      f"full filter outputs + solution): warm {_fmt_rate(w['warm_scenes_per_s'])} vs cold "
      f"{_fmt_rate(w['cold_scenes_per_s'])} scenes/s; v_cmd(warm) - v_cmd(cold): max "
      f"{w['max_abs_dv']:.3g} m/s ({100 * w['frac_dv_gt_0p05']:.2f}% of scenes > 0.05 m/s, "
      f"{100 * w['frac_dv_gt_1e_3']:.2f}% > 1e-3; max over scenes solved by both "
      f"{w['max_abs_dv_both_ok']:.3g}), fail-safe flips {w['fail_safe_flips']} "
      f"(cold {w['fail_safe_cold']}, warm {w['fail_safe_warm']}); cold and warm calls "
      f"interleaved, background load {w['load']['foreign_cores']:.2f} cores."
    )
    it = w.get("qp_iterations") or {}
    if it.get("cold") and it.get("warm"):
      c, wa = it["cold"], it["warm"]
      lines.append(
        f"- QP iterations at these settings (kernel's count, same B = {w['batch']:,} "
        f"scenes): {100 * c['frac_skipped']:.1f}% skipped (s_safe < s_safe_min: the stop, "
        f"no iteration); the others take {c['mean']:.1f} cold / {wa['mean']:.1f} warm on "
        f"average of the budget of {w['qp_iters']}, {100 * c['frac_full_budget']:.1f}% / "
        f"{100 * wa['frac_full_budget']:.1f}% spend all of it."
      )
  else:
    lines.append(f"- Warm start: failed ({w.get('error')})")
  acc = report.get("accuracy", {})
  if "frac_v_within_0p05" in acc:
    lines.append(
      f"- Accuracy vs the peer (float32 jax_acc, qp_iters = {report.get('qp_iters')}, vs "
      f"float64 numpy + Clarabel, {acc['n']} scenes): v_cmd within 0.05 m/s "
      f"{100 * acc['frac_v_within_0p05']:.1f}%, a_cmd within 0.1 m/s^2 "
      f"{100 * acc['frac_a_within_0p1']:.1f}%; max |dv| {acc['max_abs_dv']:.3g} m/s, max "
      f"|da| {acc['max_abs_da']:.3g} m/s^2; fail-safe peer {acc['fail_safe_peer']} / jax "
      f"{acc['fail_safe_jax']} (disagree {acc['fail_safe_disagree']}); s_safe within 1 mm "
      f"{100 * acc['frac_s_safe_within_1mm']:.1f}% (max diff {acc['max_abs_ds_safe']:.3g} m), "
      f"kappa max diff {acc['max_abs_dkappa']:.2g}. On the {acc['n_both_solved']} scenes "
      f"neither flags fail-safe: v within 0.05 "
      f"{100 * acc['frac_v_within_0p05_both_solved']:.1f}%, a within 0.1 "
      f"{100 * acc['frac_a_within_0p1_both_solved']:.1f}%."
    )
  else:
    lines.append(f"- Accuracy: failed ({acc.get('error')})")
  prof = report.get("profile", {})
  st = prof.get("stages", {})
  if st:

    def part(name, label):
      r = st.get(name, {})
      if "median_s" not in r:
        return f"{label}: err"
      return (
        f"{label} {1e3 * r['median_s']:,.0f} ms ({_fmt_rate(r['scenes_per_s'])} scenes/s, "
        f"{r['cpu_us_per_scene']:.0f} CPU-us/scene, compile {r['compile_s']:.1f} s)"
      )

    fl = [r.get("foreign_cores") for r in st.values() if "foreign_cores" in r]
    lines.append(
      f"- Profile at B = {prof['batch']:,}, 2 devices, stages timed in interleaved rounds "
      f"(background load {np.mean(fl) if fl else float('nan'):.2f} cores), median per call: "
      + "; ".join(
        [
          part("front", "(a) tree + collision + safe progress + curvature"),
          part("front_with_tree", "(a') same, returning world tree + collisions"),
          part("qp_only", "(b) QP only, precomputed problems"),
          part("front_plus_qp", "(a)+(b) in one jit, no input checks"),
          part("filter_sweep", "(c) full filter, sweep outputs"),
          part("filter_sweep_1device", "(c) on 1 device"),
        ]
      )
      + "."
    )
    for key, what in (("median_s", "wall time"), ("cpu_s_per_call", "CPU time")):
      a, b, ab, c = (
        st.get(k, {}).get(key) for k in ("front", "qp_only", "front_plus_qp", "filter_sweep")
      )
      if a and b and c:
        msg = (
          f"  Shares of the sweep filter's {what}: front end {100 * a / c:.0f}%, QP "
          f"{100 * b / c:.0f}%"
        )
        if ab:
          msg += (
            f", composing them in one jit {100 * (ab - a - b) / c:+.0f}%, the filter's "
            f"input sanitising + objective + fail-safe logic {100 * (c - ab) / c:.0f}%."
          )
        else:
          msg += f", rest {100 * (c - a - b) / c:.0f}%."
        lines.append(msg)
    one, two = (st.get(k, {}).get("median_s") for k in ("filter_sweep_1device", "filter_sweep"))
    if one and two:
      lines.append(f"  2-device scaling at B = {prof['batch']:,}: {one / two:.2f}x over 1 device.")
  iters = {
    r.get("qp_iters")
    for r in [
      *report["throughput"].values(),
      report.get("latency", {}),
      report.get("warm", {}),
      report.get("profile", {}),
    ]
    if isinstance(r, dict) and r.get("qp_iters") is not None
  }
  iters.add(report.get("qp_iters"))
  iters.discard(None)
  if len(iters) > 1:
    lines.append(
      f"- WARNING: params.qp_iters changed during the run ({sorted(iters)}): "
      f"src/ was edited meanwhile; rows are not comparable."
    )
  loads = [r.get("load", {}).get("foreign_cores") for r in report["throughput"].values()]
  loads = [x for x in loads if x is not None]
  if loads:
    lines.append(
      f"- Background load (other processes, during the throughput measurements): "
      f"mean {np.mean(loads):.2f} cores, max {np.max(loads):.2f} cores of "
      f"{m['cpu_count']}."
    )
  return "\n".join(lines)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--quick", action="store_true", help="short smoke run (small B, few repeats)")
  ap.add_argument(
    "--qp-solver",
    choices=("auto", "kernel", "jax"),
    default="auto",
    help="ACCParams.qp_solver of the benchmarked filter (default: auto)",
  )
  ap.add_argument("--trace", action="store_true", help="save a jax.profiler trace (profile step)")
  ap.add_argument("--out", type=Path, default=None, help="JSON output path")
  ap.add_argument(
    "--wait-quiet",
    type=float,
    default=0.0,
    metavar="S",
    help="before each measurement wait up to S seconds for other processes to "
    "leave the cores idle (shared machines), and measure once more what "
    "ran under background load; 0 = do not wait",
  )
  ap.add_argument(
    "--retry-budget",
    type=float,
    default=None,
    metavar="S",
    help="with --wait-quiet: no reruns once the run is S seconds old "
    "(default 420, 60 with --quick)",
  )
  ap.add_argument("--worker", help=argparse.SUPPRESS)
  ap.add_argument("--worker-out", help=argparse.SUPPRESS)
  args = ap.parse_args(argv)

  if args.worker:
    cfg = json.loads(args.worker)
    res = WORKERS[cfg["kind"]](cfg)
    with open(args.worker_out, "w") as f:
      json.dump(res, f)
    return 0

  from importlib import metadata

  os.environ["JAX_ACC_BENCH_QP_SOLVER"] = args.qp_solver  # read by the workers
  quick = args.quick
  wq = args.wait_quiet
  out_path = args.out or RESULTS / ("throughput_quick.json" if quick else "throughput.json")
  RESULTS.mkdir(parents=True, exist_ok=True)
  batches = [1, 100, 1000] if quick else [1, 100, 1000, 10_000, 100_000]
  n_peer = 20 if quick else 200
  prof_batch = 1000 if quick else 10_000
  machine = dict(
    cpu_model=_cpu_model(),
    cpu_count=os.cpu_count(),
    jax=metadata.version("jax"),
    jaxlib=metadata.version("jaxlib"),
    numpy=np.__version__,
    clarabel=metadata.version("clarabel"),
    python=platform.python_version(),
    glibc_tunables=os.environ.get("GLIBC_TUNABLES", ""),
    loadavg_start=os.getloadavg(),
  )
  report = dict(
    quick=quick,
    machine=machine,
    batches=batches,
    throughput={},
    settings=dict(
      n_devices=N_DEVICES,
      chunk=CHUNK,
      max_call=MAX_CALL,
      capacity=CAPACITY,
      n_peer=n_peer,
      profile_batch=prof_batch,
    ),
  )
  t_start = time.perf_counter()
  log = lambda msg: print(
    f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True
  )
  tmp = Path(tempfile.mkdtemp(prefix="jax_acc_bench_"))
  budget = args.retry_budget if args.retry_budget is not None else (60.0 if quick else 420.0)
  deadline = time.perf_counter() + budget

  # 2 + 5: the peer and jax_acc on the same scenes (seed 1).
  log(f"peer on {n_peer} scenes")
  report["peer"] = run_measured(
    dict(kind="peer", n=n_peer, seed=1, npz=str(tmp / "peer.npz")), 600, wq, deadline, log
  )
  log("jax_acc on the peer's scenes")
  jo = run_worker(dict(kind="jax_outputs", n=n_peer, seed=1, npz=str(tmp / "jax.npz")), 600)
  report["qp_iters"] = jo.get("qp_iters")
  report["qp_solver"] = args.qp_solver
  if "error" in report["peer"] or "error" in jo:
    report["accuracy"] = dict(error=report["peer"].get("error") or jo.get("error"))
  else:
    report["accuracy"] = compare(tmp / "peer.npz", tmp / "jax.npz")

  # 1: throughput, each (B, variant) in a fresh process.
  for b in batches:
    for variant in ("full", "sweep"):
      big = b > MAX_CALL  # chunked: one steady pass (of n_chunks calls) after the cold pass
      cfg = dict(
        kind="throughput",
        batch=b,
        variant=variant,
        seed=0,
        chunk=(CHUNK if big else b),
        target_s=(1.0 if quick else 6.0),
        min_reps=(1 if big else 3),
        max_reps=(1 if big else (10 if quick else 30)),
      )
      log(f"throughput B={b} {variant}")
      cfg["probe_unchunked"] = variant == "full" and big
      r = run_measured(cfg, 900, wq, deadline, log)
      report["throughput"][f"{b}/{variant}"] = r
      if "scenes_per_s" in r:
        log(
          f"  {r['scenes_per_s']:,.0f} scenes/s, compile {r['compile_s']:.1f} s, "
          f"peak RSS {r['peak_rss_mib']:,.0f} MiB, foreign load {r['load']['foreign_cores']:.2f}"
        )
      else:
        log(f"  error: {r.get('error')}")

  # 3: latency.
  log("single-scene latency")
  report["latency"] = run_measured(dict(kind="latency", calls=200, seed=2), 600, wq, deadline, log)
  # 4: warm start.
  log("warm start")
  report["warm"] = run_measured(
    dict(kind="warm", batch=prof_batch, seed=3, reps=3), 600, wq, deadline, log
  )
  # 6: profile.
  log("profile")
  report["profile"] = run_measured(
    dict(kind="profile", batch=prof_batch, seed=0, reps=3, trace=bool(args.trace), one_device=True),
    900,
    wq,
    deadline,
    log,
  )
  machine["loadavg_end"] = os.getloadavg()
  shutil.rmtree(tmp, ignore_errors=True)
  report["total_wall_s"] = time.perf_counter() - t_start
  report["markdown"] = render(report)
  with open(out_path, "w") as f:
    json.dump(report, f, indent=1, default=float)
  print(report["markdown"])
  print(
    f"\n(total {report['total_wall_s']:.0f} s; JSON: {out_path.relative_to(ROOT) if out_path.is_relative_to(ROOT) else out_path})"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
