"""Files built to exhaust memory, hang or crash their reader (issue 23): MCAP recordings with zstd and lz4
bombs, QTM exports of blank lines, FIFOs and devices for every file a command takes, huge and deeply nested
configurations, integers too long to convert, rig names that are no key chunk. Each is refused in one line
(exit 2) before it costs what it claims.

Whatever could blow up runs in a child whose address space is capped (:func:`limited`): a reader that
allocates what a file claims fails the test there instead of taking the machine's memory.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import lz4.frame
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from vmci_services.harness.hostile_files import chunk, lz4_bomb, mcap_file, zstd_bomb
from vmci_services.transport.session_errors import ZenohConfigError
from vmci_services.transport.zenoh_config import MAX_ZENOH_CONFIG_DEPTH, free_loopback_endpoint, read_zenoh_config
from vmci_stream.errors import FileFormatError
from vmci_stream.io.labels import read_labels
from vmci_stream.io.qtm_tsv import HAND_MARKER, HEADER_LINES, MAX_TSV_BYTES, QtmRecording, read_tsv, write_tsv
from vmci_stream.io.recording.reader import (
    DEFAULT_RECORDING,
    MAX_CHUNK_BYTES,
    MAX_CHUNK_RATIO,
    read_recording,
)
from vmci_stream.io.recording.writer import write_demonstration
from vmci_stream.service.config import load_config
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration

LIMIT_BYTES = 1 << 30
"""The address space of a child that reads a hostile file: `vmci replay` of a small file peaks at 180 MB of
virtual memory, and every file here claims or holds at least this much."""
TIMEOUT_S = 60
"""Every child's limit: a FIFO that the old readers opened blocked them forever."""
LIMITED = """
import resource, runpy, sys
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), int(sys.argv[1])))
sys.argv = sys.argv[2:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""
"""``python -c LIMITED LIMIT MODULE ARGUMENTS...``: ``python -m MODULE ARGUMENTS...`` within LIMIT bytes of
address space."""
READ = """
import sys
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.io.recording.reader import read_recording
try:
    read = read_tsv(sys.argv[2]).time_s if sys.argv[1] == "tsv" else read_recording(sys.argv[2]).messages
except ValueError as error:
    print(error, file=sys.stderr)
    raise SystemExit(2)
