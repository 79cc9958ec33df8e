"""The command line a person meets: one-line user errors (exit 2, no traceback; --debug shows it),
help texts without markup, and runs that write only inside their --out folder.

Everything runs in-process (``jax_acc.cli.main``) and stops before anything compiles, except
the tune test, whose optimisation is replaced by a stub: what it checks is the command's
handling of files. The sweep command's own run is tested in tests/studies/test_sweep.py, where
its compiled functions are shared.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from jax_acc import cli
from jax_acc.core.params import ACCParams, load_acc_params, save_acc_params

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"


@pytest.fixture(autouse=True)
def _keep_xla_flags(monkeypatch):
  # jax-acc sweep/tune set XLA_FLAGS for the device count; keep the test process's own.
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))


def _run(argv, capsys):
  code = cli.main([str(a) for a in argv])
  out, err = capsys.readouterr()
  return code, out, err


@pytest.mark.parametrize(
  "command", [[], ["step"], ["simulate"], ["sweep"], ["tune"], ["falsify"], ["view"]]
)
def test_help_is_plain_text(command, capsys):
  with pytest.raises(SystemExit) as stop:
    cli.main([*command, "--help"])
  assert stop.value.code == 0
  text = capsys.readouterr().out
  assert text.startswith("usage: jax-acc")
  for leak in ("``", ":func:", ":class:", ":mod:", "%(", "%%", "DESIGN" + ".md", "\\n", "\t"):
    assert leak not in text, (command, leak)
  assert "--debug" in text


def _files(tmp_path):
  tune_family = (SWEEPS / "tune_family.toml").read_text()
  files = {
    "typo.toml": 'name = "x"\nscenarois = 3\n',
    "section_typo.toml": 'name = "x"\n[obstacles]\ncont = [1, 2]\n',
    "negative.toml": 'name = "x"\nscenarios = -3\n',
    "wrong_type.toml": 'name = "x"\n[acc]\nhorizon = "2"\n',
    "broken.toml": 'name = "x" = 2\n',
    "family.toml": 'name = "x"\n',
    "fam.toml": tune_family,
    "tune_typo.toml": 'family = "fam.toml"\nlearning_rat = 0.1\n',
    "tune_type.toml": 'family = "fam.toml"\nsteps = "ten"\n',
    "tune_field.toml": 'family = "fam.toml"\nfields = ["a_mni"]\n',
    "tune_section.toml": 'family = "fam.toml"\n[relax]\ntau_hot = 1.0\n',
    "tune_plain.toml": 'family = "fam.toml"\n',
    "params.json": json.dumps(
      {"format": "jax-acc/ACCParams", "version": 1, "params": {"a_mni": -3.0}}
    ),
    "a_file": "",
    "not_commonroad.xml": "<root><a/></root>",
  }
  for name, text in files.items():
    (tmp_path / name).write_text(text)
  (tmp_path / "folder").mkdir()


# (argv, text the one-line message holds); paths are relative to tmp_path.
ERRORS = [
  (["sweep", "missing.toml", "--out", "o"], "family file 'missing.toml' does not exist"),
  (["sweep", "folder", "--out", "o"], "is a folder, not a file"),
  (["sweep", "typo.toml", "--out", "o"], "unknown key 'scenarois' at the top level; did you mean 'scenarios'?"),
  (["sweep", "section_typo.toml", "--out", "o"], "unknown key 'cont' in [obstacles]; did you mean 'count'?"),
  (["sweep", "negative.toml", "--out", "o"], "negative.toml: scenarios must be an integer >= 1, got -3"),
  (["sweep", "wrong_type.toml", "--out", "o"], "[acc] horizon must be a finite number, got '2'"),
  (["sweep", "broken.toml", "--out", "o"], "broken.toml: not valid TOML"),
  (["sweep", "family.toml", "--out", "o", "--scenarios", "-3"], "argument --scenarios: expected an integer >= 1, got '-3'"),
  (["sweep", "family.toml", "--out", "o", "--chunk-size", "many"], "argument --chunk-size"),
  (["sweep", "family.toml", "--out", "o", "--controllers", "accc"], "invalid choice: 'accc'"),
  (["sweep", "family.toml", "--out", "o", "--scenaros", "4"], "did you mean '--scenarios'?"),
  (["sweep", "family.toml", "--out", "o", "--params", "missing.json"], "--params: ACCParams file 'missing.json' does not exist"),
  (["sweep", "family.toml", "--out", "o", "--params", "params.json"], "unknown ACCParams fields ['a_mni']; did you mean 'a_min'?"),
  (["sweep", "family.toml", "--out", "a_file"], "--out a_file is a file, not a folder"),
  (["sweep", "family.toml"], "the following arguments are required: --out"),
  (["sweeep"], "invalid choice: 'sweeep'"),
  (["simulate", "--params", "params.json"], "did you mean 'a_min'?"),
  (["simulate", "--plot", "figure.pnj"], "--plot figure.pnj: name the image's format"),
  (["simulate", "--plot", "folder"], "--plot folder is a folder"),
  (["simulate", "--latency", "2"], "exceeds the link's buffer of 0.5 s"),
  (["simulate", "--latency", "-1"], "argument --latency: expected a number >= 0"),
  (["simulate", "--duration", "0"], "argument --duration"),
  (["simulate", "--snapshot", "s.png", "--snapshot-time", "100"], "after the run's end"),
  (["simulate", "--controller", "pid"], "invalid choice: 'pid'"),
  (["step", "--v", "nan"], "argument --v: expected a finite number, got 'nan'"),
  (["step", "--repeats", "0"], "argument --repeats"),
  (["--x", "abc"], "argument --x"),
  (["tune", "missing.toml", "--out", "o"], "tune config 'missing.toml' does not exist"),
  (["tune", "tune_typo.toml", "--out", "o"], "unknown keys ['learning_rat']; did you mean 'learning_rate'?"),
  (["tune", "tune_type.toml", "--out", "o"], "tune_type.toml: steps must be an integer, got 'ten'"),
  (["tune", "tune_field.toml", "--out", "o"], "tune_field.toml: cannot tune 'a_mni'"),
  (["tune", "tune_section.toml", "--out", "o"], "tune_section.toml: unknown keys ['tau_hot'] in [relax]; did you mean 'tau_hit'?"),
  (["tune", "tune_plain.toml", "--out", "o", "--save-params"], "--save-params without a file name needs save_params"),
  (["tune", "tune_plain.toml", "--out", "o", "--save-params", "p.txt"], "--save-params p.txt: name a .json file"),
  (["tune", "tune_plain.toml", "--out", "o", "--steps", "-1"], "argument --steps"),
  (["view", "--port", "99999"], "expected a port in 1..65535"),
  (["view", "--results", "folder"], "holds no finished sweep"),
  (["view", "--results", "missing"], "--results missing: no such folder"),
  (["view", "--host", "192.0.2.1"], "--host 192.0.2.1: cannot serve on it"),
  (["view", "--scenario", "papr"], "--scenario papr: expected paper, rc or a CommonRoad scenario .xml file"),
  (["view", "--scenario", "missing.xml"], "--scenario missing.xml: CommonRoad scenario 'missing.xml' does not exist"),
  (["view", "--scenario", "not_commonroad.xml"], "--scenario not_commonroad.xml: not_commonroad.xml is not a CommonRoad scenario file ("),
  (["view", "--scenario", "folder"], "--scenario folder is a folder, not a CommonRoad scenario file"),
]  # fmt: skip


@pytest.mark.parametrize("argv, message", ERRORS, ids=[" ".join(a) for a, _ in ERRORS])
def test_user_errors_print_one_line_and_exit_2(argv, message, tmp_path, monkeypatch, capsys):
  _files(tmp_path)
  monkeypatch.chdir(tmp_path)
  before = sorted(p.name for p in tmp_path.iterdir())
  code, out, err = _run(argv, capsys)
  assert code == 2, (out, err)
  assert out == ""
  lines = err.splitlines()
  assert len(lines) == 1, err
  assert lines[0].startswith("jax-acc") and ": error: " in lines[0]
  assert message in lines[0]
  assert "Traceback" not in err
  assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_debug_shows_the_traceback(tmp_path, monkeypatch, capsys):
  monkeypatch.chdir(tmp_path)
  for argv in (
    ["--debug", "sweep", "missing.toml", "--out", "o"],
    ["sweep", "missing.toml", "--out", "o", "--debug"],
  ):
    code, _, err = _run(argv, capsys)
    assert code == 2
    assert "Traceback (most recent call last)" in err and "FileNotFoundError" in err
    assert err.splitlines()[-1] == "jax-acc: error: family file 'missing.toml' does not exist"


def test_a_bug_still_shows_its_traceback(tmp_path, monkeypatch):
  from jax_acc.studies import families

  def broken(path):
    raise ZeroDivisionError("a bug")

  monkeypatch.setattr(families, "load_family", broken)
  with pytest.raises(ZeroDivisionError):
    cli.main(["sweep", str(tmp_path / "f.toml"), "--out", str(tmp_path / "o")])


def _fake_tune(config, family, base=None, log=print):
  """What tuning.tune returns, without the optimisation: a_min moved to -4."""
  from jax_acc.studies import tuning

  log("held-out exact objective of the base parameters: 0.50000, collisions 0/2")
  log("step    0  train loss   0.50000  |grad|        1  elapsed     0.0 s")
  log("tuned: held-out exact objective 0.40000 (base 0.50000)")
  ev = {k: np.array([0.5, 0.4]) for k in tuning.TERMS}
  ev.update(collision=np.array([False, False]), fail_safe_steps=np.array([0.0, 1.0]))
  history = [
    dict(step=0, loss=0.5, grad_norm=1.0, elapsed=0.0, held_out=0.5, held_out_collisions=0),
    dict(step=1, elapsed=0.1, held_out=0.4, held_out_collisions=0),
  ]
  return dict(
    params=ACCParams(a_min=-4.0),
    base=ACCParams(),
    history=history,
    held_out=dict(base=ev, tuned=ev),
    timing=dict(total_s=0.1),
  )


def _tree(root: Path) -> dict:
  return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_tune_writes_only_inside_out_unless_save_params_is_given(tmp_path, monkeypatch, capsys):
  import jax

  from jax_acc.studies import tuning

  monkeypatch.setattr(tuning, "tune", _fake_tune)
  n = 2 * len(jax.local_devices())
  config = tmp_path / "sweeps" / "tune.toml"
  config.parent.mkdir()
  (config.parent / "fam.toml").write_text((SWEEPS / "tune_family.toml").read_text())
  config.write_text(
    f'family = "fam.toml"\ntrain_scenarios = {n}\nheld_out_scenarios = {n}\n'
    'fields = ["a_min"]\nsave_params = "shipped.json"\n'
  )
  shipped = config.parent / "shipped.json"
  save_acc_params(shipped, ACCParams(), note="shipped")
  before = _tree(config.parent)
  out = tmp_path / "runs" / "tune"
  code, stdout, _ = _run(["tune", config, "--out", out, "--steps", "1", "--no-progress"], capsys)
  assert code == 0
  assert _tree(config.parent) == before  # the shipped file and everything beside it unchanged
  assert sorted(p.name for p in out.iterdir()) == [
    "acc_params.json",
    "history.json",
    "learning_curve.png",
    "summary.json",
  ]
  assert load_acc_params(out / "acc_params.json") == ACCParams(a_min=-4.0)
  assert "step    0  train loss" in stdout
  assert f"{shipped} (the config's save_params) is unchanged; pass --save-params" in stdout
  # --save-params JSON writes there; --save-params alone replaces the config's save_params.
  other = tmp_path / "elsewhere" / "tuned.json"
  assert (
    _run(["tune", config, "--out", out, "--save-params", other, "--no-progress"], capsys)[0] == 0
  )
  assert load_acc_params(other) == ACCParams(a_min=-4.0) and _tree(config.parent) == before
  assert _run(["tune", config, "--out", out, "--save-params", "--no-progress"], capsys)[0] == 0
  assert load_acc_params(shipped) == ACCParams(a_min=-4.0)


def test_shipped_tune_configs_name_their_save_params_file():
  """The shipped configs keep save_params (what --save-params alone writes), and each such file
  is shipped beside them."""
  import tomllib

  for path in SWEEPS.glob("tune_*.toml"):
    raw = tomllib.loads(path.read_text())
    if raw.get("save_params"):
      assert (SWEEPS / raw["save_params"]).is_file(), path


def test_simulate_writes_the_closed_loop_and_snapshot_figures(tmp_path, capsys):
  """``simulate --plot --snapshot`` end to end on the rc course: both PNGs written, the table
  printed; 8 s, so that the run without a filter collides (at 6.51 s) and its collision is
  marked (the figures read the loop's Record)."""
  from PIL import Image

  plot, snap = tmp_path / "runs.png", tmp_path / "snap.png"
  argv = ["simulate", "--scenario", "rc", "--controller", "acc", "none", "--duration", "8"]
  argv += ["--plot", str(plot), "--snapshot", str(snap), "--snapshot-time", "1", "--no-progress"]
  assert cli.main(argv) == 0
  out = capsys.readouterr().out
  assert "| acc | no |" in out and "| none | yes, at x = 6.51 m" in out
  for path in (plot, snap):
    with Image.open(path) as image:
      assert image.size[0] > 400 and image.size[1] > 300
