"""Sweeps: families, reproducibility across chunk sizes and devices, resumption, summaries."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers.reference_geometry import sampled_gap

from jax_acc.core import collision
from jax_acc.core import filter as filter_lib
from jax_acc.core.params import ACCParams
from jax_acc.sim import metrics
from jax_acc.studies import families, report, sweep

ROOT = Path(__file__).resolve().parents[2]
CAUSES = filter_lib.FAIL_SAFE_CAUSES
CAUSE_COLUMNS = tuple(f"fail_safe_{n}" for n in CAUSES)

# Small but complete: both presets, all behaviours, obstacles, latency and every fault model;
# 3 s is long enough for the unfiltered runs to collide and for ACC runs to stop in front of a box.
FAMILY = textwrap.dedent("""
    name = "test"
    seed = 7
    scenarios = 12
    chunk_size = 6
    microbatch = 2
    duration = 3.0
    controllers = ["acc", "none"]
    vehicles = ["passenger", "rc_car"]
    capacity = 6
    [operator]
    behaviours = ["track", "random", "swerve"]
    v_des = [2.0, 9.0]
    rate_scale = [0.2, 1.0]
    path_curvature = [-0.03, 0.03]
    swerve_time = [0.2, 1.0]
    [obstacles]
    count = [1, 6]
    field = [0.2, 0.6]
    start_gap = [0.0, 2.0]
    [link]
    latency = [0.0, 0.2]
    [faults]
    spike_latency = [0.0, 0.1]
    spike_duration = [0.0, 1.0]
    drop_duration = [0.0, 0.5]
    speed_noise = [0.0, 0.1]
    accel_noise = [0.0, 0.2]
    miss_prob = [0.0, 0.2]
    miss_duration = [0.0, 0.3]
    """)


@pytest.fixture(scope="module")
def family():
  return families.parse_family(FAMILY)


@pytest.fixture(scope="module")
def swept(family, tmp_path_factory):
  """The test family's finished sweep folder (both controllers, 12 scenarios each)."""
  out = tmp_path_factory.mktemp("swept") / "full"
  sweep.run_sweep(family, out, progress=False)
  return out


def _rows_equal(a, b):
  """Lists of row dicts equal, NaN equal to NaN, and of the same types."""
  same = lambda x, y: type(x) is type(y) and (x == y or (x != x and y != y))
  return len(a) == len(b) and all(
    r.keys() == q.keys() and all(same(r[k], q[k]) for k in r) for r, q in zip(a, b)
  )


def _table(path):
  import pyarrow.parquet as pq

  return pq.read_table(path)


def _same(a, b):
  a, b = np.asarray(a), np.asarray(b)
  if a.dtype.kind == "f":
    return np.array_equal(a, b, equal_nan=True)
  return np.array_equal(a, b)


@pytest.mark.parametrize(
  "text, message",
  [
    ('name = "x"\nbogus = 1', "unknown key 'bogus' at the top level"),
    ('name = "x"\nscenarois = 3', "did you mean 'scenarios'"),
    (
      'name = "x"\n[obstacles]\ncont = [1, 2]',
      r"unknown key 'cont' in \[obstacles\]; did you mean 'count'",
    ),
    ('name = "x"\nscenarios = -3', "scenarios must be an integer >= 1, got -3"),
    ('name = "x"\nduration = true', "duration"),
    ('name = "x"\n[acc]\nhorizon = "2"', r"\[acc\] horizon must be a finite number"),
    ('name = "x"\n[acc]\nn_steps = 1', "n_steps must be an int >= 2"),
    ('name = "x"\n[sim]\nmax_latency_steps = 2.5', "max_latency_steps must be an integer"),
    ('name = "x"\n[faults]\nmiss_prob = [0.0, 2.0]', "miss_prob"),
    ('name = "x"\nacc_params = 3', "acc_params must be a file name"),
    ("seed = 1", "name"),
    ('name = "x"\n[operator]\nv_des = [5.0, 1.0]', "v_des"),
    ('name = "x"\n[operator]\nbehaviours = ["dance"]', "behaviours"),
    ('name = "x"\n[operator]\nspeed = [1.0, 2.0]', "speed"),
    ('name = "x"\ncapacity = 4\n[obstacles]\ncount = [1, 6]', "count"),
    ('name = "x"\n[link]\nlatency = [0.0, 0.8]', "max_latency_steps"),
    ('name = "x"\nvehicles = ["truck"]', "vehicles"),
    ('name = "x"\n[acc]\nhorizont = 2.0', "horizont"),
    ('name = "x"\nscenarios = 0', "scenarios"),
    ('name = "x"\n[obstacles]\nlength = 2.0', "length"),
    ('name = "x" = 2', "TOML"),
  ],
)
def test_family_validation_names_the_key(text, message):
  with pytest.raises(ValueError, match=message) as err:
    families.parse_family(text, source="fam.toml")
  assert str(err.value).startswith("fam.toml: ") and "\n" not in str(err.value)


