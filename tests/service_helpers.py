"""Helpers shared by the tests that run services in-process over loopback Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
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
