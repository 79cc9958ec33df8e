"""Planted bugs: each one is a small wrong change of the code that a named test must catch.

Every entry of ``benchmarks/planted_bugs.toml`` names a file, a piece of its text and the wrong
text to put in its place, and the tests that must fail with the bug planted. The script writes
each bug into a private copy of the repository and runs its tests there (one fresh ``pytest``
process each; JAX's jit caches must not keep the unplanted program), then prints a table: the
bug, the tests, whether they failed. It exits non-zero when a planted bug goes unnoticed or a
test fails without its bug (the entry is then wrong). The entries are the weak spots that review
found in the suite: each test was mended so that it catches its bug (see docs/testing.md).

Usage (from the repository root, after the README's set-up; a few minutes):

  .venv/bin/python benchmarks/planted_bugs.py            # every bug
  .venv/bin/python benchmarks/planted_bugs.py -k overlap # the bugs whose name contains 'overlap'
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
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


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("-k", default="", help="only the bugs whose name contains this")
  p.add_argument("--skip-clean", action="store_true", help="do not run the tests without the bug")
  args = p.parse_args(argv)
  bugs = [b for b in load_bugs() if args.k.lower() in b["name"].lower()]
  if not bugs:
    sys.exit(f"no planted bug matches {args.k!r}")
  tmp = pathlib.Path(tempfile.mkdtemp(prefix="jax-acc-planted-"))
  worker = Worker(ROOT, tmp / "w", tmp / "xla-cache")
  rows, bad = [], 0
  try:
    for b in bugs:
      tests = tuple(b["tests"])
      clean = "-"
      if not args.skip_clean:
        status, _, last = worker.run_tests(tests, None)
        clean = "pass" if status == "passed" else f"FAIL ({last})"
      path = worker.dir / b["file"]
      original = path.read_text()
      path.write_text(original.replace(b["old"], b["new"]))
      try:
        status, seconds, last = worker.run_tests(tests, None)
      finally:
        path.write_text(original)
      caught = status != "passed"
      ok = caught and clean in ("pass", "-")
      bad += not ok
      verdict = f"caught ({last})" if caught else "NOT CAUGHT"
      rows.append(f"| {b['name']} | {', '.join(f'`{t}`' for t in tests)} | {clean} | {verdict} |")
      print(rows[-1], flush=True)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print()
  print("| planted bug | tests | without the bug | with the bug |")
  print("|---|---|---|---|")
  print("\n".join(rows))
  print(f"\n{len(bugs) - bad} of {len(bugs)} planted bugs caught by tests that pass without them")
  return 1 if bad else 0


if __name__ == "__main__":
  sys.exit(main())