def _box_point_distance(box, px, py):
  """Distance from a point to an oriented rectangle (numpy, from the box frame)."""
  c, s = math.cos(box[2]), math.sin(box[2])
  dx, dy = px - box[0], py - box[1]
  u, w = c * dx + s * dy, -s * dx + c * dy
  return math.hypot(max(abs(u) - box[3] / 2, 0.0), max(abs(w) - box[4] / 2, 0.0))


_SCENES = {}


def _first_scenes(family, count=40):
  """Scenarios 0..count-1 of ``family``, one vmapped program, computed once per family."""
  if family.digest not in _SCENES:
    indices = np.arange(count, dtype=np.int32)
    _SCENES[family.digest] = jax.jit(jax.vmap(lambda i: families.scenario(family, i)))(indices)
  return _SCENES[family.digest]


def test_scenarios_are_a_function_of_seed_and_index(family):
  batch = _first_scenes(family)
  one = jax.jit(lambda i: families.scenario(family, i))(np.int32(5))
  for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(batch)):
    assert _same(a, np.asarray(b)[5])
  other = families.parse_family(FAMILY.replace("seed = 7", "seed = 8"))
  v_des = jax.jit(lambda i: families.scenario(other, i)["labels"]["v_des"])(np.int32(5))
  assert not _same(v_des, one["labels"]["v_des"])
  labels = {k: np.asarray(v) for k, v in batch["labels"].items()}
  assert set(labels["vehicle"]) == {0, 1} and set(labels["behaviour"]) <= {0, 1, 2}
  assert np.all((labels["n_obstacles"] >= 1) & (labels["n_obstacles"] <= 6))  # 40 scenarios
  np.testing.assert_array_equal(np.asarray(batch["obstacles"].valid).sum(1), labels["n_obstacles"])
  assert np.all((labels["v_des"] >= 2.0) & (labels["v_des"] <= 9.0))


def test_obstacles_start_beyond_the_trees_reach(family):
  # Safe start: every box's nearest point is at least v0 * horizon + semi-major axis away.
  scenes = jax.tree_util.tree_map(np.asarray, _first_scenes(family))
  for i in range(40):
    sc = jax.tree_util.tree_map(lambda x, i=i: x[i], scenes)
    v0 = float(sc["initial"].v)
    semi_major, _ = collision.ellipse_semi_axes(sc["vehicle"], family.acc)
    reach = v0 * family.acc.horizon + float(semi_major)
    for box, valid in zip(np.asarray(sc["obstacles"].boxes), np.asarray(sc["obstacles"].valid)):
      if valid:
        assert _box_point_distance(box, 0.0, 0.0) >= reach - 1e-3


_CHILD = """
import json, sys, numpy as np, jax
from jax_acc.studies import families, sweep
fam = families.parse_family(sys.stdin.read())
rows = sweep.evaluate(fam, "acc", np.arange(12))
print(json.dumps({"devices": len(jax.local_devices()),
                  "rows": {k: np.asarray(v).tolist() for k, v in rows.items()}}))
"""


