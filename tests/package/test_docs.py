"""Every ```python block of README.md and docs/*.md runs, so that the pages cannot rot.

The blocks of one page run in order in one fresh interpreter at the repository root (one namespace, as a reader
pasting them into one session would), so a page's later blocks may use its earlier ones' names; a block's
exception fails the test and names the page and line. Three kinds of block are told apart by their first lines:

* ``# path (excerpt)``: the text of a file shown in part; it must stand in that file verbatim (the file itself is
  run by its own test, e.g. ``docs/examples/p_persistent_csma.py`` by ``tests/sim/test_extending.py``);
* ``# cnet_env/...py`` (or another package module) without "excerpt": code to add to that module; it runs in a
  copy of the module's namespace (its imports and names at hand), in the page's interpreter only;
* a block preceded by the line ``<!-- test: slow -->`` is long-running: it runs alone, in an interpreter of its
  own, under the ``slow`` marker.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SLOW_MARKER = "<!-- test: slow -->"
_FILE_LINE = re.compile(r"^# (?P<path>[\w./-]+\.py)(?P<rest>.*)$")


@dataclass(frozen=True)
class Block:
    """One ```python block of a page."""

    page: str
    line: int
    code: str
    slow: bool

    @property
    def label(self) -> str:
        return f"{self.page}:{self.line}"

    @property
    def excerpt_of(self) -> str | None:
        """The file a ``# path (excerpt)`` block is taken from."""
        match = _FILE_LINE.match(self.code.splitlines()[0])
        return match["path"] if match and "excerpt" in match["rest"] else None

    @property
    def module(self) -> str | None:
        """The package module a ``# path.py`` block (not an excerpt) is code for."""
        match = _FILE_LINE.match(self.code.splitlines()[0])
        if match is None or "excerpt" in match["rest"] or not (REPO / match["path"]).is_file():
            return None
        return match["path"].removesuffix(".py").replace("/", ".")


def blocks(page: Path) -> list[Block]:
    """The ```python blocks of ``page`` (a fence that is not closed is an error)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    found: list[Block] = []
    start: int | None = None
    for number, text in enumerate(lines, start=1):
        if start is None and text.strip() == "```python":
            start = number
        elif start is not None and text.strip() == "```":
            slow = any(lines[i].strip() == SLOW_MARKER for i in range(max(0, start - 3), start - 1))
            found.append(Block(str(page.relative_to(REPO)), start, "\n".join(lines[start:number - 1]) + "\n", slow))
            start = None
    assert start is None, f"{page.relative_to(REPO)}:{start}: a ```python block is not closed"
    return found


# Runs the blocks handed over on stdin in order: each in the page's namespace, that of __main__ (so that worker
# processes find the functions a page defines), or in a copy of its module's.
_DRIVER = """
def _run():
    import importlib, json, sys, traceback
    session = vars(sys.modules["__main__"])
    for label, module, code in json.load(sys.stdin):
        namespace = session if module is None else dict(vars(importlib.import_module(module)))
        try:
            exec(compile(code, label, "exec"), namespace)
        except BaseException:
            traceback.print_exc()
            sys.exit(f"{label}: this block failed")
_run()
"""


def run_blocks(chosen: list[Block], timeout: float) -> None:
    """Run ``chosen`` in one fresh interpreter at the repository root; fail naming the block that raised."""
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO)}
    payload = json.dumps([(block.label, block.module, block.code) for block in chosen])
    done = subprocess.run([sys.executable, "-c", _DRIVER], input=payload, cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]


ALL = [block for page in PAGES for block in blocks(page)]
RUN = [block for block in ALL if block.excerpt_of is None]


def test_pages_have_python_blocks() -> None:
    """The extraction finds the pages' blocks (a change of fence style would otherwise test nothing)."""
    assert len(ALL) >= 10 and {block.page for block in ALL} >= {"README.md", "docs/extending.md"}


@pytest.mark.parametrize("block", [b for b in ALL if b.excerpt_of is not None], ids=lambda b: b.label)
def test_excerpt_stands_in_its_file(block: Block) -> None:
    assert block.excerpt_of is not None
    body = block.code.split("\n", 1)[1]
    assert body in (REPO / block.excerpt_of).read_text(encoding="utf-8"), (
        f"{block.label}: the excerpt is not the text of {block.excerpt_of}")


@pytest.mark.parametrize("page", sorted({b.page for b in RUN if not b.slow}))
def test_page_blocks_run(page: str) -> None:
    run_blocks([b for b in RUN if b.page == page and not b.slow], timeout=300)


@pytest.mark.slow  # long-running blocks (marked in their page): each alone
@pytest.mark.parametrize("block", [b for b in RUN if b.slow], ids=lambda b: b.label)
def test_long_running_block_runs(block: Block) -> None:
    run_blocks([block], timeout=1800)


def test_the_model_is_cited_as_docs_model_md_only():
    """The repository carries its model as docs/model.md: no module, test or doc cites a ``MODEL.md`` (a file of the
    product's workspace that a clone does not have)."""
    folders = ("cnet_env", "training", "baselines", "benchmarks", "tests", "docs")
    files = [REPO / "README.md", REPO / "CHANGELOG.md"]
    files += [path for folder in folders for suffix in ("*.py", "*.md") for path in (REPO / folder).rglob(suffix)]
    citing = [str(path.relative_to(REPO)) for path in files if path != Path(__file__).resolve()
              and re.search(r"(?<![\w/])MODEL\.md", path.read_text(encoding="utf-8"))]
    assert len(files) > 100 and citing == []
