"""Window subsets written to files (decorrelated or random), and applying them to windows.

A subset file names the dataset, split list and part it was drawn from, and its windows by
(recording, track, anchor time in µs), so ``train``, ``evaluate`` and ``analyze`` select exactly
those windows again, or refuse a file that belongs to another dataset or split.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dronecast.errors import DronecastError
from dronecast.outputs import read_json
from dronecast.windows import Windows

SUBSET_VERSION = 1


def window_keys(windows: Windows) -> np.ndarray:
    """[N,3] int64 (recording, track, anchor_t_us): what identifies a window across runs."""
    return np.column_stack([windows.recording, windows.track, windows.anchor_t_us]).astype(np.int64)


def save_subset(path: str | Path, windows: Windows, index: np.ndarray, meta: dict) -> None:
    """Write the windows at ``index`` with ``meta`` (root, split, part, method, configuration)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"version": SUBSET_VERSION, **meta, "windows": window_keys(windows)[np.sort(index)].tolist()}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data) + "\n")
    tmp.replace(path)


def load_subset(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DronecastError("subset file not found", path)
    data = read_json(path)
    if not isinstance(data, dict) or data.get("version") != SUBSET_VERSION or "windows" not in data:
        raise DronecastError("not a dronecast subset file (written by 'dronecast decorrelate')", path)
    return data


def subset_mask(path: str | Path, windows: Windows, root: str | Path, split: str, part: str,
                strict: bool = True) -> np.ndarray:
    """Boolean mask of ``windows`` in the subset file; the file must come from the same root,
    split list and part, and (``strict``) every window it names must be among ``windows``; without
    ``strict``, ``windows`` may lack some (e.g. those a prepared store has no inputs for)."""
    data = load_subset(path)
    here = {"root": str(Path(root).resolve()), "split": split, "part": part}
    there = {k: data.get(k) for k in here}
    if there != here:
        diff = ", ".join(f"{k} {there[k]!r} (here {here[k]!r})" for k in here if there[k] != here[k])
        raise DronecastError(f"subset was drawn from another dataset or split: {diff}", path)
    keys, wanted = row_ids(window_keys(windows), np.array(data["windows"], dtype=np.int64).reshape(-1, 3))
    order = np.argsort(keys)
    pos = np.minimum(np.searchsorted(keys[order], wanted), max(len(keys) - 1, 0))
    found = keys[order][pos] == wanted if len(keys) else np.zeros(len(wanted), bool)
    if strict and not found.all():
        raise DronecastError(f"{int((~found).sum())} windows of the subset are not among these windows "
                             "(different caps or seed?)", path)
    mask = np.zeros(len(windows), dtype=bool)
    mask[order[pos[found]]] = True
    return mask


def row_ids(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One integer per (recording, track, anchor) row of ``a`` and ``b``, equal exactly for equal
    rows whatever the size of the ids (no bit packing that could let two windows collide)."""
    _, inverse = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return inverse[: len(a)], inverse[len(a) :]


def part_masks(files: dict[str, Path], by_part: dict[str, Windows], root: str | Path, split: str
               ) -> dict[str, np.ndarray]:
    """``{part: mask}`` of each part's windows in its subset file (``files``: ``{part: path}``), checked
    as :func:`subset_mask` checks one."""
    return {part: subset_mask(path, by_part[part], root, split, part) for part, path in files.items()}
