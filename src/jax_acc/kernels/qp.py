"""The velocity QP's interior point as one fused CPU kernel (XLA FFI), beside the JAX version.

``velocity_qp.solve`` runs ``params.qp_iters`` Mehrotra iterations. In JAX, XLA's CPU backend
executes each iteration as dozens of separate kernels over the whole batch (the (11, N, B) rows of
every scene stream through memory once per kernel; small batches pay the launch overhead instead),
which made the QP most of a filter step (docs/performance.md). ``velocity_qp.cc`` is the same
algorithm, step for step and in float32 (starting point, predictor-corrector, Riccati recursion,
step-to-boundary rule, stop test), written as one loop over a scene's rows that stays in the core's
caches, with 8 scenes in the 8 lanes of a SIMD register (batches under 8 one lane at a time; built
without fused multiply-adds, so a scene's result does not depend on its lane or its neighbours:
tested bit for bit across batch orders). Scenes stream through the lanes: one that meets the stop
test, would take a non-finite step or has spent its iteration budget leaves its lane and the batch's
next scene starts there, so a batch costs its scenes' mean iteration count, not each group of 8's
maximum. The JAX version keeps iterating on frozen iterates instead: the same iterate. A per-scene
budget (``iterate``'s ``budget``; ``velocity_qp.solve``'s ``skip`` sets it to 0) stops a scene
early; scenes the filter skips cost only their starting point. Round-off differs (summation order):
on converged scenes the commands of the two agree to 1e-4 m/s in >= 98 % of scenes and never differ
by more than 0.01 m/s, where round-off steers the two float32 runs to different, equally converged
iterates (tests/kernels/test_qp_kernel.py; docs/qp-accuracy.md).

Used by ``velocity_qp.solve`` and ``solve_onestep`` where ``ACCParams.qp_solver`` is
``"auto"`` (the default: the kernel for float32 on CPU when it builds, else the JAX version,
with one warning) or ``"kernel"``; ``"jax"`` never uses it. Derivatives are the JAX version's
(``jax.custom_jvp``: the value comes from the kernel, the tangent from differentiating the
unrolled JAX iterations), so ``jax.grad`` behaves as with ``"jax"``. On other platforms
(GPU) the JAX version runs (``lax.platform_dependent``).

Sharding: the call is ``jax_acc.kernels.batched.ffi_call``, a custom partitioning along the
batch, so under ``jax.jit`` with batch-sharded inputs each device solves its own shard (XLA's
partitioner alone would gather the whole batch onto every device; tests/kernels/test_sharding.py,
benchmarks/sharded_throughput.py). ``jax.shard_map`` works as well (the sweeps use it).

The batch is split over XLA's intra-op thread pool; the calling thread claims chunks from a
shared counter and never waits for a task that has not started (a first version that waited
for its scheduled tasks hung once in a closed-loop benchmark, its pool threads presumably busy).

The kernel is compiled on first use (``jax_acc.kernels.build``: the system C++ compiler against
the XLA FFI headers that ship with jaxlib, cached in ``$JAX_ACC_CACHE_DIR`` or
``~/.cache/jax_acc``); that takes a few seconds, once per machine.
"""

from __future__ import annotations

import functools
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from jax_acc.kernels import batched
from jax_acc.kernels import build as kernel_build

__all__ = [
  "available",
  "unavailable_reason",
  "library_path",
  "iterate",
  "KERNEL",
  "PARAM_FIELDS",
  "TARGET",
]

TARGET = "jax_acc_velocity_qp"
SOURCE = pathlib.Path(__file__).parent / "velocity_qp.cc"
# The kernel's parameter vector (its Params struct), in order; t_s is ``horizon / n_steps``.
PARAM_FIELDS = (
  "t_s",
  "v_min",
  "a_min",
  "a_max",
  "j_max",
  "w_vdes",
  "w_vterm",
  "w_slack_lin",
  "w_slack_quad",
)


@functools.cache
def library_path() -> pathlib.Path:
  """Builds the kernel library if it is not in the cache yet and returns its path
  (``jax_acc.kernels.build.build``).

  Raises:
    RuntimeError: no compiler, or the build failed (with the compiler's message).
  """
  return kernel_build.build(SOURCE)


