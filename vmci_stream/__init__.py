"""vmci-stream: online velocity-based Multiple Change-point Inference (vMCI).

The library is synchronous and has no network code: algorithm, signal
processing, file formats, message models and scoring. The ``vmci`` command
and the asyncio/Zenoh programs are a separate package above it; nothing here
imports them.

The names below are the public API: import them from here, so that the
modules behind them can move. They load on first use (PEP 562), so importing
a light submodule, e.g. the wire codec, does not load numpy and scipy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_HOMES: dict[str, str] = {
    "StreamSegmenter": "vmci_stream.stream.pipeline",
    "SegmenterParams": "vmci_stream.params",
    "segment": "vmci_stream.stream.pipeline",
    "VmciSegmenter": "vmci_stream.model.engine",
    "ChangePoint": "vmci_stream.events",
    "InputError": "vmci_stream.errors",
    "FileFormatError": "vmci_stream.errors",
    "read_tsv": "vmci_stream.io.qtm_tsv",
    "HAND_MARKER": "vmci_stream.io.qtm_tsv",
    "Gallery": "vmci_stream.labelling.gallery",
    "read_gallery": "vmci_stream.labelling.gallery",
    "gallery_from_demos": "vmci_stream.labelling.examples",
    "NearestNeighbour": "vmci_stream.labelling.classifier",
    "SegmentLabel": "vmci_stream.labelling.classifier",
    "StreamLabeller": "vmci_stream.labelling.classifier",
    "history_samples": "vmci_stream.labelling.classifier",
}
"""Public name -> the module that defines it."""

__all__ = [
    "HAND_MARKER", "ChangePoint", "FileFormatError", "Gallery", "InputError", "NearestNeighbour", "SegmentLabel",
    "SegmenterParams", "StreamLabeller", "StreamSegmenter", "VmciSegmenter", "__version__", "gallery_from_demos",
    "history_samples", "read_gallery", "read_tsv", "segment",
]

if TYPE_CHECKING:
    from vmci_stream.errors import FileFormatError, InputError
    from vmci_stream.events import ChangePoint
    from vmci_stream.io.qtm_tsv import HAND_MARKER, read_tsv
    from vmci_stream.labelling.classifier import NearestNeighbour, SegmentLabel, StreamLabeller, history_samples
    from vmci_stream.labelling.examples import gallery_from_demos
    from vmci_stream.labelling.gallery import Gallery, read_gallery
    from vmci_stream.model.engine import VmciSegmenter
    from vmci_stream.params import SegmenterParams
    from vmci_stream.stream.pipeline import StreamSegmenter, segment


def __getattr__(name: str) -> object:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'vmci_stream' has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # found once; later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
