"""Track segments → forecast windows, stored as arrays (docs/protocol.md, Windows).

A window anchored at label time t0 holds 13 history boxes (t0−12τ … t0) and 24 future boxes
(t0+τ … t0+24τ); the 400 ms experiments use the first 12 future boxes of the same windows.
Times are relative to the anchor, in seconds, computed from integer µs so that windows with
the same time steps have bit-identical time rows (the Kalman fast path relies on it).

Built windows hold each recording's boxes once and a start row a window; their dense arrays are
built when first read (see :class:`Windows`), so that building stays within about 2× the
annotation files in memory, and reading them in chunks adds only a chunk's arrays.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dronecast.constants import FUTURE_BOXES, HISTORY_BOXES, HORIZONS_S
from dronecast.datasets.fred.annotations import Annotations, Segments, read_coordinates, segment_tracks
from dronecast.datasets.fred.layout import SPLIT_FILES, TRAIN_EVAL_FILES, validation_holdout
from dronecast.datasets.root import FRED_FRAME, Frame, Root
from dronecast.errors import DronecastError


@dataclass(frozen=True)
class WindowConfig:
    """Window shape: ``history`` boxes up to and including the anchor, ``future`` boxes after it
    (24: 0.8 s at FRED's 30 Hz; :meth:`for_frame` gives the same horizon at another rate)."""

    history: int = HISTORY_BOXES
    future: int = FUTURE_BOXES

    @classmethod
    def for_frame(cls, frame: Frame, future_s: float = max(HORIZONS_S)) -> WindowConfig:
        """13 history boxes and ``future_s`` of future ones at ``frame``'s label rate (0.8 s: 20 at 25 Hz)."""
        return cls(HISTORY_BOXES, frame.horizon_steps(future_s))

    @property
    def length(self) -> int:
        return self.history + self.future


@dataclass(frozen=True)
class TrackSegments:
    """One recording's boxes cut into track segments by its root's rule (one id, every step in (0, 1.5
    label periods]; a gap or a repeated time starts a new segment), in (track, time) order: what every
    window is made of. A window is consecutive rows of one segment: the batch windows are every full
    one (:func:`annotation_windows`); :meth:`around` also gives the shorter ones near a segment's ends
    (what ``show`` draws and ``replay`` scores against); the streaming Forecaster cuts a live track by
    the same rule, from its own recent steps."""

    segments: Segments  # order [M] (annotation rows in (track, time) order), start / length / track [S]
    t_us: np.ndarray  # [M] label times, in that order
    segment: np.ndarray  # [M] each row's segment

    @classmethod
    def of(cls, ann: Annotations, frame: Frame = FRED_FRAME) -> TrackSegments:
        seg = segment_tracks(ann, frame.max_step_us)
        return cls(seg, ann.t_us[seg.order], np.repeat(np.arange(len(seg.start)), seg.length))

    def track_rows(self, track: int) -> slice:
        """The rows of ``track`` (an empty slice for an id the recording does not have)."""
        ids = self.segments.track[self.segment]
        return slice(int(np.searchsorted(ids, track, "left")), int(np.searchsorted(ids, track, "right")))

    def around(self, track: int, t_us: int, history: int, future: int) -> tuple[np.ndarray, np.ndarray]:
        """Annotation rows of the window of ``track`` anchored at its last box at or before ``t_us``:
        up to ``history`` rows ending at the anchor and up to ``future`` after it, all in the anchor's
        segment (both empty if the track has no box by then)."""
        rows = self.track_rows(track)
        i = rows.start + int(np.searchsorted(self.t_us[rows], t_us, "right")) - 1
        if i < rows.start:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        s = self.segment[i]
        first, end = self.segments.start[s], self.segments.start[s] + self.segments.length[s]
        order = self.segments.order
        return order[max(first, i - history + 1) : i + 1], order[i + 1 : min(end, i + 1 + future)]


DENSE_FIELDS = ("history_boxes", "history_t_s", "future_boxes", "future_t_s")
ID_FIELDS = ("recording", "track", "anchor_t_us")
GATHER_CHUNK = 16_384  # windows whose box indices are held at once (5 MB)


@dataclass(frozen=True)
class _BoxPool:
    """Boxes of one or more recordings in track-segment order, 40 bytes a box: a window is
    consecutive rows of it, so one start row stands for its 37 boxes and times."""

    boxes: np.ndarray  # [M,4] normalized (cx, cy, w, h)
    t_us: np.ndarray  # [M] label clock, µs


@dataclass(frozen=True)
class _PooledBoxes:
    """Where windows lie in a pool: window i is rows ``start[i]`` … ``start[i] + history + future - 1``,
    the anchor at ``start[i] + history - 1``."""

    pool: _BoxPool
    start: np.ndarray  # [N] int64
    history: int
    future: int

    def gather(self, name: str) -> np.ndarray:
        """One dense field of every window (float64), gathered a chunk of windows at a time."""
        h, n = self.history, len(self.start)
        offset, width = (0, h) if name.startswith("history") else (h, self.future)
        boxes = name.endswith("boxes")
        out = np.empty((n, width, 4) if boxes else (n, width))
        steps = np.arange(offset, offset + width)
        for a in range(0, n, GATHER_CHUNK):
            start = self.start[a : a + GATHER_CHUNK]
            rows = start[:, None] + steps
            if boxes:  # mode "clip": the indices are in range, and "raise" would go through a temporary copy
                np.take(self.pool.boxes, rows, axis=0, out=out[a : a + GATHER_CHUNK], mode="clip")
            else:  # from integer µs: equal time steps give bit-identical rows
                anchor_us = self.pool.t_us[start + (h - 1)]
                np.divide(self.pool.t_us[rows] - anchor_us[:, None], 1e6, out=out[a : a + GATHER_CHUNK])
        return out


def _dense_field(name: str, doc: str) -> property:
    def get(self: Windows) -> np.ndarray:
        value = self._dense.get(name)
        if value is None:  # built on first use and kept (so that writes into it stay)
            value = self._dense[name] = self._pooled.gather(name)
            if len(self._dense) == len(DENSE_FIELDS):
                self._pooled = None  # every field held: the pool is no longer needed here
        return value

    def set(self: Windows, value: np.ndarray) -> None:
        self._dense[name] = value

    return property(get, set, doc=doc)


class Windows:
    """N forecast windows as arrays; boxes normalized (cx, cy, w, h), times relative to the anchor.

    history_boxes [N,H,4], history_t_s [N,H] (last is 0), future_boxes [N,T,4], future_t_s [N,T],
    recording [N], track [N], anchor_t_us [N] (label clock, µs); ``frame``: the sensor the boxes
    are normalized by and the label period of the root they come from.

    Windows built from annotations (:func:`annotation_windows`, :func:`recording_windows`,
    :func:`split_windows`) hold their recordings' boxes once, in track order (40 bytes a box), and
    one start row a window (with recording, track and anchor: 32 bytes a window), not the dense
    float64 arrays (1,504 bytes a window, about 26× the annotation files): each dense array is built
    on first use and then kept. :meth:`take`, :meth:`horizon` and :meth:`concat` of such windows
    give such windows, so chunks read as ``take(slice(a, b)).horizon(steps)`` (as the scoring
    protocol reads them) build only their own arrays. Windows given arrays hold those arrays.
    """

    history_boxes = _dense_field("history_boxes", "[N,H,4] normalized boxes up to and including the anchor")
    history_t_s = _dense_field("history_t_s", "[N,H] seconds relative to the anchor (last is 0)")
    future_boxes = _dense_field("future_boxes", "[N,T,4] normalized boxes after the anchor")
    future_t_s = _dense_field("future_t_s", "[N,T] seconds after the anchor")

    def __init__(self, history_boxes: np.ndarray, history_t_s: np.ndarray, future_boxes: np.ndarray,
                 future_t_s: np.ndarray, recording: np.ndarray, track: np.ndarray, anchor_t_us: np.ndarray,
                 frame: Frame = FRED_FRAME):
        self._init(dict(zip(DENSE_FIELDS, (history_boxes, history_t_s, future_boxes, future_t_s), strict=True)),
                   None, recording, track, anchor_t_us, frame)

    def _init(self, dense: dict[str, np.ndarray], pooled: _PooledBoxes | None, recording: np.ndarray,
              track: np.ndarray, anchor_t_us: np.ndarray, frame: Frame) -> None:
        self._dense = dense
        self._pooled = pooled
        self.recording, self.track, self.anchor_t_us, self.frame = recording, track, anchor_t_us, frame

    @classmethod
    def _pooled_windows(cls, pooled: _PooledBoxes, recording: np.ndarray, track: np.ndarray,
                        anchor_t_us: np.ndarray, frame: Frame, dense: dict[str, np.ndarray] | None = None) -> Windows:
        out = cls.__new__(cls)
        out._init(dict(dense or {}), pooled, recording, track, anchor_t_us, frame)
        return out

    def __len__(self) -> int:
        return len(self.recording)

    def __repr__(self) -> str:
        held = f"; dense: {', '.join(self.materialized) or 'none yet'}" if self._pooled is not None else ""
        return (f"Windows({len(self)} windows, {self.history_steps} history + {self.future_steps} future boxes, "
                f"{self.frame}{held})")

    @property
    def history_steps(self) -> int:
        """H, without building any array."""
        if "history_boxes" in self._dense:
            return self._dense["history_boxes"].shape[1]
        return self._pooled.history

    @property
    def future_steps(self) -> int:
        """T, without building any array."""
        if "future_boxes" in self._dense:
            return self._dense["future_boxes"].shape[1]
        return self._pooled.future

    @property
    def materialized(self) -> tuple[str, ...]:
        """The dense fields held in memory (all four for windows given arrays)."""
        return tuple(k for k in DENSE_FIELDS if k in self._dense)

    def _field(self, name: str) -> np.ndarray:
        """A dense field, held or built (then not kept)."""
        value = self._dense.get(name)
        return self._pooled.gather(name) if value is None else value

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-window arrays by field name (every dense one built, and kept)."""
        return {k: getattr(self, k) for k in DENSE_FIELDS + ID_FIELDS}

    def take(self, index: np.ndarray) -> Windows:
        """The windows at ``index`` (integer indices, a slice or a boolean mask)."""
        ids = [getattr(self, k)[index] for k in ID_FIELDS]
        dense = {k: v[index] for k, v in self._dense.items()}
        if self._pooled is None:
            return Windows(**dense, **dict(zip(ID_FIELDS, ids, strict=True)), frame=self.frame)
        pooled = replace(self._pooled, start=self._pooled.start[index])
        return Windows._pooled_windows(pooled, *ids, self.frame, dense)

    def horizon(self, steps: int) -> Windows:
        """The same windows with only the first ``steps`` future boxes (12 for 400 ms)."""
        if not 1 <= steps <= self.future_steps:
            raise DronecastError(f"horizon of {steps} steps outside 1..{self.future_steps}")
        dense = {k: v[:, :steps] if k.startswith("future") else v[:] for k, v in self._dense.items()}
        pooled = None if self._pooled is None else replace(self._pooled, future=steps)
        return Windows._pooled_windows(pooled, *(getattr(self, k)[:] for k in ID_FIELDS), self.frame, dense)

    @staticmethod
    def concat(parts: list[Windows], config: WindowConfig = WindowConfig()) -> Windows:
        if not parts:
            return empty_windows(config)
        if len({p.frame for p in parts}) > 1:
            raise DronecastError("windows of roots with different sensors or label rates cannot be joined: "
                                 f"{', '.join(sorted({str(p.frame) for p in parts}))}")
        ids = [np.concatenate([getattr(p, k) for p in parts]) for k in ID_FIELDS]
        shapes = {None if p._pooled is None else (p._pooled.history, p._pooled.future) for p in parts}
        if None in shapes or len(shapes) > 1:
            dense = {k: np.concatenate([p._field(k) for p in parts]) for k in DENSE_FIELDS}
            return Windows(**dense, **dict(zip(ID_FIELDS, ids, strict=True)), frame=parts[0].frame)
        # pooled parts stay pooled: each distinct pool once, the start rows moved to where it lands
        pools, row = {}, 0
        for p in parts:
            if id(p._pooled.pool) not in pools:
                pools[id(p._pooled.pool)] = (p._pooled.pool, row)
                row += len(p._pooled.pool.t_us)
        if len(pools) == 1:
            pool = parts[0]._pooled.pool
        else:
            pool = _BoxPool(np.concatenate([q.boxes for q, _ in pools.values()]),
                            np.concatenate([q.t_us for q, _ in pools.values()]))
        start = np.concatenate([p._pooled.start + pools[id(p._pooled.pool)][1] for p in parts])
        (h, t), = shapes
        held = {k for p in parts for k in p._dense}  # kept dense where any part holds it (it may have been written)
        dense = {k: np.concatenate([p._field(k) for p in parts]) for k in DENSE_FIELDS if k in held}
        return Windows._pooled_windows(_PooledBoxes(pool, start, h, t), *ids, parts[0].frame, dense)


def empty_windows(config: WindowConfig = WindowConfig(), frame: Frame = FRED_FRAME) -> Windows:
    h, t = config.history, config.future
    return Windows(
        np.zeros((0, h, 4)), np.zeros((0, h)), np.zeros((0, t, 4)), np.zeros((0, t)),
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), frame,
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


@dataclass
class _WindowSource:
    """One recording's boxes in track-segment order and where its windows lie in them: window k of
    segment s starts at box ``seg_start[s] + k``. About 40 bytes a box, against 1.5 kB a window
    in dense arrays: a split holds every recording's source while it draws the windows to keep;
    the boxes then move into the windows' pool."""

    recording: int
    boxes: np.ndarray  # [M,4] normalized (cx, cy, w, h), in segment order
    t_us: np.ndarray  # [M] in segment order
    seg_start: np.ndarray  # [S] first box of each segment long enough for a window
    seg_first_window: np.ndarray  # [S] windows of the earlier segments
    seg_track: np.ndarray  # [S]
    count: int  # windows

    def __len__(self) -> int:
        return self.count


def _window_source(ann: Annotations, recording: int, config: WindowConfig, skip_short_tracks: bool,
                   frame: Frame = FRED_FRAME) -> tuple[_WindowSource, list[str]]:
    """The source of every window (stride 1) of one recording; short tracks as :func:`annotation_windows`."""
    segments = TrackSegments.of(ann, frame)
    seg = segments.segments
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
    used = n_per_seg > 0
    n_per_seg = n_per_seg[used]
    source = _WindowSource(
        recording=recording,
        boxes=ann.normalized_boxes()[seg.order],  # the same numbers as normalizing each window's boxes
        t_us=segments.t_us,
        seg_start=seg.start[used],
        seg_first_window=np.cumsum(n_per_seg) - n_per_seg,
        seg_track=seg.track[used],
        count=int(n_per_seg.sum()),
    )
    return source, short


def _build_windows(sources: list[_WindowSource], keep: np.ndarray | None, config: WindowConfig,
                   frame: Frame = FRED_FRAME) -> Windows:
    """The windows at the sorted indices ``keep`` (None: all) of the sources' concatenation, as one
    pool of the sources' boxes and a start row a window (no dense array is built here). Each
    source's boxes are moved into the pool and released from the source."""
    total = sum(len(s) for s in sources)
    keep = np.arange(total) if keep is None else np.asarray(keep, dtype=np.int64)
    n, h = len(keep), config.history
    if n == 0:
        return empty_windows(config, frame)
    sizes = [len(s.t_us) for s in sources]
    pool_row = np.concatenate([[0], np.cumsum(sizes)])
    if len(sources) == 1:
        pool = _BoxPool(sources[0].boxes, sources[0].t_us)
    else:  # copied in one source at a time: never every source's boxes twice
        pool = _BoxPool(np.empty((pool_row[-1], 4)), np.empty(pool_row[-1], np.int64))
        for src, row in zip(sources, pool_row, strict=False):
            pool.boxes[row : row + len(src.t_us)] = src.boxes
            pool.t_us[row : row + len(src.t_us)] = src.t_us
            src.boxes = src.t_us = None
    start, recording, track = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    source_end = np.cumsum([len(s) for s in sources])
    bounds = np.searchsorted(keep, np.concatenate([[0], source_end]))  # keep[bounds[r]:bounds[r+1]]: source r's
    for r, src in enumerate(sources):
        for a in range(bounds[r], bounds[r + 1], GATHER_CHUNK):
            b = min(a + GATHER_CHUNK, bounds[r + 1])
            local = keep[a:b] - (source_end[r] - len(src))
            seg = np.searchsorted(src.seg_first_window, local, side="right") - 1
            start[a:b] = pool_row[r] + src.seg_start[seg] + local - src.seg_first_window[seg]
            recording[a:b] = src.recording
            track[a:b] = src.seg_track[seg]
    anchor_t_us = pool.t_us[start + (h - 1)]
    return Windows._pooled_windows(_PooledBoxes(pool, start, h, config.future), recording, track, anchor_t_us, frame)


def annotation_windows(
    ann: Annotations, recording: int, config: WindowConfig = WindowConfig(), skip_short_tracks: bool = False,
    frame: Frame = FRED_FRAME,
) -> tuple[Windows, list[str]]:
    """Every window (stride 1) of one recording's annotations.

    A track whose longest segment is shorter than ``config.length`` boxes gives no window: that
    is an error naming the file and the track's lines, or, with ``skip_short_tracks``, returned
    in the list of skipped-track descriptions.
    """
    source, short = _window_source(ann, recording, config, skip_short_tracks, frame)
    return _build_windows([source], None, config, frame), short


def _window_sources(folders: dict[int, Path], config: WindowConfig, skip_bad_lines: bool,
                    frame: Frame = FRED_FRAME, skip_short_tracks: bool | None = None
                    ) -> tuple[list[_WindowSource], WindowReport]:
    """Each recording's window source; one annotation file parsed at a time. Short tracks are
    skipped (and counted) with ``skip_short_tracks``, by default when bad lines are."""
    skip_short_tracks = skip_bad_lines if skip_short_tracks is None else skip_short_tracks
    sources = []
    report = WindowReport()
    for rec, folder in folders.items():
        ann = read_coordinates(Path(folder) / "coordinates.txt", skip_bad_lines, frame.sensor_px)
        report.skipped_lines.update(ann.skipped)
        source, short = _window_source(ann, rec, config, skip_short_tracks, frame)
        del ann  # only the source is kept
        report.short_tracks.extend(short)
        sources.append(source)
    return sources, report


def recording_windows(
    folders: dict[int, Path], config: WindowConfig = WindowConfig(), skip_bad_lines: bool = False,
    frame: Frame = FRED_FRAME,
) -> tuple[Windows, WindowReport]:
    """Windows of several recordings (id → folder holding ``coordinates.txt``), concatenated."""
    sources, report = _window_sources(folders, config, skip_bad_lines, frame)
    return _build_windows(sources, None, config, frame), report


def _cap_draw(count: int, cap: int | None, seed: int) -> np.ndarray | None:
    """Sorted indices of a seeded draw of ``cap`` of ``count`` windows; None: keep them all."""
    if cap is None or count <= cap:
        return None
    return np.sort(np.random.default_rng(seed).choice(count, size=cap, replace=False))


def cap_windows(windows: Windows, cap: int | None, seed: int = 0) -> Windows:
    """A seeded random draw of at most ``cap`` windows, kept in their original order."""
    keep = _cap_draw(len(windows), cap, seed)
    return windows if keep is None else windows.take(keep)


def save_windows(windows: Windows, path: Path, force: bool = False) -> None:
    """Write the windows' arrays, their sensor (``sensor_px``) and label period (``label_period_s``) as one
    ``.npz`` (plain arrays: ``np.load`` reads it without pickle), as the ``windows`` command's output."""
    from dronecast.outputs import write_output_files

    def write_arrays(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.savez would append .npz to a name
            np.savez(f, **windows.arrays(), sensor_px=np.array(windows.frame.sensor_px),
                     label_period_s=np.array(windows.frame.label_period_s))

    write_output_files({Path(path): write_arrays}, "windows", force)


@dataclass(frozen=True)
class SplitConfig:
    """Which windows a stage uses (docs/protocol.md, Splits): split list, validation holdout, caps, seed."""

    split: str = "canonical"
    holdout_fraction: float = 0.2
    train_cap: int | None = 80_000
    train_eval_cap: int | None = 20_000
    seed: int = 0
    skip_bad_lines: bool = False


def _why_empty(part: str, split: str, train_listed: int | None, holdout_fraction: float) -> str:
    """What an empty part's error adds: why it is empty and what to do. ``train_listed``: the train list's
    length where train-eval is a holdout of it, else None (the root lists its train-eval part)."""
    if part == "train-eval" and train_listed is None:
        return f" (its {TRAIN_EVAL_FILES[split]} lists none)"
    if part == "train-eval":
        return (f" (a {holdout_fraction:.0%} folder holdout of a train list of {train_listed} recording"
                f"{'' if train_listed == 1 else 's'} is empty: list at least two train recordings, or the "
                f"train-eval ones in {TRAIN_EVAL_FILES.get(split, 'a train-eval list')})")
    if part == "test":
        return (f" (its {SPLIT_FILES.get((split, 'test'), 'test list')} lists none: list the recordings to score "
                "there, one '<id>/' a line, or score --split train-eval)")
    return f" (its {SPLIT_FILES.get((split, 'train'), 'train list')} lists none: training needs train recordings)"


def split_windows(
    root: str | Path | Root, part: str, config: SplitConfig = SplitConfig(), windows: WindowConfig | None = None
) -> tuple[Windows, WindowReport]:
    """Windows of one part: ``train`` / ``train-eval`` (capped; train-eval is the root's train-eval
    list where it has one, else a folder-level holdout of the train list, and train is then the
    rest) or ``test`` (whole) or ``train-all`` (the whole train list, uncapped). ``windows``
    defaults to 13 history boxes and 0.8 s of future ones at the root's label rate."""
    if part not in ("train", "train-eval", "test", "train-all"):
        raise DronecastError(f"unknown part {part!r}; expected train, train-eval, test or train-all")
    root = root if isinstance(root, Root) else Root.open(root)
    windows = WindowConfig.for_frame(root.frame) if windows is None else windows
    listed_eval = root.split("train-eval", config.split)
    if part == "train-eval" and listed_eval is not None:
        folders = listed_eval
    else:
        folders = root.split("test" if part == "test" else "train", config.split)
    cap, train_listed = None, None
    if part in ("train", "train-eval"):
        if listed_eval is None:
            train_listed = len(folders)
            train_ids, eval_ids = validation_holdout(list(folders), config.holdout_fraction, config.seed)
            folders = {rec: folders[rec] for rec in (train_ids if part == "train" else eval_ids)}
        cap = config.train_cap if part == "train" else config.train_eval_cap
    if not folders:
        why = _why_empty(part, config.split, train_listed, config.holdout_fraction)
        raise DronecastError(f"the {part} part of the {config.split} split has no recordings{why}", root.path)
    # an imported dataset's tracks end wherever the target was not visible: its short runs are routine,
    # skipped and counted; in FRED a track too short for any window is a labelling error
    sources, report = _window_sources(folders, windows, config.skip_bad_lines, root.frame,
                                      config.skip_bad_lines or root.description is not None)
    count = sum(len(s) for s in sources)
    if count == 0:
        raise DronecastError(f"the {part} part of the {config.split} split has no windows: its {len(folders)} "
                             f"recording(s) have no track of {windows.length} consecutive boxes", root.path)
    # the same draw as cap_windows over all the windows, but only the drawn ones are built
    return _build_windows(sources, _cap_draw(count, cap, config.seed), windows, root.frame), report