print(len(read))
"""
"""``READ tsv|mcap PATH``: how many frames (or messages) a reader reads; exit 2 with its error."""


def limited(module: str, *arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """``python -m module arguments`` with its address space capped at :data:`LIMIT_BYTES`."""
    return subprocess.run([sys.executable, "-c", LIMITED, str(LIMIT_BYTES), module, *arguments], capture_output=True,
                          text=True, timeout=TIMEOUT_S, cwd=cwd, check=False)


def vmci(*arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return limited("vmci_services.cli", *arguments, cwd=cwd)


def read(tmp_path: Path, kind: str, path: Path) -> subprocess.CompletedProcess[str]:
    """:data:`READ` of ``path`` in a child within :data:`LIMIT_BYTES`."""
    (tmp_path / "hostile_read.py").write_text(READ)
    return limited("hostile_read", kind, str(path), cwd=tmp_path)


def refused_in_one_line(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert all(fragment in lines[0] for fragment in fragments), lines[0]


# --- MCAP ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("compression,data", [
    ("zstd", zstandard.ZstdCompressor(write_content_size=False).compress(b"vmci")),
    ("lz4", lz4.frame.compress(b"vmci")),
], ids=["zstd", "lz4"])
def test_a_chunk_that_says_it_holds_a_terabyte_is_refused_in_one_line(tmp_path: Path, compression: str,
                                                                     data: bytes) -> None:
    """mcap gave zstd the size a chunk says as the output to allocate: 149 bytes asked for 1 TB (MemoryError,
    a traceback, exit 1)."""
    path = mcap_file(tmp_path / "terabyte.mcap", chunk(data, compression, 1 << 40))
    assert path.stat().st_size < 200
    with pytest.raises(FileFormatError, match="says it holds 1099511627776"):
        read_recording(path)
    refused_in_one_line(vmci("replay", str(path)), "terabyte.mcap", "no message is readable",
                        f"chunks are read up to {MAX_CHUNK_BYTES >> 20} MiB")


def test_a_zstd_bomb_is_refused_by_what_it_says_before_anything_is_decompressed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An 8 kB bomb that says what it holds (as mcap writes a chunk) cost 315 MB and 48 s of CPU: the size it
    says, against the chunk budget and the ratio to its compressed size, refuses it with nothing unpacked."""
    size = MAX_CHUNK_BYTES  # within the budget by size: the ratio refuses it
    bomb = zstd_bomb(size, content_size=True)
    assert size > MAX_CHUNK_RATIO * len(bomb)
    path = mcap_file(tmp_path / "bomb.mcap", chunk(bomb, "zstd", size))

    def no_decompression(*args: object, **kwargs: object) -> None:
        raise AssertionError("decompressed a chunk the budget refuses")

    monkeypatch.setattr(zstandard, "decompress", no_decompression)
    monkeypatch.setattr(zstandard, "ZstdDecompressor", no_decompression)
    with pytest.raises(FileFormatError, match=f"says it holds {size}: .* {MAX_CHUNK_RATIO} times"):
        read_recording(path)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_bomb_that_says_less_than_it_holds_is_cut_where_it_says(tmp_path: Path, compression: str) -> None:
    """A frame header saying 1 GiB inside a chunk saying less: zstd and lz4 allocated what the frame says."""
    bomb = zstd_bomb(1 << 30, content_size=True) if compression == "zstd" else lz4_bomb(1 << 30)
    says = len(bomb)  # within every budget
    path = mcap_file(tmp_path / "liar.mcap", chunk(bomb, compression, says))
    result = read(tmp_path, "mcap", path)
    assert result.returncode == 2, result.stderr[-2000:]
    assert f"ChunkTooLarge: a {compression} chunk holds more than the {says} bytes it says" in result.stderr


def test_a_record_longer_than_what_is_left_of_the_file_is_damage(tmp_path: Path) -> None:
    good = DEFAULT_RECORDING.read_bytes()
    path = tmp_path / "long.mcap"
    # The first record after the magic is the header: its length field is bytes 9 to 17.
    path.write_bytes(good[:9] + (1 << 62).to_bytes(8, "little") + good[17:])
    with pytest.raises(FileFormatError, match=f"of {1 << 62} bytes, only {len(good) - 17} left"):
        read_recording(path)


def copy_recording(source: Path, target: Path, compression: CompressionType) -> Path:
    """``source`` written again by mcap's own writer with another compression (vmci's writer uses zstd)."""
    with source.open("rb") as file, target.open("wb") as out:
        writer = Writer(out, compression=compression, chunk_size=256 << 10)
        writer.start(profile="vmci", library="copy")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(file).iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0), channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        writer.finish()
    return target


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.NONE], ids=["lz4", "none"])
def test_recordings_of_other_writers_read_as_before(tmp_path: Path, compression: CompressionType) -> None:
    recording, labels = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=2), seed=1)
    source = tmp_path / "source.mcap"
    write_demonstration(source, recording, labels, rig="lab-a", demo="demo", foxglove_channels=True)
    copy = read_recording(copy_recording(source, tmp_path / "copy.mcap", compression))
    original = read_recording(source)
    assert not copy.truncated and copy.views == original.views > 0 and len(copy.frames()) == len(recording.time_s)
    assert list(map(repr, copy.messages)) == list(map(repr, original.messages))  # repr: NaN equals NaN


