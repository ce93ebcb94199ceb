"""Shared fixtures: the shared reference data folder and seeded random generators."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$BATLOC_SHARED_DATA`` or ``../shared/data`` beside the repository (CI lays it there)."""
    env = os.environ.get("BATLOC_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        pytest.fail(f"reference data folder {d} is missing; set BATLOC_SHARED_DATA")
    return d


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
