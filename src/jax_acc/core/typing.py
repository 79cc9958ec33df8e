"""The project's array types: jaxtyping annotations with named dimensions, for readers and tools.

Annotations are documentation and input to static checkers only: nothing in the project checks
them at run time (no ``jaxtyped`` or beartype decorators), and the modules that use them import
``from __future__ import annotations``, so they are never evaluated under ``jit`` or ``vmap``.
The filter's functions are written for one scene and batched with ``vmap``; their shapes are
per scene.

Dimension names, the same in every module::

    branches     M    branches of the trajectory tree (``ACCParams.n_branches``)
    stages       N+1  stages 0..N of the tree and of the velocity plan
    steps        N    steps between stages (``ACCParams.n_steps``): the plan's jerks
    boxes        K    obstacle slots (padding included; ``Obstacles.valid`` marks the real ones)
    plant_steps  T    samples of a closed-loop record at the plant rate (100 Hz)
    *batch            any leading shape, the same for the arguments and the result that name it
    #*batch           broadcastable to ``*batch`` (the result has the broadcast shape)
    ...               any leading shape, unrelated to the others

Other names are local to one function or class and say what they count (e.g. the viewer's
``points`` and ``segments``).

A shape of one name or one number is written with a leading space (``Float[Array, " stages"]``,
``Float[Array, " 3"]``), as jaxtyping recommends: ruff would otherwise read the string as a
forward reference (to a name ``stages``) or as a needlessly quoted ``3``.
(``F722``, which flags every multi-name shape string as a syntax error, is off in pyproject.)
Fixed sizes are literal (``"stages 5"``: the state ``[x, y, theta, delta, v]``; ``"boxes 5"``:
the box ``[x, y, yaw, length, width]``; ``"11 steps"``: the QP's constraint rows).

The CPU kernels (``jax_acc.kernels``) sit below this layer and import jaxtyping directly, with
the same names.
"""

from __future__ import annotations

import os

from jax.typing import DTypeLike
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Real, Shaped, UInt8, UInt32

__all__ = [
  "Array",
  "ArrayLike",
  "DTypeLike",
  "Bool",
  "Float",
  "Int",
  "Real",
  "Shaped",
  "UInt8",
  "UInt32",
  "Scalar",
  "ScalarLike",
  "BoolScalar",
  "IntScalar",
  "PathLike",
]

#: A float array of shape () (traced or concrete).
Scalar = Float[Array, ""]
#: A scalar input that may also be a Python number.
ScalarLike = float | Float[Array, ""]
#: A bool array of shape ().
BoolScalar = Bool[Array, ""]
#: An integer array of shape ().
IntScalar = Int[Array, ""]
#: A file path: a string or a ``pathlib.Path``.
PathLike = str | os.PathLike[str]
