"""The layout the README's "Where things are" describes: the library stands without the programs above it."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from collections.abc import Iterable
from pathlib import Path

from conftest import REPO

SERVICES = "vmci_services"
"""The programs' import name (the folder ``services/``)."""

IMPORT_ALL_WITHOUT_SERVICES = f"""
import importlib, importlib.abc, pkgutil, sys

class WithoutServices(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ({SERVICES!r}, "services"):
            raise ModuleNotFoundError(f"{{name}} is blocked: the library must not need it", name=name)
        return None

sys.meta_path.insert(0, WithoutServices())
import vmci_stream

def failed(name):
    raise SystemExit(f"cannot import {{name}}")

names = [info.name for info in pkgutil.walk_packages(vmci_stream.__path__, "vmci_stream.", onerror=failed)]
for name in names:
    importlib.import_module(name)
print(len(names))
"""


def test_every_library_module_imports_without_the_services() -> None:
    result = subprocess.run([sys.executable, "-c", IMPORT_ALL_WITHOUT_SERVICES], cwd=REPO, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert int(result.stdout) > 30, "walk_packages found too few modules: is the tree walked at all?"


def test_no_library_file_names_the_services() -> None:
    """Not even a lazy import or a module name in a string: the library knows nothing above it."""
    imports = re.compile(rb"^\s*(from|import)\s+(vmci_)?services\b", re.MULTILINE)
    offenders = [str(path.relative_to(REPO)) for path in sorted((REPO / "vmci_stream").rglob("*"))
                 if path.is_file() and "__pycache__" not in path.parts
                 and (SERVICES.encode() in (text := path.read_bytes()) or imports.search(text))]
    assert not offenders


def test_the_services_install_under_their_own_name(tmp_path: Path) -> None:
    """Outside the repository only ``vmci_services`` resolves, not a bare ``services`` another wheel could own."""
    probe = "import importlib.util as u; print(u.find_spec('vmci_services') is not None, u.find_spec('services'))"
    result = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert result.stdout.split() == ["True", "None"], result.stderr


def test_the_wheel_lists_every_package() -> None:
    """The explicit package list in pyproject.toml (needed for the services' import name) misses no folder."""
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    import_name = {folder: name for name, folder in setuptools["package-dir"].items()}
    on_disk = set()
    for top in ("vmci_stream", "services"):
        for init in (REPO / top).rglob("__init__.py"):
            parts = init.parent.relative_to(REPO).parts
            on_disk.add(".".join((import_name.get(parts[0], parts[0]), *parts[1:])))
    assert sorted(setuptools["packages"]) == sorted(on_disk)


def _readme_may_import() -> dict[str, set[str]]:
    """Folder -> the folders its row in the README's "Where things are" table lets it import."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `vmci_stream/(\w+)/` \|.*\| (.*) \|$", readme, re.MULTILINE)
    return {folder: set(re.findall(r"`(\w+)`", allowed)) for folder, allowed in rows}


def _project_imports(paths: Iterable[Path]) -> set[str]:
    """The vmci_stream modules that the files ``paths`` import."""
    return {node.module for path in paths for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vmci_stream.")}


def test_each_folder_imports_only_what_the_readme_allows() -> None:
    allowed = _readme_may_import()
    folders = sorted(p.name for p in (REPO / "vmci_stream").iterdir() if (p / "__init__.py").is_file())
    assert sorted(allowed) == folders, "the README's table and the folders under vmci_stream/ differ"
    beyond = {}
    for folder in folders:
        used = {module.split(".")[1] for module in _project_imports((REPO / "vmci_stream" / folder).rglob("*.py"))}
        if extra := used - allowed[folder] - {folder}:
            beyond[folder] = sorted(extra)
    assert not beyond, f"imports the README's table does not allow: {beyond}"
    assert not _project_imports([REPO / "vmci_stream" / "errors.py", REPO / "vmci_stream" / "events.py"])


def test_nothing_imports_pydantic() -> None:
    """msgspec validates every message and configuration: one validation library, and the serving path is spared
    pydantic's ~15 MB and ~100 ms of start-up (tests/test_footprint.py checks the running service)."""
    imports = re.compile(r"^\s*(from|import)\s+pydantic", re.MULTILINE)
    offenders = [str(path.relative_to(REPO)) for top in ("vmci_stream", "services", "tests")
                 for path in sorted((REPO / top).rglob("*.py")) if imports.search(path.read_text(encoding="utf-8"))]
    assert not offenders


def test_naming_on_the_serving_path_imports_neither_scipy_nor_matplotlib() -> None:
    """What `vmci serve` uses of labelling/ (the gallery, the classifier) stays light, and the service
    draws nothing (building galleries from files, labelling/examples.py, is offline and may use more)."""
    probe = ("import sys; import vmci_stream.labelling.classifier, vmci_stream.labelling.gallery; "
             "print(sorted(m for m in ('scipy', 'matplotlib') if m in sys.modules)); "
             "import vmci_services.programs.serve; print('matplotlib' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.stdout.split("\n")[:2] == ["[]", "False"], result.stderr


def test_the_serving_path_never_loads_the_foxglove_extra() -> None:
    """foxglove-sdk (19 MB of compiled code) is an optional extra: ``vmci serve`` and ``vmci replay`` never load it,
    even where it is installed (as in the test extra)."""
    probe = ("import sys, importlib.util, vmci_services.programs.serve, vmci_services.programs.replay; "
             "print(importlib.util.find_spec('foxglove') is not None, "
             "sorted(m for m in ('foxglove', 'google.protobuf') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.stdout.split(maxsplit=1) == ["True", "[]\n"], result.stdout + result.stderr


def _readme_tree() -> str:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    return readme.split("## Where things are", 1)[1].split("```", 2)[1]


def test_the_readme_tree_names_every_program_module() -> None:
    """Each folder under services/ is a line of the README's tree, and the modules it holds are the ones named
    there: moving a program without the map fails here."""
    tree = _readme_tree()
    for folder in sorted(p for p in (REPO / "services").iterdir() if (p / "__init__.py").is_file()):
        if folder.name == "commands":
            continue
        section = re.search(rf"^  {folder.name}/ +(.*(?:\n {{24}}.*)*)", tree, re.MULTILINE)
        assert section, f"services/{folder.name}/ is not in the README's tree"
        named = set(re.findall(r"(\w+\.py)", section.group(1)))
        on_disk = {p.name for p in folder.glob("*.py") if p.name != "__init__.py"}
        assert named == on_disk, f"services/{folder.name}/: README names {sorted(named)}, disk has {sorted(on_disk)}"


def test_every_design_citation_names_a_section_of_the_project_design() -> None:
    """The code cites ``docs/design.md §N, title``: the design is the project's own file, and each cited
    section is there under that title."""
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    sections = {number: title.lower() for number, title in re.findall(r"^## (\d+)\. (.+)$", design, re.MULTILINE)}
    citations = [(path, match) for top in ("vmci_stream", "services") for path in sorted((REPO / top).rglob("*.py"))
                 for match in re.findall(r"docs/design\.md §(\d+), ([a-z ,]+?)\)", path.read_text(encoding="utf-8"))]
    assert len(citations) >= 9, "the engine's modules cite the design: are the citations found at all?"
    wrong = [(str(path.relative_to(REPO)), number, title) for path, (number, title) in citations
             if not sections.get(number, "").startswith(title)]
    assert not wrong
    assert not [path for path in (REPO / "vmci_stream").rglob("*.py") if "shared/docs/design" in path.read_text()]
