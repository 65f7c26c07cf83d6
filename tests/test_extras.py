"""A plain install carries what ``vmci serve`` needs: matplotlib (the ``plots`` extra) and scipy (``baselines``)
are extras, and a command that needs one that is missing says which to install, on one line, exit 2.

The commands run in a Python where importing matplotlib or scipy fails as it does where they are not installed
(``ModuleNotFoundError``), so one venv with every extra tests both."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from conftest import DATASET, REPO

WITHOUT_EXTRAS = """
import importlib.abc, sys

class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("matplotlib", "scipy"):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NotInstalled())
from vmci_services.cli import main
sys.exit(main(sys.argv[1:]))
"""
DEMO = str(DATASET / "subject2_run1.tsv")


def vmci_without_extras(arguments: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", WITHOUT_EXTRAS, *arguments], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_the_plain_install_pulls_neither_matplotlib_nor_scipy() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = {requirement.split(">")[0].split("=")[0].split("<")[0].strip() for requirement in project["dependencies"]}
    assert not names & {"matplotlib", "scipy"}, names
    extras = project["optional-dependencies"]
    assert extras["plots"] == ["matplotlib>=3.8"] and extras["baselines"] == ["scipy>=1.11"]
    union = {requirement for name, group in extras.items() if name not in ("all", "test") for requirement in group}
    assert sorted(extras["all"]) == sorted(union), "the all extra is every other extra but test"
    assert set(extras["all"]) <= set(extras["test"]), "the test extra must pull everything the suite runs"


@pytest.mark.parametrize("arguments, extra", [
    (["demo", "--max"], "plots"),
    (["evaluate", "--method", "bparhmm", "--bparhmm-iterations", "2", DEMO], "baselines"),
    (["evaluate", "--method", "probs", DEMO], "baselines"),
    (["evaluate", "--method", "bparhmm", "--traces", "traces.png", DEMO], "plots"),
])
def test_a_command_whose_extra_is_missing_names_it(arguments: list[str], extra: str, tmp_path: Path) -> None:
    done = vmci_without_extras(arguments, tmp_path)
    assert done.returncode == 2, done.stdout + done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith(f"vmci {arguments[0]}: ") and line.endswith(f"pip install 'vmci-stream[{extra}]'"), line
    assert not list(tmp_path.iterdir()), "it stopped before it wrote anything"


def test_evaluating_with_vmci_needs_no_extra(tmp_path: Path) -> None:
    """The product's own methods use neither scipy nor matplotlib: a plain install scores demonstrations."""
    done = vmci_without_extras(["evaluate", "--json", "report.json", DEMO], tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "subject2_run1" in done.stdout and (tmp_path / "report.json").is_file()
