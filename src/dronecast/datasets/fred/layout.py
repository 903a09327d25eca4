"""Where things are in a FRED root: recordings (flat or train/test folders) and split lists.

Both releases are accepted: the Drive release keeps recordings as ``<root>/<id>/`` and the
Hugging Face release as ``<root>/train/<id>/`` and ``<root>/test/<id>/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dronecast.errors import DronecastError

NO_SPLIT_LISTS = "none"  # a split name for a folder of recordings without dataset_splits/: all of them train
SPLIT_FILES = {
    ("canonical", "train"): "dataset_splits/canonical/train_split.txt",
    ("canonical", "test"): "dataset_splits/canonical/test_split.txt",
    ("challenging", "train"): "dataset_splits/challenging/challenging_train_split.txt",
    ("challenging", "test"): "dataset_splits/challenging/challenging_test_split.txt",
}
TRAIN_EVAL_FILES = {  # written by 'dronecast import' where the source has a validation part
    "canonical": "dataset_splits/canonical/train_eval_split.txt",
    "challenging": "dataset_splits/challenging/challenging_train_eval_split.txt",
}


def _is_id(name: str) -> bool:
    """A recording id: ASCII digits only. str.isdigit() also accepts '²' (int() refuses it) and
    '٣' (int() reads 3, which would alias recording 3)."""
    return name.isascii() and name.isdigit()


def find_recordings(root: str | Path) -> dict[int, Path]:
    """Map recording id → recording folder, for both FRED layouts.

    A folder counts as a recording when its name is an integer. If an id occurs in both the
    flat layout and a ``train``/``test`` folder, that is ambiguous and an error.
    """
    root = Path(root)
    if not root.is_dir():
        raise DronecastError("root folder not found", root)
    found: dict[int, Path] = {}
    for parent in (root, root / "train", root / "test"):
        if not parent.is_dir():
            continue
        for child in parent.iterdir():
            if child.is_dir() and _is_id(child.name):
                rec = int(child.name)
                if rec in found:
                    raise DronecastError(f"recording {rec} found twice: {found[rec]} and {child}", root)
                found[rec] = child
    return dict(sorted(found.items()))


def read_split_list(root: str | Path, split: str = "canonical", part: str = "train") -> list[int]:
    """Recording ids listed in ``dataset_splits/`` for ``split`` (canonical|challenging), ``part`` (train|test)."""
    key = (split, part)
    if key not in SPLIT_FILES:
        raise DronecastError(
            f"unknown split {split!r}/{part!r}; expected canonical or challenging, train or test"
        )
    path = Path(root) / SPLIT_FILES[key]
    if not path.is_file():
        raise DronecastError(f"split list not found (expected one '<id>/' per line); for a folder of recordings "
                             f"without split lists, write this file, or pass --split-list {NO_SPLIT_LISTS} where a "
                             "command takes it (every recording trains, train-eval is a folder holdout, no test "
                             "part)", path)
    return _read_ids(path)


def _read_ids(path: Path) -> list[int]:
    ids: list[int] = []
    for line_no, raw in enumerate(path.read_text().splitlines(), start=1):
        text = raw.strip().rstrip("/")
        if not text:
            continue
        if not _is_id(text):
            raise DronecastError(f"expected a recording id like '12/', got {raw!r}", path, line_no)
        ids.append(int(text))
    return ids


def split_recordings(root: str | Path, split: str = "canonical", part: str = "train") -> dict[int, Path]:
    """Recording folders of a split, in split-list order; a listed id with no folder is an error,
    and so is one listed in both parts (the test recording would train). ``split`` :data:`NO_SPLIT_LISTS`:
    every recording is in the train part, and there is no test part."""
    folders = find_recordings(root)
    if split == NO_SPLIT_LISTS:
        if part == "test":
            raise DronecastError(f"--split-list {NO_SPLIT_LISTS} has no test part: list the test recordings in "
                                 f"{SPLIT_FILES[('canonical', 'test')]} (and the others in train_split.txt), "
                                 "or score another part (--split train-eval)", root)
        return dict(sorted(folders.items()))
    listed = read_split_list(root, split, part)
    other = "test" if part == "train" else "train"
    if (Path(root) / SPLIT_FILES[(split, other)]).is_file():
        both = sorted(set(listed) & set(read_split_list(root, split, other)))
        if both:
            shown = ", ".join(map(str, both[:5])) + (" …" if len(both) > 5 else "")
            raise DronecastError(f"{len(both)} recording(s) listed for training are also listed in "
                                 f"{SPLIT_FILES[(split, 'test')]} ({shown}): a recording belongs to one part",
                                 Path(root) / SPLIT_FILES[(split, "train")])
    missing = [rec for rec in listed if rec not in folders]
    if missing:
        path = Path(root) / SPLIT_FILES[(split, part)]
        shown = ", ".join(map(str, missing[:5])) + (" …" if len(missing) > 5 else "")
        raise DronecastError(f"{len(missing)} listed recording(s) have no folder under the root: {shown}", path)
    return {rec: folders[rec] for rec in listed}


def validation_holdout(ids: list[int], fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split recording ids at folder level into (train, train-eval); seeded, order-independent.

    The held-out count is ``round(fraction * len(ids))`` (at least one when fraction > 0 and there
    are at least two recordings), so no recording contributes windows to both sides.
    """
    if not 0.0 <= fraction < 1.0:
        raise DronecastError(f"validation fraction must be in [0, 1), got {fraction}")
    ordered = sorted(ids)
    n_eval = int(round(fraction * len(ordered)))
    if fraction > 0 and n_eval == 0 and len(ordered) >= 2:
        n_eval = 1
    rng = np.random.default_rng(seed)
    picked = set(rng.permutation(len(ordered))[:n_eval].tolist())
    train = [rec for i, rec in enumerate(ordered) if i not in picked]
    held = [rec for i, rec in enumerate(ordered) if i in picked]
    return train, held


def train_eval_recordings(root: str | Path, split: str = "canonical") -> dict[int, Path] | None:
    """The recordings of the split's train-eval list (``train_eval_split.txt``), or None when the
    root has none (the train-eval part is then a folder holdout of the train list). A listed
    recording that is also in the train or test list, or has no folder, is an error."""
    path = Path(root) / TRAIN_EVAL_FILES.get(split, "")
    if split not in TRAIN_EVAL_FILES or not path.is_file():
        return None
    listed = _read_ids(path)
    for part in ("train", "test"):
        if (Path(root) / SPLIT_FILES[(split, part)]).is_file():
            both = sorted(set(listed) & set(read_split_list(root, split, part)))
            if both:
                raise DronecastError(f"{len(both)} recording(s) listed for train-eval are also in the {part} list "
                                     f"({', '.join(map(str, both[:5]))}): a recording belongs to one part", path)
    folders = find_recordings(root)
    missing = [rec for rec in listed if rec not in folders]
    if missing:
        raise DronecastError(f"{len(missing)} listed recording(s) have no folder under the root: "
                             f"{', '.join(map(str, missing[:5]))}", path)
    return {rec: folders[rec] for rec in listed}
