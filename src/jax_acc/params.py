"""Vehicle and controller parameters: the single source of truth for every default.

All defaults are those of DESIGN.md section 2 (the authors' public implementation). Nothing else
in the project repeats these numbers: scripts, tests and benchmarks read them from here.

Both classes are pytrees. Float fields are leaves (differentiable, batchable); fields that shape
arrays or select code paths (``n_steps``, ``n_branches``, ``collision_test``, solver iteration
counts) are static metadata, so changing them recompiles.
"""

from __future__ import annotations

import dataclasses
import math

import jax

__all__ = ["VehicleParams", "ACCParams", "SimParams", "MPCParams", "COLLISION_TESTS", "RelaxParams",
           "TuneObjective", "TuneConfig", "TUNE_BOUNDS", "save_acc_params", "load_acc_params"]

COLLISION_TESTS = ("point", "exact")
QP_SOLVERS = ("auto", "kernel", "jax")
COLLISION_SOLVERS = QP_SOLVERS


def _pytree(static=()):
  """Registers a frozen dataclass as a pytree; ``static`` names are metadata, the rest leaves."""

  def wrap(cls):
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(
        cls,
        data_fields=[n for n in names if n not in static],
        meta_fields=[n for n in names if n in static],
    )

  return wrap


def _vehicle_preset(cls, name):
  """``cls.passenger()`` or ``cls.rc_car()`` by name; any other name raises ``ValueError``."""
  presets = {"passenger": cls.passenger, "rc_car": cls.rc_car}
  if name not in presets:
    raise ValueError(f"unknown vehicle preset {name!r}; choose one of {sorted(presets)}")
  return presets[name]()


@_pytree()
@dataclasses.dataclass(frozen=True)
class VehicleParams:
  """Geometry of the controlled vehicle (kinematic bicycle referenced at the centre of mass).

  Attributes:
    lf: CoM to front axle [m].
    lr: CoM to rear axle [m].
    width: body width [m].
    front_overhang: CoM to front bumper [m].
    rear_overhang: CoM to rear bumper [m].
    delta_max: road-wheel steering limit [rad].
  """

  lf: float = 1.446
  lr: float = 1.556
  width: float = 2.177
  front_overhang: float = 2.408
  rear_overhang: float = 2.681
  delta_max: float = 0.6108

  @classmethod
  def passenger(cls) -> "VehicleParams":
    """The passenger car of the paper's simulations (DESIGN.md section 2)."""
    return cls()

  @classmethod
  def rc_car(cls) -> "VehicleParams":
    """The 1:10-scale rc car of the paper's experiments (DESIGN.md section 2)."""
    return cls(lf=0.23, lr=0.10, width=0.25, front_overhang=0.365, rear_overhang=0.035,
               delta_max=0.430)

  @classmethod
  def preset(cls, name: str) -> "VehicleParams":
    """``"passenger"`` or ``"rc_car"``; any other name raises ``ValueError`` naming the choices."""
    return _vehicle_preset(cls, name)

  @property
  def length(self):
    """Body length, bumper to bumper [m]."""
    return self.front_overhang + self.rear_overhang

  @property
  def wheelbase(self):
    return self.lf + self.lr


_ACC_STATIC = ("n_steps", "n_branches", "collision_test", "qp_iters", "qp_solver",
               "collision_solver")


