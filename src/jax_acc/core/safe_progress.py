"""Per-branch and global safe progress from the tree's collision matrix.

A branch's safe progress is the progress of its last collision-free state before the first
colliding one: 0 if state 0 collides, the full progress ``p_N`` if no state collides. The global
safe progress ``s_safe`` is the minimum over the branches that collide, ``p_N`` if none does; since
non-colliding branches carry ``p_N``, the maximum, it is the minimum over all branches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jax_acc.core.typing import Array, Bool, Float, Int, Scalar

__all__ = [
  "first_collision",
  "safe_progress_from_first",
  "branch_safe_progress",
  "global_safe_progress",
]


@jax.named_scope("jax_acc.first_collision")
def first_collision(collision: Bool[Array, "branches stages"]) -> Int[Array, " branches"]:
  """(M,) int: the first colliding stage of each branch of the (M, N+1) bool matrix, N+1 where
  none collides (``jax_acc.kernels.first_collision`` computes the same without the matrix)."""
  # One reduction: with `any` and `argmax` as two consumers, XLA fused the whole collision test
  # into each and computed it twice.
  n1 = collision.shape[-1]
  return jnp.min(jnp.where(collision, jnp.arange(n1), n1), axis=-1)


def safe_progress_from_first(
  first: Int[Array, " branches"], progress: Float[Array, " stages"]
) -> Float[Array, " branches"]:
  """(M,) safe progress [m] of branches whose first colliding stage is ``first`` (M,) int
  (N+1: none), along the (N+1,) progress p_n."""
  n1 = progress.shape[-1]
  any_hit = first < n1
  before = progress[jnp.clip(first - 1, 0, n1 - 1)]
  return jnp.where(any_hit, jnp.where(first > 0, before, 0.0), progress[-1])


@jax.named_scope("jax_acc.branch_safe_progress")
def branch_safe_progress(
  collision: Bool[Array, "branches stages"], progress: Float[Array, " stages"]
) -> Float[Array, " branches"]:
  """Safe progress of each branch.

  Args:
    collision: (M, N+1) bool.
    progress: (N+1,) progress p_n along the branches [m].

  Returns:
    (M,) safe progress [m].
  """
  return safe_progress_from_first(first_collision(collision), progress)


def global_safe_progress(safe_progress: Float[Array, " branches"]) -> Scalar:
  """() minimum of the per-branch safe progress (M,) [m]."""
  return jnp.min(safe_progress, axis=-1)
