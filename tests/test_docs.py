"""The repository's markdown pages link only to files that exist, and nothing refers outside it.

The pages: README.md, CONTRIBUTING.md, docs/*.md, benchmarks/README.md. The files searched for
outside references: every file git tracks or would track (``git ls-files``), text only.
"""

from __future__ import annotations

import pathlib
import re
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [
  ROOT / "README.md",
  ROOT / "CONTRIBUTING.md",
  ROOT / "benchmarks" / "README.md",
  *sorted((ROOT / "docs").glob("*.md")),
]

#: Markdown links and images ``[text](target)``; the target up to a space or ``)``.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")

#: References to files outside the repository: the project's former external design notes and
#: a shared folder beside the checkout (written in pieces so that this file does not match).
OUTSIDE = re.compile("DESIGN" + r"\.md|\.\./" + "shared")


def relative_links(page: pathlib.Path) -> list[str]:
  """The relative link targets of ``page`` (no URL, no pure anchor), without their anchors."""
  targets = []
  for target in LINK.findall(page.read_text()):
    if re.match(r"^[a-z]+:", target) or target.startswith("#"):
      continue
    targets.append(target.split("#", 1)[0])
  return targets


def test_link_parser():
  page = "[a](docs/x.md) ![b](y.png) [c](https://e.org/z) [d](#top) [e](docs/w.md#part)"
  assert [t.split("#")[0] for t in LINK.findall(page)] == [
    "docs/x.md",
    "y.png",
    "https://e.org/z",
    "",
    "docs/w.md",
  ]


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_relative_links_resolve(page):
  missing = [t for t in relative_links(page) if not (page.parent / t).exists()]
  assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def _repository_files() -> list[pathlib.Path]:
  if shutil.which("git") is None or not (ROOT / ".git").exists():
    pytest.skip("not a git checkout")
  listed = subprocess.run(
    ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
    cwd=ROOT,
    capture_output=True,
    text=True,
    check=True,
  ).stdout.split("\n")
  return [ROOT / name for name in listed if name and (ROOT / name).is_file()]


def test_nothing_refers_outside_the_repository():
  hits = []
  for path in _repository_files():
    try:
      text = path.read_text()
    except UnicodeDecodeError:
      continue  # binary (figures)
    for number, line in enumerate(text.split("\n"), 1):
      if OUTSIDE.search(line):
        hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:80]}")
  assert not hits, "references outside the repository:\n" + "\n".join(hits)
