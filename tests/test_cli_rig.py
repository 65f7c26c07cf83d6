"""Your own rig from the command line, run as a user runs it: ``--hand-marker`` where a marker is chosen (a
missing one named with the markers there are), a ``--log-level`` before the command as after it, and the
libraries' debug logs kept quiet unless ``--log-level-all`` asks for them."""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
from pathlib import Path

import pytest

from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import StreamStarted, decode_message

from service_helpers import Lines, LoopbackSessions, subscribed, until

OWN_DEBUG = re.compile(r"^\S+ \S+ DEBUG vmci\.cli: vmci evaluate ", re.MULTILINE)
THIRD_PARTY = re.compile(r"^\S+ \S+ DEBUG (matplotlib|PIL|asyncio)", re.MULTILINE)
MARKERS = "'Back left', 'Back right', 'Back top', 'Box back', 'Box left', 'Elbow', 'Hand left', 'Hand right', " \
          "'Hand top', 'Index', 'Middle', 'Shoulder', 'Thumb'"


def vmci(*arguments: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vmci_services.cli", *arguments], capture_output=True, text=True,
                          timeout=120, cwd=cwd, check=False)


@pytest.fixture
def figure_run(dataset_dir: Path, tmp_path: Path) -> list[str]:
    """A short evaluation that draws a figure with matplotlib (whose font search logs hundreds of debug lines)."""
    return ["--method", "bparhmm", "--bparhmm-iterations", "2", "--chains", "1", "--traces", str(tmp_path / "t.png"),
            str(dataset_dir / "subject1_run1.tsv")]


def test_log_level_before_the_command_sets_vmci_loggers_and_leaves_the_libraries_at_warning(
        figure_run: list[str]) -> None:
    for arguments in (["--log-level", "debug", "evaluate", *figure_run], ["evaluate", *figure_run, "--log-level=debug"],
                      ["--log-level=debug", "evaluate", *figure_run]):
        result = vmci(*arguments)
        assert result.returncode == 0, (arguments, result.stderr[-2000:])
        assert OWN_DEBUG.search(result.stderr), (arguments, result.stderr[-2000:])
        assert not THIRD_PARTY.search(result.stderr), (arguments, THIRD_PARTY.findall(result.stderr)[:5])


def test_log_level_all_lets_every_logger_through_and_after_the_command_wins(figure_run: list[str]) -> None:
    everything = vmci("--log-level-all", "debug", "evaluate", *figure_run)
    assert everything.returncode == 0, everything.stderr[-2000:]
    assert OWN_DEBUG.search(everything.stderr) and "DEBUG matplotlib" in everything.stderr
    # Libraries at debug, vmci's own at warning: --log-level sets ours whatever --log-level-all says.
    ours_quiet = vmci("--log-level-all", "debug", "evaluate", *figure_run, "--log-level", "warning")
    assert "DEBUG matplotlib" in ours_quiet.stderr and not OWN_DEBUG.search(ours_quiet.stderr)
    # The command's own option wins over the one before it.
    after_wins = vmci("--log-level", "debug", "evaluate", *figure_run, "--log-level", "info")
    assert after_wins.returncode == 0 and not OWN_DEBUG.search(after_wins.stderr)


def test_a_bad_global_option_is_a_usage_error() -> None:
    for arguments in (["--log-level", "loud", "evaluate"], ["--log-level"], ["--log-level", "debug"],
                      ["--log-level-all", "debug", "nonsense"]):
        result = vmci(*arguments)
        assert result.returncode == 2 and result.stdout == "", arguments
        assert "usage: vmci" in result.stderr, arguments
    assert "invalid choice: 'loud'" in vmci("--log-level", "loud", "evaluate").stderr
    assert "--log-level-all" in vmci("--help").stdout


@pytest.mark.parametrize("command", ["evaluate", "gallery", "import"])
def test_a_hand_marker_the_file_lacks_is_refused_naming_the_markers_it_has(
        command: str, dataset_dir: Path, tmp_path: Path) -> None:
    output = {"gallery": ["-o", str(tmp_path / "g.json")], "import": ["-o", str(tmp_path / "x.mcap")]}.get(command, [])
    result = vmci(command, str(dataset_dir / "subject1_run1.tsv"), *output, "--hand-marker", "Wrist")
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == f"vmci {command}: no marker 'Wrist'; markers are [{MARKERS}]\n"
    assert not (tmp_path / "x.mcap").exists()


def test_evaluate_and_gallery_segment_the_hand_marker_given(dataset_dir: Path, tmp_path: Path) -> None:
    demo = str(dataset_dir / "subject1_run1.tsv")
    default = vmci("evaluate", demo, "--json", "-")
    thumb = vmci("evaluate", demo, "--json", "-", "--hand-marker", "Thumb")
    assert default.returncode == thumb.returncode == 0
    assert '"hand_marker": "Thumb"' in thumb.stdout and '"hand_marker": "Hand top"' in default.stdout
    assert vmci("gallery", demo, "-o", str(tmp_path / "g.json"), "--hand-marker", "Thumb").returncode == 0


async def test_serve_segments_the_hand_marker_given_and_names_the_markers_a_frame_has_without_it(
        endpoint: str, sessions: LoopbackSessions) -> None:
    serve = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", "serve", "--rig", "own", "--unpaced-rig",
                              "own", "--listen", endpoint, "--hand-marker", "Wrist"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lines = Lines(serve.stderr)  # type: ignore[arg-type]
        await asyncio.to_thread(lines.wait_for, "segmenting vmci/own/frames", 30)
        client = sessions(connect=[endpoint])
        started: list[StreamStarted] = []
        loop = asyncio.get_running_loop()

        def received(sample: object) -> None:
            message = decode_message(sample.payload.to_bytes())  # type: ignore[attr-defined]
            if isinstance(message, StreamStarted):
                loop.call_soon_threadsafe(started.append, message)

        client.declare_subscriber("vmci/own/segments", received)
        await subscribed(client, "vmci/own/frames")
        # A frame of a rig that calls the hand something else: refused, and the log says what it has.
        client.put("vmci/own/frames", encode_frame_values("own", 1, 1_000_000, 250.0, (HAND_MARKER, "Elbow"),
                                                          [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
        refused = await asyncio.to_thread(lines.wait_for, "missing_marker", 30)
        assert "no marker 'Wrist' in frame 1; markers are ['Hand top', 'Elbow']" in refused
        # With the marker, the stream starts.
        for number in range(2, 12):
            client.put("vmci/own/frames", encode_frame_values("own", number, number * 4_000_000, 250.0,
                                                              ("Wrist", "Elbow"), [float(number), 2.0, 3.0] * 2))
        await until(lambda: len(started) == 1, 30, what="the stream of the Wrist marker to start")
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    assert serve.returncode == 0
