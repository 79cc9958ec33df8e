"""The controller interface of the closed loop: what a controller sees, what it commands.

A controller is a frozen dataclass pytree holding its parameters, with two pure functions:
``init`` gives its memory at t = 0 (what it carries between control instants: a warm start, a
fed-back acceleration, or nothing), and ``step`` maps its memory and one ``Observation`` to a
``Command`` and its next memory. ``jax_acc.sim.loop.simulate`` runs any controller on the same
schedule (20 Hz, between the operator's 50 Hz and the plant's 100 Hz), so the exact ACC, the
relaxed ACC of the gradient path, the MPC baseline and the pass-through share one loop; each
lives in its own module of this package.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import jax.numpy as jnp

from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.pytree import dataclass_pytree

__all__ = ["Controller", "Observation", "Command"]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Observation:
  """What a controller sees at a control instant (scalars unless stated).

  Attributes:
    t: time [s].
    step: controller step index (int32: 0, 1, ...; keys the faults' random draws).
    state: the vehicle as measured: pose and road-wheel angle of the plant, the speed the
      sensor reports and, in ``a``, the measured acceleration (the plant's over the last
      50 ms, with sensor noise where faults add it) [world frame, SI units].
    v_des: the desired speed the vehicle holds: the newest the link delivered, 0 after a link
      timeout [m/s].
    delta_op: the operator's road-wheel angle the vehicle holds (the link's) [rad].
    obstacles: what perception reports (``jax_acc.sim.faults.perceive`` of the true boxes).
  """

  t: Array
  step: Array
  state: State
  v_des: Array
  delta_op: Array
  obstacles: Obstacles


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Command:
  """What a controller commands the plant, with its diagnostics (scalars).

  Attributes:
    v_cmd: commanded speed [m/s].
    delta_cmd: commanded road-wheel angle [rad].
    fail_safe: bool, the command is the ACC's fail-safe stop (False for other controllers).
    fail_safe_cause: int32, the ACC's ``FilterOutput.fail_safe_cause`` (0 for other controllers).
    s_safe: the ACC's global safe progress [m] (0 for other controllers).
    gate: the ACC's fail-safe gate in [0, 1]: smooth for the relaxed filter, 0 at a fail-safe
      stop and 1 otherwise for the exact one, 1 for other controllers.
  """

  v_cmd: Array
  delta_cmd: Array
  fail_safe: Array
  fail_safe_cause: Array
  s_safe: Array
  gate: Array

  @classmethod
  def plain(cls, v_cmd: Array, delta_cmd: Array) -> Command:
    """The command of a controller without the ACC's diagnostics (no fail-safe, gate 1)."""
    v_cmd = jnp.asarray(v_cmd)
    return cls(
      v_cmd=v_cmd,
      delta_cmd=delta_cmd,
      fail_safe=jnp.bool_(False),
      fail_safe_cause=jnp.int32(0),
      s_safe=jnp.zeros_like(v_cmd),
      gate=jnp.ones_like(v_cmd),
    )


class Controller(abc.ABC):
  """A controller of the closed loop; subclasses are frozen ``dataclass_pytree`` dataclasses."""

  @abc.abstractmethod
  def init(self, initial: State, v_des: Array, obstacles: Obstacles) -> Any:
    """The controller's memory before its first step (a pytree).

    Args:
      initial: the plant at t = 0 (``a``: the ACC's first a_0), in the loop's dtype.
      v_des: () the operator's desired speed [m/s].
      obstacles: the true obstacles.
    """

  @abc.abstractmethod
  def step(self, memory: Any, obs: Observation) -> tuple[Command, Any]:
    """One control instant: (the command, the memory for the next instant)."""
