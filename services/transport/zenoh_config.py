"""Zenoh session configuration: loopback-only by default, never the scouting default config."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import socket
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Literal

import zenoh

from vmci_services.transport.session_errors import SessionOpenError, ZenohConfigError
from vmci_stream.errors import FileFormatError
from vmci_stream.io.files import json5_nested_deeper_than, read_regular_file
from vmci_stream.wire.endpoints import DEFAULT_ENDPOINT
from vmci_stream.wire.frames import BATCH_HOLD_S
from vmci_stream.wire.keys import RECORDERS

ZENOH_CONFIG_ENV = "ZENOH_CONFIG"
"""The environment variable Zenoh's own tools read a configuration file's path from; every vmci program
reads it too when ``--zenoh-config`` is not given."""

MAX_MESSAGE_BYTES = 16 << 20
"""The largest message a session takes in unless its configuration file says otherwise (Zenoh's own default
is 1 GiB: one 100 MB payload would be reassembled and copied before anything can refuse it). Frames are
about 100 bytes and every other message at most 1 MiB (``vmci_stream.wire.messages.MAX_MESSAGE_BYTES``)."""

BATCH_BYTES = 8192
"""Largest batch a link carries (negotiated down to the smaller side's) and the receive buffer per batch,
unless the configuration file says otherwise. Zenoh's default is 64 KiB, and every sample waiting in the
segmenter's queue keeps the whole receive buffer it arrived in: 10 000 payloads of a flood grew the service by
49 MiB that it never returned (8.5 MiB with 8 KiB). 8 KiB still holds 80 frames, more than 50 rigs at 500 Hz
put in Zenoh's 1 ms batching window."""

MAX_ZENOH_CONFIG_BYTES = 1 << 20
"""The largest Zenoh configuration file read: those of the secured deployment (docs/multi-host.md) are under
1 kB; read whole, ``/dev/zero`` took 24 GB in 20 s and a 200 MB file 12.8 GB."""

MAX_ZENOH_CONFIG_DEPTH = 32
"""The deepest nesting of objects and arrays read in a Zenoh configuration file: Zenoh's settings nest a few
levels (``access_control.rules[].key_exprs[]``), and its JSON5 parser recurses once per level without a limit
(a file nested 40 000 deep, 240 kB, killed ``vmci serve`` with SIGSEGV)."""

ACCEPT_LIMITS: dict[str, int] = {"transport/unicast/accept_pending": 1000, "transport/unicast/accept_timeout": 2000}
"""How many connections a listening session holds that have not finished Zenoh's handshake, and how long it
waits for one to finish (ms), unless the configuration file says otherwise. Past ``accept_pending`` Zenoh
closes every new connection at once, before any authentication: with its defaults (100 for 10 s) anyone who
reaches the port and keeps 120 idle TCP connections open, reopening those dropped, let 0 of 7 new sessions join
``vmci serve`` (``vmci drill --idle-connections 120``; 7 of 7 with ours, up to 900). A pending connection costs
the service about 12 KiB and a file descriptor (900 took 11 MB), so 1000 stays under the usual limit of 1024
open files. A loopback handshake takes milliseconds; 2 s leaves a slow network's round trips a wide margin and
drops an idle connection five times sooner (docs/multi-host.md, "Accept limits")."""

_NOT_SET = zenoh.Config()
"""What Zenoh puts where a configuration leaves a setting out: a file's value equal to it counts as unset."""


def _zenoh_message(error: Exception) -> str:
    # Zenoh appends the Rust source location of every cause (" at /root/.cargo/.../lib.rs:62."): not for users.
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(error)).strip()


def zenoh_config_path(given: str | Path | None) -> Path | None:
    """``--zenoh-config`` if given, else the file ``$ZENOH_CONFIG`` names, else None."""
    if given:
        return Path(given)
    from_env = os.environ.get(ZENOH_CONFIG_ENV)
    return Path(from_env) if from_env else None


