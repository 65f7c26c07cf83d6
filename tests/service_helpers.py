"""Helpers shared by the tests that run services in-process over loopback Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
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
