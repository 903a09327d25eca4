"""A prepared store opened for reading (``dronecast prepare``'s output): one folder, or the N
shard folders ``shard-K-of-N/`` that ``prepare --shard K/N`` jobs wrote, used together as one.

Windows and ``has_events`` are in memory; the uint8 cutouts stay memory-mapped (one file per
shard) and are gathered row by row, so a sharded store is never copied into one file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronecast.datasets.root import Root
from dronecast.errors import DronecastError
from dronecast.inputs.prepare import FORMAT_VERSION, recording_fingerprint
from dronecast.outputs import read_json
from dronecast.windows import Windows


class StackedInputs:
    """Row-wise concatenation of memory-mapped [N_k,3,S,S] arrays, indexed like one array."""

    def __init__(self, parts: list[np.ndarray]) -> None:
        self.parts = parts
        self.starts = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self.starts[-1]), *parts[0].shape[1:])
        self.dtype = parts[0].dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index) -> np.ndarray:
        rows = np.arange(len(self))[index]
        if np.ndim(rows) == 0:
            return self[np.array([rows])][0]
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        part = np.searchsorted(self.starts, rows, side="right") - 1
        for k in np.unique(part):
            mine = part == k
            out[mine] = self.parts[k][rows[mine] - self.starts[k]]
        return out

    def __array__(self, dtype=None, copy=None):
        whole = self[slice(None)]
        return whole if dtype is None else whole.astype(dtype)


@dataclass
class PreparedSplit:
    """A prepared folder opened for reading: windows and memory-mapped uint8 inputs by name."""

    windows: Windows
    has_events: np.ndarray
    inputs: dict[str, np.ndarray]
    manifest: dict


def open_prepared(out: str | Path) -> PreparedSplit:
    """Open a folder written by :func:`dronecast.inputs.prepare.prepare`, or the shard folders of
    ``prepare --shard K/N`` inside it (all N must have finished, with one configuration); an
    unfinished, missing or stale one (its sources changed since) is an error saying what to run."""
    out = Path(out)
    shards = sorted(out.glob("shard-*-of-*"))
    if not (out / "manifest.json").is_file() and shards:
        return _open_shards(out, shards)
    return _open_one(out)


def _open_shards(out: Path, shards: list[Path]) -> PreparedSplit:
    # ASCII digits: \d also matches other scripts' digits
    counts = {int(re.fullmatch(r"shard-\d+-of-(\d+)", s.name, re.ASCII).group(1)) for s in shards
              if re.fullmatch(r"shard-\d+-of-\d+", s.name, re.ASCII)}
    if len(counts) != 1:
        raise DronecastError(f"shard folders of different splits ({', '.join(s.name for s in shards)}): keep one N",
                             out)
    n = counts.pop()
    missing = [k for k in range(1, n + 1) if not (out / f"shard-{k}-of-{n}").is_dir()]
    if missing:
        raise DronecastError(f"shard(s) {', '.join(f'{k}/{n}' for k in missing)} missing: run 'dronecast prepare "
                             f"--shard K/{n}' for each", out)
    parts = [_open_one(out / f"shard-{k}-of-{n}") for k in range(1, n + 1)]
    first = parts[0].manifest
    for part, k in zip(parts[1:], range(2, n + 1), strict=True):
        if {key: part.manifest[key] for key in ("root", "config")} != {key: first[key] for key in ("root", "config")}:
            raise DronecastError(f"shard {k}/{n} was prepared from another root or configuration than shard 1/{n}",
                                 out / f"shard-{k}-of-{n}")
    manifest = {**first, "shards": n, "total_windows": sum(p.manifest["total_windows"] for p in parts)}
    for key in ("sources", "windows", "notes"):
        manifest[key] = {r: v for p in parts for r, v in p.manifest.get(key, {}).items()}
    windows = Windows.concat([p.windows for p in parts])
    inputs = {name: StackedInputs([p.inputs[name] for p in parts]) for name in first["config"]["inputs"]}
    return PreparedSplit(windows, np.concatenate([p.has_events for p in parts]), inputs, manifest)


def _open_one(out: Path) -> PreparedSplit:
    manifest_path = out / "manifest.json"
    if not manifest_path.is_file():
        raise DronecastError("no prepared inputs here; run 'dronecast prepare' first", out)
    manifest = read_json(manifest_path)
    if not manifest.get("complete"):
        raise DronecastError("preparation did not finish; rerun the same 'dronecast prepare' command to resume", out)
    if manifest.get("version") != FORMAT_VERSION:
        raise DronecastError(f"prepared by format version {manifest.get('version')}, this dronecast reads "
                             f"{FORMAT_VERSION}; prepare again", out)
    root = Path(manifest["root"])
    if root.is_dir():  # the dataset may have moved; then the store is used as it is
        folders = Root.open(root).recordings()
        stale = [rec for rec, fp in manifest["sources"].items()
                 if int(rec) not in folders or recording_fingerprint(folders[int(rec)]) != fp]
        if stale:
            raise DronecastError(f"stale: the source files of recording(s) {', '.join(stale)} changed since they were "
                                 "prepared; delete this folder and run 'dronecast prepare' again", out)
    data = dict(np.load(out / "windows.npz"))
    has_events = data.pop("has_events")
    inputs = {name: np.load(out / f"{name}.npy", mmap_mode="r") for name in manifest["config"]["inputs"]}
    return PreparedSplit(Windows(**data), has_events, inputs, manifest)
