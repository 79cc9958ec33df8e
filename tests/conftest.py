"""Test-session set-up: ``helpers`` importable, one XLA compilation cache for the session, and
the slowest test files first.

Many tests compile the same programs: each test builds its own ``jax.jit`` of a scene batch, and
the CLI tests start ``jax-acc`` in subprocesses that compile what an earlier subprocess already
compiled. XLA's persistent compilation cache, in a fresh folder for each session (so every run
starts cold and stays honest), turns those repeats into cache loads. Subprocesses inherit it
through the environment, and so do pytest-xdist's workers (this file is loaded before they
start): a program one worker compiled, the other loads. A ``JAX_COMPILATION_CACHE_DIR`` set by
the caller is kept.

The suite runs one test file per worker at a time (``--dist loadfile`` in pyproject.toml), handed
out in collection order (``--no-loadscope-reorder``); the files that take longest go first, so that no worker is left with one
of them at the end while the other idles.
"""

import atexit
import os
import shutil
import sys
import tempfile

_TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
if _TESTS_DIR not in sys.path:
  sys.path.insert(0, _TESTS_DIR)

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _cache = tempfile.mkdtemp(prefix="jax-acc-tests-xla-cache-")
  atexit.register(shutil.rmtree, _cache, ignore_errors=True)
  os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
  # Cache every program, however quick to compile: the suite compiles thousands.
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# The slowest files (`pytest -v --durations=0`, summed per file over the workers' runs),
# slowest first.
_SLOWEST_FILES = (
  "studies/test_tuning.py",
  "studies/test_sweep.py",
  "studies/test_falsify.py",
  "kernels/test_qp_kernel.py",
  "core/test_relaxed.py",
  "core/test_filter.py",
  "kernels/test_collision_kernel.py",
  "core/test_prediction.py",
  "sim/test_simulation.py",
  "sim/test_mpc.py",
)


def pytest_collection_modifyitems(items):
  """Moves the tests of ``_SLOWEST_FILES`` to the front, in that order (a stable sort: the tests
  of each file stay together and in their order)."""

  def rank(item):
    path = item.path.as_posix()
    for i, name in enumerate(_SLOWEST_FILES):
      if path.endswith("tests/" + name):
        return i
    return len(_SLOWEST_FILES)

  items.sort(key=rank)
