"""Reader and writer of Qualisys Track Manager (QTM) 3D TSV exports.

Layout: 10 ``KEY<TAB>value...`` header lines (``NO_OF_FRAMES``, ``FREQUENCY``,
``MARKER_NAMES`` ...), a column header row (``Frame``, ``Time``,
``<marker> X/Y/Z`` ...), then one row per frame; occluded values are ``null``.
"""

from __future__ import annotations

import io
import itertools
import re
from array import array
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TextIO

import numpy as np

from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import open_regular_file

HEADER_LINES = 10
MAX_TSV_BYTES = 1 << 30
"""The largest QTM TSV export read: a 10-minute take of 50 markers at 500 Hz is about 400 MB."""
MAX_TSV_LINE_CHARS = 1 << 20
"""The longest line read: a row of :data:`MAX_TSV_MARKERS` markers is about 30 kB."""
MAX_TSV_MARKERS = 1000
"""The most markers read from ``MARKER_NAMES``: a full-body marker set has about 60."""
_VISIBLE = re.compile(r"\S")
HAND_MARKER = "Hand top"
"""The hand marker's label in the pick-and-place recordings: what the paper protocol segments."""


@dataclass(frozen=True)
class QtmRecording:
    """Marker trajectories of one recording, positions in millimetres, NaN where occluded."""

    frame_numbers: np.ndarray
    time_s: np.ndarray
    markers: dict[str, np.ndarray]
    rate_hz: float
    header: dict[str, list[str]] = field(default_factory=dict)
    measurement_start: datetime | None = None
    """When the measurement started (``TIME_STAMP``), as QTM wrote it: the capture PC's local time, no zone;
    ``time_s`` counts from it. None when the export has no ``TIME_STAMP``."""

    def marker(self, name: str) -> np.ndarray:
        """The (n, 3) trajectory of the marker ``name``."""
        try:
            return self.markers[name]
        except KeyError:
            raise KeyError(f"no marker {name!r}; markers are {sorted(self.markers)}") from None


def read_tsv(path: str | Path) -> QtmRecording:
    """Read a QTM TSV export; a malformed file raises :class:`FileFormatError` naming file and line.

    A row's values are stored as it is read: what the file costs in memory is its values (8 bytes each),
    however many lines it has (100 MB of blank lines once allocated 32 GiB up front); and it is read within
    :data:`MAX_TSV_BYTES`, :data:`MAX_TSV_LINE_CHARS` a line and :data:`MAX_TSV_MARKERS`.
    """
    path = Path(path)
    file, _ = open_regular_file(path, "QTM TSV export", MAX_TSV_BYTES)
    with io.TextIOWrapper(file, encoding="utf-8", errors="strict") as text:
        try:
            return _read_tsv(path, _numbered_lines(path, text))
        except (OSError, UnicodeDecodeError) as error:
            raise FileFormatError(path, f"cannot read: {error}") from None


def _numbered_lines(path: Path, text: TextIO) -> Iterator[tuple[int, str]]:
    """The lines of ``text`` and their numbers: every one of the header, then only those that are not blank.
    Read a MiB at a time, and blank lines passed over by a search for the next visible character: 100 MB of
    them took 29 s read line by line, 5 s split and sifted a MiB at a time."""
    number, pending = 0, ""  # the lines before the block; the unfinished last line of the text read so far
    while block := text.read(1 << 20):
        block = pending + block
        cut = block.rfind("\n") + 1
        block, pending = block[:cut], block[cut:]
        start = 0
        while start < len(block):
            line_start = start
            if number >= HEADER_LINES + 1:
                visible = _VISIBLE.search(block, start)
                if visible is None:
                    number += block.count("\n", start)
                    break
                line_start = block.rfind("\n", start, visible.start()) + 1 or start
                number += block.count("\n", start, line_start)
            end = block.index("\n", line_start)
            number += 1
            yield number, _checked_length(path, block[line_start:end], number)
            start = end + 1
        _checked_length(path, pending, number + 1)
    if pending:
        yield number + 1, pending


def _checked_length(path: Path, line: str, number: int) -> str:
    if len(line) > MAX_TSV_LINE_CHARS:
        raise FileFormatError(path, f"a line of more than {MAX_TSV_LINE_CHARS} characters", number)
    return line


