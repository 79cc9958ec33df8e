"""Safe progress of ``jax.jit(jax_acc.compute_command)`` on random scenes, against numpy.

The numpy side (tests/helpers/reference_tree.py) is independent of the library: a float64
forward-Euler tree loop in the world frame, the 9-point or the analytic exact ellipse-box test,
and a loop over branches for the safe progress (docs/method.md, steps 1-4).

float32 (JAX) against float64 (numpy) can flip a collision whose state touches a box to within
rounding. Each scene is therefore also checked in numpy with the ellipse scaled by 1 - 1e-4 and by
1 + 1e-4 (both semi-axes). A collision with the smaller ellipse implies one with the larger, and
more collisions can only lower the safe progress, so for *every* scene
    collision(small) <= collision(JAX) <= collision(large)   and
    safe_progress(large) <= safe_progress(JAX) <= safe_progress(small)
must hold. A scene where the two scaled checks disagree is "borderline" and is excluded from the
exact comparison (only the bounds above are asserted there); every other scene must match numpy
exactly (collision) or to 1e-4 m (progress).

How many scenes are borderline is a property of the scene distribution, not of float32: the
ellipse value changes by about t_s*v/a ~ 0.07 between consecutive tree states, so each time a
branch crosses a box's boundary there is a chance of about 2e-4/0.07 ~ 0.3% that a state lands in
the +-1e-4 band, and a scene has tens of crossings. About 2-4% of the scenes are borderline (each
with a single state-box pair in the band); their count is bounded by 10%. The float32 flips
themselves are counted separately: the scenes where JAX disagrees with the unscaled numpy check
(measured: none) are bounded to < 1%.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from helpers import reference_tree as ref

import jax_acc
from jax_acc.core import safe_progress

PRESETS = (jax_acc.VehicleParams.passenger(), jax_acc.VehicleParams.rc_car())
PARAMS = {test: jax_acc.ACCParams(collision_test=test) for test in ("point", "exact")}
CAPACITY = 8
N_SCENES = 240
SCALE = 1e-4
PROG_TOL = 1e-4  # [m]
_compute = jax.jit(jax_acc.compute_command)


def _f32(x):
  """Rounds to float32 and back: the numpy reference sees exactly the inputs JAX sees."""
  return np.asarray(x, np.float32).astype(np.float64)


def _make_scene(i, rng):
  """One random scene: dict(veh, pose, delta, v, v_des, boxes (K, 5), kind)."""
  veh = PRESETS[i % 2]
  a, b = ref.ellipse_axes_np(veh)
  v = rng.uniform(0.0, 10.0) if i % 7 else rng.uniform(0.0, 1.0)  # some below the tree floor
  delta = rng.uniform(-0.6, 0.6)
  pose = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-math.pi, math.pi)])
  kind = ("empty", "overlap")[i % 10] if i % 10 < 2 else "random"
  boxes = []
  if kind == "empty":
    if i % 20 == 0:
      pose[:2] = 0.0  # at the world origin, on top of the padding slots' placeholder boxes
  elif kind == "overlap":
    # A box around the ego at state 0: its centre is at most (0.5a, 0.5b) away (value <= 0.5).
    c, s = math.cos(pose[2]), math.sin(pose[2])
    ex, ey = a * rng.uniform(-0.5, 0.5), b * rng.uniform(-0.5, 0.5)
    boxes.append(
      [
        pose[0] + c * ex - s * ey,
        pose[1] + s * ex + c * ey,
        rng.uniform(-math.pi, math.pi),
        a * rng.uniform(0.1, 1.0),
        b * rng.uniform(0.1, 1.0),
      ]
    )
  if kind == "random":
    k = rng.integers(1, CAPACITY + 1)
  elif kind == "overlap":
    k = rng.integers(1, 4)  # the overlapping box and up to two others
  else:
    k = 0
  states, _ = ref.tree_np(delta, v, veh, PARAMS["point"], pose=pose)
  while len(boxes) < k:
    # Near a random tree state, so that some branches collide and others do not.
    m = rng.integers(0, states.shape[0])
    n = rng.integers(4, states.shape[1])
    x, y = states[m, n, :2] + a * rng.normal(0.0, 1.2, 2)
    kind_of_box = rng.uniform()
    if kind_of_box < 0.3:  # long thin boxes: edges between test points
      length, width = a * rng.uniform(1.5, 4.0), b * rng.uniform(0.03, 0.3)
    elif kind_of_box < 0.4:  # large boxes: later states lie wholly inside (no edge in reach)
      length, width = a * rng.uniform(3.0, 8.0), a * rng.uniform(3.0, 8.0)
    else:
      length, width = a * rng.uniform(0.05, 1.0), b * rng.uniform(0.05, 1.5)
    box = np.array([x, y, rng.uniform(-math.pi, math.pi), length, width])
    # Outside "overlap" scenes, keep state 0 clear (with a generous ellipse) so that the safe
    # progress is decided further along the branches.
    if kind == "random" and ref.exact_collision_np(
      pose[0], pose[1], pose[2], box, 1.2 * a, 1.2 * b
    ):
      continue
    boxes.append(box)
  return dict(
    veh=veh,
    pose=pose,
    delta=delta,
    v=v,
    v_des=rng.uniform(0.0, 10.0),
    boxes=np.asarray(boxes, np.float64).reshape(-1, 5),
    kind=kind,
  )


def _run_jax(scene, params):
  pose = scene["pose"]
  state = jax_acc.State(
    x=float(pose[0]),
    y=float(pose[1]),
    theta=float(pose[2]),
    delta=float(scene["delta"]),
    v=float(scene["v"]),
    a=0.0,
  )
  obs = jax_acc.Obstacles.from_boxes(scene["boxes"], capacity=CAPACITY)
  out = _compute(state, float(scene["v_des"]), obs, scene["veh"], params)
  return {
    k: np.asarray(getattr(out, k))
    for k in ("tree", "collision", "safe_progress", "s_safe", "kappa_crit")
  }


def _run_numpy(scene, test):
  veh = scene["veh"]
  pose = _f32(scene["pose"])
  delta, v = _f32(scene["delta"]), _f32(scene["v"])
  states, progress = ref.tree_np(delta, v, veh, PARAMS[test], pose=pose)
  boxes = _f32(scene["boxes"])
  valid = np.ones(len(boxes), bool)
  x, y, th = states[..., 0], states[..., 1], states[..., 2]
  res = {
    "tree": states,
    "progress": progress[0],
    "kappa_crit": ref.critical_curvature_np(delta, veh, PARAMS[test]),
  }
  for label, scale in (("small", 1.0 - SCALE), ("nominal", 1.0), ("large", 1.0 + SCALE)):
    a, b = ref.ellipse_axes_np(veh, PARAMS[test], scale=scale)
    col = ref.collision_matrix_np(x, y, th, boxes, valid, a, b, test)
    sp, s_safe = ref.safe_progress_np(col, progress[0])
    res[label] = dict(collision=col, safe_progress=sp, s_safe=s_safe)
  return res


@pytest.fixture(scope="module")
def scenes():
  rng = np.random.default_rng(20240607)
  return [_make_scene(i, rng) for i in range(N_SCENES)]


@pytest.mark.parametrize("test", ["point", "exact"])
def test_safe_progress_random_scenes(scenes, test):
  params = PARAMS[test]
  m_count, n1 = params.n_branches, params.n_steps + 1
  borderline = 0
  flips = 0  # scenes where JAX and the unscaled float64 check disagree
  stats = dict(colliding=0, state0=0, partial=0, free=0, inner=0)
  for idx, scene in enumerate(scenes):
    got = _run_jax(scene, params)
    want = _run_numpy(scene, test)
    lo, hi = want["small"], want["large"]
    msg = f"scene {idx} ({scene['kind']}, {test})"
    assert got["collision"].shape == (m_count, n1) and got["safe_progress"].shape == (m_count,)
    np.testing.assert_allclose(
      got["tree"][..., :2], want["tree"][..., :2], rtol=0, atol=1e-4, err_msg=msg
    )
    np.testing.assert_allclose(
      got["kappa_crit"], want["kappa_crit"], rtol=1e-5, atol=1e-6, err_msg=msg
    )
    col = got["collision"].astype(bool)
    # Bounds, valid for every scene.
    assert not np.any(lo["collision"] & ~col), msg
    assert not np.any(col & ~hi["collision"]), msg
    assert np.all(got["safe_progress"] <= lo["safe_progress"] + PROG_TOL), msg
    assert np.all(got["safe_progress"] >= hi["safe_progress"] - PROG_TOL), msg
    assert hi["s_safe"] - PROG_TOL <= float(got["s_safe"]) <= lo["s_safe"] + PROG_TOL, msg
    if np.array_equal(lo["collision"], hi["collision"]):
      np.testing.assert_array_equal(col, lo["collision"], err_msg=msg)
      np.testing.assert_allclose(
        got["safe_progress"], lo["safe_progress"], rtol=0, atol=PROG_TOL, err_msg=msg
      )
      np.testing.assert_allclose(
        float(got["s_safe"]), lo["s_safe"], rtol=0, atol=PROG_TOL, err_msg=msg
      )
    else:
      borderline += 1
    flips += int(not np.array_equal(col, want["nominal"]["collision"]))
    # s_safe is the minimum over colliding branches, p_N if none collides.
    full = want["progress"][-1]
    if not col.any():
      stats["free"] += 1
      np.testing.assert_allclose(float(got["s_safe"]), full, rtol=0, atol=PROG_TOL, err_msg=msg)
    else:
      stats["colliding"] += 1
      stats["state0"] += int(col[:, 0].any())
      stats["partial"] += int(len(np.unique(np.round(got["safe_progress"], 3))) > 2)
      stats["inner"] += int(PROG_TOL < float(got["s_safe"]) < full - PROG_TOL)
    if scene["kind"] == "empty":
      assert not col.any(), msg  # padding slots never collide, even at the world origin
    if scene["kind"] == "overlap":
      assert col[:, 0].all() and float(got["s_safe"]) == 0.0, msg
      np.testing.assert_array_equal(got["safe_progress"], 0.0, err_msg=msg)
  assert borderline < 0.10 * len(scenes), borderline
  assert flips < 0.01 * len(scenes), flips
  # The scene set is informative.
  assert stats["free"] >= 30 and stats["colliding"] >= 100, stats
  assert stats["state0"] >= 24 and stats["partial"] >= 50 and stats["inner"] >= 80, stats


def test_point_and_exact_differ_somewhere(scenes):
  """The random scenes contain boxes that only the exact test sees (so both tests are probed)."""
  differ = 0
  for scene in scenes[:120]:
    p = _run_jax(scene, PARAMS["point"])["collision"]
    e = _run_jax(scene, PARAMS["exact"])["collision"]
    assert not np.any(p & ~e)  # a test point strictly inside implies an overlap
    differ += int(np.any(e & ~p))
  assert differ >= 5, differ


def test_branch_safe_progress_unit():
  """``branch_safe_progress`` / ``global_safe_progress`` on hand-made collision matrices."""
  progress = np.cumsum(np.r_[0.0, np.full(6, 0.5)])  # 0, 0.5, ..., 3.0
  col = np.zeros((5, 7), bool)
  col[1, 0] = True  # state 0 collides -> 0
  col[2, 3:] = True  # first hit at 3 -> progress[2] = 1.0
  col[3, [2, 5]] = True  # first hit at 2 (later hits ignored) -> 0.5
  col[4, 6] = True  # only the last state -> progress[5] = 2.5
  got = np.asarray(safe_progress.branch_safe_progress(col, progress.astype(np.float32)))
  np.testing.assert_allclose(got, [3.0, 0.0, 1.0, 0.5, 2.5], rtol=0, atol=1e-6)
  np.testing.assert_allclose(got, ref.safe_progress_np(col, progress)[0], rtol=0, atol=1e-6)
  assert float(safe_progress.global_safe_progress(got)) == 0.0
  rng = np.random.default_rng(5)
  for _ in range(50):
    col = rng.uniform(size=(17, 41)) < rng.uniform(0.0, 0.1)
    col[rng.uniform(size=17) < 0.3] = False
    progress = np.cumsum(np.r_[0.0, rng.uniform(0.0, 0.5, 40)])
    got = np.asarray(safe_progress.branch_safe_progress(col, progress.astype(np.float32)))
    want, s_safe = ref.safe_progress_np(col, progress)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(float(safe_progress.global_safe_progress(got)), s_safe, atol=1e-5)
