"""``vmci view`` against a flood of fresh rig names (issue 23, item 6): rigs taken on as ``vmci serve`` takes them
(a cap and an admission rate, junk and another rig's messages taking no place), forgotten when silent; one
advertisement per client whatever the rigs; a clean exit on SIGTERM under the flood. Watched with the WebSocket
client written from the protocol's spec (``vmci_services.harness.foxglove_client``)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from service_helpers import LoopbackSessions, wait_for
from vmci_services.harness.foxglove_client import FoxgloveWatcher
from vmci_services.programs.view import Relay, channel_specs, topic
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import encode_frame_values

pytest.importorskip("foxglove")
HAND_SPEED = topic("hand_speed")


def frames(rig: str, first: int = 0, count: int = 2) -> bytes:
    """``count`` 500 Hz frames of ``rig`` in one payload: two give a hand speed, so the client can name the rig."""
    return b"".join(encode_frame_values(rig, k, k * 2_000_000, 500.0, (HAND_MARKER,), [float(k), 0.0, 0.0])
                    for k in range(first, first + count))


@pytest.fixture
def start_view(endpoint: str, unused_tcp_port: int) -> Iterator[Callable[..., subprocess.Popen[str]]]:
    """``start_view(*options)``: ``vmci view`` as a user starts it, on ``unused_tcp_port``, connected to
    ``endpoint`` (the test's session listens there); killed after the test if still running."""
    started: list[subprocess.Popen[str]] = []

    def start(*options: str) -> subprocess.Popen[str]:
        process = subprocess.Popen([sys.executable, "-m", "vmci_services.cli", "view", "--port", str(unused_tcp_port),
                                    "--connect", endpoint, *options], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        started.append(process)
        line = process.stdout.readline()  # type: ignore[union-attr]
        assert f"on ws://127.0.0.1:{unused_tcp_port}" in line, f"vmci view did not start: {line!r}"
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=60)


def watcher(port: int) -> FoxgloveWatcher:
    client = FoxgloveWatcher(f"ws://127.0.0.1:{port}")
    client.start(30)
    wait_for(lambda: client.advertisements >= 1, 30, "the view's advertisement")
    return client


class GoodRig:
    """A rig shown before and after a flood: its frames go on where the last ones ended."""

    def __init__(self, source: zenoh.Session, client: FoxgloveWatcher) -> None:
        self.source, self.client, self.sent = source, client, 0

    def shown(self) -> None:
        """Send its next frames until the client shows them: the protocol acknowledges no subscription, and what
        the view relays before a client's subscription reached it is not sent to that client."""
        before = self.client.counts()[(HAND_SPEED, "good")]

        def arrived() -> bool:
            if self.client.counts()[(HAND_SPEED, "good")] > before:
                return True
            self.source.put("vmci/good/frames", frames("good", self.sent),
                            congestion_control=zenoh.CongestionControl.BLOCK)
            self.sent += 2
            time.sleep(0.2)  # a pace for the sends; the wait is on the client's count
            return False

        wait_for(arrived, 60, "the good rig's hand speed at the client")


def matched(session: zenoh.Session, key: str) -> None:
    probe = session.declare_publisher(key)
    try:
        wait_for(lambda: bool(probe.matching_status.matching), 30, f"the view's subscription to {key}")
    finally:
        probe.undeclare()


def test_a_flood_of_fresh_rig_names_then_sigterm_and_the_view_exits_cleanly(
        sessions: LoopbackSessions, endpoint: str, unused_tcp_port: int,
        start_view: Callable[..., subprocess.Popen[str]]) -> None:
    """20,000 fresh names as fast as they go, SIGTERM at once: before, the samples queued without bound between
    Zenoh's thread and the view's callback thread, and the view did not exit within 15 s of SIGTERM."""
    source = sessions([endpoint])
    view = start_view()
    client = watcher(unused_tcp_port)
    matched(source, "vmci/probe/frames")
    for number in range(20_000):
        source.put(f"vmci/fresh{number}/frames", frames(f"fresh{number}"))
    view.send_signal(signal.SIGTERM)
    _, errors = view.communicate(timeout=120)  # generous: the assertion is about how it exits, not how soon
    client.close()
    assert view.returncode == 0, errors[-3000:]
    assert "Traceback" not in errors, errors[-3000:]


def test_the_view_shows_at_most_max_rigs_and_each_client_gets_one_advertisement(
        sessions: LoopbackSessions, endpoint: str, unused_tcp_port: int,
        start_view: Callable[..., subprocess.Popen[str]]) -> None:
    """Before, every rig name was shown (the scene, the speed and the log of 20,000 rigs to every client); with a
    channel per rig, 25,813 channels were advertised. Now the rigs shown are capped, the rig taken on first is
    shown throughout, and one advertisement of the view's fixed channels is all a client gets."""
    source = sessions([endpoint])
    start_view("--max-rigs", "8", "--new-rigs-per-s", "1000")
    client = watcher(unused_tcp_port)
    first_advertisement = client.advertisement_bytes
    matched(source, "vmci/probe/frames")
    good = GoodRig(source, client)
    good.shown()
    for number in range(2000):
        source.put(f"vmci/fresh{number}/frames", frames(f"fresh{number}"),
                   congestion_control=zenoh.CongestionControl.BLOCK)
    good.shown()
    shown = client.rigs(HAND_SPEED)
    client.close()
    assert len(shown) == 8 and "good" in shown, sorted(shown)
    assert client.advertisements == 1 and client.advertised_channels == len(channel_specs())
    assert client.advertisement_bytes == first_advertisement


class Logged:
    """A stand-in for the live channels that keeps what is logged on each topic (the view's sink)."""

    def __init__(self) -> None:
        self.logged: dict[str, int] = {}

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self.logged[topic] = self.logged.get(topic, 0) + 1

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time_ns: int) -> None:
        self.log(topic, data, log_time_ns)


def relay(**options: float) -> tuple[Relay, Logged]:
    sink = Logged()
    return Relay(sink, **options), sink  # type: ignore[arg-type]


def test_junk_wildcards_and_another_rigs_messages_take_no_place() -> None:
    shown, sink = relay(max_rigs=2, new_rigs_per_s=1000.0)
    for number in range(100):
        shown.handle(f"vmci/junk{number}/frames", b"\x00", 0)
        shown.handle(f"vmci/other{number}/frames", frames("not-other"), 0)
    shown.handle("vmci/*/frames", frames("*"), 0)
    assert shown.rigs == [] and not sink.logged
    assert shown.skipped == {"wrong_type": 100, "rig_mismatch": 100} and shown.refused == {"not_literal_rig": 1}
    for name in ("a", "b", "c"):
        shown.handle(f"vmci/{name}/frames", frames(name), 0)
    assert shown.rigs == ["a", "b"] and shown.refused["too_many_rigs"] == 1


def test_new_rigs_are_taken_on_at_a_bounded_rate_and_silent_ones_forgotten() -> None:
    shown, _ = relay(max_rigs=1000, new_rigs_per_s=5.0, forget_after_s=10.0)
    started = time.monotonic()
    for number in range(100):
        shown.handle(f"vmci/r{number}/frames", frames(f"r{number}"), 0)
    assert 5 <= len(shown.rigs) <= 5 + 5 * (time.monotonic() - started)
    assert shown.refused["admission_limited"] == 100 - len(shown.rigs)
    shown.forget_silent_rigs(time.monotonic() + 11.0)
    assert shown.rigs == [] and shown.forgotten >= 5 and not shown._view.rigs