@_pytree(static=_ACC_STATIC)
@dataclasses.dataclass(frozen=True)
class ACCParams:
  """Parameters of the steering action-aware ACC filter.

  Attributes (float fields are differentiable leaves):
    horizon: prediction horizon T_H of the tree and of the velocity QP [s]; ``t_s = horizon/n_steps``.
    ddelta_max: steering-rate envelope of the tree, branch rates span [-ddelta_max, ddelta_max]
      [rad/s] (60 deg/s).
    v_tree_floor: the tree is planned from ``max(v, v_tree_floor)`` so that a stopped car can
      start when the way is free [m/s].
    v_min, v_max: hard speed limits of the velocity profile, stages 1..N [m/s].
    a_min, a_max: soft acceleration limits, stages 1..N [m/s^2].
    j_max: soft jerk limit |j_n| <= j_max, n = 0..N-1 [m/s^3].
    a_lat_max: hard lateral-acceleration limit along the critical curvature profile [m/s^2]
      (``sqrt((9.81/2)^2 - 3.5^2)``).
    w_vdes: weight of ``(v_1 - v_des)^2``.
    w_vterm: weight of ``v_N^2``.
    w_slack_lin, w_slack_quad: cost ``w_slack_lin*t + w_slack_quad*t^2`` of each soft bound's
      violation ``t >= 0``.
    s_safe_min: below this global safe progress the command is the fail-safe stop [m].
    ellipse_margin: added to both semi-axes of the ego ellipse [m] (0 in the paper).
    qp_tol_progress: the solve counts as failed (fail-safe stop) when the planned progress exceeds
      ``s_safe`` by more than this [m].
    qp_tol_speed: ... or when a hard speed bound is violated by more than this [m/s].
    qp_tol_gap: ... or when the interior point's duality-gap bound ``11 N mu`` exceeds this
      fraction of ``1 + objective`` (the budget ran out before the optimum).

  Static fields (shape arrays or select code; changing them recompiles):
    n_steps: N, stages of the tree and the QP (40).
    n_branches: M, branches of the tree (17; odd, so that ``ddelta = 0`` is one of them).
    collision_test: ``"point"`` (the paper's 9 test points strictly inside the ellipse) or
      ``"exact"`` (exact ellipse-rectangle overlap).
    qp_iters: primal-dual interior-point iterations of the velocity QP (fixed budget).
    qp_solver: which implementation runs those iterations (same algorithm and result):
      ``"auto"`` (the fused CPU kernel of ``jax_acc.qp_kernel`` for float32 on CPU when it
      builds, else the JAX version), ``"kernel"`` (the kernel; an error where it cannot be
      built) or ``"jax"`` (always the JAX version). Derivatives are the JAX version's in all
      three.
    collision_solver: which implementation builds the tree and finds each branch's first
      collision for the safe progress (the same tree and test in float32): ``"auto"`` (the CPU
      kernel of ``jax_acc.collision_kernel`` for float32 on CPU when it builds, else the JAX
      search over ``collision.collision_matrix``), ``"kernel"`` or ``"jax"``, as for
      ``qp_solver``. The kernel's own float32 tree can flip a state within about 1e-5 m of
      touching a box (1 of 680,000 branches measured); the ``tree`` and ``collision`` outputs
      are always the JAX ones.
  """

  horizon: float = 2.0
  ddelta_max: float = math.radians(60.0)
  v_tree_floor: float = 1.0
  v_min: float = -0.1
  v_max: float = 10.0
  a_min: float = -3.5
  a_max: float = 2.0
  j_max: float = 15.0
  a_lat_max: float = math.sqrt((9.81 / 2) ** 2 - 3.5**2)
  w_vdes: float = 12.5
  w_vterm: float = 5000.0
  w_slack_lin: float = 50.0
  w_slack_quad: float = 0.25
  s_safe_min: float = 0.1
  ellipse_margin: float = 0.0
  qp_tol_progress: float = 0.02
  qp_tol_speed: float = 0.05
  qp_tol_gap: float = 1e-2
  n_steps: int = 40
  n_branches: int = 17
  collision_test: str = "point"
  qp_iters: int = 25
  qp_solver: str = "auto"
  collision_solver: str = "auto"

  def __post_init__(self):
    # Static fields are checked at construction; float leaves may be tracers and are not.
    if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
      raise ValueError(f"n_steps must be an int >= 2, got {self.n_steps!r}")
    if not (isinstance(self.n_branches, int) and self.n_branches >= 2):
      raise ValueError(f"n_branches must be an int >= 2, got {self.n_branches!r}")
    if self.collision_test not in COLLISION_TESTS:
      raise ValueError(
          f"collision_test must be one of {COLLISION_TESTS}, got {self.collision_test!r}")
    if not (isinstance(self.qp_iters, int) and self.qp_iters >= 1):
      raise ValueError(f"qp_iters must be an int >= 1, got {self.qp_iters!r}")
    if self.qp_solver not in QP_SOLVERS:
      raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
    if self.collision_solver not in COLLISION_SOLVERS:
      raise ValueError(f"collision_solver must be one of {COLLISION_SOLVERS}, "
                       f"got {self.collision_solver!r}")

  @property
  def t_s(self):
    """Step length of the tree and the QP [s]."""
    return self.horizon / self.n_steps

  def replace(self, **changes) -> "ACCParams":
    return dataclasses.replace(self, **changes)

  @classmethod
  def float_fields(cls) -> tuple[str, ...]:
    """Names of the differentiable (leaf) fields."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in _ACC_STATIC)


@_pytree(static=("max_latency_steps", "accel_feedback"))
@dataclasses.dataclass(frozen=True)
class SimParams:
  """Closed-loop simulation: plant, simulated operator, link (DESIGN.md section 2).

  Rates are fixed by the schedule of ``jax_acc.simulation`` (plant 100 Hz, operator 50 Hz,
  controller 20 Hz); the fields below are the models' constants.

  Attributes:
    plant_a_min, plant_a_max: the plant's acceleration clamp while tracking the commanded speed
      [m/s^2].
    plant_steer_rate: road-wheel rate limit of the plant [rad/s] (90 deg/s).
    operator_gain_lateral, operator_gain_heading: gains of the feedback-linearisation path
      tracker (0.5, 0.7).
    operator_lookahead: look-ahead distance of the tracker [m].
    operator_steer_rate: the operator's steering-rate clamp [rad/s] (60 deg/s).
    operator_v_des: the operator's desired speed [m/s].
    latency: operator-to-vehicle command delay [s], rounded to the operator's 20 ms steps and
      capped at ``max_latency_steps``.
    link_timeout: when no new operator command has arrived for longer than this, the vehicle
      takes the desired speed as 0 (a stop) and keeps the last steering [s].
    max_latency_steps: static length of the delay buffer, in 20 ms operator steps.
    accel_feedback: the ACC's a_0: ``"plan"`` (the previous plan's a_1, as the authors did) or
      ``"measured"`` (the plant's acceleration averaged over the last 50 ms).
  """

  plant_a_min: float = -8.0
  plant_a_max: float = 4.0
  plant_steer_rate: float = math.radians(90.0)
  operator_gain_lateral: float = 0.5
  operator_gain_heading: float = 0.7
  operator_lookahead: float = 2.0
  operator_steer_rate: float = math.radians(60.0)
  operator_v_des: float = 5.0
  latency: float = 0.0
  link_timeout: float = 0.5
  max_latency_steps: int = 25
  accel_feedback: str = "plan"

  def __post_init__(self):
    if self.accel_feedback not in ("plan", "measured"):
      raise ValueError(f"accel_feedback must be 'plan' or 'measured', got {self.accel_feedback!r}")
    if not (isinstance(self.max_latency_steps, int) and self.max_latency_steps >= 0):
      raise ValueError(f"max_latency_steps must be an int >= 0, got {self.max_latency_steps!r}")

  def replace(self, **changes) -> "SimParams":
    return dataclasses.replace(self, **changes)


_MPC_STATIC = ("n_steps", "n_iters", "disc_positions")


@_pytree(static=_MPC_STATIC)
@dataclasses.dataclass(frozen=True)
class MPCParams:
  """Parameters of the MPC baseline with steering and speed intervention (``jax_acc.mpc``).

  The authors' formulation (DESIGN.md section 2, "MPC baseline"): kinematic bicycle
  ``[x, y, theta, delta, v]``, input ``[ddelta, a]``, forward Euler over ``t_s = horizon/n_steps``.

  Attributes (float fields are differentiable leaves):
    horizon: prediction horizon [s].
    w_ddelta, w_a: weights of ``ddelta_i^2`` and ``a_i^2``, every stage i = 0..N-1.
    w_delta, w_v: weights of ``(delta_i - delta_op)^2`` and ``(v_i - v_op)^2``, stages 1..N-1,
      each discounted by ``exp(-discount*(i-1))``.
    discount: decay rate of the tracking weights per stage.
    w_vterm: weight of the terminal ``v_N^2``.
    ddelta_max: hard steering-rate bound |ddelta| <= ddelta_max [rad/s] (60 deg/s).
    a_min, a_max: hard acceleration bounds [m/s^2].
    disc_radius_scale: ego disc radius = ``disc_radius_scale * width / 2``.
    w_slack_lin, w_slack_quad: cost ``w_slack_lin*t + w_slack_quad*t^2`` of each obstacle
      constraint's violation ``t >= 0``.

  Static fields (shape arrays; changing them recompiles):
    n_steps: N (40).
    n_iters: interior-point iterations (fixed budget, no ``while_loop``).
    disc_positions: centres of the ego discs, as fractions of the body length measured from the
      rear bumper along the heading.
  """

  horizon: float = 2.0
  w_ddelta: float = 0.01
  w_a: float = 0.01
  w_delta: float = 350.0
  w_v: float = 1.0
  discount: float = 0.05
  w_vterm: float = 1000.0
  ddelta_max: float = math.radians(60.0)
  a_min: float = -3.5
  a_max: float = 2.0
  disc_radius_scale: float = 1.2
  w_slack_lin: float = 50.0
  w_slack_quad: float = 0.25
  n_steps: int = 40
  n_iters: int = 30
  disc_positions: tuple = (0.15, 0.383, 0.617, 0.85)

  def __post_init__(self):
    if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
      raise ValueError(f"n_steps must be an int >= 2, got {self.n_steps!r}")
    if not (isinstance(self.n_iters, int) and self.n_iters >= 1):
      raise ValueError(f"n_iters must be an int >= 1, got {self.n_iters!r}")
    if not (isinstance(self.disc_positions, tuple) and len(self.disc_positions) >= 1):
      raise ValueError(f"disc_positions must be a non-empty tuple, got {self.disc_positions!r}")

  @property
  def t_s(self):
    """Step length [s]."""
    return self.horizon / self.n_steps

  @classmethod
  def passenger(cls) -> "MPCParams":
    """Weights of the authors' passenger-car MPC (the default)."""
    return cls()

  @classmethod
  def rc_car(cls) -> "MPCParams":
    """Weights of the authors' 1:10-scale rc-car MPC."""
    return cls(w_ddelta=0.25, w_a=0.005, w_delta=350.0, w_v=4.5)

  @classmethod
  def preset(cls, name: str) -> "MPCParams":
    """The weights for vehicle preset ``"passenger"`` or ``"rc_car"`` (``ValueError`` otherwise)."""
    return _vehicle_preset(cls, name)

  def replace(self, **changes) -> "MPCParams":
    return dataclasses.replace(self, **changes)


# --- smooth relaxations and gradient tuning (jax_acc.relaxed, jax_acc.tuning) ------------------


@_pytree()
@dataclasses.dataclass(frozen=True)
class RelaxParams:
  """Temperatures of the smooth relaxations of ``jax_acc.relaxed`` (gradient path only).

  Each relaxation tends to the exact filter's piece as its temperature goes to 0.

  Attributes:
    tau_hit: collision indicator ``sigmoid(-clearance/tau_hit)``; in clearance units
      (``r^2 - 1`` of the unit-disc frame, ``jax_acc.collision.clearance``).
    tau_min: soft minimum over branches ``-tau log sum exp(-s_m/tau)`` [m] (at most
      ``tau_min*log(M)`` below the minimum).
    tau_gate: fail-safe gate ``sigmoid((s_safe - s_safe_min)/tau_gate)`` [m].
  """

  tau_hit: float = 0.05
  tau_min: float = 0.05
  tau_gate: float = 0.02

  def scaled(self, factor) -> "RelaxParams":
    """All temperatures times ``factor``."""
    return RelaxParams(*(factor * getattr(self, f.name) for f in dataclasses.fields(self)))

  def replace(self, **changes) -> "RelaxParams":
    return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class TuneObjective:
  """Closed-loop objective of ``jax_acc.tuning`` (a cost: lower is better), per scenario.

  With ``T`` the run's duration, ``v_des`` the operator's desired speed, ``a_k`` the 50 ms mean
  accelerations (speed change per controller period) and ``d_t`` the body's distance to the
  nearest obstacle (``jax_acc.metrics.box_distance``)::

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

  def replace(self, **changes) -> "TuneObjective":
    return dataclasses.replace(self, **changes)


#: Bounds ``(low, high)`` of the ACCParams fields ``jax-acc tune`` may tune (None: unbounded).
#: They set the parametrisation (``jax_acc.tuning``): ``low + exp(u)``, ``high - exp(u)`` or
#: ``low + (high - low) sigmoid(u)``, so ``a_min < 0 < a_max`` and every weight and limit stay
#: positive. Physical limits: the plant brakes at most at 8 m/s^2 and accelerates at most at
#: 4 m/s^2 (``SimParams``); ``a_lat_max`` stays within the friction circle of radius g/2 that
#: sets its default. Safety premises of the method, which tuning may not trade for comfort: the
#: tree's steering envelope must cover the operators' steering rate (60 deg/s = 1.0472 rad/s in
#: the paper and the tuning family), and the ellipse must keep enclosing the body (a negative
#: margin uncovers its rear corners). The defaults sit on these premises and the
#: parametrisation needs them strictly inside, so the bounds reach 0.02 % (1.047 rad/s) and
#: 1 mm below them: tuning may widen the envelope and the ellipse, not shrink them.
TUNE_BOUNDS = {
    "w_vdes": (0.0, None), "w_vterm": (0.0, None), "w_slack_lin": (0.0, None),
    "w_slack_quad": (0.0, None), "a_min": (-8.0, 0.0), "a_max": (0.0, 4.0),
    "j_max": (0.0, None), "a_lat_max": (0.0, 9.81 / 2), "ddelta_max": (1.047, 2.0),
    "ellipse_margin": (-0.001, 1.0), "horizon": (0.5, 5.0), "v_tree_floor": (0.1, 3.0),
}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
  """A ``jax-acc tune`` run (``sweeps/tune_*.toml``; ``jax_acc.tuning.load_config``).

  Attributes:
    family: the sweep family (``jax_acc.families``, a TOML path relative to the config) whose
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
    qp_derivative: ``"onestep"`` or ``"unroll"`` (``jax_acc.relaxed.relaxed_command``).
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
  fields: tuple = ("w_vdes", "w_vterm", "w_slack_lin", "w_slack_quad", "a_min", "a_max",
                   "j_max", "a_lat_max", "ddelta_max", "ellipse_margin")
  bounds: tuple = ()
  optimizer: str = "adam"
  optimizer_args: tuple = (("eps", 1e-2),)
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

  def replace(self, **changes) -> "TuneConfig":
    return dataclasses.replace(self, **changes)


# --- tuned parameter files -------------------------------------------------------------------

ACC_PARAMS_FORMAT = "jax-acc/ACCParams"
ACC_PARAMS_VERSION = 1


def reject_unknown_keys(given, known, message: str = "unknown keys {unknown}; known: {known}"):
  """Raises ``ValueError(message)`` if ``given`` holds names outside ``known``; ``message`` is
  formatted with ``unknown`` (sorted list) and ``known`` (list, in the given order)."""
  unknown = sorted(set(given) - set(known))
  if unknown:
    raise ValueError(message.format(unknown=unknown, known=list(known)))


def read_parsed(path, what: str, parse, decode_error, language: str):
  """``(Path(path), parse(text))``; ``FileNotFoundError`` naming ``what`` if there is no such
  file, ``ValueError`` naming the file and the ``language`` if ``parse`` raises
  ``decode_error``."""
  import pathlib

  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
  try:
    return path, parse(path.read_text())
  except decode_error as err:
    raise ValueError(f"{path}: not valid {language}: {err}") from None


def save_acc_params(path, params: ACCParams, note: str | None = None) -> None:
  """Writes ``params`` (every field, float and static) to a JSON file ``load_acc_params`` reads.

  The file: ``{"format": "jax-acc/ACCParams", "version": 1, "params": {field: value},
  "note": ...}``; floats are written in full (``repr`` precision).
  """
  import json
  import pathlib

  values = {}
  for f in dataclasses.fields(ACCParams):
    value = getattr(params, f.name)
    values[f.name] = value if f.name in _ACC_STATIC else float(value)
  blob = {"format": ACC_PARAMS_FORMAT, "version": ACC_PARAMS_VERSION, "params": values}
  if note is not None:
    blob["note"] = str(note)
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(blob, indent=2) + "\n")


