"""Test-session set-up: ``helpers`` importable, and one XLA compilation cache for the session.

Many tests compile the same programs: each test builds its own ``jax.jit`` of a scene batch, and
the CLI tests start ``jax-acc`` in subprocesses that compile what an earlier subprocess already
compiled. XLA's persistent compilation cache, in a fresh folder for each session (so every run
starts cold and stays honest), turns those repeats into cache loads. Subprocesses inherit it
through the environment. A ``JAX_COMPILATION_CACHE_DIR`` set by the caller is kept.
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
