"""The filter's and the vehicle's parameters: the single source of truth for their defaults.

``VehicleParams`` (geometry, two presets), ``ACCParams`` (the safety filter), ``RelaxParams``
(temperatures of the relaxed filter used for gradients) and the ACCParams file format. The
defaults are the authors' published values (docs/method.md lists them with units and sources);
nothing else in the project repeats these numbers.

All classes are pytrees (``jax_acc.core.pytree``). Float fields are leaves (differentiable,
batchable); fields that shape arrays or select code paths (``n_steps``, ``n_branches``,
``collision_test``, solver iteration counts) are static metadata, so changing them recompiles.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Callable, Collection, Iterable
from typing import Any, TypeVar

from jax_acc.core.pytree import dataclass_pytree
from jax_acc.core.typing import PathLike, ScalarLike

__all__ = [
  "VehicleParams",
  "ACCParams",
  "RelaxParams",
  "COLLISION_TESTS",
  "QP_SOLVERS",
  "COLLISION_SOLVERS",
  "save_acc_params",
  "load_acc_params",
  "reject_unknown_keys",
  "close_match_hint",
  "read_parsed",
]

COLLISION_TESTS = ("point", "exact")
QP_SOLVERS = ("auto", "kernel", "jax")
PROGRESS_MEMORIES = ("none", "travel")
COLLISION_SOLVERS = QP_SOLVERS

_T = TypeVar("_T")


def _vehicle_preset(cls, name):
  """``cls.passenger()`` or ``cls.rc_car()`` by name; any other name raises ``ValueError``."""
  presets = {"passenger": cls.passenger, "rc_car": cls.rc_car}
  if name not in presets:
    raise ValueError(f"unknown vehicle preset {name!r}; choose one of {sorted(presets)}")
  return presets[name]()


@dataclass_pytree()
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
  def passenger(cls) -> VehicleParams:
    """The passenger car of the paper's simulations (the authors' values; docs/method.md)."""
    return cls()

  @classmethod
  def rc_car(cls) -> VehicleParams:
    """The 1:10-scale rc car of the paper's experiments (the authors' values; docs/method.md)."""
    return cls(
      lf=0.23, lr=0.10, width=0.25, front_overhang=0.365, rear_overhang=0.035, delta_max=0.430
    )

  @classmethod
  def preset(cls, name: str) -> VehicleParams:
    """``"passenger"`` or ``"rc_car"``; any other name raises ``ValueError`` naming the choices."""
    return _vehicle_preset(cls, name)

  @property
  def length(self) -> ScalarLike:
    """Body length, bumper to bumper [m]."""
    return self.front_overhang + self.rear_overhang

  @property
  def wheelbase(self) -> ScalarLike:
    """Axle to axle, ``lf + lr`` [m]."""
    return self.lf + self.lr


_ACC_STATIC = (
  "n_steps",
  "n_branches",
  "collision_test",
  "qp_iters",
  "qp_solver",
  "collision_solver",
  "progress_memory",
)


@dataclass_pytree(static=_ACC_STATIC)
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
    stop_margin: the plan stops this far short of an obstacle's safe progress, so that a
      nominal approach comes to rest with ``s_safe`` near ``stop_margin``, above ``s_safe_min``,
      instead of ending in the fail-safe stop [m]. 0 is the paper's plan, which stops exactly at
      ``s_safe``. ``jax_acc.core.filter.progress_bound`` gives the QP's bound; the margin only
      acts where a collision limits the safe progress and never asks a moving car for more than
      a comfortable stop. docs/method.md, "The planned stop", measures it.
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
      ``"auto"`` (the fused CPU kernel of ``jax_acc.kernels.qp`` for float32 on CPU when it
      builds, else the JAX version), ``"kernel"`` (the kernel; an error where it cannot be
      built) or ``"jax"`` (always the JAX version). Derivatives are the JAX version's in all
      three.
    collision_solver: which implementation builds the tree and finds each branch's first
      collision for the safe progress (the same tree and test in float32): ``"auto"`` (the CPU
      kernel of ``jax_acc.kernels.first_collision`` for float32 on CPU when it builds, else the JAX
      search over ``collision.collision_matrix``), ``"kernel"`` or ``"jax"``, as for ``qp_solver``.
      The kernel's own float32 tree can flip a state within about 1e-5 m of touching a box (rare;
      docs/performance.md gives the measured rate); the ``tree`` and ``collision`` outputs are
      always the JAX ones.
    progress_memory: what the closed-loop ACC carries of the safe progress from one step to
      the next for the plan's bound: ``"none"`` (the paper: the bound is this step's
      ``s_safe``) or ``"travel"`` (``jax_acc.core.filter.carried_progress``: where a collision
      limits ``s_safe`` and it has not grown, the bound uses the last step's value less the
      distance travelled, if lower; ``s_safe`` falls in stage-long steps, and without this the
      plan finds several centimetres of room gone at once near standstill). The fail-safe
      rules test ``s_safe`` itself either way. docs/method.md, "The planned stop", measures it.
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
  stop_margin: float = 0.0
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
  progress_memory: str = "none"

  def __post_init__(self) -> None:
    # Static fields are checked at construction; float leaves may be tracers and are not.
    if not (isinstance(self.n_steps, int) and self.n_steps >= 2):
      raise ValueError(f"n_steps must be an int >= 2, got {self.n_steps!r}")
    if not (isinstance(self.n_branches, int) and self.n_branches >= 2):
      raise ValueError(f"n_branches must be an int >= 2, got {self.n_branches!r}")
    if self.collision_test not in COLLISION_TESTS:
      raise ValueError(
        f"collision_test must be one of {COLLISION_TESTS}, got {self.collision_test!r}"
      )
    if not (isinstance(self.qp_iters, int) and self.qp_iters >= 1):
      raise ValueError(f"qp_iters must be an int >= 1, got {self.qp_iters!r}")
    if self.qp_solver not in QP_SOLVERS:
      raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
    if self.collision_solver not in COLLISION_SOLVERS:
      raise ValueError(
        f"collision_solver must be one of {COLLISION_SOLVERS}, got {self.collision_solver!r}"
      )
    if self.progress_memory not in PROGRESS_MEMORIES:
      raise ValueError(
        f"progress_memory must be one of {PROGRESS_MEMORIES}, got {self.progress_memory!r}"
      )

  @property
  def t_s(self) -> ScalarLike:
    """Step length of the tree and the QP [s]."""
    return self.horizon / self.n_steps

  def replace(self, **changes: Any) -> ACCParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)

  @classmethod
  def float_fields(cls) -> tuple[str, ...]:
    """Names of the differentiable (leaf) fields."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.name not in _ACC_STATIC)


