from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from service_helpers import LoopbackSessions
from vmci_services.transport.zenoh_config import free_loopback_endpoint

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATASET = SHARED / "datasets" / "pick_and_place"
REFERENCE = SHARED / "reference"


@pytest.fixture(scope="session")
def dataset_dir() -> Path:
    assert DATASET.is_dir(), f"shared dataset missing at {DATASET}"
    return DATASET


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    assert REFERENCE.is_dir(), f"shared reference missing at {REFERENCE}"
    return REFERENCE


@pytest.fixture
def endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` on a port the OS just reported free: where the test's service listens."""
    return free_loopback_endpoint()


@pytest.fixture
def sessions() -> Iterator[LoopbackSessions]:
    """``sessions(listen, connect, mode, timestamping=...)`` opens a loopback Zenoh session; all close after the
    test (the newest first: a subscriber's session goes before the service it listens to)."""
    opened = LoopbackSessions()
    yield opened
    opened.close()
