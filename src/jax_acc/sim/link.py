"""The link from the operator to the vehicle: delay, lost commands and the timeout stop.

The operator sends a command (road-wheel angle, desired speed) every 20 ms, stamped with its
send step. It reaches the vehicle ``SimParams.latency`` later (rounded to 20 ms steps, capped at
``max_latency_steps``), plus the latency spike of ``jax_acc.sim.faults`` while one lasts; a
command sent during a dropout is lost. The vehicle keeps the newest command it has received (an
older one arriving late is ignored) and takes the desired speed as 0 (a stop) once none has
arrived for ``SimParams.link_timeout``, keeping the last steering.

Before t = 0 the operator held the initial steering and its desired speed: the buffer starts
with those commands, stamped with the steps before 0 (-1, -2, ...), so the operator's first
command, sent at t = 0 with stamp 0, is newer than all of them and, without latency, acts at
t = 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import ScalarLike
from jax_acc.sim import faults
from jax_acc.sim.faults import Faults
from jax_acc.sim.operator import OPERATOR_DT
from jax_acc.sim.params import SimParams

__all__ = ["Link", "start", "send", "held"]

Array = Any

_LOST = -1e9  # the stamp of a command that never arrives


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Link:
  """Commands in flight and the one the vehicle holds. D = ``SimParams.max_latency_steps``.

  Attributes:
    buffer: (D+1, 3) the last D+1 commands sent, newest first; rows ``[steering [rad], desired
      speed [m/s], send stamp [operator steps]]`` (stamp -1e9: lost).
    received: (3,) the newest command the vehicle has received (a row of ``buffer``).
    age: () time since ``received`` arrived [s].
  """

  buffer: Array
  received: Array
  age: Array


def start(
  delta: ScalarLike, v_des: ScalarLike, sim: SimParams, fault_model: Faults | None = None
) -> Link:
  """The link at t = 0, before the operator's first command.

  Args:
    delta, v_des: () the steering [rad] and desired speed [m/s] the operator held before t = 0
      (their dtype is the link's).
    fault_model: the loop's faults (None: none).
  """
  depth, dtype = sim.max_latency_steps, jnp.result_type(delta)
  buffer = jnp.stack(
    [
      jnp.full((depth + 1,), delta, dtype),
      jnp.full((depth + 1,), v_des, dtype),
      -jnp.arange(1, depth + 2, dtype=dtype),
    ],
    axis=-1,
  )
  zero = jnp.zeros((), buffer.dtype)
  return Link(buffer=buffer, received=buffer[_delay_steps(zero, sim, fault_model)], age=zero)


def send(
  link: Link,
  t: ScalarLike,
  delta: ScalarLike,
  v_des: ScalarLike,
  sim: SimParams,
  fault_model: Faults | None = None,
) -> Link:
  """The operator sends ``(delta, v_des)`` at time ``t`` [s] (a multiple of 20 ms); the vehicle
  receives what reaches it at ``t``."""
  stamp = t / OPERATOR_DT
  if fault_model is not None:
    stamp = jnp.where(faults.command_lost(t, fault_model), _LOST, stamp)
  dtype = link.buffer.dtype
  sent = jnp.stack([delta, jnp.asarray(v_des, dtype), jnp.asarray(stamp, dtype)])
  buffer = jnp.concatenate([sent[None], link.buffer[:-1]], axis=0)
  item = buffer[_delay_steps(t, sim, fault_model)]
  newer = item[2] > link.received[2]
  return Link(
    buffer=buffer,
    received=jnp.where(newer, item, link.received),
    age=jnp.where(newer, 0.0, link.age + OPERATOR_DT),
  )


def held(link: Link, sim: SimParams) -> tuple[Array, Array]:
  """(steering [rad], desired speed [m/s]) the vehicle acts on: the newest command received,
  with the desired speed 0 once it is older than ``sim.link_timeout``."""
  # Ages are multiples of 20 ms summed in floating point: compare half a step past the limit.
  timed_out = link.age > sim.link_timeout + 0.5 * OPERATOR_DT
  return link.received[0], jnp.where(timed_out, 0.0, link.received[1])


def _delay_steps(t, sim: SimParams, fault_model: Faults | None):
  """Buffer index of the command that reaches the vehicle at time ``t``."""
  latency = sim.latency
  if fault_model is not None:
    latency = latency + faults.extra_latency(t, fault_model)
  delay = latency / OPERATOR_DT
  return jnp.clip(jnp.round(delay), 0, sim.max_latency_steps).astype(jnp.int32)
