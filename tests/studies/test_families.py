"""Families with moving road users (the ``[traffic]`` section of jax_acc.studies.families): what
each kind of road user does, the prediction-error label against its closed form, safe starts,
and that road users leave the rest of a scenario as it was."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_acc.core import filter as filter_lib
from jax_acc.sim import traffic
from jax_acc.studies import families

SWEEPS = Path(__file__).resolve().parents[2] / "sweeps"


@functools.cache
def _family(count=96):
  fam = families.load_family(SWEEPS / "traffic_prediction_errors.toml")
  return fam.replace(scenarios=count, duration=6.0)


@functools.cache
def _scenes():
  """96 scenarios of the prediction-error family (every kind of road user), 6 s, and the
  kinds, change times and decelerations drawn, recovered from the script's rows."""
  fam = _family()
  return jax.tree_util.tree_map(
    np.asarray, jax.jit(jax.vmap(lambda i: families.scenario(fam, i)))(jnp.arange(96))
  )


def _users(sc, i):
  """(static slots, traffic rows) of scenario ``i``: the road users are the rows after the
  family's ``capacity`` static slots."""
  k = _family().capacity
  world = jax.tree_util.tree_map(lambda x: x[i], sc["obstacles"])
  return world, np.nonzero(world.valid[0, k:])[0] + k


def _tangent_and_offset(x, y, kappa):
  """The reference arc's tangent angle at the point nearest (x, y) and the point's left offset
  from it (hand geometry: the arc of curvature kappa from the origin, heading +x, is a circle
  about (0, 1/kappa))."""
  if abs(kappa) < 1e-9:
    return 0.0, y
  sign, radius = math.copysign(1.0, kappa), 1.0 / abs(kappa)
  phi = math.atan2(x * sign, (1.0 / kappa - y) * sign)
  dist = math.hypot(x, y - 1.0 / kappa)
  return phi, (radius - dist) if kappa > 0 else (dist - radius)


def test_road_users_move_and_head_as_their_kind_says():
  """In every scenario: the static slots stand still; cars (4.5 x 1.8 m) never speed up (they
  keep their speed, turn or brake to a stop) and head along the path's tangent or against it;
  pedestrians (0.6 x 0.6 m) walk at most 1.8 m/s across the path toward the reference; 1-4
  road users, every count drawn."""
  sc = _scenes()
  fam = _family()
  k = fam.capacity
  users = sc["labels"]["n_road_users"]
  assert users.min() >= 1 and users.max() <= 4 and len(set(users.tolist())) == 4
  seen = set()
  for i in range(len(users)):
    world, rows = _users(sc, i)
    assert len(rows) == users[i]
    still = world.boxes[:, :k][:, world.valid[0, :k]]
    np.testing.assert_array_equal(still, np.broadcast_to(still[:1], still.shape))
    kappa = float(sc["operator"].path_curvature[i])
    for r in rows:
      x, y, yaw = (float(v) for v in world.boxes[0, r, :3])
      phi, offset = _tangent_and_offset(x, y, kappa)
      turn = math.remainder(yaw - phi, 2.0 * math.pi)
      speed = world.speed[:, r]
      if np.allclose(world.boxes[0, r, 3:], 0.6):
        assert speed.max() <= 1.8 + 1e-5
        assert abs(turn + math.copysign(math.pi / 2, offset)) < 1e-3, (i, r, turn, offset)
        seen.add("walker")
      else:
        np.testing.assert_allclose(world.boxes[0, r, 3:], [4.5, 1.8], rtol=1e-6)
        assert speed.max() <= speed[0] + 1e-4
        along = abs(turn) < 1e-3
        assert along or abs(abs(turn) - math.pi) < 1e-3, (i, r, turn)
        seen.add("car stops" if speed[-1] == 0.0 and speed[0] > 0 else "car")
        seen.add("along" if along else "against")
  assert seen == {"walker", "car", "car stops", "along", "against"}


