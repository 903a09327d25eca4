"""Shared fixtures: the real FRED sample in ../shared/fred-sample, laid out as FRED roots."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("DRONECAST_FRED_SAMPLE", REPO.parent / "shared" / "fred-sample"))


@pytest.fixture(scope="session")
def sample() -> Path:
    """The real FRED sample; its absence is a failure, not a skip, so CI cannot pass without it."""
    assert (SAMPLE / "recordings" / "0" / "coordinates.txt").is_file(), f"FRED sample not found at {SAMPLE}"
    return SAMPLE


def make_root(dest: Path, sample: Path, train: list[int], test: list[int], layout: str = "flat",
              copies: dict[int, int] | None = None) -> Path:
    """A FRED root holding the sample's real annotations, with split lists naming train/test ids;
    ``copies`` maps further ids to the sample recording they copy (the sample has two, and a
    recording may be listed in one part only)."""
    copies = copies or {}
    for rec, part in [(r, "train") for r in train] + [(r, "test") for r in test]:
        folder = dest / str(rec) if layout == "flat" else dest / part / str(rec)
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copy(sample / "recordings" / str(copies.get(rec, rec)) / "coordinates.txt", folder / "coordinates.txt")
    splits = dest / "dataset_splits" / "canonical"
    splits.mkdir(parents=True, exist_ok=True)
    (splits / "train_split.txt").write_text("".join(f"{r}/\n" for r in train))
    (splits / "test_split.txt").write_text("".join(f"{r}/\n" for r in test))
    return dest


@pytest.fixture()
def real_root(tmp_path: Path, sample: Path) -> Path:
    """Flat FRED root: recording 0 in the train list, 132 in the test list."""
    return make_root(tmp_path / "fred", sample, train=[0], test=[132])


@contextmanager
def lock_held_elsewhere(folder: Path) -> Iterator[int]:
    """Another process holding ``folder``'s dronecast lock for the block; yields its pid."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\n"
                               "from dronecast.outputs import output_lock\n"
                               "with output_lock(sys.argv[1]):\n"
                               "    print('held', flush=True)\n"
                               "    time.sleep(60)\n", str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()
