"""Reader of C3D files, the motion-capture format every vendor exports (Vicon, OptiTrack, Qualisys, Motion
Analysis), into the recording ``vmci import`` writes as MCAP.

The header and parameters are parsed by the ``c3d`` package (the ``c3d`` extra: pure Python, so it installs
wherever Python does; ``vmci serve`` never imports it). The rate (``POINT:RATE``), the marker names
(``POINT:LABELS``, then ``LABELS2`` ...) and the units (``POINT:UNITS``: mm, cm or m, converted to mm) come from
the file; a point whose residual is negative (the C3D mark of an invalid sample) is occluded (NaN).

A C3D file is hostile until checked: it is read as :func:`~vmci_stream.io.files.open_regular_file` reads any
file (a regular file, at most :data:`MAX_C3D_BYTES`), from memory, so that no size the file claims makes the
parser allocate more than the file holds; and the frames it claims must be in it before any array is made for
them.
"""

from __future__ import annotations

import io
import math
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from vmci_stream.errors import FileFormatError, InputError
from vmci_stream.io.files import open_regular_file
from vmci_stream.io.qtm_tsv import QtmRecording

MAX_C3D_BYTES = 512 << 20
"""The largest C3D file read: a 10-minute take of 100 markers at 500 Hz in floats is about 480 MB (its positions
then take 720 MB as float64; a file of 16-bit integers, three times its size)."""
MAX_C3D_MARKERS = 1000
"""The most markers read: a full-body marker set has about 60 (as :data:`~vmci_stream.io.qtm_tsv.MAX_TSV_MARKERS`)."""
MAX_C3D_RATE_HZ = 100_000.0
"""The fastest frame rate read: ten times any motion-capture camera's."""
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
"""``POINT:UNITS`` -> millimetres per unit."""
_BLOCK = 512
_MAGIC = 0x50


def _c3d_package() -> Any:
    try:
        import c3d  # type: ignore[import-untyped]
    except ImportError:
        raise InputError("reading C3D files needs the c3d extra: pip install 'vmci-stream[c3d]'") from None
    return c3d


def read_c3d(path: str | Path) -> QtmRecording:
    """Read a C3D file's 3-D points; a malformed or hostile file raises :class:`FileFormatError` naming it.

    Frame numbers are the file's (its first frame on), times ``(frame - 1) / rate`` as QTM counts them.

    Examples
    --------
    >>> import tempfile, warnings, c3d, numpy as np
    >>> warnings.filterwarnings("ignore", "No analog data", UserWarning)  # the package's writer: points only
    >>> writer = c3d.Writer(point_rate=250.0, point_units="m   ")
    >>> writer.set_point_labels(["Hand top"])
    >>> writer.add_frames([(np.array([[0.1 * k, 0.2, 0.3, 0.0, 0.0]]), np.empty((0, 0))) for k in range(5)])
    >>> with tempfile.NamedTemporaryFile(suffix=".c3d") as file:
    ...     writer.write(file); file.flush()
    ...     recording = read_c3d(file.name)
    >>> recording.rate_hz, recording.marker("Hand top")[2].round(3).tolist()
    (250.0, [200.0, 200.0, 300.0])
    """
    path = Path(path)
    c3d = _c3d_package()
    file, size = open_regular_file(path, "C3D file", MAX_C3D_BYTES)
    with file:
        # A read of n bytes allocates n up front: the file's size (and one byte more, to tell that it grew).
        data = file.read(size + 1)
    if len(data) > size:
        raise FileFormatError(path, f"grew while it was read, from {size} bytes")
    if len(data) < 2 * _BLOCK or data[1] != _MAGIC:
        raise FileFormatError(path, "not a C3D file (no C3D header: a 512-byte block with 0x50 as its second byte)")
    # The package reports what it finds odd (no analog channels, padding after the frames) as warnings, which
    # would only be noise on the command line; what matters is checked here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            reader = c3d.Reader(io.BytesIO(data))
            layout = _layout(reader)
        except InputError as error:
            raise FileFormatError(path, str(error)) from None
        except Exception as error:  # the package parses hostile bytes: however it fails, the file is at fault
            raise FileFormatError(path, f"not a C3D file the c3d package can read: {type(error).__name__}: "
                                        f"{error}") from None
        rate_hz, first_frame, frames, names, mm_per_unit, frame_bytes, data_start = layout
        if frames < 1:
            raise FileFormatError(path, f"no frames: the first is {first_frame}, the last {first_frame + frames - 1}")
        claimed = data_start + frames * frame_bytes
        if claimed > len(data):
            raise FileFormatError(path, f"claims {frames} frames of {len(names)} markers ({claimed} bytes with the "
                                        f"header and parameters), but holds {len(data)} bytes")
        positions = np.full((len(names), frames, 3), np.nan)
        read = 0
        try:
            for index, (_, points, _) in enumerate(reader.read_frames(copy=False)):
                valid = points[:, 3] >= 0
                positions[valid, index] = points[valid, :3]
                read = index + 1
        except Exception as error:  # as above: the frames are the file's bytes, parsed by the package
            raise FileFormatError(path, f"frame {first_frame + read}: {type(error).__name__}: {error}") from None
    if read != frames:
        raise FileFormatError(path, f"claims {frames} frames, holds {read}")
    positions *= mm_per_unit
    frame_numbers = first_frame + np.arange(frames)
    return QtmRecording(frame_numbers=frame_numbers, time_s=(frame_numbers - 1) / rate_hz,
                        markers={name: positions[k] for k, name in enumerate(names)}, rate_hz=rate_hz,
                        header={"FREQUENCY": [f"{rate_hz:g}"], "NO_OF_FRAMES": [str(frames)], "MARKER_NAMES": names})