def test_prediction_error_label_matches_the_closed_form_for_a_braking_lead():
  """For a scene whose only road user that changes its motion is a braking car, the label is
  the prediction's travel ``v T_H`` (from 50 ms before the brake to one horizon after it: the
  50 ms are driven at ``v`` in both) less the true braking travel ``min(v^2 / 2d, v T_H -
  d T_H^2 / 2)`` (d read off the sampled speeds), within the 10 ms step on which the brake
  begins; scenes whose road users all keep their motion have 0."""
  sc = _scenes()
  horizon = float(_family().acc.horizon)
  checked = exact = 0
  for i in range(len(sc["labels"]["n_road_users"])):
    world, rows = _users(sc, i)
    label = float(sc["labels"]["prediction_error"][i])
    changing = [
      r for r in rows if np.ptp(world.speed[:, r]) > 1e-4 or np.ptp(world.yaw_rate[:, r]) > 1e-6
    ]
    if not changing:
      assert label == 0.0, (i, label)
      exact += 1
      continue
    speed = world.speed[:, changing[0]]
    car = np.allclose(world.boxes[0, changing[0], 3:], [4.5, 1.8])
    if len(changing) != 1 or not car or speed[-1] != 0.0 or np.ptp(world.yaw_rate[:, changing[0]]):
      continue  # not a lone braking car
    v = float(speed[0])
    drop = int(np.nonzero(speed < v - 1e-4)[0][0])  # the first sample after the brake began
    if drop < 2 or drop * 0.05 + horizon > 6.0 or speed[drop + 1] == 0.0:
      continue  # too early, or the horizon after the brake leaves the run
    decel = float(speed[drop] - speed[drop + 1]) / 0.05
    travel = v * v / (2 * decel) if v / decel <= horizon else v * horizon - decel * horizon**2 / 2
    assert label == pytest.approx(v * horizon - travel, abs=0.01 * v + 0.02), (i, v, decel)
    checked += 1
  assert checked >= 3 and exact >= 3, (checked, exact)


def test_starts_are_safe_and_road_users_leave_the_rest_of_the_scene_alone():
  """The ACC's first command is never the fail-safe stop (every road user starts beyond the
  tree's reach by its travel over one horizon); and the road users draw from their own keys,
  so without them the same family gives the same static boxes, start and operator."""
  sc = _scenes()
  fam = _family()
  first = jax.jit(
    jax.vmap(
      lambda s: filter_lib.compute_command(
        s["initial"],
        s["operator"].v_des,
        traffic.observe(s["obstacles"], 0.0),
        s["vehicle"],
        fam.acc,
      )
    )
  )(sc)
  assert not np.asarray(first.fail_safe).any()
  bare = fam.replace(ranges={**fam.ranges, "traffic": {**fam.ranges["traffic"], "count": (0, 0)}})
  plain = jax.tree_util.tree_map(
    np.asarray, jax.jit(jax.vmap(lambda i: families.scenario(bare, i)))(jnp.arange(96))
  )
  k = fam.capacity
  np.testing.assert_array_equal(plain["obstacles"].boxes, sc["obstacles"].boxes[:, 0, :k])
  np.testing.assert_array_equal(plain["obstacles"].valid, sc["obstacles"].valid[:, 0, :k])
  np.testing.assert_array_equal(plain["initial"].v, sc["initial"].v)
  np.testing.assert_array_equal(plain["operator"].v_des, sc["operator"].v_des)
  assert (plain["labels"]["n_road_users"] == 0).all()


@pytest.mark.parametrize(
  "text, message",
  [
    ('[traffic]\nkinds = ["tram"]', r"\[traffic\] kinds must be a non-empty list"),
    ("[traffic]\ncount = [1.5, 2]", r"\[traffic\] count must be integers"),
    ("[traffic]\ndecel = [0.0, 2.0]", r"\[traffic\] decel must be >= 0.001"),
    ("[traffic]\nspeeed = [1.0, 2.0]", "did you mean 'speed'"),
  ],
)
def test_traffic_section_validation_names_the_key(text, message):
  with pytest.raises(ValueError, match=message):
    families.parse_family('name = "x"\n' + text)


# --- Recorded traffic (the [recorded] section) ---

RECORDED = """
name = "rec"
seed = 3
duration = 6.0
capacity = 24
[recorded]
behaviours = ["lane", "weave", "lane_swerve"]
start_offset = [0.0, 30.0]
start_time = [0.0, 1.5]
start_tries = 3
[operator]
v_des = [2.0, 10.0]
"""


@functools.cache
def _recorded():
  """The recorded family (every vendored recording) and its first 42 scenarios (6 per
  recording), numpy."""
  fam = families.parse_family(RECORDED)
  sc = jax.jit(jax.vmap(lambda i: families.scenario(fam, i)))(jnp.arange(42))
  return fam, jax.tree_util.tree_map(np.asarray, sc)