def test_identical_results_across_chunk_sizes_and_devices(family, tmp_path):
  flags = os.environ.get("XLA_FLAGS", "")
  env = dict(os.environ, XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4")
  (tmp_path / "fam.toml").write_text(FAMILY)
  child = subprocess.Popen(
    [sys.executable, "-c", _CHILD],
    env=env,
    stdin=open(tmp_path / "fam.toml"),
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  # Two chunks of 6 on one device (the family's chunk, as run_sweep uses) against one chunk of
  # 12 on 4 devices (3 scenarios each, padded to 2 microbatches of 2): another chunk size,
  # another share per device, padding, and another device count.
  sixes = [sweep.evaluate(family, "acc", np.arange(k, k + 6)) for k in (0, 6)]
  whole = {key: np.concatenate([h[key] for h in sixes]) for key in sixes[0]}
  out, err = child.communicate(timeout=900)
  assert child.returncode == 0, err
  four = json.loads(out.strip().splitlines()[-1])
  assert four["devices"] == 4
  assert whole["collision"].dtype == bool
  for key in sweep.COLUMNS:
    assert _same(whole[key], np.asarray(four["rows"][key], dtype=whole[key].dtype)), key
  # The ACC's first command is never the fail-safe stop: the starts are safe.
  assert np.all(whole["start_v_cmd"] > 0.0)


def test_resume_after_interruption_equals_uninterrupted_run(family, swept, tmp_path):
  full = sweep.results_file(swept)
  part = tmp_path / "part"
  assert sweep.run_sweep(family, part, progress=False, stop_after=1) is None
  chunks = sorted((part / "chunks").glob("*.parquet"))
  assert [c.name for c in chunks] == ["acc-00000.parquet"]
  # --summary-only (another host's chunks missing) evaluates nothing and reports unfinished.
  assert sweep.run_sweep(family, part, progress=False, evaluate_chunks=False) is None
  assert len(list((part / "chunks").glob("*.parquet"))) == 1
  # A crash left temporary files and a torn chunk file behind.
  (part / "chunks" / "acc-00001.parquet.tmp-999").write_bytes(b"PAR1")
  (part / "results.parquet.tmp-999").write_bytes(b"PAR1")
  (part / "chunks" / "none-00000.parquet").write_bytes(chunks[0].read_bytes()[:-100])
  before = chunks[0].stat().st_mtime_ns
  resumed = sweep.run_sweep(family, part, progress=False)
  assert chunks[0].stat().st_mtime_ns == before  # finished chunk not recomputed
  assert not list((part / "chunks").glob("*.tmp-*")) and not list(part.glob("*.tmp-*"))
  assert _rows_equal(_table(resumed).to_pylist(), _table(full).to_pylist())
  rows = sweep.load_results(part)
  assert len(rows) == 24 and {r["controller"] for r in rows} == {"acc", "none"}
  for name in ("summary.md", "summary.json", "clearance.png"):
    assert (part / name).stat().st_size > 0


def test_replay_uses_the_parameters_the_run_recorded(swept, tmp_path):
  """A folder whose run used other ACCParams than its family file's (as ``--params`` gives), and
  whose family names an ``acc_params`` file the folder does not keep: ``replay`` takes the
  parameters from ``meta.json``."""
  import shutil

  folder = tmp_path / "copy"
  shutil.copytree(swept, folder)
  meta = json.loads((folder / "meta.json").read_text())
  meta["acc_params"]["stop_margin"] = 0.25
  (folder / "meta.json").write_text(json.dumps(meta))
  family = (folder / "family.toml").read_text()
  (folder / "family.toml").write_text('acc_params = "not_kept.json"\n' + family)
  run = sweep.replay(folder, 0, "none")
  assert run["params"] == ACCParams(stop_margin=0.25) and run["family"].acc == run["params"]


_lone_filter_step = jax.jit(filter_lib.compute_command)


def _start_plan_decel(run, scenario_id):
  """The plan's hardest braking, stages 1..N, of one filter step alone at the scenario's start
  (NaN if that step is a fail-safe stop)."""
  sc = families.scenario(run["family"], scenario_id)
  out = _lone_filter_step(
    sc["initial"], sc["operator"].v_des, sc["obstacles"], sc["vehicle"], run["params"]
  )
  return math.nan if bool(out.fail_safe) else float(np.max(-np.asarray(out.acceleration)[1:]))


def _reference_row(run, scenario_id, controller_steps=5):
  """The metrics of one replayed run, computed again in numpy from its record: the body
  rectangle from the vehicle's overhangs, collision and clearance by boundary sampling
  (helpers.reference_geometry), the rest from the speed trace, as docs/sweep-data.md defines
  each column."""
  rec, veh = run["record"], run["vehicle"]
  dt = float(rec.t[0])
  length = veh.front_overhang + veh.rear_overhang
  shift = 0.5 * (veh.front_overhang - veh.rear_overhang)
  bodies = np.stack(
    [
      rec.x + shift * np.cos(rec.theta),
      rec.y + shift * np.sin(rec.theta),
      rec.theta,
      np.full_like(rec.x, length),
      np.full_like(rec.x, veh.width),
    ],
    -1,
  )
  boxes = np.asarray(run["boxes"])
  # Only pairs that can matter are sampled (the same result as sampling all of them): a pair
  # whose centre distance minus both half-diagonals exceeds 0 cannot overlap, and one whose
  # bound exceeds the sampled gap of the closest-bounded pair cannot be the minimum.
  half = lambda b: 0.5 * np.hypot(b[..., 3], b[..., 4])
  centres = np.hypot(bodies[:, None, 0] - boxes[None, :, 0], bodies[:, None, 1] - boxes[None, :, 1])
  lower = centres - half(bodies)[:, None] - half(boxes)[None, :]
  t0, k0 = np.unravel_index(np.argmin(lower), lower.shape)
  bound = max(sampled_gap(bodies[t0], boxes[k0], 60)[0], 0.0)
  hit = np.zeros(len(rec.t), bool)
  clearance = math.inf
  for t, k in zip(*np.nonzero(lower <= bound)):
    distance, overlap = sampled_gap(bodies[t], boxes[k], 60)
    hit[t] |= overlap
    clearance = min(clearance, distance)
  still = rec.v < metrics.STOP_SPEED
  travelled = np.cumsum(rec.v.astype(np.float64)) * dt
  a_mean = rec.a.reshape(-1, controller_steps).mean(axis=1)
  jerk = np.abs(np.diff(a_mean)) / (controller_steps * dt)
  cause = rec.fail_safe_cause[::controller_steps]
  planned = ~rec.fail_safe[::controller_steps]
  pairs = planned[1:] & planned[:-1]
  peak = lambda x, mask: float(np.max(x[mask])) if mask.any() else 0.0
  by_cause = {f"fail_safe_{n}": int(np.sum(cause & bit != 0)) for n, bit in CAUSES.items()}
  return dict(
    collision=bool(hit.any()),
    collision_time=float(rec.t[np.argmax(hit)]) if hit.any() else math.nan,
    min_clearance=clearance,
    stopped=bool(still.any()),
    stop_time=float(rec.t[np.argmax(still)]) if still.any() else math.nan,
    stop_distance=float(travelled[np.argmax(still)]) if still.any() else math.nan,
    distance=float(travelled[-1]),
    mean_speed_ratio=float(rec.v.mean() / run["v_des"]),
    override_share=float(np.mean(rec.v_cmd < rec.v_des_link - metrics.OVERRIDE_TOL)),
    peak_decel=float(np.max(-a_mean)),
    peak_jerk=float(np.max(np.abs(np.diff(a_mean))) / (controller_steps * dt)),
    fail_safe_count=int(rec.fail_safe[::controller_steps].sum()),
    **by_cause,
    # A phase without periods peaks at 0 (and so does one that never brakes).
    plan_peak_decel=max(peak(-a_mean, planned), 0.0),
    plan_peak_jerk=peak(jerk, pairs),
    fail_safe_peak_decel=max(peak(-a_mean, ~planned), 0.0),
    fail_safe_peak_jerk=peak(jerk, ~pairs),
    start_v_cmd=float(rec.v_cmd[0]),
    start_plan_decel=_start_plan_decel(run, scenario_id),
    n_obstacles=len(run["boxes"]),
    v_des=run["v_des"],
  )


def test_sweep_rows_match_an_independent_run_of_each_scenario(swept):
  """Each row of the sweep (a vmapped, sharded chunk) against the same scenario replayed alone
  through ``simulate`` and its metrics computed again in numpy (``_reference_row``). Rows and
  scenarios must line up, and each metric must be the one its column names."""
  rows = sweep.load_results(swept)
  seen = {}
  for row in rows:
    if row["scenario_id"] % 3 and not (row["stopped"] or row["fail_safe_count"]):
      continue  # a third of the runs, and every run that stops or brakes in the fail-safe
    run = sweep.replay(swept, row["scenario_id"], row["controller"])
    ref = _reference_row(run, row["scenario_id"])
    where = (row["controller"], row["scenario_id"])
    exact = ("collision", "stopped", "fail_safe_count", "n_obstacles", *CAUSE_COLUMNS)
    for key in exact:
      assert row[key] == ref[key], (where, key, row[key], ref[key])
      seen[key] = seen.get(key, 0) + bool(ref[key])
    seen["rc_car"] = seen.get("rc_car", 0) + (row["vehicle"] == "rc_car")
    # The body sampled every 4.5 m / 60 = 0.08 m overestimates the clearance by up to 0.08 m;
    # float32 coordinates put the row up to 1.0e-4 m above it (measured, at 14 m).
    assert ref["min_clearance"] - 0.08 <= row["min_clearance"] <= ref["min_clearance"] + 3e-4
    # The rest: a batched float32 run and a lone replay drift apart slightly in closed loop
    # (measured: at most 3.0e-4 relative, distance and mean speed after a fail-safe stop).
    for key in ref.keys() - {*exact, "min_clearance"}:
      np.testing.assert_allclose(row[key], ref[key], rtol=1e-3, atol=1e-3, err_msg=f"{where} {key}")
  # Every kind of outcome is among the rows checked (measured: 6 collisions, 3 stops).
  assert all(seen[k] >= 2 for k in ("collision", "stopped", "fail_safe_count", "rc_car")), seen


def test_results_parquet_has_typed_columns_units_and_the_family(family, tmp_path):
  import pyarrow as pa
  import pyarrow.parquet as pq

  out = tmp_path / "runs" / "default"
  results = sweep.run_sweep(family, out, progress=False, write_csv=True)
  assert results == out / "results.parquet"
  table = pq.read_table(results)
  assert table.num_rows == 24 and table.column_names == list(sweep.COLUMNS)
  types = dict(bool=pa.bool_(), int32=pa.int32(), float64=pa.float64(), string=pa.string())
  for name in sweep.COLUMNS:
    kind, unit, meaning = sweep.COLUMN_INFO[name]
    field = table.schema.field(name)
    assert field.type == types[kind], name
    assert (
      field.metadata[b"unit"].decode() == unit
      and field.metadata[b"description"].decode() == meaning
    )
  assert {
    c: str(table.schema.field(c).type) for c in ("collision", "n_obstacles", "v_des", "vehicle")
  } == dict(collision="bool", n_obstacles="int32", v_des="double", vehicle="string")
  meta = table.schema.metadata
  assert meta[b"jax_acc.format"] == b"jax-acc/sweep-rows" and meta[b"jax_acc.version"] == b"5"
  assert meta[b"jax_acc.family"] == b"test" and meta[b"jax_acc.digest"] == family.digest.encode()
  assert meta[b"jax_acc.family_toml"].decode() == FAMILY
  assert json.loads(meta[b"jax_acc.meta"]) == json.loads((out / "meta.json").read_text())
  chunk = pq.read_schema(out / "chunks" / "none-00001.parquet").metadata
  assert chunk[b"jax_acc.controller"] == b"none" and chunk[b"jax_acc.chunk"] == b"1"
  # The rows read back as load_results gives them, and --csv writes the same numbers.
  rows = sweep.load_results(out)
  assert _rows_equal(rows, table.to_pylist())
  assert [(r["controller"], r["scenario_id"]) for r in rows] == [
    (c, i) for c in ("acc", "none") for i in range(12)
  ]
  assert {type(rows[0][c]) for c in ("collision", "stopped")} == {bool}
  import csv

  with open(out / "results.csv", newline="") as fh:
    text_rows = list(csv.DictReader(fh))
  assert [list(r) for r in text_rows[:1]] == [list(sweep.COLUMNS)]
  for row, text in zip(rows, text_rows):
    for name in sweep.COLUMNS:
      assert sweep._format(name, row[name]) == text[name], name
  (out / "results.parquet").unlink()  # a folder of an older jax-acc: results.csv only
  assert _rows_equal(sweep.load_results(out), rows)


def test_sweep_data_doc_lists_every_column_and_its_snippets_run(family, tmp_path, monkeypatch):
  import re

  doc = (ROOT / "docs" / "sweep-data.md").read_text()
  table = re.findall(r"^\| `(\w+)` \| (\w+) \| ([^|]*) \| (.*) \|$", doc, re.M)
  assert [t[0] for t in table] == list(sweep.COLUMNS)
  for name, kind, unit, meaning in table:
    assert (kind, unit.strip().replace("-", ""), meaning) == sweep.COLUMN_INFO[name], name
  sweep.run_sweep(family, tmp_path / "runs" / "default", progress=False, summary=False)
  monkeypatch.chdir(tmp_path)
  blocks = re.findall(r"```python\n(.*?)```", doc, re.S)
  assert len(blocks) == 3  # pandas, polars, pyarrow
  for block in blocks:
    exec(compile(block, "docs/sweep-data.md", "exec"), {})


def test_cli_sweep_writes_only_inside_out(tmp_path, monkeypatch, capsys):
  from jax_acc import cli

  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
  (tmp_path / "fam.toml").write_text(FAMILY)
  out = tmp_path / "runs" / "x"
  argv = ["sweep", str(tmp_path / "fam.toml"), "--out", str(out), "--no-progress", "--csv"]
  assert cli.main(argv) == 0
  stdout = capsys.readouterr().out
  assert "## Results" in stdout and "How to read this" not in stdout
  assert sorted(p.name for p in tmp_path.iterdir()) == ["fam.toml", "runs"]
  assert sorted(p.name for p in out.iterdir()) == [
    "chunks",
    "clearance.png",
    "family.toml",
    "meta.json",
    "rates.png",
    "results.csv",
    "results.parquet",
    "summary.json",
    "summary.md",
  ]
  # Resuming the folder with another chunk size is a user error: one line, exit 2.
  assert cli.main(argv + ["--chunk-size", "4"]) == 2
  err = capsys.readouterr().err
  assert err.count("\n") == 1 and "chunk size" in err and "Traceback" not in err


def test_changed_family_is_refused(family, tmp_path):
  out = tmp_path / "out"
  sweep.run_sweep(family.replace(controllers=("none",)), out, progress=False)
  changed = families.parse_family(FAMILY.replace("seed = 7", "seed = 9"))
  with pytest.raises(sweep.FamilyMismatch, match="changed since that run"):
    sweep.run_sweep(changed, out, progress=False)
  # More scenarios of the same family resume the same folder.
  more = family.replace(controllers=("none",), scenarios=14)
  rows = sweep.load_results(Path(sweep.run_sweep(more, out, progress=False)).parent)
  assert [r["scenario_id"] for r in rows] == list(range(14))
  # So do other ACCParams or another chunk size: another folder's results.
  with pytest.raises(sweep.FamilyMismatch, match="chunk size"):
    sweep.run_sweep(family.replace(controllers=("none",), chunk_size=4), out, progress=False)
  # The compiled chunk program is shared by what runs the same scenarios (more of them, another
  # chunk size), and not by a family changed in memory (another duration, other parameters).
  fn = sweep.chunk_function(family, "none")
  assert sweep.chunk_function(more.replace(chunk_size=4), "none") is fn
  assert sweep.chunk_function(family.replace(duration=1.0), "none") is not fn
  assert sweep.chunk_function(family.replace(acc=family.acc.replace(a_min=-3.0)), "none") is not fn


def test_killed_cli_sweep_resumes_without_losing_chunks(tmp_path):
  # 20 chunks of 6 (the shape the other tests compiled in this process).
  text = FAMILY.replace("scenarios = 12", "scenarios = 120")
  text = text.replace('controllers = ["acc", "none"]', 'controllers = ["none"]')
  path = tmp_path / "fam.toml"
  path.write_text(text)
  out = tmp_path / "out"
  cmd = [
    sys.executable,
    "-m",
    "jax_acc.cli",
    "sweep",
    str(path),
    "--out",
    str(out),
    "--no-progress",
  ]
  proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 600
  while time.time() < deadline and len(list((out / "chunks").glob("*.parquet"))) < 2:
    time.sleep(0.05)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  done = {p.name: p.read_bytes() for p in (out / "chunks").glob("*.parquet")}
  assert len(done) >= 2
  assert subprocess.run(cmd, capture_output=True).returncode == 0
  for name, content in done.items():
    assert (out / "chunks" / name).read_bytes() == content
  fam = families.parse_family(text)
  ids = [r["scenario_id"] for r in sweep.load_results(out)]
  assert ids == list(range(120))
  again = sweep.run_sweep(fam, tmp_path / "again", progress=False)
  assert _rows_equal(_table(again).to_pylist(), _table(out / "results.parquet").to_pylist())


def _free_port():
  import socket

  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _two_processes(path, out, logs):
  """``jax-acc sweep --distributed`` as two processes of one CPU device each on this machine,
  with process 0 as the coordinator on a free local port."""
  port = _free_port()
  cmd = [sys.executable, "-m", "jax_acc.cli", "sweep", str(path), "--out", str(out)]
  cmd += ["--no-progress", "--cpu-devices", "1", "--distributed"]
  cmd += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
  env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_BIND_ADDRESS=f"127.0.0.1:{port}")
  return [
    subprocess.Popen(
      cmd + ["--process-id", str(i)],
      env=env,
      stdout=open(logs / f"process-{i}.log", "w"),
      stderr=subprocess.STDOUT,
    )
    for i in (0, 1)
  ]


def test_two_processes_write_the_rows_of_one_and_redo_a_killed_ones_chunks(tmp_path):
  """``jax-acc sweep --distributed``, two processes on jax.distributed (a local coordinator,
  CPU), against one process: the same chunk files byte for byte. The first launch loses
  process 1 (SIGKILL) after its first chunk, then process 0 (waiting at the barrier for it);
  the rerun redoes the missing chunks and keeps the written ones."""
  # The killed-CLI test's family: 20 chunks of 6, process 0 runs the even ones, 1 the odd.
  text = FAMILY.replace("scenarios = 12", "scenarios = 120")
  text = text.replace('controllers = ["acc", "none"]', 'controllers = ["none"]')
  path = tmp_path / "fam.toml"
  path.write_text(text)
  one = sweep.run_sweep(families.parse_family(text), tmp_path / "one", progress=False)
  out = tmp_path / "two"
  chunk = lambda c: out / "chunks" / f"none-{c:05d}.parquet"
  first = _two_processes(path, out, tmp_path)
  deadline = time.time() + 300
  while time.time() < deadline and not any(chunk(c).exists() for c in range(1, 20, 2)):
    time.sleep(0.01)
  first[1].send_signal(signal.SIGKILL)
  while time.time() < deadline and not all(chunk(c).exists() for c in range(0, 20, 2)):
    time.sleep(0.05)
  first[0].send_signal(signal.SIGKILL)  # it would wait for process 1 until the heartbeat timeout
  for proc in first:
    proc.wait()
  kept = {
    p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / "chunks").glob("*.parquet")
  }
  odd = [c for c in range(1, 20, 2) if chunk(c).name in kept]
  assert all(chunk(c).name in kept for c in range(0, 20, 2)), sorted(kept)
  assert 1 <= len(odd) < 10, sorted(kept)  # process 1 was killed between its chunks
  second = _two_processes(path, out, tmp_path)
  for i, proc in enumerate(second):
    assert proc.wait(timeout=300) == 0, (tmp_path / f"process-{i}.log").read_text()[-3000:]
  for name, (_, mtime) in kept.items():
    assert (out / "chunks" / name).stat().st_mtime_ns == mtime  # not recomputed
  names = sorted(p.name for p in (out / "chunks").iterdir())
  assert names == sorted(p.name for p in (tmp_path / "one" / "chunks").iterdir())
  assert len(names) == 20  # the killed process's chunks redone, its temporary file removed
  for name in names:
    assert (out / "chunks" / name).read_bytes() == (one.parent / "chunks" / name).read_bytes()
  assert _rows_equal(_table(out / "results.parquet").to_pylist(), _table(one).to_pylist())
  meta = json.loads((out / "meta.json").read_text())
  assert (
    meta["processes"] == 2 and json.loads((one.parent / "meta.json").read_text())["processes"] == 1
  )
  assert "done in" in (tmp_path / "process-1.log").read_text()  # every process reports it


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (10, 10), (1, 10000), (512, 1000)])
def test_wilson_interval_matches_scipy(k, n):
  from scipy.stats import binomtest

  ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
  np.testing.assert_allclose(report.wilson_interval(k, n), (ci.low, ci.high), atol=1e-9)


