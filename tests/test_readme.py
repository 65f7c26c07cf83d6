"""The README fits a screen and tells the truth: its links lead somewhere, its test command is CI's, and the
main job prints what it says the main job prints."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from conftest import REPO

README = REPO / "README.md"
MAX_LINES = 200
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
"""A markdown link or image: ``[text](target)``."""


def _prose(path: Path) -> str:
    """The file without its fenced code blocks (where ``[a](b)`` is code, not a link)."""
    return re.sub(r"^```.*?^```", "", path.read_text(encoding="utf-8"), flags=re.MULTILINE | re.DOTALL)


def _code_blocks(text: str) -> list[str]:
    return re.findall(r"^```[a-z]*\n(.*?)^```", text, re.MULTILINE | re.DOTALL)


def _documents() -> list[Path]:
    return [README, REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]


def test_the_readme_fits_in_200_lines() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_LINES, (
        f"README.md has {len(lines)} lines; at most {MAX_LINES}: details go to docs/ (model.md, programs.md, "
        "benchmarks.md) and the history to CHANGELOG.md")


def test_every_relative_link_leads_to_a_file_in_the_repository() -> None:
    links = [(path, target) for path in _documents() for target in LINK.findall(_prose(path))]
    relative = [(path, target) for path, target in links if not re.match(r"[a-z]+:", target)]
    assert len(relative) >= 20, "the documents link each other: are the links found at all?"
    broken = []
    for path, target in relative:
        file = target.split("#", 1)[0]
        if not file:
            continue  # a link within the same page
        resolved = (path.parent / file).resolve()
        if not resolved.exists() or not resolved.is_relative_to(REPO.resolve()):
            broken.append(f"{path.relative_to(REPO)}: {target}")
    assert not broken, f"links to nothing in the repository: {broken}"


def test_the_pypi_page_has_only_absolute_links() -> None:
    """PyPI shows docs/pypi.md away from the repository: a relative link there leads nowhere."""
    page = REPO / "docs" / "pypi.md"
    targets = LINK.findall(_prose(page))
    assert targets, "docs/pypi.md links nothing: is the link pattern right?"
    assert all(target.startswith("https://") for target in targets), targets


def test_ci_runs_exactly_the_readme_test_command() -> None:
    readme = README.read_text(encoding="utf-8")
    (command,) = [line for block in _code_blocks(readme) for line in block.splitlines() if "pytest" in line]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert command in ci, f".ci/run does not run the README's test command {command!r}"


def test_the_main_job_prints_what_the_readme_shows(tmp_path: Path) -> None:
    """The README's main-job command installs the extra the demo draws with, and the demo's scores are the ones
    its expected output shows (the port, the timings and the latencies vary from run to run; the scores do
    not, and ``--max`` gives the same as real time)."""
    readme = README.read_text(encoding="utf-8")
    blocks = _code_blocks(readme)
    (install,) = [line for block in blocks for line in block.splitlines() if line.endswith("vmci demo")]
    assert "pip install -e '.[plots]'" in install, install
    (shown,) = [block for block in blocks if block.startswith("demo: Zenoh listening on")]
    deterministic = [line for line in shown.splitlines()
                     if line.startswith(("rig1 ", "mean F1", "F1 of", "emission after", "frames: "))]
    assert len(deterministic) == 6, shown
    done = subprocess.run([sys.executable, "-m", "vmci_services.cli", "demo", "--max", "--output", str(tmp_path)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    printed = [re.sub(r" \(replayed in .*\)$", "", line) for line in done.stdout.splitlines()]
    for line in deterministic:
        assert re.sub(r" \(replayed in .*\)$", "", line) in printed, (
            f"the README's expected output says {line!r}; vmci demo printed:\n{done.stdout}")
