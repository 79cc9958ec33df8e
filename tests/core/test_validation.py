"""Validation at the API boundary and the fail-safe on non-finite input (issue 7, point 1).

Programming errors (wrong types, shapes, dtypes, sizes, capacity, presets) raise a TypeError or
ValueError naming the argument, at trace time where the shapes are known (also under ``jit`` and
``vmap``). Bad data at run time (NaN, +-inf in any input, non-finite parameters, absurd
magnitudes) gives the fail-safe stop, and no non-finite value ever leaves the filter, single and
batched.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers.scene_helpers import (
  EXACT,
  PARAMS,
  VEH,
  assert_finite,
  assert_stop,
  batched,
  command,
  f32,
  non_finite_leaves,
  stack,
  take,
)

import jax_acc
from jax_acc.core import filter as filter_lib
from jax_acc.sim import scenarios

BOXES = scenarios.PAPER_BOXES
STATE = f32(jax_acc.State(x=10.0, v=5.0))
V_DES = jnp.float32(5.0)
OBS = jax_acc.Obstacles.from_boxes(BOXES, capacity=8)

# --- Obstacles.from_boxes ----------------------------------------------------------------------

FROM_BOXES_ERRORS = {
  "wrong width": (dict(boxes=np.ones((2, 4))), ValueError, r"boxes must have shape \(K, 5\)"),
  "one box without K": (dict(boxes=np.ones(5)), ValueError, r"boxes must have shape \(K, 5\)"),
  "ragged": (dict(boxes=[[1, 2, 3, 4, 5], [1, 2]]), ValueError, "boxes must have shape"),
  "strings": (dict(boxes=[["a"] * 5]), TypeError, "boxes must hold real numbers"),
  "complex": (dict(boxes=np.ones((1, 5)) * 1j), TypeError, "boxes must hold real numbers"),
  "bool": (dict(boxes=np.ones((1, 5), bool)), TypeError, "boxes must hold real numbers"),
  "None": (dict(boxes=None), TypeError, "boxes must hold real numbers"),
  "negative length": (
    dict(boxes=[[0, 0, 0, -1.0, 1.0]]),
    ValueError,
    r"length and width .* > 0; rows \[0\]",
  ),
  "zero width": (
    dict(boxes=[[0, 0, 0, 1, 1], [0, 0, 0, 1.0, 0.0]]),
    ValueError,
    r"> 0; rows \[1\]",
  ),
  "overflow": (
    dict(boxes=np.ones((9, 5)), capacity=8),
    ValueError,
    "boxes has 9 rows, more than capacity=8",
  ),
  "zero capacity": (dict(boxes=np.ones((0, 5)), capacity=0), ValueError, "capacity must be >= 1"),
  "negative capacity": (
    dict(boxes=np.ones((1, 5)), capacity=-3),
    ValueError,
    "capacity must be >= 1",
  ),
  "float capacity": (
    dict(boxes=np.ones((1, 5)), capacity=8.0),
    TypeError,
    "capacity must be an int",
  ),
  "bool capacity": (
    dict(boxes=np.ones((1, 5)), capacity=True),
    TypeError,
    "capacity must be an int",
  ),
  "int dtype": (
    dict(boxes=np.ones((1, 5)), dtype=jnp.int32),
    TypeError,
    "dtype must be a float dtype",
  ),
}


@pytest.mark.parametrize("case", FROM_BOXES_ERRORS)
def test_from_boxes_rejects(case):
  kwargs, error, match = FROM_BOXES_ERRORS[case]
  with pytest.raises(error, match=match):
    jax_acc.Obstacles.from_boxes(**kwargs)


def test_from_boxes_accepts():
  full = jax_acc.Obstacles.from_boxes(np.ones((8, 5), np.int64), capacity=np.int64(8))
  assert full.boxes.dtype == jnp.float32 and bool(jnp.all(full.valid))
  empty = jax_acc.Obstacles.from_boxes([], capacity=3)
  assert empty.boxes.shape == (3, 5) and not bool(jnp.any(empty.valid))
  # Non-finite values are data, not programming errors: accepted here, fail-safe at run time.
  nan = jax_acc.Obstacles.from_boxes([[np.nan, 0, 0, np.inf, np.nan]], capacity=2)
  assert bool(nan.valid[0]) and np.isnan(float(nan.boxes[0, 0]))


def test_unknown_presets_and_static_fields_are_named():
  with pytest.raises(
    ValueError,
    match=r"unknown vehicle preset 'truck'; choose one of "
    r"\['passenger', 'rc_car'\]",
  ):
    jax_acc.VehicleParams.preset("truck")
  assert jax_acc.VehicleParams.preset("rc_car") == jax_acc.VehicleParams.rc_car()
  assert jax_acc.VehicleParams.preset("passenger") == jax_acc.VehicleParams.passenger()
  with pytest.raises(ValueError, match="unknown scenario"):
    scenarios.get("highway")
  for field, value in (
    ("n_steps", 1),
    ("n_branches", 1),
    ("collision_test", "sat"),
    ("qp_iters", 0),
    ("n_steps", 40.0),
  ):
    with pytest.raises(ValueError, match=field):
      jax_acc.ACCParams(**{field: value})


# --- compute_command at trace time -------------------------------------------------------------

WRONG_WARM_START = jax_acc.QPSolution(jerk=jnp.zeros(20), duals=jnp.ones((11, 20)), mu=0.0)

#: name -> (argument overrides, error, message).
CALL_ERRORS = {
  "state not a State": (
    dict(state=(0.0, 0.0, 0.0, 0.0, 5.0, 0.0)),
    TypeError,
    "state must be a jax_acc.State, got tuple",
  ),
  "batched state": (
    dict(state=STATE.replace(v=jnp.ones(3))),
    ValueError,
    r"state.v must have shape \(\), got \(3,\); batch scenes with jax.vmap",
  ),
  "state of shape (1,)": (
    dict(state=STATE.replace(x=jnp.ones(1))),
    ValueError,
    r"state.x must have shape \(\)",
  ),
  "bool steering": (
    dict(state=STATE.replace(delta=True)),
    TypeError,
    "state.delta must hold real numbers",
  ),
  "complex heading": (
    dict(state=STATE.replace(theta=1j)),
    TypeError,
    "state.theta must hold real numbers",
  ),
  "v_des vector": (dict(v_des=jnp.ones(2)), ValueError, r"v_des must have shape \(\)"),
  "v_des bool": (dict(v_des=False), TypeError, "v_des must hold real numbers"),
  "raw box array": (
    dict(obstacles=jnp.asarray(BOXES)),
    TypeError,
    r"obstacles must be a jax_acc.Obstacles \(build one with "
    r"jax_acc.Obstacles.from_boxes\), got an array of shape \(5, 5\)",
  ),
  "boxes (K, 4)": (
    dict(obstacles=jax_acc.Obstacles(boxes=OBS.boxes[:, :4], valid=OBS.valid)),
    ValueError,
    r"obstacles.boxes must have shape \(K, 5\), got \(8, 4\)",
  ),
  "batched boxes": (
    dict(obstacles=stack([OBS, OBS])),
    ValueError,
    r"obstacles.boxes must have shape \(K, 5\), got \(2, 8, 5\); batch",
  ),
  "int boxes": (
    dict(obstacles=jax_acc.Obstacles(boxes=OBS.boxes.astype(jnp.int32), valid=OBS.valid)),
    TypeError,
    "obstacles.boxes must hold floats, got dtype int32",
  ),
  "float mask": (
    dict(obstacles=jax_acc.Obstacles(boxes=OBS.boxes, valid=OBS.valid * 1.0)),
    TypeError,
    "obstacles.valid must hold bools",
  ),
  "short mask": (
    dict(obstacles=jax_acc.Obstacles(boxes=OBS.boxes, valid=OBS.valid[:7])),
    ValueError,
    r"obstacles.valid must have shape \(8,\), got \(7,\)",
  ),
  "veh and params swapped": (
    dict(veh=PARAMS, params=VEH),
    TypeError,
    "veh must be a jax_acc.VehicleParams, got ACCParams",
  ),
  "params a dict": (
    dict(params={"horizon": 2.0}),
    TypeError,
    "params must be a jax_acc.ACCParams, got dict",
  ),
  "warm start for another N": (
    dict(warm_start=WRONG_WARM_START),
    ValueError,
    r"warm_start.jerk must have shape \(40,\), got \(20,\)",
  ),
  "warm start not a QPSolution": (
    dict(warm_start=jnp.zeros(40)),
    TypeError,
    "warm_start must be a jax_acc.QPSolution",
  ),
}


def _call(fn, **overrides):
  args = dict(state=STATE, v_des=V_DES, obstacles=OBS, veh=VEH, params=PARAMS, warm_start=None)
  args.update(overrides)
  return fn(**args)


@pytest.mark.parametrize("mode", ["eager", "jit"])
@pytest.mark.parametrize("case", CALL_ERRORS)
def test_compute_command_rejects(case, mode):
  overrides, error, match = CALL_ERRORS[case]
  fn = command if mode == "jit" else jax_acc.compute_command
  with pytest.raises(error, match=match):
    _call(fn, **overrides)


def test_per_scene_shapes_are_checked_under_vmap():
  fn = jax.vmap(jax_acc.compute_command, in_axes=(0, 0, 0, None, None))
  two = stack([STATE, STATE])
  bad_boxes = jax_acc.Obstacles(boxes=jnp.ones((2, 8, 4)), valid=jnp.ones((2, 8), bool))
  with pytest.raises(ValueError, match=r"obstacles.boxes must have shape \(K, 5\), got \(8, 4\)"):
    fn(two, jnp.ones(2), bad_boxes, VEH, PARAMS)
  with pytest.raises(ValueError, match=r"state.v must have shape \(\), got \(3,\)"):
    fn(two.replace(v=jnp.ones((2, 3))), jnp.ones(2), stack([OBS, OBS]), VEH, PARAMS)


#: Concrete parameter values are checked (eagerly, or closed over by a jitted function).
VALUE_ERRORS = {
  "negative width": (
    dict(veh=dataclasses.replace(VEH, width=-2.177)),
    "veh.width must be finite and > 0",
  ),
  "zero lr": (dict(veh=dataclasses.replace(VEH, lr=0.0)), "veh.lr must be finite and > 0"),
  "steering limit": (
    dict(veh=dataclasses.replace(VEH, delta_max=2.0)),
    "veh.delta_max must be below pi/2",
  ),
  "nan steering limit": (
    dict(veh=dataclasses.replace(VEH, delta_max=float("nan"))),
    "veh.delta_max must be finite",
  ),
  "zero horizon": (dict(params=PARAMS.replace(horizon=0.0)), "params.horizon must be finite"),
  "negative jerk limit": (dict(params=PARAMS.replace(j_max=-1.0)), "params.j_max"),
  "a_min above a_max": (
    dict(params=PARAMS.replace(a_min=3.0)),
    "params.a_min must be below params.a_max",
  ),
  "v_max below v_min": (
    dict(params=PARAMS.replace(v_max=-1.0)),
    "params.v_min must be below params.v_max",
  ),
  "nan margin": (
    dict(params=PARAMS.replace(ellipse_margin=float("nan"))),
    "params.ellipse_margin must be finite",
  ),
}


@pytest.mark.parametrize("case", VALUE_ERRORS)
def test_concrete_parameter_values_are_checked(case):
  overrides, match = VALUE_ERRORS[case]
  with pytest.raises(ValueError, match=match):
    _call(jax_acc.compute_command, **overrides)
  veh, params = overrides.get("veh", VEH), overrides.get("params", PARAMS)
  closed_over = jax.jit(lambda s, o: jax_acc.compute_command(s, 5.0, o, veh, params))
  with pytest.raises(ValueError, match=match):
    closed_over(STATE, OBS)


def test_accepted_input_types_give_the_same_command():
  ref = command(STATE, V_DES, OBS, VEH, PARAMS)
  # Python ints, numpy float64 and int32 scalars are read as float32 (one more program).
  out = command(
    jax_acc.State(x=10, y=np.float64(0.0), theta=0, delta=np.int32(0), v=5, a=np.float64(0.0)),
    np.int32(5),
    OBS,
    VEH,
    PARAMS,
  )
  assert float(out.v_cmd) == float(ref.v_cmd) and float(out.s_safe) == float(ref.s_safe)
  # An obstacle set of capacity 0 is an empty road.
  none = jax_acc.Obstacles(boxes=jnp.zeros((0, 5)), valid=jnp.zeros((0,), bool))
  empty = command(STATE, V_DES, jax_acc.Obstacles.empty(8), VEH, PARAMS)
  out = command(STATE, V_DES, none, VEH, PARAMS)
  assert float(out.v_cmd) == float(empty.v_cmd) and float(out.s_safe) == float(empty.s_safe)


# --- run time: non-finite inputs give the fail-safe stop ---------------------------------------

STATE_FIELDS = ("x", "y", "theta", "delta", "v", "a")
BOX_COLUMNS = ("x", "y", "yaw", "length", "width")
FIELDS = (*(f"state.{f}" for f in STATE_FIELDS), "v_des", *(f"box.{c}" for c in BOX_COLUMNS))
BADS = (np.nan, np.inf, -np.inf)
NAN_PADDING = jax_acc.Obstacles(
  boxes=OBS.boxes.at[7].set(jnp.nan).at[6].set(jnp.inf), valid=OBS.valid
)


def corrupted(field, bad, state=STATE, v_des=5.0, obs=OBS):
  """The scene with ``bad`` written into ``field`` (a box column of valid slot 1)."""
  kind, name = field.split(".") if "." in field else (field, None)
  if kind == "state":
    state = dataclasses.replace(state, **{name: bad})
  elif kind == "box":
    obs = jax_acc.Obstacles(
      boxes=obs.boxes.at[1, BOX_COLUMNS.index(name)].set(bad), valid=obs.valid
    )
  else:
    v_des = bad
  return f32(state), jnp.float32(v_des), obs


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("bad", BADS)
def test_non_finite_input_gives_fail_safe_stop(field, bad):
  assert_stop(command(*corrupted(field, bad), VEH, PARAMS), field, filter_lib.NON_FINITE)


def test_non_finite_inputs_batched_do_not_leak_into_other_scenes():
  """Every field x {NaN, +inf, -inf} in one batch, interleaved with clean scenes."""
  clean_scenes = [
    (STATE, V_DES, OBS),
    (f32(jax_acc.State(x=40.0, y=0.5, v=4.0, a=-0.3)), jnp.float32(3.0), OBS),
    (f32(jax_acc.State(x=0.0, v=2.0)), V_DES, jax_acc.Obstacles.empty(8)),
    (STATE, V_DES, NAN_PADDING),
  ]
  scenes, bad_index = [], []
  for field in FIELDS:
    for bad in BADS:
      bad_index.append(len(scenes))
      scenes.append(corrupted(field, bad))
      scenes.append(clean_scenes[len(bad_index) % len(clean_scenes)])
  states, v_des, obs = (stack([s[k] for s in scenes]) for k in range(3))
  out = batched(states, v_des, obs, VEH, PARAMS)
  assert not non_finite_leaves(out)
  for i, scene in enumerate(scenes):
    one = take(out, i)
    if i in bad_index:
      assert_stop(one, i)
    else:
      single = command(*scene, VEH, PARAMS)
      assert bool(one.fail_safe) == bool(single.fail_safe)
      # Batched and single programs round differently (tests/core/test_filter.py, vmap test).
      np.testing.assert_allclose(float(one.v_cmd), float(single.v_cmd), atol=2e-3)
      np.testing.assert_allclose(float(one.s_safe), float(single.s_safe), atol=1e-4)


def test_non_finite_padding_slot_is_ignored():
  """Single here; batched among the clean scenes of the test above."""
  ref = command(STATE, V_DES, OBS, VEH, PARAMS)
  out = command(STATE, V_DES, NAN_PADDING, VEH, PARAMS)
  assert not bool(out.fail_safe) and float(out.v_cmd) == float(ref.v_cmd)
  assert_finite(out)


def test_non_finite_warm_start_falls_back_to_the_cold_start():
  """A warm start is a hint to the solver: a non-finite one is replaced, no fail-safe."""
  state = f32(jax_acc.State(x=40.0, y=0.3, v=4.0, a=-0.3))
  cold = command(state, V_DES, OBS, VEH, PARAMS)
  jerk, duals, mu = cold.solution.jerk, cold.solution.duals, cold.solution.mu
  for bad in (
    jax_acc.QPSolution(jerk=jerk.at[3].set(jnp.nan), duals=duals, mu=mu),
    jax_acc.QPSolution(jerk=jerk, duals=duals.at[2, 5].set(-jnp.inf), mu=mu),
    jax_acc.QPSolution(jerk=jerk, duals=duals, mu=jnp.float32(jnp.nan)),
  ):
    out = command(state, V_DES, OBS, VEH, PARAMS, bad)
    assert not bool(out.fail_safe)
    assert_finite(out)
    if not bool(jnp.all(jnp.isfinite(bad.jerk)) & jnp.all(jnp.isfinite(bad.duals))):
      assert float(out.v_cmd) == float(cold.v_cmd)  # exactly the cold start


@pytest.mark.parametrize("owner", ["params", "veh"])
def test_non_finite_parameter_gives_fail_safe_stop(owner):
  """Parameters are arguments of the jitted filter (traced): checked at run time."""
  veh, params = f32(VEH), f32(PARAMS)
  for name in (
    jax_acc.ACCParams.float_fields()
    if owner == "params"
    else [f.name for f in dataclasses.fields(VEH)]
  ):
    for bad in BADS:
      if owner == "params":
        args = (veh, dataclasses.replace(params, **{name: jnp.float32(bad)}))
      else:
        args = (dataclasses.replace(veh, **{name: jnp.float32(bad)}), params)
      assert_stop(command(STATE, V_DES, OBS, *args), (owner, name, bad), filter_lib.NON_FINITE)


@pytest.mark.parametrize(
  "overrides",
  [
    dict(x=3e38, y=-3e38),
    dict(theta=1e30),
    dict(v=1e30),
    dict(v=3.4e38, delta=0.3),
    dict(a=-1e30),
    dict(delta=1e30),
  ],
)
def test_absurd_finite_state_gives_finite_outputs(overrides):
  out = command(
    STATE.replace(**{k: jnp.float32(v) for k, v in overrides.items()}), V_DES, OBS, VEH, PARAMS
  )
  assert_finite(out, overrides)
  if "v" in overrides or "a" in overrides:
    assert_stop(out, overrides)


@pytest.mark.parametrize("params", [PARAMS, EXACT], ids=["point", "exact"])
def test_absurd_box_sizes_give_finite_outputs(params):
  state = f32(jax_acc.State(v=5.0))
  for box in ([0.0, 0.0, 0.0, 1e38, 1.0], [3e38, 3e38, 0.0, 1.0, 1.0], [10.0, 0.0, 1e30, 1, 1]):
    out = command(state, V_DES, jax_acc.Obstacles.from_boxes([box], capacity=8), VEH, params)
    assert_finite(out, box)
  # A wall 1e38 m long through the car: a collision at the first state, with either test.
  wall = jax_acc.Obstacles.from_boxes([[0.0, 0.0, 0.0, 1e38, 1.0]], capacity=8)
  assert_stop(command(state, V_DES, wall, VEH, params))
