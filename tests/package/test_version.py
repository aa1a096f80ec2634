"""The package states one version: pyproject.toml's, ``cnet_env.__version__`` and the CHANGELOG's newest entry."""

from __future__ import annotations

import re
from pathlib import Path

import cnet_env

REPO = Path(__file__).resolve().parents[2]


def test_version_is_stated_once() -> None:
    pyproject = re.search(r'^version = "([^"]+)"$', (REPO / "pyproject.toml").read_text(), re.MULTILINE)
    changelog = (REPO / "CHANGELOG.md").read_text(encoding="utf-8")
    newest = re.search(r"^## (\S+) — \d{4}-\d{2}-\d{2}$", changelog, re.MULTILINE)
    assert pyproject is not None and newest is not None
    assert pyproject.group(1) == cnet_env.__version__ == newest.group(1)
