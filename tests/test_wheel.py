"""The wheel works outside the checkout: built without a warning, installed into a fresh virtual environment,
run from another folder, ``vmci`` finds its package data (the schemas, the embedded recording) and runs its
demo; its metadata is what PyPI shows (an SPDX license, the short PyPI page, the extras)."""

from __future__ import annotations

import email
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from conftest import REPO


def run(command: list[str], cwd: Path, timeout: float, drop: tuple[str, ...] = ()) -> subprocess.CompletedProcess[str]:
    environment = {key: value for key, value in os.environ.items()
                   if key not in ("PYTHONPATH", "VIRTUAL_ENV", *drop)}
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=environment,
                          check=False)


def test_a_wheel_built_without_a_warning_runs_its_demo_in_a_fresh_venv_from_another_folder(tmp_path: Path) -> None:
    # Built from a copy of what the wheel is made of, so the build leaves nothing in the checkout.
    source = tmp_path / "source"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for folder in ("vmci_stream", "services"):
        shutil.copytree(REPO / folder, source / folder, ignore=ignore)
    for name in ("pyproject.toml", "LICENSE", "docs/pypi.md"):
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / name, source / name)
    # -v shows what the build backend prints, its warnings included (as `python -m build` does). Without
    # PYTHONDONTWRITEBYTECODE: setuptools warns that it skips byte-compiling where the environment forbids it.
    built = run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation", "--no-index",
                 "-w", str(tmp_path / "dist"), str(source)], tmp_path, 300, drop=("PYTHONDONTWRITEBYTECODE",))
    assert built.returncode == 0, built.stdout + built.stderr
    warnings = [line.strip() for line in (built.stdout + built.stderr).splitlines() if re.search("warn", line, re.I)]
    assert not warnings, warnings
    (wheel,) = (tmp_path / "dist").glob("vmci_stream-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "vmci_stream/io/recordings/default.mcap" in names
    assert "vmci_stream/wire/json_schemas/frame.schema.json" in names

    (metadata_name,) = [name for name in names if name.endswith(".dist-info/METADATA")]
    metadata = email.message_from_bytes(zipfile.ZipFile(wheel).read(metadata_name))
    assert metadata["License-Expression"] == "BSD-3-Clause" and metadata.get_all("License-File") == ["LICENSE"]
    assert metadata_name.replace("METADATA", "licenses/LICENSE") in names
    assert metadata["Description-Content-Type"] == "text/markdown"
    assert metadata.get_payload().strip() == (REPO / "docs" / "pypi.md").read_text(encoding="utf-8").strip()
    # A plain install pulls neither matplotlib nor scipy: they come with an extra only.
    unconditional = [r for r in metadata.get_all("Requires-Dist") if "extra ==" not in r]
    assert not [r for r in unconditional if r.startswith(("matplotlib", "scipy"))], unconditional

    # A fresh venv; the dependencies come from this one's site-packages (a path line, not its .pth files, so
    # the checkout's editable install stays out of it): only the wheel is installed.
    venv = tmp_path / "venv"
    created = run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path, 120)
    assert created.returncode == 0, created.stderr
    fresh_python = venv / "bin" / "python"
    fresh_site = Path(run([str(fresh_python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          tmp_path, 60).stdout.strip())
    (fresh_site / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    installed = run([sys.executable, "-m", "pip", "--python", str(fresh_python), "install", "--no-deps", "--no-index",
                     str(wheel)], tmp_path, 300)
    assert installed.returncode == 0, installed.stdout + installed.stderr

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = run([str(fresh_python), "-c", "import vmci_stream, vmci_services; print(vmci_stream.__file__); "
                 "print(vmci_services.__file__)"], elsewhere, 60)
    assert where.returncode == 0, where.stderr
    assert all(Path(line).is_relative_to(venv) for line in where.stdout.split()), where.stdout

    vmci = str(venv / "bin" / "vmci")
    version = run([vmci, "--version"], elsewhere, 60)
    assert version.returncode == 0 and version.stdout.strip() == "vmci 0.1.0", version.stdout + version.stderr
    demo = run([vmci, "demo", "--max", "--output", "out"], elsewhere, 300)
    assert demo.returncode == 0, demo.stdout + demo.stderr
    assert "37500 segmented, 0 dropped, 0 rejected" in demo.stdout
    (report,) = json.loads((elsewhere / "out" / "summary.json").read_text())["reports"]
    assert report["score"]["f1"] > 0.4
    schemas = run([str(fresh_python), "-c", "from vmci_stream.wire.schemas import SCHEMA_DIR, schema_files; "
                   "print(all((SCHEMA_DIR / n).read_text() == t for n, t in schema_files().items()))"], elsewhere, 60)
    assert schemas.stdout.strip() == "True", schemas.stdout + schemas.stderr
