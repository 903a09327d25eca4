"""Track segments → forecast windows, stored as arrays (SPEC §2).

A window anchored at label time t0 holds 13 history boxes (t0−12τ … t0) and 24 future boxes
(t0+τ … t0+24τ); the 400 ms experiments use the first 12 future boxes of the same windows.
Times are relative to the anchor, in seconds, computed from integer µs so that windows with
the same time steps have bit-identical time rows (the Kalman fast path relies on it).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from dronecast.constants import HISTORY_BOXES
from dronecast.errors import DronecastError
from dronecast.fred.annotations import Annotations, read_coordinates, segment_tracks
from dronecast.fred.layout import split_recordings, validation_holdout


@dataclass(frozen=True)
class WindowConfig:
    """Window shape: ``history`` boxes up to and including the anchor, ``future`` boxes after it."""

    history: int = HISTORY_BOXES
    future: int = 24

    @property
    def length(self) -> int:
        return self.history + self.future


@dataclass
class Windows:
    """N forecast windows as arrays; boxes normalized (cx, cy, w, h), times relative to the anchor.

    history_boxes [N,H,4], history_t_s [N,H] (last is 0), future_boxes [N,T,4], future_t_s [N,T],
    recording [N], track [N], anchor_t_us [N] (label clock, µs).
    """

    history_boxes: np.ndarray
    history_t_s: np.ndarray
    future_boxes: np.ndarray
    future_t_s: np.ndarray
    recording: np.ndarray
    track: np.ndarray
    anchor_t_us: np.ndarray

    def __len__(self) -> int:
        return len(self.recording)

    def take(self, index: np.ndarray) -> Windows:
        """The windows at ``index`` (integer indices or a boolean mask)."""
        return Windows(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def horizon(self, steps: int) -> Windows:
        """The same windows with only the first ``steps`` future boxes (12 for 400 ms)."""
        if not 1 <= steps <= self.future_boxes.shape[1]:
            raise DronecastError(f"horizon of {steps} steps outside 1..{self.future_boxes.shape[1]}")
        out = self.take(slice(None))
        out.future_boxes = self.future_boxes[:, :steps]
        out.future_t_s = self.future_t_s[:, :steps]
        return out

    @staticmethod
    def concat(parts: list[Windows], config: WindowConfig = WindowConfig()) -> Windows:
        if not parts:
            return empty_windows(config)
        return Windows(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Windows)})


def empty_windows(config: WindowConfig = WindowConfig()) -> Windows:
    h, t = config.history, config.future
    return Windows(
        np.zeros((0, h, 4)), np.zeros((0, h)), np.zeros((0, t, 4)), np.zeros((0, t)),
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
    )


@dataclass
class WindowReport:
    """What building windows skipped, for the summary printed at the end of a command."""

    skipped_lines: Counter = field(default_factory=Counter)
    short_tracks: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line per kind of skip; empty when nothing was skipped."""
        lines = []
        if self.skipped_lines:
            detail = ", ".join(f"{n} {reason}" for reason, n in sorted(self.skipped_lines.items()))
            lines.append(f"skipped {sum(self.skipped_lines.values())} bad annotation line(s): {detail}")
        if self.short_tracks:
            lines.append(f"skipped {len(self.short_tracks)} track(s) too short for any window")
        return "\n".join(lines)


