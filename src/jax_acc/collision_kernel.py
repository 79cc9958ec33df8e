"""Each tree branch's first colliding stage as one fused CPU kernel (XLA FFI), beside the JAX test.

``collision.collision_matrix`` tests every state of the tree against every obstacle slot: XLA
evaluates all M (N+1) K pairs, although safe progress only needs each branch's first colliding
stage. ``_kernels/first_collision.cc`` runs the same test, formula for formula in float32, on
the same tree states (from ``tree.build_tree`` and ``dynamics.cos_sin``), but stops each
branch at its first collision and skips a box at a state where the box's bounding circle cannot
reach the ego ellipse's (with a margin of 1e-3 relative, so that no collision is dropped).

Used by ``jax_acc.filter.safety_envelope`` where ``ACCParams.collision_solver`` is ``"auto"``
(the default: the kernel for float32 on CPU when it builds, else the JAX search, with one
warning) or ``"kernel"``; ``"jax"`` never uses it. The result is an integer index, so no
derivative flows through it; safe progress stays differentiable through the progress values, as
with the JAX search. The filter's ``collision`` output is still ``collision_matrix`` (XLA drops
it where a caller does not use it). Measured: the first colliding stage equals the JAX search's
on every one of 680,000 branches of 40,000 random scenes, for both tests
(tests/test_collision_kernel.py checks it on fresh scenes).

Sharding: as for ``jax_acc.qp_kernel``, shard with ``jax.shard_map``.
"""

from __future__ import annotations

import functools
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jax_acc import kernel_build

__all__ = ["available", "unavailable_reason", "first_collision", "TARGET", "MAX_BOXES"]

TARGET = "jax_acc_first_collision"
MAX_BOXES = 64          # obstacle slots the kernel takes (kMaxBoxes); more: the JAX search
SOURCE = pathlib.Path(__file__).parent / "_kernels" / "first_collision.cc"


@functools.lru_cache(maxsize=None)
def _load():
  """(True, "") once the kernel is built and registered with XLA, else (False, reason)."""
  return kernel_build.register(SOURCE, TARGET, "JaxAccFirstCollision")


def available() -> bool:
  """Whether the CPU kernel is built and registered (builds it on the first call)."""
  return _load()[0]


def unavailable_reason() -> str:
  """Why ``available()`` is False ("" when it is True)."""
  return _load()[1]


@functools.lru_cache(maxsize=None)
def warn_unavailable() -> None:
  """Warns once that ``collision_solver="auto"`` falls back to the JAX search."""
  warnings.warn(f"jax_acc: the CPU first-collision kernel is not available "
                f"({unavailable_reason()}); the filter uses the JAX search (same result, "
                "slower). Set ACCParams(collision_solver='jax') to silence this.",
                RuntimeWarning, stacklevel=3)


def first_collision(x, y, heading, boxes, valid, a, b, exact: bool):
  """The first colliding stage of each branch of one scene (``vmap`` it for batches).

  Args:
    x, y: (M, N+1) tree positions; heading: (M, N+1, 2) ``[cos, sin]`` of the tree headings
      (``dynamics.cos_sin``), all in the frame of ``boxes``.
    boxes: (K, 5) ``[x, y, yaw, length, width]``; valid: (K,) bool.
    a, b: the ego ellipse's semi-axes (``collision.ellipse_semi_axes``).
    exact: the exact overlap test (else the paper's point test).

  Returns:
    (M,) int32: the first stage whose state collides with a valid box, N+1 where none does.
  """
  if not available():
    raise RuntimeError(f"the CPU first-collision kernel is not available: {unavailable_reason()}")
  f32 = jnp.float32
  const = jax.lax.stop_gradient     # an index: nothing to differentiate
  m = x.shape[-2]
  call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((m,), jnp.int32),
                          vmap_method="broadcast_all")
  axes = jnp.stack([jnp.asarray(a, f32), jnp.asarray(b, f32)])
  return call(const(jnp.asarray(x, f32)), const(jnp.asarray(y, f32)),
              const(jnp.asarray(heading, f32)), const(jnp.asarray(boxes, f32)),
              jnp.asarray(valid, jnp.int32), const(axes), exact=np.int32(bool(exact)))