KERNEL = kernel_build.Kernel(
  SOURCE,
  TARGET,
  "JaxAccQpSolve",
  "the CPU QP kernel",
  "velocity_qp uses its JAX version (same algorithm and results, slower)",
  "qp_solver",
)
available = KERNEL.available
unavailable_reason = KERNEL.unavailable_reason
warn_unavailable = KERNEL.warn_unavailable

#: ``jax_acc.core.velocity_qp.QPProblem`` and ``jax_acc.core.params.ACCParams``: this layer sits
#: below the core and reads their fields by name (array shapes: ``jax_acc.core.typing``).
QPProblemLike = Any
ACCParamsLike = Any


def param_vector(params: ACCParamsLike) -> Float[Array, " 9"]:
  """(9,) float32: the kernel's parameters, ``PARAM_FIELDS`` order."""
  values = [params.t_s] + [getattr(params, name) for name in PARAM_FIELDS[1:]]
  return jnp.stack([jnp.asarray(v, jnp.float32) for v in values])


def iterate(
  problem: QPProblemLike,
  params: ACCParamsLike,
  jerk0: Float[Array, " steps"],
  duals0: Float[Array, "11 steps"],
  budget: int | Int[Array, ""] | None = None,
  cold: bool = False,
) -> tuple[
  tuple[
    Float[Array, " steps"],
    Float[Array, "4 steps"],
    Float[Array, "11 steps"],
    Float[Array, "11 steps"],
  ],
  Int[Array, ""],
]:
  """Runs the kernel on one scene (``vmap`` it for batches; the batch reaches the kernel whole).

  Args:
    problem: ``velocity_qp.QPProblem`` (float32).
    params: ACCParams (``qp_iters``, ``n_steps`` and the float fields of ``PARAM_FIELDS``).
    jerk0: (N,) starting jerk; duals0: (11, N) starting duals (cold start: zeros and ones).
    budget: optional () int: iterations this scene may take, capped at ``params.qp_iters``
      (default: ``qp_iters``; 0: the starting point).
    cold: ``jerk0`` and ``duals0`` are the cold start (zeros, ones): they are not passed, and
      the kernel fills them in (saves materialising the batch's (11, N) ones).

  Returns:
    ((jerk (N,), t (4, N), sigma (11, N), y (11, N)), moved ()): the final iterate, as
    ``velocity_qp._iterate``, and the number of iterations that changed it.
  """
  if not available():
    raise RuntimeError(f"the CPU QP kernel is not available: {unavailable_reason()}")
  n = params.n_steps
  f32 = jnp.float32
  scalars = jnp.stack(
    [jnp.asarray(x, f32) for x in (problem.v0, problem.a0, problem.v_des, problem.s_safe)]
  )
  shapes = (
    jax.ShapeDtypeStruct((n,), f32),
    jax.ShapeDtypeStruct((4, n), f32),
    jax.ShapeDtypeStruct((11, n), f32),
    jax.ShapeDtypeStruct((11, n), f32),
    jax.ShapeDtypeStruct((), jnp.int32),
  )
  call = batched.ffi_call(TARGET, shapes)
  budget = jnp.asarray(params.qp_iters if budget is None else budget, jnp.int32)
  if cold:
    empty = jnp.zeros((0,), f32)
    jerk, t, sigma, y, moved = call(
      scalars,
      jnp.asarray(problem.v_upper, f32),
      param_vector(params),
      empty,
      empty,
      budget,
      iters=np.int32(params.qp_iters),
      cold=np.int32(1),
    )
    return (jerk, t, sigma, y), moved
  jerk, t, sigma, y, moved = call(
    scalars,
    jnp.asarray(problem.v_upper, f32),
    param_vector(params),
    jnp.asarray(jerk0, f32),
    jnp.asarray(duals0, f32),
    budget,
    iters=np.int32(params.qp_iters),
    cold=np.int32(0),
  )
  return (jerk, t, sigma, y), moved