@dataclass_pytree()
@dataclasses.dataclass(frozen=True)
class RelaxParams:
  """Temperatures of the smooth relaxations of ``jax_acc.core.relaxed`` (gradient path only).

  Each relaxation tends to the exact filter's piece as its temperature goes to 0.

  Attributes:
    tau_hit: collision indicator ``sigmoid(-clearance/tau_hit)``; in clearance units
      (``r^2 - 1`` of the unit-disc frame, ``jax_acc.core.collision.clearance``).
    tau_min: soft minimum over branches ``-tau log sum exp(-s_m/tau)`` [m] (at most
      ``tau_min*log(M)`` below the minimum).
    tau_gate: fail-safe gate ``sigmoid((s_safe - s_safe_min)/tau_gate)`` [m].
  """

  tau_hit: float = 0.05
  tau_min: float = 0.05
  tau_gate: float = 0.02

  def scaled(self, factor: ScalarLike) -> RelaxParams:
    """All temperatures times ``factor``."""
    return RelaxParams(*(factor * getattr(self, f.name) for f in dataclasses.fields(self)))

  def replace(self, **changes: Any) -> RelaxParams:
    """A copy with ``changes`` (field names and values)."""
    return dataclasses.replace(self, **changes)


# --- tuned parameter files -------------------------------------------------------------------

ACC_PARAMS_FORMAT = "jax-acc/ACCParams"
ACC_PARAMS_VERSION = 1


def close_match_hint(unknown: list[str], known: Iterable[str]) -> str:
  """``"did you mean 'x'?"`` for the names of ``unknown`` close to one of ``known`` (difflib);
  ``""`` when none is close."""
  import difflib

  names = [str(k) for k in known]
  pairs = [
    (u, match[0])
    for u in unknown
    if (match := difflib.get_close_matches(str(u), names, n=1, cutoff=0.6))
  ]
  if not pairs:
    return ""
  if len(unknown) == 1:
    return f"did you mean {pairs[0][1]!r}?"
  return "did you mean " + ", ".join(f"{m!r} for {u!r}" for u, m in pairs) + "?"


