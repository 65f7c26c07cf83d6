"""The secured deployment of docs/multi-host.md on loopback, with real certificates made here: a router with
TLS, user/password authentication and access control, the segmenter, a bridge and a controller as clients
configured by Zenoh configuration files (``--zenoh-config``). A session without the credentials cannot get a
frame accepted or an event delivered; one with a controller's credentials cannot publish frames or segments."""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from service_helpers import UNPACED, running, subscribed, until
from vmci_services.programs.serve import SegmenterService
from vmci_services.transport.session_errors import SessionOpenError, ZenohConfigError
from vmci_services.transport.zenoh_config import free_loopback_endpoint, open_session, session_config, zenoh_config_path
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.io.recording.reader import DEFAULT_RECORDING
from vmci_stream.service.config import ServiceConfig
from vmci_stream.sim.simulate import SimulationParams, simulate_demonstration
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.frames import decode_marker, encode_frame_values
from vmci_stream.wire.messages import EndOfStream, SegmentEvent, StreamStarted, decode_message, encode_message

PASSWORDS = {"bridge": "bridge-secret", "segmenter": "segmenter-secret", "controller": "controller-secret"}
PROBE_KEY = "test/probe"
RATE_HZ = 60.0


def _openssl(*args: str, cwd: Path) -> None:
    assert shutil.which("openssl"), "the secured-deployment test makes its certificates with the openssl command"
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(directory: Path) -> None:
    """A self-signed test CA and the router's certificate for localhost, as docs/multi-host.md makes them."""
    curve = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *curve, "-keyout", "ca.key", "-out", "ca.pem", "-days", "1", "-subj", "/CN=vmci test CA",
             cwd=directory)
    _openssl("req", *curve, "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost", cwd=directory)
    (directory / "router.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                          "extendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "router.pem", "-days", "1", "-extfile", "router.ext", cwd=directory)


def router_config(directory: Path, endpoint: str) -> Path:
    """The router of the secured deployment: only the bridge may publish frames and labels, only the
    segmenter segments and metrics; every authenticated user may subscribe and receive."""
    (directory / "credentials.txt").write_text("".join(f"{user}:{pw}\n" for user, pw in PASSWORDS.items()))
    config = {
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(directory / "ca.pem"),
                             "listen_private_key": str(directory / "router.key"),
                             "listen_certificate": str(directory / "router.pem")}},
            "auth": {"usrpwd": {"dictionary_file": str(directory / "credentials.txt")}},
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {"id": "publish-frames", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                 "key_exprs": ["vmci/*/frames", "vmci/*/labels"]},
                {"id": "publish-segments", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                 "key_exprs": ["vmci/*/segments", "vmci/*/metrics"]},
                {"id": "receive", "messages": ["put"], "flows": ["egress"], "permission": "allow",
                 "key_exprs": ["vmci/**"]},
                {"id": "subscribe", "messages": ["declare_subscriber"], "flows": ["ingress", "egress"],
                 "permission": "allow", "key_exprs": ["vmci/**"]},
                # The test's own probe, outside vmci/**: it follows the intruder's puts through the router.
                {"id": "probe", "messages": ["put", "declare_subscriber"], "flows": ["ingress", "egress"],
                 "permission": "allow", "key_exprs": [PROBE_KEY]},
            ],
            "subjects": [{"id": "bridge", "usernames": ["bridge"]}, {"id": "segmenter", "usernames": ["segmenter"]},
                         {"id": "anyone", "usernames": list(PASSWORDS)}],
            "policies": [{"rules": ["publish-frames"], "subjects": ["bridge"]},
                         {"rules": ["publish-segments"], "subjects": ["segmenter"]},
                         {"rules": ["receive", "subscribe", "probe"], "subjects": ["anyone"]}],
        },
    }
    path = directory / "router.json5"
    path.write_text(json.dumps(config, indent=1))
    return path


def client_config(directory: Path, user: str | None, password: str | None = None) -> Path:
    """A client of the secured router: the test CA to check the router's certificate, and a user/password."""
    config: dict[str, object] = {"transport": {"link": {"tls": {"root_ca_certificate": str(directory / "ca.pem")}}}}
    if user is not None:
        config["transport"]["auth"] = {"usrpwd": {"user": user, "password": password or PASSWORDS[user]}}  # type: ignore[index]
    path = directory / f"{user or 'anonymous'}-{password or 'right'}.json5"
    path.write_text(json.dumps(config))
    return path


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    make_certificates(tmp_path)
    endpoint = "tls/localhost:" + free_loopback_endpoint().rsplit(":", 1)[1]
    router = open_session(session_config(zenoh_config=router_config(tmp_path, endpoint), explicit=()))
    yield tmp_path, endpoint
    router.close()


def client(directory: Path, endpoint: str, user: str | None, password: str | None = None) -> zenoh.Session:
    return open_session(session_config([], [endpoint], "client", connect_timeout_ms=3000, timestamping=True,
                                       zenoh_config=client_config(directory, user, password),
                                       explicit=("mode", "connect")))


def good_frames(rig: str) -> list[bytes]:
    recording, _ = simulate_demonstration(SimulationParams(rate_hz=RATE_HZ, reaches=3), seed=9)
    hand = recording.marker(HAND_MARKER)
    return [encode_frame_values(rig, int(n), int(round(t * 1e9)), RATE_HZ, (HAND_MARKER,), hand[i].tolist())
            for i, (n, t) in enumerate(zip(recording.frame_numbers, recording.time_s))]


