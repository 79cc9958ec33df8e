"""Mutation testing of the core modules: how many planted bugs does each module's own test file catch?

Mutants come from ``mutmut`` (2.x: its operators and its mutant list, ``mutmut.list_mutations``
and ``mutmut.mutate``): one small change each (a number, an operator, a comparison, a keyword, a
string). Each mutant is written into a private copy of the repository and that module's test
files run against it in a fresh ``pytest -x`` process (a fresh process per mutant: JAX's jit
caches must not keep the unmutated program). A mutant is *killed* when the tests fail, *survived*
when they pass, *timeout* when they run past ``--timeout-factor`` x the unmutated run (+ 30 s).

Mutants of ``jax.named_scope`` labels are not run (profiler labels only; they cannot change an
output). Surviving mutants that cannot change any output either (equivalent mutants) are listed
with the reason in ``benchmarks/mutation_equivalent.toml``; the table counts them apart.

A full run (about 1,400 mutants) takes hours on 2 cores; ``--sample K`` runs a seeded random
sample of K mutants per module (the same K mutants for a given seed and source, so a before/after
comparison runs the same mutants), and the table states the sample.

Usage (from the repository root, after the README's set-up and ``pip install "mutmut==2.5.1"``):

  .venv/bin/python benchmarks/mutation.py --sample 30 --workers 2 --out benchmarks/results/mutation.json
  .venv/bin/python benchmarks/mutation.py --report benchmarks/results/mutation.json

``--survivors-of FILE`` reruns only the mutants that survived in an earlier run and carries the
others' outcomes (marked ``carried``): the quick check after mending tests, exact only where the
mends added tests and removed none (a full rerun is the same command without it).
``--resume FILE`` keeps the outcomes in an earlier run's file (same source and tests) and runs
only the rest.

``--repo DIR`` measures another checkout's tests (e.g. a worktree of an older commit) with this
script.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import pathlib
import platform
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
EQUIVALENT_FILE = ROOT / "benchmarks" / "mutation_equivalent.toml"

# Module (under src/jax_acc) -> its own test files.
MODULES: dict[str, tuple[str, ...]] = {
  "core/tree.py": ("tests/core/test_tree.py",),
  "core/collision.py": ("tests/core/test_collision.py",),
  "core/safe_progress.py": ("tests/core/test_safe_progress.py",),
  "core/velocity_qp.py": ("tests/core/test_velocity_qp.py",),
  "core/filter.py": ("tests/core/test_filter.py", "tests/core/test_validation.py"),
  "sim/metrics.py": ("tests/sim/test_metrics.py",),
  "sim/plant.py": ("tests/sim/test_simulation.py",),
  "sim/link.py": ("tests/sim/test_simulation.py", "tests/sim/test_operator.py"),
}


@dataclasses.dataclass(frozen=True)
class Mutant:
  """One mutant: ``index``-th mutation of source line ``line_number`` (0-based) of ``module``."""

  module: str
  line_number: int
  index: int
  line: str

  @property
  def key(self) -> str:
    """Identifies the mutant by the text of its line (stable when other lines move)."""
    return f"{self.module}::{self.line.strip()}::{self.index}"


def _mutmut():
  try:
    import mutmut
  except ImportError:
    sys.exit('mutation.py needs mutmut 2.x: .venv/bin/pip install "mutmut==2.5.1"')
  if not hasattr(mutmut, "list_mutations"):
    sys.exit('mutation.py needs the mutmut 2.x API: .venv/bin/pip install "mutmut==2.5.1"')
  return mutmut


def list_mutants(repo: pathlib.Path, module: str) -> list[Mutant]:
  """Every mutant mutmut generates for ``module``, named_scope labels left out."""
  mutmut = _mutmut()
  path = repo / "src" / "jax_acc" / module
  ctx = mutmut.Context(source=path.read_text(), filename=str(path))
  out = []
  for mid in mutmut.list_mutations(ctx):
    if "named_scope(" in mid.line:
      continue
    out.append(Mutant(module, mid.line_number, mid.index, mid.line))
  return out


def mutated_source(repo: pathlib.Path, m: Mutant) -> tuple[str, str]:
  """(mutated source of the module, the mutated line)."""
  mutmut = _mutmut()
  path = repo / "src" / "jax_acc" / m.module
  src = path.read_text()
  mid = mutmut.RelativeMutationID(m.line, m.index, m.line_number, filename=str(path))
  new, n = mutmut.mutate(mutmut.Context(source=src, mutation_id=mid, filename=str(path)))
  if n != 1:
    raise RuntimeError(f"mutant {m.key} applied {n} times")
  # The first line that differs (a mutant of a string or a bracket may sit on another line
  # than the one mutmut names).
  changed = [b for a, b in zip(src.splitlines(), new.splitlines()) if a != b]
  return new, changed[0] if changed else ""


def sample(mutants: list[Mutant], k: int | None, seed: int) -> list[Mutant]:
  """A seeded random sample of ``k`` mutants (all when ``k`` is None or >= their number).

  The sample is the first ``k`` of a seeded random order (``random.sample`` of at least
  ``SAMPLE_ORDER`` mutants), so for a given seed a smaller sample is the start of a larger one
  and a run can be extended or cut without losing the mutants it ran.
  """
  if k is None or k >= len(mutants):
    return list(mutants)
  rng = random.Random(f"{seed}:{mutants[0].module}")
  return rng.sample(mutants, min(max(k, SAMPLE_ORDER), len(mutants)))[:k]


SAMPLE_ORDER = 25


class Worker:
  """A private copy of the repository that one mutant at a time is written into."""

  def __init__(self, repo: pathlib.Path, root: pathlib.Path, cache: pathlib.Path):
    self.repo, self.dir = repo, root
    for part in ("src", "tests", "pyproject.toml", "sweeps"):
      src = repo / part
      if src.is_dir():
        shutil.copytree(src, root / part, ignore=shutil.ignore_patterns("__pycache__"))
      elif src.exists():
        shutil.copy2(src, root / part)
    self.env = dict(os.environ)
    self.env.update(
      PYTHONPATH=str(root / "src"),
      JAX_COMPILATION_CACHE_DIR=str(cache),
      JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
      JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
      PYTHONDONTWRITEBYTECODE="1",
    )

  def run_tests(self, tests: tuple[str, ...], timeout: float | None) -> tuple[str, float, str]:
    """(``passed`` / ``failed`` / ``timeout``, seconds, last output line) of the test files."""
    # -n 0: in one process (pyproject.toml asks pytest-xdist for a worker per core).
    cmd = [sys.executable, "-m", "pytest", "-n", "0", "-x", "-q", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    try:
      proc = subprocess.run(
        cmd, cwd=self.dir, env=self.env, capture_output=True, text=True, timeout=timeout
      )
    except subprocess.TimeoutExpired:
      return "timeout", time.perf_counter() - t0, ""
    lines = (proc.stdout.strip() or proc.stderr.strip() or "").splitlines()
    status = "passed" if proc.returncode == 0 else "failed"
    return status, time.perf_counter() - t0, lines[-1] if lines else ""

  def run_mutant(self, m: Mutant, timeout: float) -> dict:
    path = self.dir / "src" / "jax_acc" / m.module
    original = path.read_text()
    new, new_line = mutated_source(self.repo, m)
    try:
      path.write_text(new)
      status, seconds, last = self.run_tests(MODULES[m.module], timeout)
    finally:
      path.write_text(original)
    outcome = {"passed": "survived", "failed": "killed", "timeout": "timeout"}[status]
    return dict(
      key=m.key,
      module=m.module,
      line_number=m.line_number + 1,
      index=m.index,
      original=m.line.strip(),
      mutated=new_line.strip(),
      status=outcome,
      seconds=round(seconds, 2),
      last_line=last,
    )


def load_equivalent() -> dict[str, str]:
  """key -> reason of every mutant argued equivalent in ``mutation_equivalent.toml``."""
  if not EQUIVALENT_FILE.exists():
    return {}
  data = tomllib.loads(EQUIVALENT_FILE.read_text())
  out = {}
  for e in data.get("equivalent", []):
    out[f"{e['module']}::{e['line'].strip()}::{e['index']}"] = e["reason"]
  return out


def run(args) -> dict:
  repo = pathlib.Path(args.repo).resolve()
  modules = args.modules or list(MODULES)
  for mod in modules:
    if mod not in MODULES:
      sys.exit(f"unknown module {mod!r}; known: {', '.join(MODULES)}")
  population = {mod: list_mutants(repo, mod) for mod in modules}
  chosen = [m for mod in modules for m in sample(population[mod], args.sample, args.seed)]
  results = []
  if args.survivors_of:  # rerun only what survived there; carry the rest, marked as carried
    earlier = json.loads(pathlib.Path(args.survivors_of).read_text())["mutants"]
    earlier = {r["key"]: r for r in earlier}
    rerun = {k for k, r in earlier.items() if r["status"] == "survived"}
    results = [
      dict(earlier[m.key], carried=True) for m in chosen if m.key in earlier and m.key not in rerun
    ]
    chosen = [m for m in chosen if m.key in rerun]
    modules = [mod for mod in modules if any(m.module == mod for m in chosen)]
    print(
      f"{len(chosen)} survivors of {args.survivors_of} to rerun, {len(results)} carried", flush=True
    )
  if args.resume:  # outcomes of an earlier run of the same source and tests, kept
    done = {r["key"]: r for r in json.loads(pathlib.Path(args.resume).read_text())["mutants"]}
    results = [done[m.key] for m in chosen if m.key in done]
    chosen = [m for m in chosen if m.key not in done]
    print(f"resumed: {len(results)} mutants from {args.resume}, {len(chosen)} to run", flush=True)
  tmp = pathlib.Path(tempfile.mkdtemp(prefix="jax-acc-mutation-"))
  cache = tmp / "xla-cache"
  workers = [Worker(repo, tmp / f"w{i}", cache) for i in range(args.workers)]
  # The unmutated run of each module's tests: must pass, warms the XLA cache, sets the timeout.
  baseline = {}
  for mod in modules:
    if args.timeout:
      baseline[mod] = None
      continue
    status, seconds, last = workers[0].run_tests(MODULES[mod], None)
    if status != "passed":
      sys.exit(f"the unmutated tests of {mod} fail: {last}")
    baseline[mod] = round(seconds, 2)
    print(f"baseline {mod}: {seconds:.1f} s ({last})", flush=True)
  free = list(workers)
  lock = threading.Lock()

  def one(m: Mutant) -> dict:
    with lock:
      w = free.pop()
    try:
      limit = args.timeout or args.timeout_factor * baseline[m.module] + 30.0
      return w.run_mutant(m, limit)
    finally:
      with lock:
        free.append(w)

  from tqdm import tqdm

  t0 = time.time()
  with concurrent.futures.ThreadPoolExecutor(args.workers) as pool:
    futures = [pool.submit(one, m) for m in chosen]
    bar = tqdm(concurrent.futures.as_completed(futures), total=len(futures), desc="mutants")
    for fut in bar:
      r = fut.result()
      results.append(r)
      bar.set_postfix_str(f"{r['module']}:{r['line_number']} {r['status']}")
      if args.out:  # partial results survive an interrupted run
        _write(args, repo, modules, population, baseline, results, t0)
  shutil.rmtree(tmp, ignore_errors=True)
  return _write(args, repo, modules, population, baseline, results, t0)


def _write(args, repo, modules, population, baseline, results, t0) -> dict:
  commit = subprocess.run(
    ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
  ).stdout.strip()
  data = dict(
    repo_commit=commit,
    machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
    python=platform.python_version(),
    seed=args.seed,
    sample_per_module=args.sample,
    workers=args.workers,
    timeout_factor=args.timeout_factor,
    wall_s=round(time.time() - t0, 1),
    population={mod: len(population[mod]) for mod in population},
    baseline_s=baseline,
    survivors_of=args.survivors_of,
    tests={mod: list(MODULES[mod]) for mod in population},
    mutants=sorted(results, key=lambda r: (r["module"], r["line_number"], r["index"])),
  )
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(data, indent=1) + "\n")
  return data


def table(data: dict, equivalent: dict[str, str]) -> str:
  """Markdown table: per module killed / survived / timeout / equivalent, and the kill rate."""
  rows = [
    "| module | mutants (run / all) | killed | timeout | survived | equivalent | killed of non-equivalent |",
    "|---|---|---|---|---|---|---|",
  ]
  tot = dict(run=0, all=0, killed=0, timeout=0, survived=0, equivalent=0)
  for mod, n_all in data["population"].items():
    rs = [r for r in data["mutants"] if r["module"] == mod]
    eq = sum(r["status"] == "survived" and r["key"] in equivalent for r in rs)
    c = dict(
      run=len(rs),
      all=n_all,
      killed=sum(r["status"] == "killed" for r in rs),
      timeout=sum(r["status"] == "timeout" for r in rs),
      survived=sum(r["status"] == "survived" for r in rs) - eq,
      equivalent=eq,
    )
    for k in tot:
      tot[k] += c[k]
    rows.append(_row(mod, c))
  rows.append(_row("**all**", tot))
  return "\n".join(rows)


def _row(name: str, c: dict) -> str:
  # A timeout counts as killed (the mutant made the tests hang), as mutmut and cosmic-ray count it.
  detected = c["killed"] + c["timeout"]
  denom = detected + c["survived"]
  rate = f"{100 * detected / denom:.0f} % ({detected}/{denom})" if denom else "-"
  return (
    f"| {name} | {c['run']} / {c['all']} | {c['killed']} | {c['timeout']} | {c['survived']} "
    f"| {c['equivalent']} | {rate} |"
  )


def survivors(data: dict, equivalent: dict[str, str]) -> str:
  """The surviving mutants, equivalent ones with their reason."""
  out = []
  for r in data["mutants"]:
    if r["status"] != "survived":
      continue
    why = equivalent.get(r["key"])
    tag = f"equivalent: {why}" if why else "NOT KILLED"
    out.append(
      f"- `{r['module']}:{r['line_number']}` `{r['original']}` -> `{r['mutated']}` ({tag})"
    )
  return "\n".join(out)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument(
    "--modules", nargs="*", help=f"modules under src/jax_acc (default: all of {list(MODULES)})"
  )
  p.add_argument("--sample", type=int, default=None, help="mutants per module (default: all)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--workers", type=int, default=2, help="mutants run at once")
  p.add_argument("--timeout-factor", type=float, default=3.0)
  p.add_argument("--repo", default=str(ROOT), help="checkout whose src and tests are measured")
  p.add_argument("--out", help="JSON file of every mutant's outcome")
  p.add_argument("--resume", help="JSON file of an earlier run: its mutants are not run again")
  p.add_argument(
    "--survivors-of",
    help="JSON file of an earlier run: rerun only its survivors, carry its other outcomes",
  )
  p.add_argument(
    "--timeout", type=float, help="seconds per mutant, instead of timing the unmutated tests"
  )
  p.add_argument("--report", help="print the table of an earlier run's JSON file and stop")
  args = p.parse_args(argv)
  if args.workers < 1:
    p.error("--workers must be at least 1")
  if args.sample is not None and args.sample < 1:
    p.error("--sample must be at least 1")
  data = json.loads(pathlib.Path(args.report).read_text()) if args.report else run(args)
  eq = load_equivalent()
  print(table(data, eq))
  print()
  print(survivors(data, eq))


if __name__ == "__main__":
  main()
