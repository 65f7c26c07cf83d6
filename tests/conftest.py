from __future__ import annotations

from pathlib import Path

import pytest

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
