"""``vmci drill --attack hostile-files``: files built to exhaust memory, hang or crash their reader (issue 23, item 5),
each given to the ``vmci`` command that reads it, as a subprocess, as a user would.

The files are made here, in a temporary folder: MCAP recordings with zstd and lz4 bombs (mcap's own record
classes, written by its ``RecordBuilder``), a chunk that says it holds a terabyte, FIFOs and ``/dev/zero`` for a
configuration, JSON5 nested 40 000 deep, integers of 5000 digits, a QTM export with 100 MB of blank lines, a
recording whose rig is ``a//b``. For each, the command's exit status, the first line of its stderr, its peak RSS
(``VmHWM``) and its CPU seconds (its rusage, ``os.wait4``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, DataEnd, Footer, Header, McapRecord

from vmci_services.transport.zenoh_config import MAX_ZENOH_CONFIG_BYTES, free_loopback_endpoint
from vmci_stream.bench.drill import HOSTILE_TIMEOUT_S, HostileFileResult, HostileFilesReport
from vmci_stream.io.labels import LabelSegment
from vmci_stream.io.qtm_tsv import HEADER_LINES, QtmRecording, write_tsv
from vmci_stream.io.recording.writer import write_demonstration
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration

MCAP_MAGIC = b"\x89MCAP0\r\n"
BLANK_LINES_BYTES = 100_000_000
"""The blank lines of the hostile QTM export (issue 23: 100 MB of them tried to allocate 32 GiB)."""


def mcap_file(path: Path, *records: McapRecord) -> Path:
    """A real MCAP file of ``records`` between the magic, a header, a data end and a footer."""
    builder = RecordBuilder()
    for record in (Header(profile="vmci", library="hostile"), *records, DataEnd(data_section_crc=0),
                   Footer(summary_start=0, summary_offset_start=0, summary_crc=0)):
        record.write(builder)
    path.write_bytes(MCAP_MAGIC + builder.end() + MCAP_MAGIC)
    return path


def chunk(data: bytes, compression: str, says: int) -> Chunk:
    """A chunk holding ``data`` that says it holds ``says`` bytes once decompressed."""
    return Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0,
                 uncompressed_size=says)


def _zeros(size: int) -> Iterator[bytes]:
    for start in range(0, size, 1 << 20):
        yield bytes(min(1 << 20, size - start))


def zstd_bomb(size: int, *, content_size: bool = True) -> bytes:
    """``size`` zero bytes as one zstd frame (1 GiB is 33 kB), its header saying the size unless told not to."""
    compressor = zstandard.ZstdCompressor(write_content_size=content_size).compressobj(size=size)
    return b"".join(compressor.compress(part) for part in _zeros(size)) + compressor.flush()


def lz4_bomb(size: int) -> bytes:
    """``size`` zero bytes as one lz4 frame whose header says the size (1 GiB is 4.4 MB)."""
    compressor = lz4.frame.LZ4FrameCompressor()
    return (compressor.begin(source_size=size) + b"".join(compressor.compress(part) for part in _zeros(size))
            + compressor.flush())


def _text(path: Path, content: str) -> Path:
    path.write_text(content)
    return path


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def _sparse(path: Path, size: int) -> Path:
    with path.open("wb") as file:
        file.truncate(size)
    return path


def _demo(folder: Path) -> tuple[Path, QtmRecording, list[LabelSegment]]:
    """A small labelled demonstration as a QTM export, and the recording and labels it holds."""
    recording, labels = simulate_demonstration(SimulationParams(rate_hz=20.0, reaches=2), seed=1)
    tsv = folder / "demo.tsv"
    write_tsv(tsv, recording)
    return tsv, recording, labels


Made = tuple[list[str], Path | None]
"""The command line after ``vmci``, and the hostile file (None: not made here)."""


def _replayed(path: Path) -> Made:
    return ["replay", str(path)], path


def _served(option: str, path: Path) -> Made:
    return ["serve", option, str(path)], path


def zstd_315_mb(folder: Path) -> Made:
    return _replayed(mcap_file(folder / "bomb.mcap", chunk(zstd_bomb(315_000_000), "zstd", 315_000_000)))


def zstd_1_1_gb(folder: Path) -> Made:
    return _replayed(mcap_file(folder / "bomb1g.mcap", chunk(zstd_bomb(1_100_000_000), "zstd", 1_100_000_000)))


def terabyte(folder: Path) -> Made:
    data = zstandard.ZstdCompressor(write_content_size=False).compress(b"vmci")
    return _replayed(mcap_file(folder / "terabyte.mcap", chunk(data, "zstd", 1 << 40)))


def zstd_liar(folder: Path) -> Made:
    bomb = zstd_bomb(1 << 30)
    return _replayed(mcap_file(folder / "liar.mcap", chunk(bomb, "zstd", len(bomb))))


def lz4_liar(folder: Path) -> Made:
    bomb = lz4_bomb(1 << 30)
    return _replayed(mcap_file(folder / "liar4.mcap", chunk(bomb, "lz4", len(bomb))))


def dev_zero(folder: Path) -> Made:
    return ["serve", "--zenoh-config", "/dev/zero"], None


def big_json5(folder: Path) -> Made:
    return _served("--zenoh-config", _sparse(folder / "big.json5", 200_000_000))


def deep_json5(folder: Path) -> Made:
    return _served("--zenoh-config", _text(folder / "deep.json5", "{a:" * 40_000 + "1" + "}" * 40_000))


def fifo_zenoh_config(folder: Path) -> Made:
    return _served("--zenoh-config", _fifo(folder / "zenoh.json5"))


def fifo_config(folder: Path) -> Made:
    return _served("--config", _fifo(folder / "serve.toml"))


def digits_in_config(folder: Path) -> Made:
    return _served("--config", _text(folder / "digits.toml", f"max_rigs = {'9' * 5000}\n"))


def digits_in_labels(folder: Path) -> Made:
    tsv, _, _ = _demo(folder)
    labels = _text(folder / "demo_manually_segmented.json",
                   f'[{{"start index": {"1" * 5000}, "end index": 2, "label": "x"}}]')
    return ["evaluate", str(tsv)], labels


def blank_lines(folder: Path) -> Made:
    tsv, _, _ = _demo(folder)
    lines = tsv.read_text().split("\n")
    path = folder / "blank.tsv"
    with path.open("w") as file:
        file.write("\n".join(lines[:HEADER_LINES + 1]))
        for _ in range(BLANK_LINES_BYTES // (1 << 20)):
            file.write("\n" * (1 << 20))
        file.write("\n".join(lines[HEADER_LINES + 1:]))
    return ["import", str(path), "-o", str(folder / "blank.mcap")], path


def rig_a_b(folder: Path) -> Made:
    _, recording, labels = _demo(folder)
    path = folder / "rig.mcap"
    write_demonstration(path, recording, labels, rig="a//b", demo="demo")
    return ["replay", "--wait", "1", "--connect", free_loopback_endpoint(), str(path)], path


Case = tuple[str, Callable[[Path], Made], int, str]
"""(the file in words, what makes it in a folder, the exit status the command must give, what its one line of
stderr must say)."""

CASES: list[Case] = [
    ("MCAP, a zstd chunk of 315 MB of zeros that says so", zstd_315_mb, 2, "says it holds 315000000"),
    ("MCAP, a zstd chunk of 1.1 GB of zeros that says so", zstd_1_1_gb, 2, "says it holds 1100000000"),
    ("MCAP, a zstd chunk that says it holds 1 TB", terabyte, 2, "says it holds 1099511627776"),
    ("MCAP, a zstd frame of 1 GiB in a chunk that says its own size", zstd_liar, 2, "holds more than the"),
    ("MCAP, an lz4 frame of 1 GiB in a chunk that says its own size", lz4_liar, 2, "holds more than the"),
    ("/dev/zero as vmci serve --zenoh-config", dev_zero, 2, "not a regular file but a character device"),
    ("a 200 MB Zenoh configuration", big_json5, 2, f"more than the {MAX_ZENOH_CONFIG_BYTES}"),
    ("JSON5 nested 40 000 deep as vmci serve --zenoh-config", deep_json5, 2, "nested more than"),
    ("a FIFO as vmci serve --zenoh-config", fifo_zenoh_config, 2, "not a regular file but a FIFO"),
    ("a FIFO as vmci serve --config", fifo_config, 2, "not a regular file but a FIFO"),
    ("a 5000-digit integer in a serve configuration", digits_in_config, 2, "an integer of more than 4300 digits"),
    ("a 5000-digit integer in a label file (vmci evaluate)", digits_in_labels, 2,
     "an integer of more than 4300 digits"),
    ("a QTM export with 100 MB of blank lines (vmci import)", blank_lines, 0, ""),
    ("a recording whose rig is a//b (vmci replay)", rig_a_b, 2, "the recording's rig 'a//b' is not a rig name"),
]


def _high_water_bytes(pid: int) -> int:
    """The peak RSS of process ``pid`` so far (``VmHWM``; 0 once it has exited)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _run(arguments: list[str], folder: Path) -> tuple[int, str, int, float, float]:
    """``vmci ARGUMENTS`` in ``folder``: (exit status, stderr, peak RSS bytes, CPU seconds, wall seconds).

    The peak RSS is the child's ``VmHWM``, read every 2 ms until it exits: its rusage's ``ru_maxrss`` is no use,
    since Linux counts in it the memory of the process it was forked from (this one) before its exec."""
    errors = folder / "stderr.txt"
    started = time.perf_counter()
    with errors.open("wb") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", *arguments], stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=stderr, cwd=folder)
    deadline = time.monotonic() + HOSTILE_TIMEOUT_S
    peak = 0
    while True:
        pid, status, usage = os.wait4(process.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() > deadline:
            process.kill()
            pid, status, usage = os.wait4(process.pid, 0)
            break
        peak = max(peak, _high_water_bytes(process.pid))
        time.sleep(0.002)
    process.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait for it again
    return (process.returncode, errors.read_text(errors="replace"), peak, usage.ru_utime + usage.ru_stime,
            time.perf_counter() - started)


def run_hostile_files(*, workdir: Path) -> HostileFilesReport:
    """Every case of :data:`CASES`, one after the other, each in a folder of its own under ``workdir``."""
    started_at = time.perf_counter()
    results = []
    for number, (case, make, expected_exit, says) in enumerate(CASES):
        folder = workdir / f"case{number}"
        folder.mkdir()
        arguments, path = make(folder)
        print(f"drill: {case}", file=sys.stderr, flush=True)
        exit_code, stderr, rss, cpu, wall = _run(arguments, folder)
        lines = stderr.replace(f"{folder}/", "").strip().splitlines()  # the file's name alone, as in `command`
        size = path.stat().st_size if path is not None and path.is_file() else -1
        command = " ".join(["vmci", *(Path(a).name if a.startswith(str(workdir)) else a for a in arguments)])
        results.append(HostileFileResult(
            case=case, file_bytes=size, command=command, exit_code=exit_code, expected_exit=expected_exit,
            stderr_lines=len(lines), first_stderr_line=lines[0] if lines else "", says=says, peak_rss_bytes=rss,
            cpu_s=cpu, wall_s=wall))
    return HostileFilesReport(files=results, wall_s=time.perf_counter() - started_at)
