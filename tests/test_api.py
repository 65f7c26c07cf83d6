"""The public API at the package root, and the README's library example that uses it."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

import vmci_stream
from conftest import REPO


def test_every_public_name_resolves() -> None:
    for name in vmci_stream.__all__:
        assert getattr(vmci_stream, name) is not None, name
    assert set(vmci_stream.__all__) <= set(dir(vmci_stream))


def test_the_segmenter_names_import_from_the_root() -> None:
    from vmci_stream import ChangePoint, SegmenterParams, StreamSegmenter, VmciSegmenter, segment

    assert StreamSegmenter(SegmenterParams(), source_rate_hz=60.0).params.rate_hz == 20.0
    assert (ChangePoint.__module__, VmciSegmenter.__module__, segment.__module__) == (
        "vmci_stream.events", "vmci_stream.model.engine", "vmci_stream.stream.pipeline")


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'Segmenter'"):
        vmci_stream.Segmenter  # noqa: B018


def test_the_wire_codec_loads_no_numerics() -> None:
    """The root names load on first use: a sender that only encodes frames does not pay for numpy and scipy."""
    probe = ("import sys, vmci_stream.wire.frames, vmci_stream.wire.messages; "
             "print(sorted(m for m in ('numpy', 'scipy') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.stdout.strip() == "[]", result.stderr


def test_the_readme_library_example_runs(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    example = re.search(r"^## The library\n\n```python\n(.*?)^```", readme, re.MULTILINE | re.DOTALL)
    assert example is not None, "README.md has no library example"
    monkeypatch.chdir(REPO)  # the example reads ../shared like the README's other commands
    exec(compile(example.group(1), "README.md", "exec"), {})
    assert "boundary at" in capsys.readouterr().out
