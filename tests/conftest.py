"""Shared fixtures: the real FRED sample in ../shared/fred-sample, laid out as FRED roots."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("DRONECAST_FRED_SAMPLE", REPO.parent / "shared" / "fred-sample"))


@pytest.fixture(scope="session")
def sample() -> Path:
    """The real FRED sample; its absence is a failure, not a skip, so CI cannot pass without it."""
    assert (SAMPLE / "recordings" / "0" / "coordinates.txt").is_file(), f"FRED sample not found at {SAMPLE}"
    return SAMPLE


def make_root(dest: Path, sample: Path, train: list[int], test: list[int], layout: str = "flat") -> Path:
    """A FRED root holding the sample's real annotations, with split lists naming train/test ids."""
    for rec, part in [(r, "train") for r in train] + [(r, "test") for r in test]:
        folder = dest / str(rec) if layout == "flat" else dest / part / str(rec)
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copy(sample / "recordings" / str(rec) / "coordinates.txt", folder / "coordinates.txt")
    splits = dest / "dataset_splits" / "canonical"
    splits.mkdir(parents=True, exist_ok=True)
    (splits / "train_split.txt").write_text("".join(f"{r}/\n" for r in train))
    (splits / "test_split.txt").write_text("".join(f"{r}/\n" for r in test))
    return dest


@pytest.fixture()
def real_root(tmp_path: Path, sample: Path) -> Path:
    """Flat FRED root: recording 0 in the train list, 132 in the test list."""
    return make_root(tmp_path / "fred", sample, train=[0], test=[132])