def _layout(reader: Any) -> tuple[float, int, int, list[str], float, int, int]:
    """Rate, first frame, frames, marker names, millimetres per unit, bytes per frame and where the frames start,
    from the parameters the package parsed; InputError for what the file may not claim."""
    rate_hz = float(reader.point_rate)
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= MAX_C3D_RATE_HZ):
        raise InputError(f"POINT:RATE must be a positive number of Hz up to {MAX_C3D_RATE_HZ:g}, got {rate_hz:g}")
    used = int(reader.point_used)
    if used > MAX_C3D_MARKERS:
        raise InputError(f"{used} markers, more than the {MAX_C3D_MARKERS} read")
    names = _labels(reader, used)
    units = reader.get("POINT:UNITS")
    unit = units.string_value.strip().lower() if units is not None else "mm"
    if unit not in UNITS_MM:
        raise InputError(f"POINT:UNITS {unit!r} is none of {', '.join(UNITS_MM)}")
    word = 4 if reader.point_scale < 0 else 2  # a negative scale: floats
    analog_values = int(reader.analog_used) * (int(reader.analog_per_frame) if reader.analog_used else 0)
    frame_bytes = 4 * used * word + analog_values * word
    data_start = (int(reader.header.data_block) - 1) * _BLOCK
    if data_start < _BLOCK:
        raise InputError(f"the frames cannot start at block {reader.header.data_block}: the header is there")
    return rate_hz, int(reader.first_frame), int(reader.frame_count), names, UNITS_MM[unit], frame_bytes, data_start


def _labels(reader: Any, used: int) -> list[str]:
    """The ``used`` marker names: ``POINT:LABELS``, continued by ``LABELS2``, ``LABELS3`` ... beyond 255."""
    if used < 1:
        raise InputError("no 3-D points (POINT:USED is 0)")
    names: list[str] = []
    for key in ("POINT:LABELS", *(f"POINT:LABELS{n}" for n in range(2, 2 + used // 255 + 1))):
        param = reader.get(key)
        if param is None or len(names) >= used:
            break
        names += [str(label).strip() for label in np.ravel(param.string_array)]
    names = names[:used]
    if len(names) < used:
        raise InputError(f"POINT:LABELS names {len(names)} markers, POINT:USED says {used}")
    if "" in names:
        raise InputError(f"marker {names.index('') + 1} has an empty label")
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise InputError(f"markers labelled alike: {duplicates}")
    return names
