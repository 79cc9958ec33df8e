"""The perception pipeline of the closed loop: lidar scan -> boxes -> obstacle memory -> filter.

``Pipeline`` holds the sensor, the scan-to-boxes rules, the memory's rules and the scan noise's
PRNG key; ``jax_acc.sim.loop.simulate(..., perception_model=pipeline)`` tells the controller,
at each control instant, what this chain makes of the true boxes instead of the boxes
themselves (docs/perception.md, "In the closed loop"):

1. ``lidar.cast`` from the sensor's pose on the car (the plant's true pose, ``lidar.sensor_pose``)
   of the true boxes, with the noise and dropouts of ``fold_in(key, controller step)``;
2. ``perception.detect``: clusters and conservative boxes;
3. the perception-miss fault (``faults.perceive``, where the loop has a ``fault_model``) on the
   detections: a missed detection is not given to the memory;
4. ``memory.update`` with the car's true position as odometry, then ``memory.held``: the
   ``MemoryParams.capacity`` boxes told to the filter.

``Pipeline.preset(name, memory=False)`` (``MemoryParams.none()``) is the paper's chain: each
frame's detections only. The plant and the metrics always use the true boxes. Pure JAX with
fixed shapes; the pipeline is a pytree (its parameters' floats and the key are leaves), so
batches of pipelines run in one ``vmap`` where their static fields (beam count, capacities)
agree.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jax_acc.core.datatypes import Obstacles, State
from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import Int, ScalarLike, UInt32
from jax_acc.sim import faults, lidar, memory, perception
from jax_acc.sim.faults import Faults
from jax_acc.sim.params import ClusterParams, LidarParams, MemoryParams

__all__ = ["Pipeline", "start", "step"]

Array = Any


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class Pipeline:
  """What turns the true boxes into the filter's boxes (module docstring).

  Attributes:
    lidar: the sensor.
    clusters: scan to boxes.
    memory: the obstacle memory (``MemoryParams.none()``: none, the paper's).
    key: (2,) uint32 PRNG key of the scans' noise and dropouts (folded with the controller
      step, so a run's scans do not depend on how runs are batched).
  """

  lidar: LidarParams = LidarParams()
  clusters: ClusterParams = ClusterParams()
  memory: MemoryParams = MemoryParams()
  key: tuple[int, int] | UInt32[Array, " 2"] = (0, 0)

  @classmethod
  def preset(cls, name: str, memory: bool = True, key=(0, 0)) -> Pipeline:
    """The chain of vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise):
    its lidar, rules and memory (``memory=False``: ``MemoryParams.none()``)."""
    held = MemoryParams.preset(name)
    return cls(
      lidar=LidarParams.preset(name),
      clusters=ClusterParams.preset(name),
      memory=held if memory else MemoryParams.none(held.capacity),
      key=key,
    )

  def replace(self, **changes: Any) -> Pipeline:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


def start(pipeline: Pipeline, initial: State, dtype=jnp.float32) -> memory.ObstacleMemory:
  """The empty memory at t = 0, the car at ``initial``'s position."""
  ego = jnp.stack([jnp.asarray(initial.x, dtype), jnp.asarray(initial.y, dtype)])
  return memory.init(pipeline.memory.capacity, ego, 0.0, dtype)


def step(
  pipeline: Pipeline,
  held: memory.ObstacleMemory,
  truth: Obstacles,
  plant: State,
  t: ScalarLike,
  period: int | Int[Array, ""],
  fault_model: Faults | None = None,
) -> tuple[Obstacles, memory.ObstacleMemory]:
  """One control instant of the chain (module docstring, steps 1-4).

  Args:
    pipeline: the chain.
    held: the memory after the previous instant (``start`` before the first).
    truth: the true boxes (K slots; static boxes, no motion).
    plant: the plant now (its true pose places the sensor and is the odometry).
    t: () now [s].
    period: () int32 controller step (folds the scan's key and the perception-miss draw).
    fault_model: perception misses applied to the detections (None: none).

  Returns:
    (the ``MemoryParams.capacity`` boxes told to the filter, the memory after this instant).
  """
  dtype = held.boxes.dtype
  pose = lidar.sensor_pose(plant.x, plant.y, plant.theta, pipeline.lidar).astype(dtype)
  key = jax.random.fold_in(jnp.asarray(pipeline.key, jnp.uint32), period)
  scan = lidar.cast(pose, truth.boxes, truth.valid, pipeline.lidar, key)
  found = perception.detect(scan, pipeline.lidar, pipeline.clusters)
  if fault_model is not None:
    kept = faults.perceive(found.obstacles(), t, period, fault_model).valid
    found = dataclasses.replace(found, valid=kept)
  ego = jnp.stack([plant.x, plant.y]).astype(dtype)
  held = memory.update(held, found, scan, ego, t, pipeline.memory, pipeline.clusters)
  return memory.held(held, pipeline.memory), held