def _foot(lane, point):
  """(signed left distance of ``point`` from the polyline ``lane``, arc length of its foot)."""
  a, d = lane[:-1], np.diff(lane, axis=0)
  u = np.clip(np.sum((point - a) * d, -1) / np.sum(d * d, -1), 0.0, 1.0)
  near = a + u[:, None] * d
  i = int(np.argmin(np.hypot(*(near - point).T)))
  arc = np.concatenate([[0.0], np.cumsum(np.hypot(*d.T))])
  side = np.sign(d[i, 0] * (point[1] - near[i, 1]) - d[i, 1] * (point[0] - near[i, 0]))
  return side * np.hypot(*(near[i] - point)), arc[i] + u[i] * np.hypot(*d[i])


def test_recorded_scenarios_start_on_their_lane_and_end_with_their_recording():
  """Scenario i is on recording i % 7 (the files in name order); v_des is drawn within
  [2, 10] m/s (<= ACCParams.v_max) and the start speed is min(recorded speed, v_des); the start
  lies start_offset further along the ego lane's read centre line than the planning problem's
  and as far to its side (numpy, on the polyline read); the world is the recording
  start_time later (t0 = -start_time) and the run lasts to its end in whole 50 ms periods; a
  start not clear (the ACC's first command is the fail-safe stop) only where the planning
  problem's own start is not; the operator's path is the centre line, a weave of the drawn
  amplitude about it or a swerve of the drawn shift off it."""
  from jax_acc.sim import recorded

  fam, sc = _recorded()
  paths = sorted(recorded.DATA.glob("*.xml"))
  assert fam.recording_names == tuple(p.stem for p in paths)
  scenes = [recorded.read_scenario(p, capacity=24) for p in paths]
  lab = sc["labels"]
  np.testing.assert_array_equal(lab["recording"], np.arange(42) % 7)
  assert 2.0 <= lab["v_des"].min() and lab["v_des"].max() <= fam.acc.v_max
  assert {b for b in lab["behaviour"]} == {
    families.BEHAVIOURS[b] for b in families.RECORDED_BEHAVIOURS
  }

  def clear(s):
    out = filter_lib.compute_command(
      s["initial"], s["operator"].v_des, traffic.observe(s["obstacles"], 0.0), s["vehicle"], fam.acc
    )
    # Not the fail-safe stop, and a plan the plant can follow (it brakes at most 8 m/s^2).
    return ~out.fail_safe & (jnp.max(-out.acceleration[1:]) <= 8.0)

  first_clear = jax.jit(jax.vmap(clear))(sc)
  for i in range(42):
    scene = scenes[i % 7]
    v0 = min(scene.initial.v, float(lab["v_des"][i]))
    assert sc["initial"].v[i] == pytest.approx(v0, rel=1e-6)
    start = np.array([sc["initial"].x[i], sc["initial"].y[i]])
    side0, arc0 = _foot(scene.lane, np.array([scene.initial.x, scene.initial.y]))
    side, arc = _foot(scene.lane, start)
    assert arc - arc0 == pytest.approx(float(lab["start_offset"][i]), abs=0.02), i
    assert side == pytest.approx(side0, abs=0.02), i
    assert float(sc["obstacles"].t0[i]) == pytest.approx(-float(lab["start_time"][i]))
    end = float(scene.traffic.end_time) - float(lab["start_time"][i])
    run = float(lab["run_duration"][i])
    assert end - 0.05 < run <= end + 1e-5 and abs(run / 0.05 - round(run / 0.05)) < 1e-4, i
    assert bool(first_clear[i]) == bool(lab["start_clear"][i]), i
    if not lab["start_clear"][i]:
      assert lab["start_offset"][i] == 0.0 and lab["start_time"][i] == 0.0
    path = sc["operator"].lane[i]
    length = np.hypot(*np.diff(scene.lane, axis=0).T).sum()
    feet = [_foot(scene.lane, p) for p in path[::10]]
    # Beside the read lane, within the reach of a run (30 m + 10 m/s x 6 s, and more).
    away = np.array([abs(d) for d, s in feet if s < min(length - 1.0, arc0 + 150.0)])
    kind = {v: k for k, v in families.BEHAVIOURS.items()}[int(lab["behaviour"][i])]
    shift = float(lab["lane_shift"][i])
    if kind == "lane":
      assert shift == 0.0 and away.max() < 0.02
    else:
      assert 0.5 <= shift <= 4.0 and shift - 0.05 < away.max() < shift + 0.05, (i, kind)
  # Half the starts are clear (21 of 42 measured); not Lanker's and ZAM's, nor those faster than
  # the plant can stop within s_safe.
  assert lab["start_clear"].sum() >= 15


