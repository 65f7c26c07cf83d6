"""The dependency floors are honest: the suite passes with every dependency at the lowest version pyproject allows.

``constraints-floors.txt`` pins each floor of pyproject.toml (its ``>=`` bound);
the first test keeps the two in step, the second installs the project with
those pins into a fresh venv (the README's test command's install, constrained) and
runs the suite there. A feature used from a newer release than the floor
(``Writer.flush`` of mcap 1.5, ``Timestamp.get_time_as_ntp64`` of
eclipse-zenoh 1.7) fails it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from conftest import REPO

CONSTRAINTS = REPO / "constraints-floors.txt"
FLOOR_TESTS = [f"tests/{name}.py" for name in (
    "test_messages",          # msgspec, hypothesis: the wire messages and their schemas
    "test_recording",         # mcap, zstandard: writing, flushing, CRC-checked reading
    "test_services",          # eclipse-zenoh, pytest-asyncio: the services over loopback
    "test_demo",              # all of them end to end, matplotlib's figures included (the plots extra)
    "test_evidence",          # numpy, scipy: the model's maths against the reference
    "test_qualisys_bridge",   # qtm-rt against the emulator
    "test_live_evaluation",
    "test_view",              # foxglove-sdk's WebSocket server, websockets as its client
)]
"""Not the whole suite a second time: CI stays within its 10 minutes on a shared 2-core machine (the whole suite
on the floors took 7.7 min there)."""
REQUIREMENT = re.compile(r"^([A-Za-z0-9_.-]+)\s*>=\s*([0-9][0-9.]*)")


def pyproject_floors() -> dict[str, str]:
    """Distribution name -> its ``>=`` bound, for the dependencies and every extra (one floor per name: an
    extra that names a dependency another names too gives it the same floor)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    floors: dict[str, str] = {}
    extras = [requirement for group in project["optional-dependencies"].values() for requirement in group]
    for requirement in [*project["dependencies"], *extras]:
        match = REQUIREMENT.match(requirement)
        assert match, f"{requirement!r} has no >= floor: every dependency names the lowest version it works with"
        name, floor = match.group(1).lower(), match.group(2)
        assert floors.setdefault(name, floor) == floor, f"{name}: two floors in pyproject.toml, {floors[name]} and {floor}"
    return floors


def pinned_floors() -> dict[str, str]:
    pins = {}
    for line in CONSTRAINTS.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[name.strip().lower()] = version.strip()
    return pins


def same_version(a: str, b: str) -> bool:
    def parts(version: str) -> list[int]:
        numbers = [int(p) for p in version.split(".")]
        return numbers + [0] * (3 - len(numbers))

    return parts(a) == parts(b)


def test_the_constraints_pin_every_floor_of_pyproject() -> None:
    floors, pins = pyproject_floors(), pinned_floors()
    assert sorted(floors) == sorted(pins)
    assert all(same_version(floors[name], pins[name]) for name in floors), (floors, pins)


def test_the_suite_passes_on_the_lowest_versions(tmp_path: Path) -> None:
    environment = {key: value for key, value in os.environ.items() if key not in ("PYTHONPATH", "VIRTUAL_ENV")}

    def run(command: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=environment,
                              check=False)

    venv = tmp_path / "floors"
    created = run([sys.executable, "-m", "venv", str(venv)], 120)
    assert created.returncode == 0, created.stderr
    python = str(venv / "bin" / "python")
    installed = run([python, "-m", "pip", "install", "-q", "-c", str(CONSTRAINTS), "-e", ".[test]"], 480)
    assert installed.returncode == 0, f"the floors do not install together:\n{installed.stdout}{installed.stderr}"
    pins = pinned_floors()
    listing = run([python, "-c", "import importlib.metadata as m, sys; "
                   "print(' '.join(m.version(n) for n in sys.argv[1:]))", *pins], 60)
    versions = dict(zip(pins, listing.stdout.split()))
    assert versions.keys() == pins.keys() and all(same_version(versions[n], pins[n]) for n in pins), listing.stderr
    # The tests that use every dependency's API, here on the floors, once: they wait on conditions, not on the
    # clock, so a failure is the floors' (or a defect's), never a loaded machine's.
    suite = [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", *FLOOR_TESTS]
    result = run(suite, 540)
    tail = "\n".join(result.stdout.splitlines()[-30:])
    assert result.returncode == 0, f"the suite fails on the floors:\n{tail}\n{result.stderr[-2000:]}"
    assert re.search(r"^\d+ passed", tail.splitlines()[-1]), tail
