"""Shared fixtures. Real data lives in ../shared/data (see its README); tests that need it skip
with a reason when it is absent, and CI (which has it) must run them: set GRIM_REQUIRE_DATA=1
(.ci/run does, through CI=true) to turn those skips into failures."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))


def _require_data() -> bool:
    return os.environ.get("GRIM_REQUIRE_DATA") == "1" or os.environ.get("CI") == "true"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data``; skips (or fails in CI) when it is missing."""
    if not SHARED_DATA.is_dir():
        msg = f"real data folder {SHARED_DATA} is absent"
        if _require_data():
            pytest.fail(msg + " (CI must have it)")
        pytest.skip(msg)
    return SHARED_DATA


@pytest.fixture(scope="session")
def mug_scan(shared_data: Path) -> Path:
    """The real TaskGrasp 018_mug scan folder."""
    return shared_data / "taskgrasp" / "scans" / "018_mug"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