def session_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
    connect_timeout_ms: int | None = None,
    timestamping: bool = False,
    *,
    zenoh_config: str | Path | None = None,
    explicit: Collection[str] = ("mode", "listen", "connect"),
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off, over the user's file if any.

    The default ``zenoh.Config()`` listens on every interface and scouts the
    real network; everything in vmci-stream goes through this function instead.
    ``connect_timeout_ms`` lets a client wait for a router that starts later
    (without it a client fails at once when none is up). ``timestamping`` stamps
    every sample on reception that has no timestamp yet (:class:`~vmci_services.transport.queues.FrameQueue`
    reads the arrival time from it); a router is opened without it, so that
    frames keep no router's clock and the segmenter stamps them itself.

    ``zenoh_config`` is a full Zenoh configuration file (JSON5, as ``zenohd`` reads): TLS, user/password
    authentication, access control, anything Zenoh offers. Our safe defaults fill what it leaves unset:
    no multicast scouting (always: vmci never scouts), no shared memory (always: see below),
    ``MAX_MESSAGE_BYTES``, ``BATCH_BYTES``, ``ACCEPT_LIMITS``, the connect timeout, and
    ``mode``, ``listen`` and ``connect`` unless they are ``explicit`` (given on the command line, which
    wins over the file). ``timestamping`` is always ours: the segmenter's latencies depend on it.

    Shared memory is off because a receiver that takes it maps every sending session's pool (16 MiB by
    default, and any size a sender picks) and Zenoh never unmaps it, not even after that session closed:
    ``vmci serve`` kept ~20 MB per replayed take, for good. Off on the receiving side, the sender's Zenoh
    sends the bytes over the link instead, so no sender can grow the receiver that way; off on the sending
    side, no pool is made. Payloads of a few kB gain nothing from it.
    """
    config = zenoh.Config() if zenoh_config is None else read_zenoh_config(Path(zenoh_config))

    def unset(key: str) -> bool:
        return config.get_json(key) == _NOT_SET.get_json(key)

    for key, name, value in (("mode", "mode", mode), ("listen/endpoints", "listen", list(listen or [])),
                             ("connect/endpoints", "connect", list(connect or []))):
        if name in explicit or unset(key):
            config.insert_json5(key, json.dumps(value))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")
    config.insert_json5("timestamping/enabled", json.dumps(timestamping))
    if unset("transport/link/rx/max_message_size"):
        config.insert_json5("transport/link/rx/max_message_size", json.dumps(MAX_MESSAGE_BYTES))
    for key in ("transport/link/tx/batch_size", "transport/link/rx/buffer_size"):
        if unset(key):
            config.insert_json5(key, json.dumps(BATCH_BYTES))
    for key, limit in ACCEPT_LIMITS.items():
        if unset(key):
            config.insert_json5(key, json.dumps(limit))
    if connect_timeout_ms is not None and unset("connect/timeout_ms"):
        config.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    return config


def read_zenoh_config(path: Path) -> zenoh.Config:
    """A Zenoh configuration file (JSON5), read as every file the programs take is (a regular file, at most
    :data:`MAX_ZENOH_CONFIG_BYTES`) and refused when it nests more than :data:`MAX_ZENOH_CONFIG_DEPTH` deep,
    before Zenoh's parser sees it; :class:`ZenohConfigError` (exit 2) says what is wrong in one line."""
    if path.suffix.lower() in (".yaml", ".yml"):
        raise ZenohConfigError(f"{path}: a Zenoh configuration file is read as JSON5 (docs/multi-host.md), not YAML")
    try:
        text = read_regular_file(path, "Zenoh configuration", MAX_ZENOH_CONFIG_BYTES).decode("utf-8")
    except FileFormatError as error:
        raise ZenohConfigError(str(error)) from None
    except UnicodeDecodeError as error:
        raise ZenohConfigError(f"{path}: not UTF-8: {error}") from None
    if json5_nested_deeper_than(text, MAX_ZENOH_CONFIG_DEPTH):
        raise ZenohConfigError(f"{path}: nested more than {MAX_ZENOH_CONFIG_DEPTH} levels deep")
    try:
        return zenoh.Config.from_json5(text)
    except (zenoh.ZError, ValueError) as error:
        raise ZenohConfigError(f"{path}: {_zenoh_message(error)}") from None


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open``, with :class:`SessionOpenError` saying why in one line instead of a Rust traceback."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        raise SessionOpenError(f"cannot open the Zenoh session: {_zenoh_message(error)}") from None


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` with a port the OS just reported free (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def wait_listening(endpoint: str, timeout_s: float, *, check: Callable[[], None] = lambda: None) -> None:
    """Block until something accepts TCP connections on ``endpoint`` (``tcp/HOST:PORT``): a service started
    as a process is up. ``check`` runs before every try, to fail at once when that process has exited;
    TimeoutError after ``timeout_s``."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        check()
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {endpoint} after {timeout_s:g} s") from None
            time.sleep(0.05)


ANY_LOOPBACK_PORT = "tcp/127.0.0.1:0"
"""A peer that only connects still listens here (a port the OS picks): Zenoh's gossip then tells the
other peers where it is and they connect to each other directly, so that e.g. a replayer's labels reach
an evaluator although both only know the segmenter's endpoint. Peers do not route for each other."""


ZenohRole = Literal["connects", "overrides_config", "router"]
"""How a program meets the others: it ``connects`` to the segmenter's endpoint (replayer, recorder, evaluator,
bridge), its Zenoh options override its configuration file (``vmci serve``), or it is the ``router``."""

_DEFAULTS_HELP: dict[ZenohRole, tuple[str, str]] = {
    "connects": (f"default: {ANY_LOOPBACK_PORT} in peer mode", f"default: {DEFAULT_ENDPOINT}"),
    "overrides_config": ("overrides the config's zenoh.listen", "overrides the config's zenoh.connect"),
    "router": (f"default: {DEFAULT_ENDPOINT}; tcp/0.0.0.0:7447 or a LAN address for other hosts",
               "another router, default: none"),
}


MAX_BATCH_HOLD_S = 1.0
"""A frame held longer would be late for any controller (their budget is half a second)."""


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: ZenohRole) -> None:
    """``--listen``, ``--connect`` and (but for the router, always in router mode) ``--mode``, for every program.

    Defaults are None where the program fills them in: :func:`config_from_args` for one that
    ``connects``, the configuration file for ``vmci serve``.
    """
    listen_help, connect_help = _DEFAULTS_HELP[role]
    group = parser.add_argument_group("Zenoh")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"endpoint to listen on, repeatable ({listen_help})")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"endpoint to connect to, repeatable ({connect_help})")
    if role == "overrides_config":
        group.add_argument("--mode", choices=["peer", "client"], help="overrides the config's zenoh.mode")
    elif role == "connects":
        group.add_argument("--mode", choices=["peer", "client"], help="Zenoh mode (default: peer)")
    group.add_argument("--zenoh-config", metavar="FILE", type=Path,
                       help=f"a full Zenoh configuration file (JSON5: TLS, user/password, access control; default: "
                            f"${ZENOH_CONFIG_ENV} if set); the options above win over it, our safe defaults fill "
                            f"what it leaves unset (docs/multi-host.md)")


def add_batch_hold_argument(parser: argparse.ArgumentParser) -> None:
    """``--batch-hold S`` of the programs that publish frames: how long a frame may wait to go with later ones."""
    parser.add_argument("--batch-hold", type=_hold_seconds, default=BATCH_HOLD_S, metavar="S",
                        help="longest a frame waits to be published with later ones, in seconds: fewer messages "
                             "cost the receiver less CPU (default: %(default)s, one 20 Hz segmentation period: 25 frames per "
                             "message at 500 Hz, each ending with the frame the segmenter samples; "
                             "0 publishes every frame alone)")


def _hold_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0 <= value <= MAX_BATCH_HOLD_S:
        raise argparse.ArgumentTypeError(f"must be between 0 and {MAX_BATCH_HOLD_S:g} s, got {text}")
    return value


def given_options(args: argparse.Namespace) -> set[str]:
    """Which of ``mode``, ``listen`` and ``connect`` the command line gave (they win over a Zenoh config file)."""
    return {name for name in ("mode", "listen", "connect") if getattr(args, name, None) is not None}


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The session of a program that ``connects``, from its Zenoh options."""
    mode = args.mode or "peer"
    if args.listen is not None:
        listen = args.listen
    else:
        listen = [ANY_LOOPBACK_PORT] if mode == "peer" else []
    connect = args.connect if args.connect is not None else [DEFAULT_ENDPOINT]
    # A client waits for its router instead of failing at once when it is not up yet.
    return session_config(listen, connect, mode, connect_timeout_ms=10_000 if mode == "client" else None,
                          zenoh_config=zenoh_config_path(args.zenoh_config), explicit=given_options(args))


def is_matched(publisher: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``publisher`` now."""
    return publisher.matching_status.matching  # type: ignore[attr-defined]  # stub: bool; it is a MatchingStatus


async def wait_matched(publishers: list[zenoh.Publisher], timeout_s: float) -> bool:
    """Wait until every publisher has a subscriber: what is published before that is lost."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not all(is_matched(publisher) for publisher in publishers):
        if loop.time() >= deadline:
            return False
        await asyncio.sleep(0.005)
    return True


def linked(session: zenoh.Session) -> int:
    """How many peers and routers ``session`` has a link to. A peer session opens even when nothing answers at
    its connect endpoints (Zenoh retries in the background); a peer's ``zenoh.open`` returns once it has tried
    each of them, so right after it this counts what it reached."""
    return len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))


def connect_endpoints(config: zenoh.Config) -> str:
    """The endpoints a configuration connects to, for a message."""
    endpoints = json.loads(config.get_json("connect/endpoints"))
    return ", ".join(endpoints) if isinstance(endpoints, list) and endpoints else "none"


async def wait_recorders(session: zenoh.Session, count: int, timeout_s: float) -> int:
    """Wait until ``count`` recorders (``vmci record``) have announced themselves to ``session``; returns how
    many had after ``timeout_s`` if fewer.

    A recorder declares its liveliness token (:data:`~vmci_stream.wire.keys.RECORDERS`) after its
    subscriptions, and Zenoh carries one session's declarations over a link in order: once the token is
    here, so are the subscriptions, and whatever this session publishes from then on reaches the recorder.
    A publisher's matching status cannot tell that: it turns true with any subscriber (``vmci serve``'s),
    while the link to a recorder that gossip names is still opening (measured: 3 ms after ``zenoh.open``,
    long enough for a replay's labels and first frame to miss it).
    """
    alive: set[str] = set()

    def on_token(sample: zenoh.Sample) -> None:
        # On a Zenoh thread; a set's add and discard are atomic under the GIL.
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(str(sample.key_expr))
        else:
            alive.discard(str(sample.key_expr))

    subscriber = session.liveliness().declare_subscriber(RECORDERS, on_token, history=True)
    try:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while len(alive) < count and loop.time() < deadline:
            await asyncio.sleep(0.005)
        return len(alive)
    finally:
        subscriber.undeclare()
