"""Builds the C++ sources of ``jax_acc/kernels`` into shared libraries, once per machine.

Each kernel is compiled on first use with the system C++ compiler (``$CXX``, else ``c++``;
``-O3 -march=native -ffp-contract=off``) against the XLA FFI headers that ship with jaxlib,
into ``$JAX_ACC_CACHE_DIR`` (default ``~/.cache/jax_acc``), under a name keyed by a hash of
the source and the headers beside it, the flags, the compiler, the jaxlib version and the CPU.
A build writes to a temporary file and renames it, so concurrent builds leave one complete
library. No fused multiply-adds (``-ffp-contract=off``): a kernel's lanes then compute exactly
what one lane alone would.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import platform
import subprocess
import tempfile
import warnings

import jax

__all__ = ["build", "register", "select", "Kernel", "cache_dir", "FLAGS"]

FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-std=c++17", "-shared", "-fPIC", "-w")


def cache_dir() -> pathlib.Path:
  base = os.environ.get("JAX_ACC_CACHE_DIR")
  if base:
    return pathlib.Path(base)
  xdg = os.environ.get("XDG_CACHE_HOME")
  return (pathlib.Path(xdg) if xdg else pathlib.Path.home() / ".cache") / "jax_acc"


def _cpu_signature() -> str:
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith(("flags", "Features")):
        return line
  except OSError:
    pass
  return platform.processor() or platform.machine()


def build(source: pathlib.Path) -> pathlib.Path:
  """The library built from ``source`` (a .cc in ``jax_acc/kernels``), building it if the cache
  does not hold it yet.

  Raises:
    RuntimeError: no compiler, or the build failed (with the compiler's message).
  """
  import jaxlib

  cxx = os.environ.get("CXX", "c++")
  include = jax.ffi.include_dir()
  try:
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=True).stdout
  except (OSError, subprocess.CalledProcessError) as err:
    raise RuntimeError(f"no C++ compiler ({cxx!r}): {err}") from None
  headers = sorted(source.parent.glob("*.h"))
  key = hashlib.sha256(
    "\0".join(
      [
        source.read_text(),
        *(h.read_text() for h in headers),
        " ".join(FLAGS),
        version,
        jaxlib.__version__,
        _cpu_signature(),
        platform.machine(),
      ]
    ).encode()
  ).hexdigest()[:16]
  out = cache_dir() / f"{source.stem}-{key}.so"
  if out.exists():
    return out
  out.parent.mkdir(parents=True, exist_ok=True)
  with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
    tmp_out = pathlib.Path(tmp) / out.name
    cmd = [cxx, *FLAGS, f"-I{include}", f"-I{source.parent}", str(source), "-o", str(tmp_out)]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
      raise RuntimeError(f"building {source.name} failed ({' '.join(cmd)}):\n{result.stderr}")
    os.replace(tmp_out, out)  # atomic: concurrent builds leave one complete file
  return out


def register(source: pathlib.Path, target: str, symbol: str) -> tuple[bool, str]:
  """Builds ``source`` and registers its FFI handler ``symbol`` with XLA as ``target`` (CPU).

  Returns:
    (True, "") on success, else (False, the reason): any failure means the JAX fallback.
  """
  try:
    lib = ctypes.cdll.LoadLibrary(str(build(source)))
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
  except Exception as err:  # noqa: BLE001 - any failure means: use the JAX version
    return False, f"{type(err).__name__}: {err}"
  return True, ""


class Kernel:
  """One kernel of ``jax_acc/kernels``: built and registered with XLA (``register``) on the
  first ``available()``, which reports whether that worked; ``warn_unavailable`` warns once
  that the JAX version runs instead. Tests replace ``load`` (a function returning
  ``(ok, reason)``) to simulate a failed build."""

  def __init__(
    self, source: pathlib.Path, target: str, symbol: str, name: str, fallback: str, field: str
  ) -> None:
    self.source, self.target, self.symbol = source, target, symbol
    self._name, self._fallback, self._field = name, fallback, field
    self._loaded: tuple[bool, str] | None = None
    self.warned = False

  def load(self) -> tuple[bool, str]:
    """(True, "") once the kernel is built and registered, else (False, the reason)."""
    if self._loaded is None:
      self._loaded = register(self.source, self.target, self.symbol)
    return self._loaded

  def available(self) -> bool:
    """Whether the kernel is built and registered (builds it on the first call)."""
    return self.load()[0]

  def unavailable_reason(self) -> str:
    """Why ``available()`` is False ("" when it is True)."""
    return self.load()[1]

  def warn_unavailable(self) -> None:
    """Warns, once, that ``"auto"`` falls back to the JAX version."""
    if self.warned:
      return
    self.warned = True
    warnings.warn(
      f"jax_acc: {self._name} is not available ({self.unavailable_reason()}); "
      f"{self._fallback}. Set ACCParams({self._field}='jax') to silence this.",
      RuntimeWarning,
      stacklevel=3,
    )


def select(field: str, setting: str, kernel: Kernel, unsupported: str = "") -> bool:
  """The rule of an ``ACCParams`` ``"auto"`` / ``"kernel"`` / ``"jax"`` field: whether to run
  ``kernel``.

  ``"jax"``: never. ``unsupported`` (why the kernel cannot take this call, e.g. float64):
  ``"kernel"`` raises ValueError, ``"auto"`` runs the JAX version. Otherwise the kernel where it
  is available; where it is not, ``"kernel"`` raises RuntimeError and ``"auto"`` warns once.
  """
  if setting == "jax":
    return False
  if unsupported:
    if setting == "kernel":
      raise ValueError(f"{field}='kernel' {unsupported} (use {field}='auto' or 'jax')")
    return False
  if kernel.available():
    return True
  if setting == "kernel":
    raise RuntimeError(f"{field}='kernel': {kernel.unavailable_reason()}")
  kernel.warn_unavailable()
  return False
