"""The kernels under ``jax.jit`` on a batch sharded over devices: each shard stays on its device.

A child process with 2 CPU devices (``--xla_force_host_platform_device_count=2``; the test
session has one) compiles ``jax.jit(jax.vmap(compute_command))`` (both kernels) for inputs
placed with a ``NamedSharding`` over the batch, and the same nested in two ``vmap`` levels
sharded along the outer one. The references: the same function on one device, called on each
device's half of the batch (XLA's float32 round-off may depend on a call's batch size, so each
shard's own batch is the reference, bit for bit). Before the kernels' custom partitioning
(``jax_acc.kernels.batched``) the HLO gathered the batch onto every device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

HELPERS = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
sys.path.insert(0, sys.argv[1])
from helpers.scene_helpers import random_scenes
import jax_acc
from jax_acc.kernels import first_collision, qp

veh, params = jax_acc.VehicleParams(), jax_acc.ACCParams()
assert first_collision.available() and qp.available()
flat = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
nested = jax.vmap(flat, in_axes=(0, 0, 0, None, None))
mesh = Mesh(np.array(jax.devices()), ("batch",))
one = jax.devices()[0]
scenes = random_scenes(32, seed=3)
report = {"devices": len(jax.devices())}
for name, fn, shape in (("flat", flat, (32,)), ("nested", nested, (4, 8))):
  f = jax.jit(lambda s, vd, o, fn=fn: fn(s, vd, o, veh, params))
  args = jax.tree_util.tree_map(lambda x: np.asarray(x).reshape(shape + x.shape[1:]), scenes)
  compiled = f.lower(*jax.device_put(args, NamedSharding(mesh, P("batch")))).compile()
  hlo = compiled.as_text()
  out = compiled(*jax.device_put(args, NamedSharding(mesh, P("batch"))))
  half = shape[0] // 2
  halves = [
    f(*jax.device_put(jax.tree_util.tree_map(lambda x: x[lo : lo + half], args), one))
    for lo in (0, half)
  ]
  leaves = jax.tree_util.tree_leaves(out)
  refs = [np.concatenate([np.asarray(a), np.asarray(b)]) for a, b in
          zip(*map(jax.tree_util.tree_leaves, halves))]
  report[name] = dict(
    kernels=sorted(t for t in (qp.TARGET, first_collision.TARGET) if t in hlo),
    all_gather="all-gather" in hlo,
    sharded=all(x.sharding.spec == P("batch") and len(x.sharding.device_set) == 2
                for x in leaves),
    unequal=[i for i, (a, b) in enumerate(zip(leaves, refs))
             if not np.array_equal(np.asarray(a), b, equal_nan=True)],
    leaves=len(leaves),
    fail_safe=int(np.asarray(out.fail_safe).sum()),
  )
print(json.dumps(report))
"""


def test_a_batch_sharded_over_two_devices_stays_sharded_through_the_kernels():
  flags = os.environ.get("XLA_FLAGS", "")
  env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=2")
  run = subprocess.run(
    [sys.executable, "-c", _CHILD, str(HELPERS)],
    env=env,
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert run.returncode == 0, run.stderr[-3000:]
  report = json.loads(run.stdout.strip().splitlines()[-1])
  assert report["devices"] == 2
  for name in ("flat", "nested"):
    r = report[name]
    # Both kernels are in the program, no all-gather of the batch, every output split.
    assert r["kernels"] == ["jax_acc_tree_first_collision", "jax_acc_velocity_qp"], r
    assert not r["all_gather"] and r["sharded"], r
    assert r["unequal"] == [] and r["leaves"] >= 15, r
    # Scenes of both kinds (measured: 7 of 32 end in the fail-safe stop).
    assert 0 < r["fail_safe"] < 32, r
