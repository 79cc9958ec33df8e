"""Planted bugs: each one is a small wrong change of the code that a named test must catch.

Every entry of ``benchmarks/planted_bugs.toml`` names a file, a piece of its text and the wrong
text to put in its place, and the tests that must fail with the bug planted. The script writes
each bug into a private copy of the repository and runs its tests there (one fresh ``pytest``
process each; JAX's jit caches must not keep the unplanted program), then prints a table: the
bug, the tests, whether they failed. It exits non-zero when a planted bug goes unnoticed or a
test fails without its bug (the entry is then wrong). The entries are the weak spots that review
found in the suite: each test was mended so that it catches its bug (see docs/testing.md).

With ``--before REV`` each bug also runs against the test files of git revision ``REV`` (the
entry's ``before`` node ids, default its ``tests``; the entry's ``before_rev``, default ``REV``):
the suite before the mend, which should miss the bug.

Usage (from the repository root, after the README's set-up; a few minutes):

  .venv/bin/python benchmarks/planted_bugs.py             # every bug
  .venv/bin/python benchmarks/planted_bugs.py -k overlap  # the bugs whose name contains 'overlap'
  .venv/bin/python benchmarks/planted_bugs.py --before 660bfa2  # and the tests of 660bfa2
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import subprocess
import sys
import tempfile
import tomllib

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from mutation import ROOT, Worker  # noqa: E402

BUGS_FILE = ROOT / "benchmarks" / "planted_bugs.toml"


def load_bugs(path: pathlib.Path = BUGS_FILE) -> list[dict]:
  """The entries of ``planted_bugs.toml``, each checked to apply exactly once."""
  bugs = tomllib.loads(path.read_text())["bug"]
  for b in bugs:
    for key in ("name", "file", "old", "new", "tests"):
      if key not in b:
        sys.exit(f"planted bug {b.get('name', '?')!r} has no {key!r}")
    text = (ROOT / b["file"]).read_text()
    if text.count(b["old"]) != 1:
      sys.exit(
        f"planted bug {b['name']!r}: its text occurs {text.count(b['old'])} times in {b['file']}"
      )
  return bugs


def _planted(worker: Worker, bug: dict, tests: tuple[str, ...]) -> tuple[str, str]:
  """(status, last output line) of ``tests`` in ``worker``'s copy with ``bug`` planted."""
  path = worker.dir / bug["file"]
  original = path.read_text()
  path.write_text(original.replace(bug["old"], bug["new"]))
  try:
    status, _, last = worker.run_tests(tests, None)
  finally:
    path.write_text(original)
  return status, last


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("-k", default="", help="only the bugs whose name contains this")
  p.add_argument("--skip-clean", action="store_true", help="do not run the tests without the bug")
  p.add_argument("--before", metavar="REV", help="also run the tests of this git revision")
  args = p.parse_args(argv)
  bugs = [b for b in load_bugs() if args.k.lower() in b["name"].lower()]
  if not bugs:
    sys.exit(f"no planted bug matches {args.k!r}")
  tmp = pathlib.Path(tempfile.mkdtemp(prefix="jax-acc-planted-"))
  worker = Worker(ROOT, tmp / "w", tmp / "xla-cache")
  olds: dict[str, Worker] = {}

  def old_worker(rev: str) -> Worker:
    """A copy with today's source and the tests of ``rev``."""
    if rev not in olds:
      w = olds[rev] = Worker(ROOT, tmp / f"old-{len(olds)}", tmp / "xla-cache")
      shutil.rmtree(w.dir / "tests")
      archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", rev, "tests"], capture_output=True, check=True
      ).stdout
      subprocess.run(["tar", "-x", "-C", str(w.dir)], input=archive, check=True)
    return olds[rev]

  rows, bad = [], 0
  try:
    for b in bugs:
      tests = tuple(b["tests"])
      clean = "-"
      if not args.skip_clean:
        status, _, last = worker.run_tests(tests, None)
        clean = "pass" if status == "passed" else f"FAIL ({last})"
      status, last = _planted(worker, b, tests)
      caught = status != "passed"
      ok = caught and clean in ("pass", "-")
      bad += not ok
      verdict = f"caught ({last})" if caught else "NOT CAUGHT"
      before = ""
      if args.before:
        rev = b.get("before_rev", args.before)
        status, last = _planted(old_worker(rev), b, tuple(b.get("before", tests)))
        before = f" | {rev}: " + ("missed" if status == "passed" else f"caught ({last})")
      names = ", ".join(f"`{t}`" for t in tests)
      rows.append(f"| {b['name']} | {names} | {clean} | {verdict}{before} |")
      print(rows[-1], flush=True)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print()
  extra = (" the tests before the mend, with the bug |", "---|") if args.before else ("", "")
  print("| planted bug | tests | without the bug | with the bug |" + extra[0])
  print("|---|---|---|---|" + extra[1])
  print("\n".join(rows))
  print(f"\n{len(bugs) - bad} of {len(bugs)} planted bugs caught by tests that pass without them")
  return 1 if bad else 0


if __name__ == "__main__":
  sys.exit(main())
