"""Helpers shared by the tests that run services in-process over loopback Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import subprocess
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import IO, Protocol

import zenoh

from vmci_services.transport.zenoh_config import ANY_LOOPBACK_PORT, session_config


class Service(Protocol):
    ready: asyncio.Event

    async def run(self) -> None: ...


@contextlib.asynccontextmanager
async def running(service: Service) -> AsyncIterator[None]:
    """Run ``service`` as a task while the block runs; cancel it after."""
    task = asyncio.create_task(service.run())
    ready = asyncio.create_task(service.ready.wait())
    await asyncio.wait([ready, task], timeout=10, return_when=asyncio.FIRST_COMPLETED)
    if not ready.done():
        ready.cancel()
        if task.done():
            task.result()  # the service failed before it was ready: its own error says why
        task.cancel()
        raise TimeoutError(f"{type(service).__name__} declared no subscribers within 10 s (its ready event)")
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def _described(condition: Callable[[], object]) -> str:
    try:
        return " ".join(inspect.getsource(condition).split())
    except (OSError, TypeError):
        return repr(condition)


async def until(condition: Callable[[], bool], timeout_s: float = 30.0, what: str | None = None) -> None:
    """Poll ``condition`` while the event loop runs (services, subscribers).

    After ``timeout_s`` it fails with a TimeoutError that names what it waited for: ``what`` (which key,
    which subscriber, which end of stream), or else the condition's source line. A test that waits must
    say on what, never hang mute until a global time limit.
    """
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not condition():
        if loop.time() > deadline:
            raise TimeoutError(f"waited {timeout_s:g} s for {what or _described(condition)}")
        await asyncio.sleep(0.01)


def still_running(process: subprocess.Popen[bytes]) -> Callable[[], None]:
    """A ``wait_listening`` check: fails at once when ``process`` has exited."""
    def check() -> None:
        assert process.poll() is None, f"exited with {process.returncode}"
    return check


def wait_for(condition: Callable[[], bool], timeout_s: float = 30.0, what: str | None = None) -> None:
    """:func:`until` for synchronous code (hypothesis tests, a process's output): blocks this thread."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"waited {timeout_s:g} s for {what or _described(condition)}")
        time.sleep(0.002)


async def subscribed(session: zenoh.Session, key: str, timeout_s: float = 30.0) -> None:
    """Wait until ``session`` knows a subscriber on ``key``: from then on what it puts on ``key`` is delivered.

    Zenoh tells a publisher whether it matches a subscriber, not which one. To wait for one subscriber when
    others listen on the same keys, give ``key`` a name that only its key expression covers (a recorder on
    ``vmci/*/frames`` covers ``vmci/probe/frames``; a service that segments only ``rig1`` does not). The order
    in which a session learns another's subscriptions is not their declaration order (a link that comes up
    later carries them from a hash table), so each awaited key is probed, never inferred from another.
    """
    probe = session.declare_publisher(key)
    try:
        await until(lambda: bool(probe.matching_status.matching), timeout_s,
                    what=f"a subscriber on {key} to reach the session {session.info.zid()}")
    finally:
        probe.undeclare()


class LoopbackSessions:
    """Opens Zenoh sessions on loopback only (explicit endpoints, no scouting) and closes them all at the end.

    ``listen`` defaults to a port the OS picks, so that a peer that only connects still takes direct links
    from the others (Zenoh's gossip: peers do not route for each other); give ``[]`` for none (a client).
    ``timestamping`` stamps the samples a session receives or sends without a stamp: the segmenter's queue
    reads frame arrival from it.
    """

    def __init__(self) -> None:
        self.opened: list[zenoh.Session] = []

    def __call__(self, listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer", *,
                 timestamping: bool = True) -> zenoh.Session:
        session = zenoh.open(session_config(
            [ANY_LOOPBACK_PORT] if listen is None else listen, connect or [], mode,
            connect_timeout_ms=10_000 if mode == "client" else None, timestamping=timestamping))
        self.opened.append(session)
        return session

    def close(self) -> None:
        for session in reversed(self.opened):
            session.close()
        self.opened.clear()


class Lines:
    """A process's text stream read on a thread: every line kept, and a wait for the one that says it is ready.

    A pipe nobody reads fills (64 KiB) and blocks the writer: reading it all the time also keeps a chatty
    process (``-X importtime``) from stalling.
    """

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:
            self._closed = True
            self._changed.notify_all()

    def wait_for(self, needle: str, timeout_s: float = 30.0) -> str:
        """The first line that holds ``needle``; TimeoutError (with the last lines) if none comes in time or the
        stream ends without one."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                found = next((line for line in self.lines if needle in line), None)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    tail = "\n".join(self.lines[-10:])
                    raise TimeoutError(f"no line with {needle!r} after {timeout_s:g} s"
                                       f"{' (the stream ended)' if self._closed else ''}; last lines:\n{tail}")
                self._changed.wait(left)

    def join(self, timeout_s: float = 30.0) -> list[str]:
        """Every line, once the stream has ended (the process exited)."""
        self._thread.join(timeout_s)
        return list(self.lines)



UNPACED = ["*"]
"""``unpaced_rigs`` for tests whose sources publish faster than real time (replays as fast as the service takes
them, streams put in a loop): every rig may run ahead of the wall clock. The pace limit has tests of its own."""
