"""The library and the programs pass ruff (pyflakes, isort, bugbear) and mypy as pyproject.toml configures them:
part of the suite, so that `.ci/run` (the README's test command) runs them. The versions are pinned in the test
extra (to a minor release): a new release's new rules are a change to make on purpose, not a red CI one morning."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO


def _run(*command: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *command], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_ruff_finds_nothing() -> None:
    result = _run("ruff", "check", "vmci_stream", "services")
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy_finds_nothing() -> None:
    result = _run("mypy")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Success: no issues found" in result.stdout
