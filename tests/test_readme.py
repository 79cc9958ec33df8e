"""The README's Python example runs as written, and the README stays short.

Every fenced ```python block of README.md is executed in order, in one namespace (later blocks
use the names of earlier ones), exactly as a reader would paste them.
"""

from __future__ import annotations

import contextlib
import io
import math
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: The README is an entry point, not a notebook: topic pages live in docs/.
MAX_README_LINES = 260


def python_blocks(markdown: str) -> list[str]:
  """The contents of the fenced ```python blocks of ``markdown``, in order."""
  return re.findall(r"^```python\n(.*?)^```$", markdown, flags=re.MULTILINE | re.DOTALL)


def test_python_blocks_are_found():
  blocks = python_blocks("text\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb = a\n```\n")
  assert blocks == ["a = 1\n", "b = a\n"]


def test_readme_python_blocks_run():
  blocks = python_blocks(README.read_text())
  assert len(blocks) >= 4, "the README shows one scene, a batch, a gradient and a closed loop"
  namespace: dict = {"__name__": "__readme__"}
  printed = io.StringIO()
  with contextlib.redirect_stdout(printed):
    for i, block in enumerate(blocks):
      exec(compile(block, f"README.md python block {i + 1}", "exec"), namespace)
  out = namespace["out"]
  assert not bool(out.fail_safe) and 0.0 < float(out.v_cmd) <= 5.0
  assert namespace["outs"].v_cmd.shape == (namespace["batch"],)
  assert all(math.isfinite(float(getattr(namespace["grad"], f))) for f in ("a_min", "j_max"))
  assert "standstill at x = " in printed.getvalue()


def test_readme_is_short():
  lines = README.read_text().count("\n")
  assert lines <= MAX_README_LINES, f"README.md has {lines} lines; move detail into docs/"
