"""Helpers shared by the tests that run services in-process over loopback Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
from collections.abc import AsyncIterator, Callable
from typing import Protocol


class Service(Protocol):
    ready: asyncio.Event

    async def run(self) -> None: ...


@contextlib.asynccontextmanager
async def running(service: Service) -> AsyncIterator[None]:
    """Run ``service`` as a task while the block runs; cancel it after."""
    task = asyncio.create_task(service.run())
    await asyncio.wait_for(service.ready.wait(), 10)
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def until(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    """Poll ``condition`` while the event loop runs (services, subscribers); TimeoutError after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not condition():
            await asyncio.sleep(0.01)


def still_running(process: subprocess.Popen[bytes]) -> Callable[[], None]:
    """A ``wait_listening`` check: fails at once when ``process`` has exited."""
    def check() -> None:
        assert process.poll() is None, f"exited with {process.returncode}"
    return check
