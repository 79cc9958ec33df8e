"""The one way this project defines pytrees: frozen dataclasses registered with JAX.

Parameter sets, the filter's datatypes and the simulator's models are frozen dataclasses whose
fields are leaves (arrays: differentiable, batchable with ``vmap``) unless named ``static``
(sizes and switches that shape arrays or select code paths; changing them recompiles).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection
from typing import TypeVar

import jax

__all__ = ["dataclass_pytree"]

_T = TypeVar("_T")


def dataclass_pytree(static: Collection[str] = ()) -> Callable[[type[_T]], type[_T]]:
  """Registers a frozen dataclass as a pytree; ``static`` names are metadata, the rest leaves."""

  def wrap(cls: type[_T]) -> type[_T]:
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]  # a dataclass
    return jax.tree_util.register_dataclass(
      cls,
      data_fields=[n for n in names if n not in static],
      meta_fields=[n for n in names if n in static],
    )

  return wrap