def offline(frames: list[bytes]) -> list[tuple[int, int]]:
    segmenter = StreamSegmenter(SegmenterParams(), source_rate_hz=RATE_HZ)
    points = []
    for payload in frames:
        sample = decode_marker(payload, HAND_MARKER)
        points += segmenter.push(sample.time_ns / 1e9, sample.position_mm)
    return [(p.sample_index, p.segment_start_index) for p in points + segmenter.finish()]


async def test_only_credentialed_sessions_allowed_by_the_access_control_get_frames_in_and_events_out(
    deployment: tuple[Path, str],
) -> None:
    directory, endpoint = deployment
    sessions = []
    try:
        for user, password in ((None, None), ("bridge", "guessed")):
            with pytest.raises(SessionOpenError, match="Unable to connect"):
                sessions.append(client(directory, endpoint, user, password))
        segmenter, bridge, controller, intruder = (client(directory, endpoint, user)
                                                   for user in ("segmenter", "bridge", "controller", "controller"))
        sessions += [segmenter, bridge, controller, intruder]
        loop = asyncio.get_running_loop()
        received: list[object] = []
        controller.declare_subscriber("vmci/**/segments", lambda sample: loop.call_soon_threadsafe(
            received.append, decode_message(sample.payload.to_bytes())))
        service = SegmenterService(segmenter, ServiceConfig(unpaced_rigs=UNPACED, rigs=["*"]))
        frames = good_frames("good")
        probed = threading.Event()
        segmenter.declare_subscriber(PROBE_KEY, lambda _sample: probed.set())
        async with running(service):
            publisher = bridge.declare_publisher("vmci/good/frames", congestion_control=zenoh.CongestionControl.BLOCK)
            await until(lambda: bool(publisher.matching_status.matching), 30)
            await subscribed(intruder, PROBE_KEY)
            # The intruder is authenticated, but the access control lets it publish neither frames (a forged end
            # of stream would split the good stream, a frame of its own would start a rig) nor segments.
            intruder.put("vmci/good/frames", encode_message(EndOfStream(rig="good", frames=1)))
            intruder.put("vmci/evil/frames", good_frames("evil")[0])
            intruder.put("vmci/good/segments", encode_message(StreamStarted(
                rig="good", run_id=1, epoch=7, sequence=99, reason="end_of_stream", first_frame_number=0,
                first_time_ns=0)))
            half = len(frames) // 2
            for payload in frames[:half]:
                publisher.put(payload)
            # The intruder's probe, put after them, goes the same way through the router (one link each way, one
            # priority): once it is at the segmenter, the refused puts would have been there before it, and the
            # service takes them in that order; what the router sends the controller comes in order too.
            intruder.put(PROBE_KEY, b"", congestion_control=zenoh.CongestionControl.BLOCK)
            await until(probed.is_set, 30, what="the intruder's probe at the segmenter")
            for payload in frames[half:]:
                publisher.put(payload)
            publisher.put(encode_message(EndOfStream(rig="good", frames=len(frames))))
            await until(lambda: any(isinstance(m, EndOfStream) for m in received), 30)
        assert set(service.streams) == {"good"}, "the intruder's frames reached the segmenter"
        assert service.streams["good"].frames_in == len(frames) + 1
        assert [m.epoch for m in received if isinstance(m, StreamStarted)] == [0], "the intruder's segments got out"
        events = [(m.sample_index, m.segment_start_index) for m in received if isinstance(m, SegmentEvent)]
        assert events == offline(frames) and len(events) > 3
    finally:
        for session in sessions:
            session.close()


def test_a_broken_zenoh_config_file_is_a_usage_error(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{mode: "peer", listen: {endpoints: [')
    with pytest.raises(ZenohConfigError, match="zenoh.json5"):
        session_config(zenoh_config=path)


def test_a_zenoh_config_file_keeps_our_safe_defaults_where_it_says_nothing(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{transport: {auth: {usrpwd: {user: "bridge", password: "x"}}, shared_memory: {enabled: true}, '
                    'unicast: {accept_timeout: 5000}}, connect: {endpoints: ["tcp/10.0.0.1:7447"]}}')
    config = session_config(["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], zenoh_config=path, explicit=("listen",))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    # Always off: a receiver maps each sender's pool for good (issue 22).
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]  # given: wins over the file
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]  # the file's
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) == 16 << 20
    # Each sample queued in the segmenter keeps its receive buffer: 8 KiB, not Zenoh's 64 KiB (issue 15).
    assert json.loads(config.get_json("transport/link/rx/buffer_size")) == 8192
    assert json.loads(config.get_json("transport/link/tx/batch_size")) == 8192
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "bridge"
    # Idle connections must not lock new sessions out (issue 23): ours where the file says nothing, else the file's.
    assert json.loads(config.get_json("transport/unicast/accept_pending")) == 1000
    assert json.loads(config.get_json("transport/unicast/accept_timeout")) == 5000


def test_every_program_reads_the_zenoh_config_file_from_the_flag_or_zenoh_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text('{mode: "peer", listen: {endpoints: [')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    assert zenoh_config_path(None) == path
    assert zenoh_config_path(tmp_path / "given.json5") == tmp_path / "given.json5"
    # The environment reaches a program started from here: a broken file is a usage error naming it.
    # serve and router build their sessions apart; replay stands for every program that connects.
    for argv in (["serve"], ["router"], ["replay", str(DEFAULT_RECORDING), "--wait", "1"]):
        done = subprocess.run([sys.executable, "-m", "vmci_services.cli", *argv], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 2 and "zenoh.json5" in done.stderr and "Traceback" not in done.stderr, (
            argv, done.stderr)