@pytest.mark.parametrize("rig", ["a//b", "*", "lab/a"])
def test_a_recording_whose_rig_is_no_key_chunk_is_refused_before_replaying(tmp_path: Path, rig: str) -> None:
    """``a//b`` gave a Zenoh key traceback (exit 1); ``*`` would publish on every rig's keys."""
    recording, labels = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=2), seed=1)
    path = tmp_path / "rig.mcap"
    write_demonstration(path, recording, labels, rig=rig, demo="demo")
    refused_in_one_line(vmci("replay", "--wait", "1", "--connect", free_loopback_endpoint(), str(path)),
                        "rig.mcap", f"rig {rig!r} is not a rig name")
    good = tmp_path / "good.mcap"
    write_demonstration(good, recording, labels, rig="lab-a", demo="demo")
    refused_in_one_line(vmci("replay", "--rig", rig, str(good)), f"--rig {rig!r} is not a rig name")


# --- QTM TSV exports -----------------------------------------------------------------------------------------

def test_blank_lines_in_a_tsv_export_cost_nothing(tmp_path: Path) -> None:
    """Values were allocated for every line before the rows were read: 100 MB of blank lines asked for
    32 GiB. Here 1000 markers and 2 MB of blank lines (48 GB that way); read, it is two frames."""
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=2), seed=1)
    hand = recording.marker(HAND_MARKER)[:2]
    path = tmp_path / "blank.tsv"
    write_tsv(path, QtmRecording(recording.frame_numbers[:2], recording.time_s[:2],
                                 {f"m{i}": hand for i in range(1000)}, recording.rate_hz))
    lines = path.read_text().split("\n")
    path.write_text("\n".join(lines[:HEADER_LINES + 1]) + "\n" * (2 << 20) + "\n".join(lines[HEADER_LINES + 1:]))
    result = read(tmp_path, "tsv", path)
    assert result.returncode == 0 and result.stdout.strip() == "2", result.stderr[-2000:]


def test_a_tsv_export_over_the_cap_is_refused_by_its_size(tmp_path: Path) -> None:
    path = tmp_path / "huge.tsv"
    with path.open("wb") as file:
        file.truncate(MAX_TSV_BYTES + 1)  # sparse: no disk, but 1 GiB of NULs to a reader that reads it whole
    result = read(tmp_path, "tsv", path)
    assert result.returncode == 2 and f"{MAX_TSV_BYTES + 1} bytes, more than the" in result.stderr, result.stderr


def test_a_line_over_the_cap_is_refused_by_its_length(tmp_path: Path) -> None:
    path = tmp_path / "long.tsv"
    path.write_text("NO_OF_FRAMES\t" + "1" * (2 << 20) + "\n")
    with pytest.raises(FileFormatError, match="line of more than") as refused:
        read_tsv(path)
    assert refused.value.line == 1


# --- What every command reads: FIFOs, devices, sizes ---------------------------------------------------------

@pytest.fixture
def demo(tmp_path: Path) -> Path:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=2), seed=1)
    tsv = tmp_path / "demo.tsv"
    write_tsv(tsv, recording)
    return tsv


def fifo(path: Path) -> str:
    os.mkfifo(path)
    return str(path)


def sparse(path: Path, size: int) -> str:
    with path.open("wb") as file:
        file.truncate(size)
    return str(path)


def text(path: Path, content: str) -> str:
    path.write_text(content)
    return str(path)