def annotation_windows(
    ann: Annotations, recording: int, config: WindowConfig = WindowConfig(), skip_short_tracks: bool = False
) -> tuple[Windows, list[str]]:
    """Every window (stride 1) of one recording's annotations.

    A track whose longest segment is shorter than ``config.length`` boxes gives no window: that
    is an error naming the file and the track's lines, or, with ``skip_short_tracks``, returned
    in the list of skipped-track descriptions.
    """
    seg = segment_tracks(ann)
    need = config.length
    short: list[str] = []
    for track in np.unique(seg.track):
        mine = seg.track == track
        if seg.length[mine].max() < need:
            rows = seg.order[seg.start[mine][0] : seg.start[mine][-1] + seg.length[mine][-1]]
            lines = ann.line[rows]
            msg = (
                f"track {track} (lines {lines.min()}-{lines.max()}) is too short for any window: its longest "
                f"gap-free run has {seg.length[mine].max()} boxes, a window needs {need} "
                f"({config.history} history + {config.future} future)"
            )
            if not skip_short_tracks:
                raise DronecastError(msg + " (use --skip-bad-lines to skip it)", ann.path, int(lines.min()))
            short.append(f"{ann.path}: {msg}")
    n_per_seg = np.maximum(seg.length - need + 1, 0)
    if n_per_seg.sum() == 0:
        return empty_windows(config), short
    # first box (in sorted order) of every window, all segments at once
    seg_of_window = np.repeat(np.arange(len(seg.start)), n_per_seg)
    offset_in_seg = np.arange(n_per_seg.sum()) - np.repeat(np.cumsum(n_per_seg) - n_per_seg, n_per_seg)
    first = seg.start[seg_of_window] + offset_in_seg
    rows = seg.order[first[:, None] + np.arange(need)]
    boxes = ann.normalized_boxes()[rows]
    t_us = ann.t_us[rows]
    anchor_us = t_us[:, config.history - 1]
    rel_s = (t_us - anchor_us[:, None]) / 1e6
    h = config.history
    return (
        Windows(
            history_boxes=boxes[:, :h],
            history_t_s=rel_s[:, :h],
            future_boxes=boxes[:, h:],
            future_t_s=rel_s[:, h:],
            recording=np.full(len(rows), recording, dtype=np.int64),
            track=seg.track[seg_of_window],
            anchor_t_us=anchor_us,
        ),
        short,
    )


def recording_windows(
    folders: dict[int, Path], config: WindowConfig = WindowConfig(), skip_bad_lines: bool = False
) -> tuple[Windows, WindowReport]:
    """Windows of several recordings (id → folder holding ``coordinates.txt``), concatenated."""
    parts = []
    report = WindowReport()
    for rec, folder in folders.items():
        ann = read_coordinates(Path(folder) / "coordinates.txt", skip_bad_lines=skip_bad_lines)
        report.skipped_lines.update(ann.skipped)
        win, short = annotation_windows(ann, rec, config, skip_short_tracks=skip_bad_lines)
        report.short_tracks.extend(short)
        parts.append(win)
    return Windows.concat(parts, config), report


def cap_windows(windows: Windows, cap: int | None, seed: int = 0) -> Windows:
    """A seeded random draw of at most ``cap`` windows, kept in their original order."""
    if cap is None or len(windows) <= cap:
        return windows
    keep = np.sort(np.random.default_rng(seed).choice(len(windows), size=cap, replace=False))
    return windows.take(keep)


@dataclass(frozen=True)
class SplitConfig:
    """Which windows a stage uses (SPEC §2): split list, validation holdout, caps, seed."""

    split: str = "canonical"
    holdout_fraction: float = 0.2
    train_cap: int | None = 80_000
    train_eval_cap: int | None = 20_000
    seed: int = 0
    skip_bad_lines: bool = False


def split_windows(
    root: str | Path, part: str, config: SplitConfig = SplitConfig(), windows: WindowConfig = WindowConfig()
) -> tuple[Windows, WindowReport]:
    """Windows of one part: ``train`` / ``train-eval`` (folder-level holdout of the train list, capped)
    or ``test`` (whole) or ``train-all`` (the whole train list, uncapped)."""
    if part not in ("train", "train-eval", "test", "train-all"):
        raise DronecastError(f"unknown part {part!r}; expected train, train-eval, test or train-all")
    list_part = "test" if part == "test" else "train"
    folders = split_recordings(root, config.split, list_part)
    cap = None
    if part in ("train", "train-eval"):
        train_ids, eval_ids = validation_holdout(list(folders), config.holdout_fraction, config.seed)
        ids = train_ids if part == "train" else eval_ids
        folders = {rec: folders[rec] for rec in ids}
        cap = config.train_cap if part == "train" else config.train_eval_cap
    if not folders:
        why = (" (a 20 % folder holdout of a one-recording train list is empty: train-eval needs at least two train "
               "recordings)" if part == "train-eval" else "")
        raise DronecastError(f"the {part} part of the {config.split} split has no recordings{why}", root)
    win, report = recording_windows(folders, windows, config.skip_bad_lines)
    if len(win) == 0:
        raise DronecastError(f"the {part} part of the {config.split} split has no windows: its {len(folders)} "
                             f"recording(s) have no track of {windows.length} consecutive boxes", root)
    return cap_windows(win, cap, config.seed), report