def _read_tsv(path: Path, lines: Iterator[tuple[int, str]]) -> QtmRecording:
    head = [line for _, line in itertools.islice(lines, HEADER_LINES + 1)]
    if len(head) < HEADER_LINES + 1:
        raise FileFormatError(path, f"expected {HEADER_LINES} header lines and a column header, found {len(head)} lines")
    header: dict[str, list[str]] = {}
    for number, line in enumerate(head[:HEADER_LINES], start=1):
        key, *entries = line.split("\t")
        if not key or not key.isupper():
            raise FileFormatError(path, f"header line should be 'KEY<TAB>value', got {line[:60]!r}", number)
        header[key] = entries
    for required in ("FREQUENCY", "MARKER_NAMES"):
        if required not in header:
            raise FileFormatError(path, f"header has no {required} line")
    try:
        rate_hz = float(header["FREQUENCY"][0])
    except (IndexError, ValueError):
        raise FileFormatError(path, f"FREQUENCY is not a number: {header['FREQUENCY']!r}") from None
    if not rate_hz > 0:
        raise FileFormatError(path, f"FREQUENCY must be positive, got {rate_hz}")
    measurement_start = _measurement_start(path, header, head)
    names = [name for name in header["MARKER_NAMES"] if name]
    if len(names) > MAX_TSV_MARKERS:
        raise FileFormatError(path, f"{len(names)} marker names, more than the {MAX_TSV_MARKERS} read")
    columns = head[HEADER_LINES].split("\t")
    expected = ["Frame", "Time"] + [f"{name} {axis}" for name in names for axis in "XYZ"]
    if columns[: len(expected)] != expected:
        raise FileFormatError(
            path, f"column header does not match MARKER_NAMES: expected {expected[:5]}..., got {columns[:5]}...",
            HEADER_LINES + 1,
        )
    width = len(expected)
    row_values = array("d")
    for number, line in lines:
        if not line.strip():
            continue
        cells = line.split("\t")
        while cells and cells[-1] == "" and len(cells) > width:
            cells.pop()
        if len(cells) != width:
            raise FileFormatError(path, f"expected {width} tab-separated values, found {len(cells)}", number)
        try:
            row_values.extend([np.nan if cell == "null" else float(cell) for cell in cells])
        except ValueError as error:
            raise FileFormatError(path, f"not a number: {error}", number) from None
    if not row_values:
        raise FileFormatError(path, "no data rows")
    values = np.frombuffer(row_values, dtype=np.float64).reshape(-1, width)
    frames, times = values[:, 0], values[:, 1]
    if not (np.all(np.isfinite(frames)) and np.all(frames == np.round(frames))):
        raise FileFormatError(path, "Frame column must hold integers")
    if not np.all(np.isfinite(times)):
        raise FileFormatError(path, "Time column has missing values")
    backwards = np.flatnonzero(np.diff(times) <= 0)
    if backwards.size:
        raise FileFormatError(path, "Time does not increase", HEADER_LINES + 3 + int(backwards[0]))
    markers = {name: values[:, 2 + 3 * i : 5 + 3 * i].copy() for i, name in enumerate(names)}
    return QtmRecording(frames.astype(np.int64), times.copy(), markers, rate_hz, header, measurement_start)


_TIME_STAMP_FORMATS = ("%Y-%m-%d, %H:%M:%S", "%Y-%m-%d, %H:%M:%S.%f")


def _measurement_start(path: Path, header: dict[str, list[str]], lines: list[str]) -> datetime | None:
    """``TIME_STAMP<TAB>2015-11-12, 11:44:43<TAB>5888.89``: the date and time (the number after it is the QTM
    PC's uptime, which says nothing about the wall clock)."""
    if "TIME_STAMP" not in header:
        return None
    text = header["TIME_STAMP"][0].strip() if header["TIME_STAMP"] else ""
    for layout in _TIME_STAMP_FORMATS:
        try:
            return datetime.strptime(text, layout)
        except ValueError:
            continue
    number = next(i for i, line in enumerate(lines, start=1) if line.startswith("TIME_STAMP"))
    raise FileFormatError(path, f"TIME_STAMP should be 'YYYY-MM-DD, hh:mm:ss', got {text!r}", number)


def write_tsv(path: str | Path, recording: QtmRecording, description: str = "--") -> None:
    """Write ``recording`` in QTM's TSV layout (the inverse of :func:`read_tsv`)."""
    names = list(recording.markers)
    n = len(recording.time_s)
    header = [
        ("NO_OF_FRAMES", str(n)),
        ("NO_OF_CAMERAS", "0"),
        ("NO_OF_MARKERS", str(len(names))),
        ("FREQUENCY", f"{recording.rate_hz:g}"),
        ("NO_OF_ANALOG", "0"),
        ("ANALOG_FREQUENCY", "0"),
        ("DESCRIPTION", description),
        ("TIME_STAMP", "1970-01-01, 00:00:00\t0.0"),
        ("DATA_INCLUDED", "3D"),
        ("MARKER_NAMES", "\t".join(names)),
    ]
    columns = ["Frame", "Time"] + [f"{name} {axis}" for name in names for axis in "XYZ"]
    with Path(path).open("w", encoding="utf-8", newline="\n") as out:
        for key, value in header:
            out.write(f"{key}\t{value}\n")
        out.write("\t".join(columns) + "\n")
        for i in range(n):
            cells = [str(int(recording.frame_numbers[i])), f"{recording.time_s[i]:.5f}"]
            for name in names:
                cells.extend("null" if np.isnan(v) else f"{v:.3f}" for v in recording.markers[name][i])
            out.write("\t".join(cells) + "\n")
