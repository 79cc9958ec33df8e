"""Faults of the closed loop: the link, the speed sensor and perception.

A ``Faults`` pytree holds one scenario's fault settings (all leaves, so batches of fault levels
run in one ``vmap``). ``Faults()`` is the fault-free loop: every model below is then the
identity, and ``jax_acc.sim.loop.simulate`` gives what it gives without faults.

Models (times in seconds of simulated time):

* Latency spike: during ``[spike_time, spike_time + spike_duration)`` the link delay is
  ``spike_latency`` longer (on top of ``SimParams.latency``): at time t the vehicle receives
  what was sent at ``t - latency - spike_latency``. The vehicle keeps the newest command it
  has received (commands carry their send time; an older one arriving late is ignored), so it
  holds its command at the spike's start and jumps ahead at its end.
* Dropout: commands sent during ``[drop_time, drop_time + drop_duration)`` are lost. The vehicle
  acts on the last command it received; once none has arrived for ``SimParams.link_timeout``,
  it takes the desired speed as 0 (a stop) and keeps the last steering.
* Sensor noise: the speed the controller measures is ``max(v + speed_noise * n, 0)`` and the
  measured acceleration (``accel_feedback = "measured"``, and the MPC) ``a + accel_noise * n``,
  with independent standard normal ``n`` per controller step.
* Perception misses: at each controller step each obstacle is missed independently with
  probability ``miss_prob``, and every obstacle is missed during
  ``[miss_time, miss_time + miss_duration)``. The plant and the metrics always use the true
  obstacles.

Random draws come from ``key`` folded with the controller-step index, so a scenario's faults
do not depend on how scenarios are batched.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jax_acc.core.datatypes import Obstacles
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import Array, BoolScalar, Int, Scalar, ScalarLike, UInt32

__all__ = ["Faults", "command_lost", "extra_latency", "measure", "perceive"]

_NEVER = 1e9


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Faults:
  """Fault settings of one closed loop (scalars; ``key`` a (2,) uint32 PRNG key)."""

  spike_time: ScalarLike = _NEVER
  spike_duration: ScalarLike = 0.0
  spike_latency: ScalarLike = 0.0
  drop_time: ScalarLike = _NEVER
  drop_duration: ScalarLike = 0.0
  speed_noise: ScalarLike = 0.0
  accel_noise: ScalarLike = 0.0
  miss_prob: ScalarLike = 0.0
  miss_time: ScalarLike = _NEVER
  miss_duration: ScalarLike = 0.0
  key: tuple[int, int] | UInt32[Array, " 2"] = (0, 0)

  def replace(self, **changes: Any) -> Faults:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


def _within(t, start, duration):
  return (t >= start) & (t < start + duration)


def extra_latency(t: ScalarLike, faults: Faults) -> Scalar:
  """() extra link delay at (receive) time ``t`` [s]."""
  return jnp.where(_within(t, faults.spike_time, faults.spike_duration), faults.spike_latency, 0.0)


def command_lost(t: ScalarLike, faults: Faults) -> BoolScalar:
  """() bool: the command sent at time ``t`` never arrives."""
  return _within(t, faults.drop_time, faults.drop_duration)


def _step_key(faults: Faults, step):
  return jax.random.fold_in(jnp.asarray(faults.key, jnp.uint32), step)


def measure(
  v: ScalarLike, a: ScalarLike, step: int | Int[Array, ""], faults: Faults
) -> tuple[Scalar, Scalar]:
  """The speed and acceleration the controller measures at controller step ``step``."""
  noise = jax.random.normal(_step_key(faults, step), (2,), jnp.result_type(v, jnp.float32))
  return jnp.maximum(v + faults.speed_noise * noise[0], 0.0), a + faults.accel_noise * noise[1]


def perceive(
  obstacles: Obstacles, t: ScalarLike, step: int | Int[Array, ""], faults: Faults
) -> Obstacles:
  """The obstacles perception reports at controller step ``step`` (time ``t``)."""
  key = jax.random.fold_in(_step_key(faults, step), 1)
  missed = jax.random.uniform(key, obstacles.valid.shape) < faults.miss_prob
  missed = missed | _within(t, faults.miss_time, faults.miss_duration)
  return dataclasses.replace(obstacles, valid=obstacles.valid & ~missed)
