"""Scene-batched FFI calls that XLA can partition along the batch: a sharded batch stays sharded.

``ffi_call(target, result_shapes)`` is ``jax.ffi.ffi_call(target, result_shapes,
vmap_method="broadcast_all")`` for a kernel that treats every leading batch index as its own
scene: called on one scene's operands, ``vmap`` (any number of levels) hands the kernel the
whole batch in one call, every operand broadcast to the batch's leading dimensions, as
``broadcast_all`` does. What it adds: XLA's SPMD partitioner cannot split a custom call it
does not know, so under ``jax.jit`` with a batch sharded over devices a plain FFI call gathers
the whole batch onto every device, and each device computes all of it. Here the batched call
is a ``jax.experimental.custom_partitioning`` whose rule shards every operand and result along
the leading batch dimensions as the operands are sharded (the scene dimensions replicated),
and whose partition calls the kernel on each device's shard: ``jax.jit(jax.vmap(f))`` of a
function ``f`` that calls the kernels keeps each shard on its device.

How: ``jax.custom_batching.custom_vmap`` gives the per-scene call a batching rule that
broadcasts the unbatched operands and calls the batched form, which has its own rule for a
further ``vmap`` level (one more leading dimension). On one device, and inside a
``jax.shard_map`` (every mesh axis manual), the custom partitioning lowers to the plain call.
Derivatives: none (the kernels' callers wrap them in ``jax.custom_jvp`` or pass indices).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding, PartitionSpec

__all__ = ["ffi_call"]


def ffi_call(
  target: str, result_shapes: Sequence[jax.ShapeDtypeStruct]
) -> Callable[..., tuple[jax.Array, ...]]:
  """The per-scene call of FFI ``target`` with results ``result_shapes`` (one scene's); call
  it as ``jax.ffi.ffi_call``'s result, attributes as keyword arguments (numpy scalars)."""
  shapes = tuple((tuple(s.shape), np.dtype(s.dtype).name) for s in result_shapes)

  def call(*args, **attrs):
    key = tuple(
      sorted((k, np.asarray(v).dtype.name, np.asarray(v).item()) for k, v in attrs.items())
    )
    return _batched(target, shapes, key, 0)(*args)

  return call


@functools.cache
def _batched(target: str, shapes, attrs, nbatch: int):
  """The call on operands with ``nbatch`` leading batch dimensions (the same on each operand),
  ``vmap``-able (one more level: ``nbatch + 1``) and, for ``nbatch >= 1``, partitionable
  along them."""
  kwargs = {name: np.dtype(kind).type(value) for name, kind, value in attrs}

  def plain(*args):
    batch = args[0].shape[:nbatch]
    out = jax.ffi.ffi_call(target, [jax.ShapeDtypeStruct(batch + s, d) for s, d in shapes])
    return tuple(out(*args, **kwargs))

  fun = plain if nbatch == 0 else _partitioned(plain, nbatch)

  @jax.custom_batching.custom_vmap
  def batched(*args):
    return fun(*args)

  @batched.def_vmap
  def rule(axis_size, in_batched, *args):
    args = [
      a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a)) for a, b in zip(args, in_batched)
    ]
    out = _batched(target, shapes, attrs, nbatch + 1)(*args)
    return out, (True,) * len(out)

  return batched


def _partitioned(plain, nbatch: int):
  """``plain`` as a ``custom_partitioning``: every operand and result sharded along its
  ``nbatch`` leading dimensions as the first operand sharded there is, replicated beyond."""
  fun = custom_partitioning(plain)

  def batch_spec(mesh, shardings):
    for sharding in shardings:
      spec = tuple(getattr(sharding, "spec", ()))[:nbatch]
      if any(p is not None for p in spec):
        return spec + (None,) * (nbatch - len(spec))
    return (None,) * nbatch

  def like(mesh, spec, ndim):
    return NamedSharding(mesh, PartitionSpec(*spec, *((None,) * (ndim - nbatch))))

  def infer(mesh, arg_shapes, result_shape):
    spec = batch_spec(mesh, [a.sharding for a in arg_shapes])
    return tuple(like(mesh, spec, len(r.shape)) for r in result_shape)

  def partition(mesh, arg_shapes, result_shape):
    spec = batch_spec(mesh, [a.sharding for a in arg_shapes])
    args = tuple(like(mesh, spec, len(a.shape)) for a in arg_shapes)
    results = tuple(like(mesh, spec, len(r.shape)) for r in result_shape)
    return mesh, plain, results, args

  def rule(mesh, operand_types, result_types):
    # Einsum-like: the batch factors b0.. shared by all, every other dimension its own factor.
    names = iter(f"d{i}" for i in range(10_000))
    batch = " ".join(f"b{i}" for i in range(nbatch))
    side = lambda types: ", ".join(
      " ".join([batch] + [next(names) for _ in range(len(t.shape) - nbatch)]).strip() for t in types
    )
    return f"{side(operand_types)} -> {side(result_types)}"

  fun.def_partition(
    partition=partition,
    infer_sharding_from_operands=infer,
    sharding_rule=rule,
  )
  return fun