def load_acc_params(path) -> ACCParams:
  """Reads a file of ``save_acc_params``; fields it omits keep their defaults.

  Raises:
    FileNotFoundError: no such file.
    ValueError: not such a file (format tag), an unknown version, an unknown field (named, with
      the known ones), or a value of the wrong type.
  """
  import json

  path, blob = read_parsed(path, "ACCParams file", json.loads, json.JSONDecodeError, "JSON")
  if not isinstance(blob, dict) or blob.get("format") != ACC_PARAMS_FORMAT:
    raise ValueError(f"{path}: not an ACCParams file (expected \"format\": "
                     f"\"{ACC_PARAMS_FORMAT}\")")
  if blob.get("version") != ACC_PARAMS_VERSION:
    raise ValueError(f"{path}: ACCParams file version {blob.get('version')!r} is not supported "
                     f"(this jax-acc reads version {ACC_PARAMS_VERSION})")
  reject_unknown_keys(blob, ("format", "version", "params", "note"),
                      f"{path}: unknown keys {{unknown}}; known: format, version, params, note")
  values = blob.get("params")
  if not isinstance(values, dict):
    raise ValueError(f"{path}: \"params\" must be an object of field values")
  names = [f.name for f in dataclasses.fields(ACCParams)]
  reject_unknown_keys(values, names,
                      f"{path}: unknown ACCParams fields {{unknown}}; known: {{known}}")
  kwargs = {}
  for name, value in values.items():
    if name in _ACC_STATIC:
      want = str if name in ("collision_test", "qp_solver", "collision_solver") else int
      if not isinstance(value, want) or isinstance(value, bool):
        raise ValueError(f"{path}: {name} must be {want.__name__}, got {value!r}")
    elif not isinstance(value, (int, float)) or isinstance(value, bool):
      raise ValueError(f"{path}: {name} must be a number, got {value!r}")
    else:
      value = float(value)
    kwargs[name] = value
  return ACCParams(**kwargs)
