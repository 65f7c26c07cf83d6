"""C3D files (``vmci import take.c3d``), written here with the c3d package the reader uses: units, rate and
marker names from the file, the same segmentation as the QTM TSV a C3D was converted from, and hostile files
refused with one line before anything is allocated for what they claim."""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import tracemalloc
import warnings
from pathlib import Path

import c3d
import numpy as np
import pytest

from vmci_stream.errors import FileFormatError
from vmci_stream.io.c3d import MAX_C3D_BYTES, read_c3d
from vmci_stream.io.qtm_tsv import HAND_MARKER, QtmRecording, read_tsv
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.params import SegmenterParams
from vmci_stream.stream.pipeline import segment


def c3d_bytes(names: list[str], positions: np.ndarray, rate_hz: float, *, units: str = "mm", first_frame: int = 1,
              scale: float = -1.0) -> bytes:
    """A C3D file of ``positions`` (frames x markers x 3, NaN: occluded), as the c3d package writes one."""
    writer = c3d.Writer(point_rate=rate_hz, point_units=units.ljust(4), point_scale=scale)
    writer.set_point_labels(names)
    writer.set_start_frame(first_frame)
    frames = []
    for frame in positions:
        points = np.zeros((len(names), 5))
        occluded = np.isnan(frame).any(axis=1)
        points[:, :3] = np.where(occluded[:, None], 0.0, frame)
        points[occluded, 3] = -1.0  # C3D's mark of an invalid sample
        frames.append((points, np.empty((0, 0))))
    writer.add_frames(frames)
    handle = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no analog data": there is none
        writer.write(handle)
    return handle.getvalue()


def tsv_as_c3d(recording: QtmRecording, path: Path) -> None:
    names = list(recording.markers)
    positions = np.stack([recording.markers[name] for name in names], axis=1)
    path.write_bytes(c3d_bytes(names, positions, recording.rate_hz, first_frame=int(recording.frame_numbers[0])))


def vmci(*arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vmci_services.cli", *arguments], capture_output=True, text=True,
                          timeout=120, cwd=cwd, check=False)


def test_units_rate_and_marker_names_come_from_the_file(tmp_path: Path) -> None:
    frames = 40
    positions = np.random.default_rng(0).uniform(-2.0, 2.0, (frames, 3, 3))  # metres
    positions[5:9, 1] = np.nan
    path = tmp_path / "take.c3d"
    path.write_bytes(c3d_bytes(["Wrist", "Elbow", "Hand top"], positions, 250.0, units="m", first_frame=7))
    recording = read_c3d(path)
    assert recording.rate_hz == 250.0 and list(recording.markers) == ["Wrist", "Elbow", "Hand top"]
    assert recording.frame_numbers.tolist() == list(range(7, 7 + frames))
    assert np.allclose(recording.time_s, (recording.frame_numbers - 1) / 250.0)
    expected = positions * 1000.0  # to millimetres, through float32
    for k, name in enumerate(recording.markers):
        got = recording.marker(name)
        assert np.array_equal(np.isnan(got), np.isnan(expected[:, k]))
        assert np.allclose(got, expected[:, k], rtol=1e-6, atol=1e-3, equal_nan=True)
    centimetres = tmp_path / "cm.c3d"
    centimetres.write_bytes(c3d_bytes(["Wrist"], np.full((3, 1, 3), 12.5), 100.0, units="cm"))
    assert read_c3d(centimetres).marker("Wrist").tolist() == [[125.0] * 3] * 3
    # 16-bit integers, scaled: the other way C3D stores points.
    integers = tmp_path / "int.c3d"
    integers.write_bytes(c3d_bytes(["Wrist"], positions[:, :1] * 1000.0, 250.0, scale=0.1))
    # (the writer truncates to its 0.1 mm steps)
    assert np.allclose(read_c3d(integers).marker("Wrist"), positions[:, 0] * 1000.0, atol=0.1001, equal_nan=True)


def test_a_shared_demo_converted_to_c3d_is_segmented_as_its_tsv(dataset_dir: Path, tmp_path: Path) -> None:
    tsv = dataset_dir / "subject1_run1.tsv"
    take = tmp_path / "subject1_run1.c3d"
    recording = read_tsv(tsv)
    tsv_as_c3d(recording, take)
    converted = read_c3d(take)
    assert converted.frame_numbers.tolist() == recording.frame_numbers.tolist()
    assert converted.rate_hz == recording.rate_hz and list(converted.markers) == list(recording.markers)
    params = SegmenterParams()
    from_tsv = segment(recording.time_s, recording.marker(HAND_MARKER), params, source_rate_hz=recording.rate_hz)
    from_c3d = segment(converted.time_s, converted.marker(HAND_MARKER), params, source_rate_hz=converted.rate_hz)
    assert from_c3d.change_points == from_tsv.change_points and len(from_tsv.change_points) > 5
    # vmci import takes it as it takes the TSV, labels beside it included.
    (tmp_path / "subject1_run1_manually_segmented.json").write_bytes(
        (dataset_dir / "subject1_run1_manually_segmented.json").read_bytes())
    result = vmci("import", str(take), "-o", str(tmp_path / "take.mcap"), "--json-only")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"{tmp_path / 'take.mcap'}: {len(recording.time_s)} frames at 60 Hz, ")
    replayed = read_recording(tmp_path / "take.mcap")
    (labels,) = replayed.labels()
    assert len(labels.segments) == len(json.loads((dataset_dir / "subject1_run1_manually_segmented.json").read_text()))
    assert labels.first_frame == 690 and labels.rate_hz == 60.0
    hand = np.array([frame.markers[HAND_MARKER] for frame in replayed.frames()])
    assert np.array_equal(hand, converted.marker(HAND_MARKER), equal_nan=True)