def _row(
  controller,
  collision=False,
  stopped=False,
  override=0.0,
  latency=0.0,
  clearance=1.0,
  decel=3.0,
  fail_safe=None,
  start=2.0,
):
  return dict(
    controller=controller,
    collision=collision,
    stopped=stopped,
    override_share=override,
    latency=latency,
    v_des=5.0,
    density=0.1,
    behaviour="track",
    vehicle="passenger",
    rate_scale=1.0,
    spike_latency=0.0,
    drop_duration=0.0,
    speed_noise=0.0,
    accel_noise=0.0,
    miss_prob=0.0,
    miss_duration=0.0,
    min_clearance=clearance,
    fail_safe_count=int(stopped) if fail_safe is None else fail_safe,
    mean_speed_ratio=0.5,
    peak_decel=decel,
    peak_jerk=10.0,
    stop_time=1.0 if stopped else float("nan"),
    start_plan_decel=start,
  )


def test_summary_outcomes_and_bins():
  rows = (
    [_row("acc", stopped=True, latency=x) for x in (0.4, 0.45, 0.5)]
    + [_row("acc", override=0.2, latency=x) for x in (0.0, 0.05)]
    + [dict(_row("acc", collision=True, stopped=True, latency=0.5, clearance=0.0),
            collision_standing=True)]
    + [dict(_row("none", collision=True, clearance=0.0), collision_moving=True)] * 4
    + [_row("none", latency=0.4)]
  )  # fmt: skip
  summary = report.summarise(rows)
  acc, none = summary["acc"], summary["none"]
  # Contacts by the ego's speed; rows without the columns (older sweeps) count as none.
  assert (acc["collision_moving"]["count"], acc["collision_standing"]["count"]) == (0, 1)
  assert (none["collision_moving"]["count"], none["collision_standing"]["count"]) == (4, 0)
  assert report.binned_rates(rows, "prediction_error") == []  # a column these rows lack
  assert (
    acc["collision"]["count"],
    acc["stopped"]["count"],
    acc["slowed"]["count"],
    acc["free"]["count"],
  ) == (1, 3, 2, 0)
  assert acc["fail_safe"]["count"] == 4 and none["collision"]["rate"] == 0.8
  lo, hi = report.wilson_interval(1, 6)
  assert acc["collision"]["low"] == lo and acc["collision"]["high"] == hi
  # Quantile bins of the 11 latencies: edges 0, 0.05 (the median), 0.5.
  by_latency = report.binned_rates(rows, "latency", bins=2)
  acc_bins = [b for b in by_latency if b["controller"] == "acc"]
  assert [(b["low"], b["high"]) for b in acc_bins] == [(0.0, 0.05), (0.05, 0.5)]
  assert [(b["collision"]["count"], b["collision"]["n"]) for b in acc_bins] == [(0, 1), (1, 5)]
  assert report.binned_rates(rows, "v_des") == []  # constant: no bins


