"""Idle TCP connections held open to a Zenoh listener, reopened as it drops them: the attacker of
``vmci drill --idle-connections`` and of ``tests/test_session_lockout.py``.

Anyone who reaches the port can do it, before any authentication: the connections never send a byte, so
Zenoh waits for the first message of its handshake on each until its accept timeout.
"""

from __future__ import annotations

import resource
import selectors
import socket
import threading
from types import TracebackType


def raise_open_file_limit(needed: int) -> None:
    """Raise this process's soft limit of open files to ``needed`` if it is lower (never above the hard limit):
    the idle connections, and a listener's ends of them in the same process, each take one."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        resource.setrlimit(resource.RLIMIT_NOFILE, (needed if hard == resource.RLIM_INFINITY else min(needed, hard), hard))


class IdleConnections:
    """``count`` plain TCP connections to ``endpoint`` (``tcp/HOST:PORT``) while the ``with`` block runs, on a
    thread that reopens each one as soon as the listener closes it."""

    def __init__(self, endpoint: str, count: int) -> None:
        host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
        self._address = (host, int(port))
        self._count = count
        self._selector = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._hold, name="idle-connections", daemon=True)
        self.reopened = 0
        """How many the listener closed, each opened again at once."""
        self.error: OSError | None = None
        """Why the thread stopped reopening them early (the listener refused a connection), if it did."""

    def __enter__(self) -> IdleConnections:
        try:
            for _ in range(self._count):
                self._connect()
        except OSError:
            self._close()
            raise
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join()
        self._close()

    def _close(self) -> None:
        for key in list(self._selector.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]  # only sockets are registered
        self._selector.close()

    def _connect(self) -> None:
        self._selector.register(socket.create_connection(self._address), selectors.EVENT_READ)

    def _hold(self) -> None:
        try:
            while not self._stop.is_set():
                for key, _ in self._selector.select(0.05):
                    # Readable: the listener closed it, since it never sends first.
                    connection = key.fileobj
                    assert isinstance(connection, socket.socket)
                    self._selector.unregister(connection)
                    connection.close()
                    if not self._stop.is_set():
                        self._connect()
                        self.reopened += 1
        except OSError as error:
            self.error = error
