"""Windows plus their event inputs for one split, stored for training (``dronecast prepare``).

Layout of the output folder::

    manifest.json        configuration, source fingerprints, per-recording window counts, complete flag
    shards/<id>/         one finished recording: windows.npz, cstr.npy, ef.npy (uint8, value × 255)
    windows.npz          all windows (the arrays of :class:`dronecast.windows.Windows`, plus has_events)
    cstr.npy, ef.npy     [N,3,64,64] uint8 cutouts in the same order, memory-mappable

Recordings are processed in parallel; each shard is written under a temporary name and renamed
when complete, so a killed run never leaves a shard that looks finished, and a rerun skips the
finished ones. A folder prepared with another configuration, or from changed source files, is
refused instead of silently reused. A recording without an event file keeps its windows with
``has_events`` false and zero inputs, and is reported.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dronecast.boxes import in_pixels
from dronecast.constants import EVENT_INPUTS
from dronecast.datasets.fred.events import RecordingEvents, find_event_file, fingerprint
from dronecast.datasets.fred.frames import frames_on_label_clock
from dronecast.datasets.root import Root
from dronecast.errors import DronecastError
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts
from dronecast.inputs.event_frames import event_frame_cutouts
from dronecast.outputs import output_folder, read_json, worker_pool, write_json
from dronecast.progress import progress_bar
from dronecast.windows import SplitConfig, Windows, split_windows

FORMAT_VERSION = 2  # 2: the index file is one of the sources
EVENT_BLOCK_US = 1_000_000  # anchors whose events are read at once: bounds the events in memory
OWNED = ("manifest.json*", "shards", "windows.npz*", "cstr.npy*", "ef.npy*")  # what prepare writes


@dataclass(frozen=True)
class PrepareConfig:
    """What to prepare: a split part, which inputs, and their geometry."""

    part: str = "train"
    split: SplitConfig = field(default_factory=SplitConfig)
    inputs: tuple[str, ...] = EVENT_INPUTS
    cutout: CutoutConfig = field(default_factory=CutoutConfig)
    clock: str | int = "auto"  # event and frame clocks: see dronecast.datasets.fred.events.parse_clock

    def as_dict(self) -> dict:
        out = asdict(self)
        out["inputs"] = list(self.inputs)
        return out


def _fingerprint(paths: list[Path]) -> str:
    """One fingerprint of a recording's source files (each: path, size, modification time)."""
    return hashlib.sha1("".join(fingerprint(p) for p in paths).encode()).hexdigest()[:16]


def _sources(folder: Path) -> list[Path]:
    event_file = find_event_file(folder)
    index = folder / "Event" / "events.raw.tmp_index"  # its ts_shift_us places every event
    return [folder / "coordinates.txt"] + ([event_file] if event_file else []) + ([index] if index.is_file() else [])


def recording_fingerprint(folder: Path) -> str:
    """The fingerprint of a recording's source files (labels, events, index): a prepared store
    whose recording's fingerprint changed is stale."""
    return _fingerprint(_sources(folder))


def quantize_cutouts(x: np.ndarray) -> np.ndarray:
    """Cutouts in [0, 1] as the uint8 values stored (training reads them back as value / 255)."""
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


@contextmanager
def writing(path: Path) -> Iterator[None]:
    """A failed write inside (a full disk, a quota) as one error naming the file being written: the
    OSError of a write() names none."""
    try:
        yield
    except OSError as exc:
        free = ""
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            try:
                free = f" ({shutil.disk_usage(path.parent).free / 1e6:.0f} MB free there)"
            except OSError:
                pass
        raise DronecastError(f"could not write it: {exc.strerror or exc}{free}", path) from exc


def open_uint8_output(path: Path, shape: tuple[int, ...]) -> np.memmap:
    """A new .npy file mapped for writing, its blocks reserved on disk first: on a full disk a write
    into a sparse mapping kills the process (SIGBUS), with no message and a lock left behind."""
    with writing(path):
        arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=shape)
        if hasattr(os, "posix_fallocate"):  # not on macOS: there the risk stays
            fd = os.open(path, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
            except OSError as exc:
                if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):  # a file system that cannot reserve
                    del arr
                    path.unlink(missing_ok=True)
                    raise
            finally:
                os.close(fd)
    return arr


def anchor_blocks(anchor_t_us: np.ndarray, block_us: int) -> list[np.ndarray]:
    """Window indices grouped so that each group's anchors span less than ``block_us``: one event
    read per group, whatever the order of the windows."""
    order = np.argsort(anchor_t_us, kind="stable")
    t = anchor_t_us[order]
    blocks, start = [], 0
    while start < len(t):
        end = int(np.searchsorted(t, t[start] + block_us, side="left"))
        blocks.append(order[start:end])
        start = end
    return blocks


