"""The obstacle memory on hand sequences: hold for the hold time, growth by the odometry drift
and the time unseen, fusion, release when seen free, capacity, and no memory (the paper's)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.sim import memory, perception
from jax_acc.sim.lidar import Scan
from jax_acc.sim.params import ClusterParams, MemoryParams

RULES = ClusterParams()
PARAMS = MemoryParams(hold_time=0.2, odom_drift=0.1, shape_growth=0.5, capacity=4)
NO_MEMORY = MemoryParams.none(capacity=4)
C, B = 3, 8
BOX = [2.0, 0.0, 0.0, 0.4, 0.2]


def detections(rows):
  """Detections with the given boxes in the first slots (C slots)."""
  boxes = np.tile([0.0, 0.0, 0.0, 1.0, 1.0], (C, 1))
  if rows:
    boxes[: len(rows)] = rows
  return perception.Detections(
    boxes=jnp.asarray(boxes, jnp.float32),
    valid=jnp.arange(C) < len(rows),
    n_points=jnp.where(jnp.arange(C) < len(rows), 5, 0).astype(jnp.int32),
    cluster=jnp.full((B,), -1, jnp.int32),
    n_dropped=jnp.int32(0),
  )


def scan(ego, ranges=None):
  """B beams from ``ego`` along +x, spread over +-0.07 rad; ``ranges`` None: no returns."""
  angles = jnp.linspace(-0.07, 0.07, B)
  hit = jnp.zeros(B, bool) if ranges is None else jnp.isfinite(jnp.asarray(ranges))
  r = jnp.full(B, jnp.inf) if ranges is None else jnp.asarray(ranges, jnp.float32)
  origin = jnp.asarray([ego[0], ego[1], 0.0], jnp.float32)
  pts = origin[:2] + jnp.where(hit, r, 0.0)[:, None] * jnp.stack(
    [jnp.cos(angles), jnp.sin(angles)], -1
  )
  return Scan(ranges=r, hit=hit, angles=angles, points=pts, label=jnp.full(B, -1), origin=origin)


_update = jax.jit(memory.update, static_argnames=("params", "cluster_params"))


def run(params, frames, dt=0.05):
  """Steps the memory through ``frames`` [(ego x, detection rows, ranges or None)]."""
  mem = memory.init(params.capacity, jnp.zeros(2))
  out = []
  for i, (x, rows, ranges) in enumerate(frames):
    ego = jnp.asarray([x, 0.0])
    mem = _update(mem, detections(rows), scan((x, 0.0), ranges), ego, dt * i, params, RULES)
    out.append(mem)
  return out


def test_held_for_the_hold_time_then_released():
  frames = [(0.0, [BOX], None)] + [(0.0, [], None)] * 6
  mems = run(PARAMS, frames)
  held = [int(m.valid.sum()) for m in mems]
  # last seen at t = 0; held while age <= 0.2 s: t = 0.05 .. 0.2, released at t = 0.25
  assert held == [1, 1, 1, 1, 1, 0, 0]
  assert bool(mems[0].seen[0]) and not bool(mems[1].seen[0])


def test_growth_by_drift_and_age():
  frames = [(0.0, [BOX], None), (0.1, [], None), (0.3, [], None)]
  mem = run(PARAMS, frames)[-1]
  told = memory.held(mem, PARAMS)
  # travelled 0.3 m, unseen 0.1 s: each side out by 0.1 * 0.3 + 0.5 * 0.1 = 0.08 m
  np.testing.assert_allclose(np.asarray(told.boxes[0]), [2.0, 0.0, 0.0, 0.56, 0.36], atol=1e-6)
  np.testing.assert_array_equal(np.asarray(mem.boxes[0]), np.float32(BOX))  # the base is kept


def test_fusion_holds_both_views():
  later = [2.1, 0.05, 0.0, 0.4, 0.2]  # overlaps BOX: one held box around both
  mem = run(PARAMS, [(0.0, [BOX], None), (0.0, [later], None)])[-1]
  assert int(mem.valid.sum()) == 1 and bool(mem.seen[0])
  np.testing.assert_allclose(np.asarray(mem.boxes[0]), [2.05, 0.025, 0.0, 0.5, 0.25], atol=1e-5)
  assert float(mem.last_seen[0]) == pytest.approx(0.05) and float(mem.travelled[0]) == 0.0
  apart = [3.0, 1.0, 0.0, 0.2, 0.2]  # overlaps nothing: held as a second box
  mem = run(PARAMS, [(0.0, [BOX], None), (0.0, [apart], None)])[-1]
  assert int(mem.valid.sum()) == 2 and int(mem.seen.sum()) == 1


def test_released_when_seen_free():
  # BOX spans x in [1.8, 2.2]; returns from 5 m passed through it: free
  beyond = np.full(B, 5.0)
  few = np.where(np.arange(B) < 2, 5.0, np.inf)  # 2 < free_beams = 3 returns: still held
  short = np.full(B, 2.0)  # returns from inside the box: not free
  # 3 beams through, one return inside (the object there, its detection missed): not free (a
  # missed frame's beams through the fused part of a box released it, issue 18's sweeps)
  one_inside = np.where(np.arange(B) == B // 2, 2.0, 5.0)
  for ranges, kept in ((beyond, 0), (few, 1), (short, 1), (one_inside, 1), (None, 1)):
    mem = run(PARAMS, [(0.0, [BOX], None), (0.0, [], ranges)])[-1]
    assert int(mem.valid.sum()) == kept, ranges
  # a detection that refreshes the box keeps it, whatever the free space says
  mem = run(PARAMS, [(0.0, [BOX], None), (0.0, [BOX], beyond)])[-1]
  assert int(mem.valid.sum()) == 1


def test_capacity_keeps_the_nearest():
  rows = [[d, 0.0, 0.0, 0.2, 0.2] for d in (4.0, 1.0, 3.0)]
  more = [[d, 2.0, 0.0, 0.2, 0.2] for d in (5.0, 0.5)]
  mem = run(PARAMS, [(0.0, rows, None), (0.0, more, None)])[-1]  # 5 boxes, 4 slots
  assert int(mem.n_overflow) == 1 and bool(mem.valid.all())
  kept = sorted(np.round(np.asarray(mem.boxes[:, 0]), 3).tolist())
  assert kept == [0.5, 1.0, 3.0, 4.0]  # the farthest (5, 2) left out


def test_no_memory_tells_each_frame_only():
  seq = [(0.0, [BOX], None), (0.05, [], None), (0.1, [[3.0, 1.0, 0.3, 0.3, 0.2], BOX], None)]
  for mem, (_, rows, _) in zip(run(NO_MEMORY, seq), seq, strict=True):
    told = memory.held(mem, NO_MEMORY)
    got = np.asarray(told.boxes)[np.asarray(told.valid)]
    assert sorted(map(tuple, got.round(6))) == sorted(map(tuple, np.float32(rows).round(6)))


def test_overlap_against_sampling():
  rng = np.random.default_rng(4)
  a = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(-3, 3, 40), rng.uniform(0.2, 1, (40, 2))]
  b = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(-3, 3, 40), rng.uniform(0.2, 1, (40, 2))]
  got = np.asarray(jax.jit(memory.overlap)(jnp.asarray(a), jnp.asarray(b)))
  # a sampled reference: a grid of points of a_i inside b_j (misses only slivers)
  g = (np.arange(30) + 0.5) / 30 - 0.5
  u, v = np.meshgrid(g, g)
  agree = 0
  for i in range(40):
    x, y, yaw, length, width = a[i]
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.stack([x + c * u * length - s * v * width, y + s * u * length + c * v * width], -1)
    for j in range(40):
      d = pts.reshape(-1, 2) - b[j, :2]
      cb, sb = np.cos(b[j, 2]), np.sin(b[j, 2])
      du, dv = d[:, 0] * cb + d[:, 1] * sb, -d[:, 0] * sb + d[:, 1] * cb
      sampled = np.any((np.abs(du) <= b[j, 3] / 2) & (np.abs(dv) <= b[j, 4] / 2))
      if sampled:
        assert got[i, j]
      agree += got[i, j] == sampled
  assert agree >= 0.97 * 1600 and got.mean() > 0.2  # both outcomes are reached


@pytest.mark.parametrize("bad", [dict(hold_time=-1.0), dict(capacity=0), dict(gate=-0.1)])
def test_bad_parameters_name_the_field(bad):
  with pytest.raises(ValueError, match=next(iter(bad))):
    MemoryParams(**bad)
