"""SIGINT and SIGTERM end a program by cancelling its main task, so that its own unwinding (sessions closed,
files finished, last messages sent) runs as for any other end."""

from __future__ import annotations

import asyncio
import signal
from typing import Any


def cancel_on_signals(task: asyncio.Task[Any]) -> None:
    """SIGINT and SIGTERM cancel ``task`` (the running loop's handlers)."""
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, task.cancel)


async def until_signalled(task: asyncio.Task[Any]) -> None:
    """Wait for ``task``; a signal's cancellation is its normal end, not an error."""
    try:
        await task
    except asyncio.CancelledError:
        pass