def prepare_recording(job) -> tuple[int, int, str, list[str]]:
    """Compute and write one recording's shard; ``job`` is (recording folder, its ``Windows``, the
    ``PrepareConfig``, the shard folder), a tuple so that a process pool can send it; returns (recording,
    windows, note, warnings)."""
    folder, windows, config, shard = job
    folder, shard = Path(folder), Path(shard)
    tmp = shard.with_name(shard.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    with writing(tmp):
        tmp.mkdir(parents=True)
    try:
        notes, warnings = _write_shard(folder, windows, config, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # never resumed from; on a full disk, its space back
        raise
    shutil.rmtree(shard, ignore_errors=True)
    with writing(shard):
        tmp.replace(shard)
    return int(windows.recording[0]) if len(windows) else -1, len(windows), "; ".join(notes), warnings


def _write_shard(folder: Path, windows: Windows, config: PrepareConfig, tmp: Path) -> tuple[list[str], list[str]]:
    """One recording's windows and inputs written into ``tmp``; returns (notes, warnings)."""
    n = len(windows)
    center_px = in_pixels(windows.history_boxes[:, -1], windows.frame.sensor_px)[:, :2]
    notes, warnings = [], []
    has_events = np.ones(n, dtype=bool)  # every requested input was available
    cut = config.cutout
    # written into the shard's files as they are computed: memory does not grow with the recording
    outputs = {name: open_uint8_output(tmp / f"{name}.npy", (n, 3, cut.size, cut.size)) for name in config.inputs}
    if "cstr" in config.inputs:
        if find_event_file(folder) is None:
            notes.append("no event file: windows kept without CSTR inputs")
            has_events[:] = False
        else:
            events = RecordingEvents(folder, config.clock)
            notes.append(f"events: {events.clock}")
            if events.warning:
                warnings.append(events.warning)
            for rows in anchor_blocks(windows.anchor_t_us, EVENT_BLOCK_US):
                t0 = windows.anchor_t_us[rows]
                ev = events.window(int(t0.min()) - cut.window_us, int(t0.max()) + 1)
                cutouts = cstr_cutouts(ev, t0, center_px[rows], cut)
                outputs["cstr"][rows] = quantize_cutouts(cutouts)
    if "ef" in config.inputs:
        frame_t, paths, offset, warning = frames_on_label_clock(folder, windows.anchor_t_us, config.clock)
        if warning:
            warnings.append(warning)
        if not paths:
            notes.append("no event frames: windows kept without EF inputs")
            has_events[:] = False
        else:
            for rows in anchor_blocks(windows.anchor_t_us, EVENT_BLOCK_US):
                cutouts, found = event_frame_cutouts(frame_t, paths, windows.anchor_t_us[rows], center_px[rows], cut)
                outputs["ef"][rows] = quantize_cutouts(cutouts)
                has_events[rows] &= found
            notes.append(f"frame-name clock offset {offset} µs")
    with writing(tmp / "windows.npz"):
        np.savez(tmp / "windows.npz", has_events=has_events,
                 **windows.arrays())
    for name, arr in outputs.items():
        with writing(tmp / f"{name}.npy"):
            arr.flush()
    return notes, warnings


def parse_shard(text: str) -> tuple[int, int]:
    """``--shard K/N`` → (K, N), 1 <= K <= N."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text, re.ASCII)
    if m is None or not 1 <= int(m.group(1)) <= int(m.group(2)):
        raise DronecastError(f"--shard must be K/N with 1 <= K <= N (e.g. 2/8), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def shard_folder(out: str | Path, shard: tuple[int, int]) -> Path:
    """Where shard K of N of a store lives: ``out/shard-K-of-N`` (see :mod:`dronecast.inputs.store`)."""
    return Path(out) / f"shard-{shard[0]}-of-{shard[1]}"


def prepare(root: str | Path, out: str | Path, config: PrepareConfig = PrepareConfig(), workers: int | None = None,
            progress: bool = True, force: bool = False, shard: tuple[int, int] | None = None) -> dict:
    """Prepare (or resume preparing) ``config.part`` of the FRED root into ``out``; returns the manifest.
    ``out`` must be new, empty or an earlier ``prepare``'s (``force``: replace what prepare writes
    there); one writer at a time. ``shard`` (K, N): only every N-th recording from the K-th, into
    ``out/shard-K-of-N`` (one job of an array on N machines); once all N have finished, ``out``
    opens as one store."""
    root, out = Path(root), Path(out)
    if shard is not None:
        out = shard_folder(out, shard)
    unknown = set(config.inputs) - set(EVENT_INPUTS)
    if unknown:
        raise DronecastError(f"unknown inputs {sorted(unknown)}; expected some of {', '.join(EVENT_INPUTS)}")
    windows, report = split_windows(root, config.part, config.split)
    folders = Root.open(root).recordings()
    recordings = sorted(set(windows.recording.tolist()))
    if shard is not None:
        recordings = recordings[shard[0] - 1 :: shard[1]]
        windows = windows.take(np.isin(windows.recording, recordings))
    sources = {rec: recording_fingerprint(folders[rec]) for rec in recordings}
    with output_folder(out, "prepare", OWNED, force, signature="manifest.json"):
        return _prepare_into(root, out, config, windows, report, folders, recordings, sources, workers, progress)


def _prepare_into(root, out, config, windows, report, folders, recordings, sources, workers, progress) -> dict:
    manifest_path = out / "manifest.json"
    wanted = {"version": FORMAT_VERSION, "root": str(root.resolve()), "config": config.as_dict()}
    old = read_json(manifest_path) if manifest_path.is_file() else {}
    if old:
        if {k: old.get(k) for k in wanted} != wanted:
            raise DronecastError("prepared with another configuration or dataset; choose a new output folder "
                                 "or delete this one", manifest_path)
        changed = [r for r in recordings if old.get("sources", {}).get(str(r)) not in (None, sources[r])]
        if changed:
            raise DronecastError(f"source files of recording(s) {changed} changed since they were prepared; "
                                 "delete the folder to prepare again", manifest_path)
    manifest = {**wanted, "part": config.part, "sources": {str(r): sources[r] for r in recordings},
                "windows": {}, "notes": {}, "complete": False}
    for key in ("notes", "warnings"):  # what finished shards said, kept on resume
        kept = {r: v for r, v in old.get(key, {}).items() if (out / "shards" / r / "windows.npz").is_file()}
        if kept:
            manifest[key] = kept
    _write_manifest(manifest_path, manifest)
    jobs = []
    for rec in recordings:
        shard = out / "shards" / str(rec)
        mine = windows.take(windows.recording == rec)
        if (shard / "windows.npz").is_file():
            manifest["windows"][str(rec)] = len(mine)
            continue
        jobs.append((folders[rec], mine, config, shard))
    bar = progress_bar(total=len(recordings), initial=len(recordings) - len(jobs), desc=f"prepare {config.part}",
               unit="rec", disable=not progress)
    workers = workers or min(os.cpu_count() or 1, 4)
    runner = worker_pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        results = runner.map(prepare_recording, jobs) if runner else map(prepare_recording, jobs)
        for rec, n, note, warnings in results:
            manifest["windows"][str(rec)] = n
            if note:
                manifest["notes"][str(rec)] = note
            for warning in warnings:  # a guessed clock: said at once, and kept in the manifest
                bar.write(f"dronecast: warning: recording {rec}: {warning}", file=sys.stderr)
                manifest.setdefault("warnings", {}).setdefault(str(rec), []).append(warning)
            _write_manifest(manifest_path, manifest)  # progress survives a kill
            bar.update()
    finally:
        if runner:
            runner.shutdown(cancel_futures=True)
        bar.close()
    _assemble(out, recordings, config)
    manifest["complete"] = True
    manifest["total_windows"] = int(sum(manifest["windows"].values()))
    manifest["skipped"] = report.summary()
    _write_manifest(manifest_path, manifest)
    return manifest


def _write_manifest(path: Path, manifest: dict) -> None:
    with writing(path):
        write_json(path, manifest)


def _assemble(out: Path, recordings: list[int], config: PrepareConfig) -> None:
    """Concatenate the shards in recording order into the memory-mappable top-level arrays."""
    shards = [out / "shards" / str(r) for r in recordings]
    parts = [dict(np.load(s / "windows.npz")) for s in shards]
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    with writing(out / "windows.npz"):
        np.savez(out / "windows.npz.tmp.npz", **merged)
        os.replace(out / "windows.npz.tmp.npz", out / "windows.npz")
    total = len(merged.get("anchor_t_us", []))
    for name in config.inputs:
        tmp = out / f"{name}.npy.tmp"
        arr = open_uint8_output(tmp, (total, 3, config.cutout.size, config.cutout.size))
        at = 0
        for s in shards:
            part = np.load(s / f"{name}.npy", mmap_mode="r")
            arr[at : at + len(part)] = part
            at += len(part)
        with writing(tmp):
            arr.flush()
        del arr
        os.replace(tmp, out / f"{name}.npy")
