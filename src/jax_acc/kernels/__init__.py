"""Fused CPU kernels (XLA FFI custom calls), the lowest layer of jax-acc.

``build``: compiles the C++ sources beside this file on first use into a per-machine cache and
registers them with XLA (``Kernel``), plus the auto / kernel / jax selection rule (``select``).
``qp``: the velocity QP's interior point for SIMD-batched scenes (``velocity_qp.cc``).
``first_collision``: the trajectory tree and each branch's first collision
(``first_collision.cc``). ``batched``: the FFI calls both use, partitionable along the batch. The kernels know nothing of the filter's types: they take arrays and
duck-typed parameter objects, so this layer imports no other part of jax-acc.
"""

from jax_acc.kernels import batched, build, first_collision, qp

__all__ = ["batched", "build", "first_collision", "qp"]
