"""The package's layers import one way: kernels <- core <- sim <- studies <- viz, root <- cli.

Each module's imports (module level and inside functions) are read from its source with
``ast`` and mapped to a layer; a module may import its own layer and the ones below it.
"""

from __future__ import annotations

import ast
import importlib.util
import pathlib

import pytest

import jax_acc

PACKAGE = pathlib.Path(jax_acc.__file__).parent

#: Rank of each layer: a module may import layers of its rank or lower. ``_version`` is a leaf
#: anyone may import; the root namespace re-exports core, sim and studies for users.
LAYERS = {"_version": 0, "kernels": 0, "core": 1, "sim": 2, "studies": 3, "viz": 4, "": 4, "cli": 5}


def layer_of(module: str) -> str:
  """The layer of a dotted ``jax_acc...`` module name (``""`` for the root namespace)."""
  parts = module.split(".")
  assert parts[0] == "jax_acc", module
  return parts[1] if len(parts) > 1 else ""


def imported_modules(source: str, module: str) -> list[str]:
  """The ``jax_acc`` modules that ``source`` (the text of ``module``) imports."""
  found = []
  spec = importlib.util.find_spec(module)
  is_package = spec is not None and spec.submodule_search_locations is not None
  package = module if is_package else module.rsplit(".", 1)[0]  # what relative imports start from
  for node in ast.walk(ast.parse(source)):
    if isinstance(node, ast.Import):
      found += [a.name for a in node.names if a.name.split(".")[0] == "jax_acc"]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:
        base = ".".join(
          package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
        )
      if base.split(".")[0] != "jax_acc":
        continue
      if base == "jax_acc":  # from jax_acc import core, sim: each name is a module or the root
        found += [
          f"jax_acc.{a.name}" if f"jax_acc.{a.name}".split(".")[1] in LAYERS else "jax_acc"
          for a in node.names
        ]
      else:
        found.append(base)
  return found


def violations(module: str, source: str) -> list[str]:
  """``"module -> imported"`` for each import of a higher layer."""
  own = LAYERS[layer_of(module)]
  bad = []
  for target in imported_modules(source, module):
    if LAYERS[layer_of(target)] > own:
      bad.append(f"{module} -> {target}")
  return bad


def package_modules():
  """(dotted name, source) of every module of the installed package, the viewer included."""
  out = []
  for path in sorted(PACKAGE.rglob("*.py")):
    rel = path.relative_to(PACKAGE).with_suffix("")
    name = ".".join(("jax_acc", *rel.parts)).removesuffix(".__init__")
    out.append((name, path.read_text()))
  viewer = pathlib.Path(__import__("jax_acc.viz", fromlist=["x"]).__file__).parent
  for path in sorted(viewer.glob("*.py")):
    name = "jax_acc.viz" + ("" if path.stem == "__init__" else f".{path.stem}")
    out.append((name, path.read_text()))
  return out


def test_every_module_belongs_to_a_layer():
  for name, _ in package_modules():
    assert layer_of(name) in LAYERS, f"{name} is in no layer of LAYERS"


def test_no_module_imports_a_higher_layer():
  bad = [v for name, source in package_modules() for v in violations(name, source)]
  assert not bad, "upward imports: " + "; ".join(bad)


@pytest.mark.parametrize(
  "module, planted",
  [
    ("jax_acc.core.tree", "from jax_acc.sim import loop\n"),
    ("jax_acc.core.filter", "def f():\n  import jax_acc.studies.sweep\n"),
    ("jax_acc.kernels.qp", "from jax_acc.core import collision\n"),
    ("jax_acc.sim.loop", "from jax_acc import simulate\n"),
    ("jax_acc.studies.sweep", "from jax_acc.viz import scene\n"),
    ("jax_acc.core.tree", "from ..sim import loop\n"),
    ("jax_acc.core", "from ..sim import loop\n"),  # relative to a package's __init__
  ],
)
def test_a_planted_upward_import_is_caught(module, planted):
  source = dict(package_modules())[module]
  assert not violations(module, source)
  assert violations(module, source + planted)


def test_downward_imports_pass():
  assert not violations("jax_acc.cli", "import jax_acc\nfrom jax_acc.viz import app\n")
  assert not violations("jax_acc.sim.loop", "from jax_acc.core import filter\n")
