"""Shared fixtures: the real FRED sample in ../shared/fred-sample, laid out as FRED roots (shared
functions are in helpers.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

pytest.register_assert_rewrite("helpers")  # its asserts report like the tests' own

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("DRONECAST_FRED_SAMPLE", REPO.parent / "shared" / "fred-sample"))


@pytest.fixture(scope="session")
def sample() -> Path:
    """The real FRED sample; its absence is a failure, not a skip, so CI cannot pass without it."""
    assert (SAMPLE / "recordings" / "0" / "coordinates.txt").is_file(), f"FRED sample not found at {SAMPLE}"
    return SAMPLE


@pytest.fixture()
def real_root(tmp_path: Path, sample: Path) -> Path:
    """Flat FRED root: recording 0 in the train list, 132 in the test list."""
    from helpers import make_root

    return make_root(tmp_path / "fred", sample, train=[0], test=[132])
