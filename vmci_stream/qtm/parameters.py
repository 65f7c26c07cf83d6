"""The XML parameters document of ``getparameters general 3d``: capture frequency and 3D marker labels.

QTM answers ``getparameters`` with one document, root ``QTM_Parameters_Ver_<version>``,
holding a section per requested component: ``<General><Frequency>`` is the
capture rate, ``<The_3D><Label><Name>`` the labelled markers in the order the
3D data component sends them.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from xml.sax.saxutils import escape

from vmci_stream.qtm.framing import QtmProtocolError

ROOT_PREFIX = "QTM_Parameters_Ver_"
MAX_DOCUMENT_BYTES = 4 << 20
"""Longest parameters document read. QTM's ``general 3d`` takes about 100 bytes per label and a few kB per
camera; parsing 4 MiB of the smallest elements took 0.8 s on a loaded 2-core VM, and a client parses on its
event loop."""
MAX_LABELS = 10_000
"""Most 3D labels a document may list: far above a marker set's hundreds, and it bounds what a document costs
its reader past the parse (the lookups of the markers to publish, a 3D frame of 120 kB)."""


@dataclass(frozen=True, slots=True)
class Parameters:
    """What a parameters document says; a section not in the document is None."""

    frequency_hz: float | None
    labels: tuple[str, ...] | None


def build_parameters_xml(
    version: str, *, frequency_hz: float | None = None, labels: Sequence[str] | None = None
) -> str:
    """A document with a ``General`` section when ``frequency_hz`` is given and a ``The_3D`` one when ``labels`` are."""
    sections = []
    if frequency_hz is not None:
        sections.append(
            f"<General><Frequency>{frequency_hz:g}</Frequency><Capture_Time>0</Capture_Time>"
            "<Start_On_External_Trigger>False</Start_On_External_Trigger></General>"
        )
    if labels is not None:
        label_elements = "".join(
            f"<Label><Name>{escape(name)}</Name><RGBColor>65280</RGBColor><Trajectory_Type>Measured"
            "</Trajectory_Type></Label>"
            for name in labels
        )
        sections.append(
            f"<The_3D><AxisUpwards>+Z</AxisUpwards><CalibrationTime>1970-01-01 00:00:00</CalibrationTime>"
            f"<Labels>{len(labels)}</Labels>{label_elements}</The_3D>"
        )
    root = f"{ROOT_PREFIX}{version}"
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<{root}>{"".join(sections)}</{root}>'


def parse_parameters(document: str | bytes) -> Parameters:
    """Read the capture frequency and marker labels; a malformed document raises :class:`QtmProtocolError`, as
    does one over :data:`MAX_DOCUMENT_BYTES` (characters of a ``str``), before it is parsed."""
    if len(document) > MAX_DOCUMENT_BYTES:
        raise QtmProtocolError(
            f"parameters document of {len(document)} bytes is over the limit of {MAX_DOCUMENT_BYTES}"
        )
    try:
        root = ElementTree.fromstring(document)
    except ElementTree.ParseError as error:
        raise QtmProtocolError(f"parameters document is not well-formed XML: {error}") from None
    if not root.tag.startswith(ROOT_PREFIX):
        raise QtmProtocolError(f"parameters document root is <{root.tag}>, expected <{ROOT_PREFIX}...>")
    return Parameters(_frequency(root.find("General")), _labels(root.find("The_3D")))


def _frequency(general: ElementTree.Element | None) -> float | None:
    if general is None:
        return None
    text = general.findtext("Frequency")
    if text is None:
        raise QtmProtocolError("parameters <General> section has no <Frequency>")
    try:
        frequency = float(text)
    except ValueError:
        raise QtmProtocolError(f"parameters <General><Frequency> is not a number: {text!r}") from None
    if not (math.isfinite(frequency) and frequency > 0):
        raise QtmProtocolError(f"parameters <General><Frequency> must be positive, got {text!r}")
    return frequency


def _labels(the_3d: ElementTree.Element | None) -> tuple[str, ...] | None:
    if the_3d is None:
        return None
    names = []
    for index, label in enumerate(the_3d.iterfind("Label"), start=1):
        if index > MAX_LABELS:
            raise QtmProtocolError(f"parameters <The_3D> lists more than {MAX_LABELS} labels")
        name = label.findtext("Name")
        if not name:
            raise QtmProtocolError(f"parameters <The_3D> label {index} has no <Name>")
        names.append(name)
    declared = the_3d.findtext("Labels")
    if declared is not None and declared.strip() != str(len(names)):
        raise QtmProtocolError(f"parameters <The_3D> declares {declared.strip()} labels but lists {len(names)}")
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise QtmProtocolError(f"parameters <The_3D> has duplicate marker labels: {duplicates}")
    return tuple(names)