@pytest.mark.parametrize(
  "text, message",
  [
    ("[operator]\nv_des = [2.0, 12.0]", r"v_des up to 12 m/s exceeds ACCParams.v_max = 10"),
    ("[obstacles]\ncount = [1, 2]", r"remove \[obstacles\]"),
    ('[operator]\nbehaviours = ["track"]', r"\[operator\] behaviours does not apply"),
    ('[recorded]\nbehaviours = ["track"]', r"\[recorded\] behaviours must be a non-empty list"),
    ("[recorded]\nstart_time = [0.0, 2.5]", "leaves less than 1 s of the shortest recording"),
    ('[recorded]\nscenarios = ["data/commonroad/nowhere.xml"]', "does not exist"),
    ("[recorded]\nstart_offest = [0.0, 1.0]", "did you mean 'start_offset'"),
  ],
)
def test_recorded_section_validation_names_the_key(text, message):
  head = 'name = "x"\ncapacity = 24\n'
  if "[recorded]" not in text:
    text = "[recorded]\n" + text
  with pytest.raises((ValueError, FileNotFoundError), match=message):
    families.parse_family(head + text)


def test_recorded_family_needs_the_capacity_of_its_recordings():
  with pytest.raises(ValueError, match=r"obstacles do not fit capacity=8 \(raise capacity\)"):
    families.parse_family('name = "x"\n[recorded]\n')


_LIDAR = 'name = "lidar"\nvehicles = ["passenger", "rc_car"]\n'


@pytest.mark.parametrize(
  "section, message",
  [
    ("[perception]\nmemory = true\n", "lidars have"),  # 761 and 1,080 beams: one count needed
    ("[perception]\nn_beams = 1080\nhold = 1.0\n", "unknown"),
    ("[perception]\nn_beams = 1080\nmemory = 1\n", "memory must be true or false"),
    ("[perception]\nn_beams = 1\n", "n_beams must be"),
    ("[perception]\nn_beams = 1080\nhold_time = -1.0\n", "hold_time must be"),
    ("[perception]\nn_beams = 1080\n[traffic]\ncount = [1, 2]\n", "static boxes only"),
  ],
)
def test_perception_section_errors(section, message):
  with pytest.raises(ValueError, match=message):
    families.parse_family(_LIDAR + section)


def test_perception_section_gives_each_vehicle_its_pipeline():
  """Each scenario's pipeline is its vehicle's preset (the rc car's 10 m lidar, the passenger
  car's 80 m one) with the family's beam count, memory and hold time; a family without the
  section has none, and its scenes are those of the family with it."""
  fam = families.parse_family(_LIDAR + "[perception]\nn_beams = 900\nhold_time = 1.5\n")
  plain = families.parse_family(_LIDAR)
  scenes = {id(f): jax.jit(functools.partial(families.scenario, f)) for f in (fam, plain)}
  scene = lambda f, i: scenes.setdefault(id(f), jax.jit(functools.partial(families.scenario, f)))(
    jnp.int32(i)
  )
  seen = set()
  for i in range(6):
    sc, bare = scene(fam, i), scene(plain, i)
    pipe, vehicle = sc["perception"], int(sc["labels"]["vehicle"])
    assert bare["perception"] is None
    np.testing.assert_array_equal(sc["obstacles"].boxes, bare["obstacles"].boxes)
    assert pipe.lidar.n_beams == 900
    assert float(pipe.lidar.range_max) == (80.0 if vehicle == 0 else 10.0)
    assert float(pipe.memory.hold_time) == 1.5
    seen.add(vehicle)
  assert seen == {0, 1}  # both vehicles drawn
  off = families.parse_family(_LIDAR + "[perception]\nn_beams = 900\nmemory = false\n")
  assert float(scene(off, 0)["perception"].memory.hold_time) == 0.0
