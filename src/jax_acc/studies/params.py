"""Parameters of gradient tuning (``jax_acc.studies.tuning``, ``jax-acc tune``).

``TuneObjective`` (the closed-loop cost), ``TUNE_BOUNDS`` (the admissible range of each
tunable ACCParams field) and ``TuneConfig`` (one tuning run, read from ``sweeps/tune_*.toml``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from jax_acc.core.params import RelaxParams

__all__ = ["TuneObjective", "TUNE_BOUNDS", "TuneConfig"]


@dataclasses.dataclass(frozen=True)
class TuneObjective:
  """Closed-loop objective of ``jax_acc.studies.tuning`` (a cost: lower is better), per scenario.

  With ``T`` the run's duration, ``v_des`` the operator's desired speed, ``a_k`` the 50 ms mean
  accelerations (speed change per controller period) and ``d_t`` the body's distance to the
  nearest obstacle (``jax_acc.sim.metrics.box_distance``)::

      J = - w_progress * distance / (v_des T)                       progress (reward)
          + w_speed    * mean_t ((v_t - v_des) / v_des)^2             speed tracking
          + w_jerk     * mean_k ((a_k - a_{k-1}) / (0.05 s j_ref))^2  jerk
          + w_decel    * mean_k (max(-a_k, 0) / a_ref)^2              deceleration
          + w_safety   * mean_t max(1 - d_t / d_margin, 0)^2          safety-margin loss
          + w_terminal * (min(b_T, b_cap) / a_ref)^2                  braking left at the end

  ``b_T`` is the deceleration still owed at the end of the run, beyond a free road's: with the
  final speed ``v_T``, the safe progress ``s_T`` of the tree of the *default* ACCParams from the
  final state (exact, or relaxed on the gradient path) and its free-road progress ``p_T``,
  ``b_T = v_T^2 / 2 (1 / max(s_T, s_floor) - 1 / p_T)``. Without it a short run rewards
  braking later than the run lasts.

  Attributes:
    w_progress, w_speed, w_jerk, w_decel, w_safety, w_terminal: weights of the terms.
    j_ref: jerk scale [m/s^3]; a_ref: deceleration scale [m/s^2].
    d_margin: safety margin [m]: the body closer than this to an obstacle is penalised,
      quadratically, up to 1 at contact.
    b_cap: cap of the owed deceleration [m/s^2]; s_floor: floor of ``s_T`` [m].
    v_des_floor: ``v_des`` is read as at least this in the normalisations [m/s].
  """

  w_progress: float = 1.0
  w_speed: float = 1.0
  w_jerk: float = 0.02
  w_decel: float = 0.2
  w_safety: float = 5.0
  w_terminal: float = 0.2
  j_ref: float = 10.0
  a_ref: float = 3.5
  d_margin: float = 0.5
  b_cap: float = 8.0
  s_floor: float = 0.1
  v_des_floor: float = 1.0

  def replace(self, **changes: Any) -> TuneObjective:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


#: Bounds ``(low, high)`` of the ACCParams fields ``jax-acc tune`` may tune (None: unbounded).
#: They set the parametrisation (``jax_acc.studies.tuning``): ``low + exp(u)``, ``high - exp(u)`` or
#: ``low + (high - low) sigmoid(u)``, so ``a_min < 0 < a_max`` and every weight and limit stay
#: positive. Physical limits: the plant brakes at most at 8 m/s^2 and accelerates at most at
#: 4 m/s^2 (``SimParams``); ``a_lat_max`` stays within the friction circle of radius g/2 that
#: sets its default. Safety premises of the method, which tuning may not trade for comfort: the
#: tree's steering envelope must cover the operators' steering rate (60 deg/s = 1.0472 rad/s in
#: the paper and the tuning family), and the ellipse must keep enclosing the body (a negative
#: margin uncovers its rear corners). The defaults sit on these premises and the
#: parametrisation needs them strictly inside, so the bounds reach 0.02 % (1.047 rad/s) and
#: 1 mm below them: tuning may widen the envelope and the ellipse, not shrink them.
TUNE_BOUNDS: dict[str, tuple[float, float | None]] = {
  "w_vdes": (0.0, None),
  "w_vterm": (0.0, None),
  "w_slack_lin": (0.0, None),
  "w_slack_quad": (0.0, None),
  "a_min": (-8.0, 0.0),
  "a_max": (0.0, 4.0),
  "j_max": (0.0, None),
  "a_lat_max": (0.0, 9.81 / 2),
  "ddelta_max": (1.047, 2.0),
  "ellipse_margin": (-0.001, 1.0),
  "horizon": (0.5, 5.0),
  "v_tree_floor": (0.1, 3.0),
}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
  """A ``jax-acc tune`` run (``sweeps/tune_*.toml``; ``jax_acc.studies.tuning.load_config``).

  Attributes:
    family: the sweep family (``jax_acc.studies.families``, a TOML path relative to the config) whose
      scenarios are tuned on; its duration is the rollout's. Training and held-out scenarios
      are its scenarios under ``train_seed`` and ``held_out_seed``.
    train_scenarios, held_out_scenarios: how many (every step uses all training scenarios).
    fields: the ACCParams fields tuned (each in ``bounds``).
    bounds: ``{field: (low, high)}`` overriding ``TUNE_BOUNDS``.
    optimizer: an optax optimiser name (``adam``, ``adamw``, ``sgd``, ...) and
      optimizer_args, its keyword arguments besides the learning rate (``eps = 1e-2`` for Adam:
      parameters whose gradient is far below that, inert in the objective, then barely move
      instead of taking full steps on noise); learning_rate, clip_norm (global gradient-norm
      clip; 0: none), steps, eval_every (held-out exact evaluation every this many steps, and
      at the end).
    qp_derivative: ``"onestep"`` or ``"unroll"`` (``jax_acc.core.relaxed.relaxed_command``).
    grad_qp_iters: the QP's iteration budget on the gradient path (0: the tuned params').
    checkpoint: rematerialise each controller step in the backward pass (less memory).
    relax: temperatures of the relaxations; objective: the objective's weights.
    save_params: also write the tuned ACCParams here (relative to the config; "" : only the
      output folder's ``acc_params.json``).
  """

  family: str = "tune_family.toml"
  train_seed: int = 1
  held_out_seed: int = 2
  train_scenarios: int = 256
  held_out_scenarios: int = 256
  fields: tuple[str, ...] = (
    "w_vdes",
    "w_vterm",
    "w_slack_lin",
    "w_slack_quad",
    "a_min",
    "a_max",
    "j_max",
    "a_lat_max",
    "ddelta_max",
    "ellipse_margin",
  )
  bounds: tuple[tuple[str, tuple[float | None, float | None]], ...] = ()
  optimizer: str = "adam"
  optimizer_args: tuple[tuple[str, Any], ...] = (("eps", 1e-2),)
  learning_rate: float = 0.03
  clip_norm: float = 1.0
  steps: int = 300
  eval_every: int = 25
  qp_derivative: str = "onestep"
  grad_qp_iters: int = 0
  checkpoint: bool = False
  relax: RelaxParams = RelaxParams()
  objective: TuneObjective = TuneObjective()
  save_params: str = ""

  def replace(self, **changes: Any) -> TuneConfig:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)