def reject_unknown_keys(
  given: Iterable[str], known: Collection[str], message: str = "unknown keys {unknown}; {hint}"
) -> None:
  """Raises ``ValueError(message)`` if ``given`` holds names outside ``known``.

  ``message`` is formatted with ``unknown`` (sorted list), ``keys`` (``"key 'a'"`` or
  ``"keys 'a', 'b'"``), ``known`` (list, in the given order) and ``hint``: ``"did you mean
  'x'?"`` where an unknown name is close to a known one, else ``"known: [...]"``. Where there
  is a close match, a message without ``{hint}`` gets it in place of its ``"; known: {known}"``
  or appended.
  """
  unknown = sorted(set(given) - set(known))
  if unknown:
    suggestion = close_match_hint(unknown, known)
    keys = ("key " if len(unknown) == 1 else "keys ") + ", ".join(repr(u) for u in unknown)
    if suggestion and "{hint}" not in message:
      # A close match says more than the list of every known name.
      message = message.replace("; known: {known}", "; {hint}")
    text = message.format(
      unknown=unknown,
      keys=keys,
      known=list(known),
      hint=suggestion or f"known: {list(known)}",
    )
    if suggestion and "{hint}" not in message:
      text += f"; {suggestion}"
    raise ValueError(text)


def read_parsed(
  path: PathLike,
  what: str,
  parse: Callable[[str], _T],
  decode_error: type[Exception] | tuple[type[Exception], ...],
  language: str,
) -> tuple[pathlib.Path, _T]:
  """``(Path(path), parse(text))``; ``FileNotFoundError`` naming ``what`` if there is no such
  file, ``ValueError`` naming the file and the ``language`` if ``parse`` raises
  ``decode_error``."""
  path = pathlib.Path(path)
  if path.is_dir():
    raise IsADirectoryError(f"{what} {str(path)!r} is a folder, not a file")
  if not path.is_file():
    raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
  try:
    return path, parse(path.read_text())
  except UnicodeDecodeError:
    raise ValueError(f"{path}: not a text file ({language} expected)") from None
  except decode_error as err:
    raise ValueError(f"{path}: not valid {language}: {err}") from None


def save_acc_params(path: PathLike, params: ACCParams, note: str | None = None) -> None:
  """Writes ``params`` (every field, float and static) to a JSON file ``load_acc_params`` reads.

  The file: ``{"format": "jax-acc/ACCParams", "version": 1, "params": {field: value},
  "note": ...}``; floats are written in full (``repr`` precision).
  """
  import json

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


def load_acc_params(path: PathLike) -> ACCParams:
  """Reads a file of ``save_acc_params``; fields it omits keep their defaults.

  Raises:
    FileNotFoundError: no such file.
    ValueError: not such a file (format tag), an unknown version, an unknown field (named, with
      the known ones), or a value of the wrong type.
  """
  import json

  path, blob = read_parsed(path, "ACCParams file", json.loads, json.JSONDecodeError, "JSON")
  if not isinstance(blob, dict) or blob.get("format") != ACC_PARAMS_FORMAT:
    raise ValueError(f'{path}: not an ACCParams file (expected "format": "{ACC_PARAMS_FORMAT}")')
  if blob.get("version") != ACC_PARAMS_VERSION:
    raise ValueError(
      f"{path}: ACCParams file version {blob.get('version')!r} is not supported "
      f"(this jax-acc reads version {ACC_PARAMS_VERSION})"
    )
  reject_unknown_keys(
    blob,
    ("format", "version", "params", "note"),
    f"{path}: unknown keys {{unknown}}; {{hint}}",
  )
  values = blob.get("params")
  if not isinstance(values, dict):
    raise ValueError(f'{path}: "params" must be an object of field values')
  names = [f.name for f in dataclasses.fields(ACCParams)]
  reject_unknown_keys(values, names, f"{path}: unknown ACCParams fields {{unknown}}; {{hint}}")
  kwargs = {}
  for name, value in values.items():
    if name in _ACC_STATIC:
      want = type(getattr(ACCParams(), name))  # str or int, as its default
      if not isinstance(value, want) or isinstance(value, bool):
        raise ValueError(f"{path}: {name} must be {want.__name__}, got {value!r}")
    elif not isinstance(value, (int, float)) or isinstance(value, bool):
      raise ValueError(f"{path}: {name} must be a number, got {value!r}")
    else:
      value = float(value)
    kwargs[name] = value
  try:
    return ACCParams(**kwargs)
  except ValueError as err:
    raise ValueError(f"{path}: {err}") from None