def test_comfortable_starts_are_counted_and_their_peaks_taken_apart():
  """A run starts comfortably where the plan from its start brakes at most -a_min + 0.05 m/s^2
  (3.55 for the default a_min of -3.5); NaN (a fail-safe first step) and a missing column
  (older rows) do not; the comfortable runs' peak p95 is taken over them alone."""
  starts = (3.0, 3.54, 3.56, 8.0, float("nan"), None)
  rows = [_row("acc", decel=d, start=s) for d, s in zip((1.0, 2.0, 7.0, 8.0, 6.0, 5.0), starts)]
  del rows[-1]["start_plan_decel"]
  acc = report.summarise(rows)["acc"]
  assert acc["comfortable_start"]["count"] == 2 and acc["comfortable_start"]["n"] == 6
  assert acc["metrics"]["comfortable_start_peak_decel_p95"] == np.percentile([1.0, 2.0], 95)
  loose = report.summarise(rows, ACCParams(a_min=-4.0))["acc"]
  assert loose["comfortable_start"]["count"] == 3


def test_summary_opens_with_a_glossary_and_names_figures_beyond_parameters(tmp_path):
  rows = (
    [_row("acc", stopped=True, decel=8.0, fail_safe=2, latency=x) for x in (0.1, 0.2)]
    + [_row("acc", override=0.2, decel=8.0, fail_safe=0, latency=x) for x in (0.0, 0.3)]
    + [_row("none", latency=x) for x in (0.0, 0.1, 0.2, 0.3)]
  )
  text = report.write_summary(rows, tmp_path, title="t")
  assert text == (tmp_path / "summary.md").read_text()
  head, results = text.split("## Results")
  assert head.index("## How to read this") < 40  # right after the title
  for term in ("**collision**", "**stopped**", "**slowed**", "**free**", "**any fail-safe**"):
    assert term in head
  assert "0.01 m/s" in head and "0.1 m/s" in head  # the thresholds of stopped and slowed
  for column in (
    "min clearance p5 / median [m]",
    "mean v / v_des",
    "override share",
    "peak decel p95 [m/s^2]",
    "peak jerk p95 [m/s^3]",
    "median stop time [s]",
    "tuning objective",
  ):
    assert f"**{column}**" in head and column in results
  assert "latency [s]" in head and "v_des [m/s]" in head and "### by latency [s]" in results
  assert "clamp of 8 m/s^2" in head
  beyond = "exceeds |ACCParams.a_min| = 3.5 m/s^2"
  assert beyond in results
  assert "4 of the 4 acc runs go beyond it, 2 of them with a fail-safe step" in results
  assert "exceeds ACCParams.j_max" not in results  # peak jerk 10 < 15
  calm = [dict(r, peak_decel=3.0) for r in rows]
  assert beyond not in report.write_summary(calm, tmp_path, title="t")