def _patched(data: bytes, parameter: str, value: bytes) -> bytes:
    """``data`` with the start of parameter ``GROUP:NAME``'s value replaced. A group is announced as its name's
    length, minus its id and its name; a parameter of it as its name's length, the id, the name, the offset to
    the next, the element size, the number of dimensions and each dimension, then its value."""
    group, name = (part.encode() for part in parameter.split(":"))
    group_id = next(i for i in range(1, 128) if bytes([len(group), 256 - i]) + group in data)
    at = data.index(bytes([len(name), group_id]) + name) + 2 + len(name) + 2 + 1
    at += 1 + data[at]
    return data[:at] + value + data[at + len(value):]


def test_a_file_claiming_more_frames_than_it_holds_is_refused_before_allocating(tmp_path: Path) -> None:
    data = c3d_bytes(["Hand top"], np.zeros((10, 1, 3)), 500.0)
    path = tmp_path / "claims.c3d"
    # Two billion frames in TRIAL:ACTUAL_END_FIELD (two 16-bit words), 48 GB of floats to read them into.
    path.write_bytes(_patched(data, "TRIAL:ACTUAL_END_FIELD", struct.pack("<HH", 0xFFFF, 0x7FFF)))
    tracemalloc.start()
    try:
        with pytest.raises(FileFormatError, match=r"claims 2147483647 frames of 1 markers .* but holds \d+ bytes"):
            read_c3d(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20  # the file and the parser's own, nothing for the frames it claims


@pytest.mark.parametrize("rate", [0.0, float("nan"), float("inf"), -250.0, 1e9])
def test_an_impossible_rate_in_the_file_is_refused(tmp_path: Path, rate: float) -> None:
    path = tmp_path / "rate.c3d"
    data = c3d_bytes(["Hand top"], np.zeros((3, 1, 3)), 100.0)
    patched = _patched(data, "POINT:RATE", struct.pack("<f", rate))
    path.write_bytes(patched[:20] + struct.pack("<f", rate) + patched[24:])  # and the header's, at byte 20
    # (NaN the package refuses itself: it is not equal to itself)
    with pytest.raises(FileFormatError, match="POINT:RATE must be a positive number of Hz up to 100000, got "
                                              "|inconsistent frame rate! nan header != nan POINT:RATE"):
        read_c3d(path)


def test_what_is_not_a_c3d_file_is_refused_in_one_line(tmp_path: Path) -> None:
    short = tmp_path / "short.c3d"
    short.write_bytes(b"\x02\x50" + bytes(100))
    text = tmp_path / "text.c3d"
    text.write_text("Frame\tTime\n" * 200)
    folder = tmp_path / "folder.c3d"
    folder.mkdir()
    huge = tmp_path / "huge.c3d"
    with huge.open("wb") as handle:  # sparse: no disk used
        handle.truncate(MAX_C3D_BYTES + 1)
    for path, message in [(short, "not a C3D file"), (text, "not a C3D file"), (folder, "not a regular file"),
                          (huge, f"more than the {MAX_C3D_BYTES} a C3D file may have")]:
        with pytest.raises(FileFormatError, match=message):
            read_c3d(path)
    result = vmci("import", str(text))
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.startswith(f"vmci import: {text}: not a C3D file") and result.stderr.count("\n") == 1


def test_damaged_parameters_are_a_one_line_error_never_a_crash(tmp_path: Path) -> None:
    data = c3d_bytes(["Hand top", "Elbow"], np.random.default_rng(1).normal(size=(20, 2, 3)), 250.0)
    parameters = range(512, (data[512 + 2] + 1) * 512)  # the parameter section: blocks 2 on
    path = tmp_path / "damaged.c3d"
    outcomes = set()
    for at in parameters[::3]:
        path.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:])
        try:
            read_c3d(path)
            outcomes.add("read")
        except FileFormatError as error:
            assert "\n" not in str(error) and str(error).startswith(f"{path}: ")
            outcomes.add("refused")
    assert outcomes == {"read", "refused"}  # some bytes matter, some do not: both were tried


def test_the_c3d_package_is_an_extra_that_vmci_serve_never_imports(tmp_path: Path) -> None:
    path = tmp_path / "take.c3d"
    path.write_bytes(c3d_bytes(["Hand top"], np.zeros((3, 1, 3)), 100.0))
    without = subprocess.run([sys.executable, "-c", "import sys; sys.modules['c3d'] = None; "
                              "from vmci_services.cli import main; sys.exit(main(sys.argv[1:]))", "import", str(path)],
                             capture_output=True, text=True, timeout=60, check=False)
    assert without.returncode == 2
    assert without.stderr == "vmci import: reading C3D files needs the c3d extra: pip install 'vmci-stream[c3d]'\n"
    serving = subprocess.run([sys.executable, "-c", "import sys, vmci_services.programs.serve, vmci_stream; "
                              "import vmci_services.commands.import_take; print('c3d' in sys.modules)"],
                             capture_output=True, text=True, timeout=60, check=False, env={**os.environ})
    assert serving.stdout == "False\n", serving.stderr