HOSTILE: dict[str, Callable[[Path, str], tuple[list[str], str]]] = {
    # Each makes its file in the folder and gives the command line (the demo TSV given) and what its error says.
    "mcap FIFO": lambda d, _: (["replay", fifo(d / "r.mcap")], "r.mcap: not a regular file but a FIFO"),
    "tsv FIFO": lambda d, _: (["import", fifo(d / "t.tsv"), "-o", str(d / "o.mcap")], "t.tsv: not a regular"),
    "labels FIFO": lambda d, tsv: (fifo(d / "demo_manually_segmented.json") and ["evaluate", tsv],
                                   "demo_manually_segmented.json: not a regular file but a FIFO"),
    "gallery FIFO": lambda d, tsv: (["evaluate", "--gallery", fifo(d / "g.json"), tsv], "g.json: not a regular"),
    "gallery /dev/zero": lambda d, tsv: (["evaluate", "--gallery", "/dev/zero", tsv], "but a character device"),
    "report /dev/zero": lambda d, tsv: (["evaluate", "--table", "--reuse", "/dev/zero", tsv], "a character device"),
    "report of another shape": lambda d, tsv: (["evaluate", "--table", "--reuse", text(d / "r.json", "[1]"), tsv],
                                               "r.json: not a report of `vmci evaluate --json`"),
    "config FIFO": lambda d, _: (["serve", "--config", fifo(d / "s.toml")], "s.toml: not a regular file but a FIFO"),
    "config /dev/zero": lambda d, _: (["serve", "--config", "/dev/zero"], "but a character device"),
    "config with a 5000-digit integer": lambda d, _: (
        ["serve", "--config", text(d / "s.toml", f"max_rigs = {'9' * 5000}\n")],
        "s.toml: invalid TOML: an integer of more than 4300 digits"),
    "zenoh config FIFO": lambda d, _: (["serve", "--zenoh-config", fifo(d / "z.json5")], "z.json5: not a regular"),
    "zenoh config /dev/zero": lambda d, _: (["serve", "--zenoh-config", "/dev/zero"], "but a character device"),
    "zenoh config of 2 GiB": lambda d, _: (["serve", "--zenoh-config", sparse(d / "z.json5", 2 << 30)],
                                           "z.json5: 2147483648 bytes, more than the 1048576"),
    "zenoh config nested 40 000 deep": lambda d, _: (
        ["serve", "--zenoh-config", text(d / "z.json5", "{a:" * 40_000 + "1" + "}" * 40_000)],
        f"z.json5: nested more than {MAX_ZENOH_CONFIG_DEPTH} levels deep"),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_every_command_refuses_a_hostile_file_in_one_line(tmp_path: Path, demo: Path, case: str) -> None:
    """Before: a FIFO hung the command forever, ``--zenoh-config /dev/zero`` took 24 GB in 20 s (a 200 MB file
    12.8 GB), one nested 40 000 deep killed ``vmci serve`` (SIGSEGV), ``/dev/zero`` as a gallery or report was
    read without end, a report of another shape and a 5000-digit integer were tracebacks (exit 1)."""
    arguments, says = HOSTILE[case](tmp_path, str(demo))
    refused_in_one_line(vmci(*arguments, cwd=tmp_path), says)


def test_integers_too_long_to_convert_are_file_format_errors(tmp_path: Path) -> None:
    labels = tmp_path / "labels.json"
    labels.write_text(f'[{{"start index": {"1" * 5000}, "end index": 2, "label": "x"}}]')
    with pytest.raises(FileFormatError, match="labels.json: invalid JSON: an integer of more than 4300 digits"):
        read_labels(labels)
    config = tmp_path / "serve.json"
    config.write_text(json.dumps({"max_rigs": 1}).replace("1", "1" * 5000))
    with pytest.raises(FileFormatError, match="serve.json: invalid JSON: an integer of more than 4300 digits"):
        load_config(config)


def test_a_zenoh_config_file_is_json5_read_from_its_text(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    # Brackets in strings and comments are no nesting; Zenoh's parser reads the rest.
    path.write_text("// {[{[\n{mode: 'client', /* [[[[ */ connect: {endpoints: [\"tcp/127.0.0.1:1\"]}, "
                    "metadata: {name: '" + "[" * 100 + "'}}")
    config = read_zenoh_config(path)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    yaml = tmp_path / "zenoh.yaml"
    yaml.write_text("mode: client\n")
    with pytest.raises(ZenohConfigError, match="zenoh.yaml: a Zenoh configuration file is read as JSON5"):
        read_zenoh_config(yaml)
