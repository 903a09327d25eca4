"""Online forecasting: boxes arrive from your tracker, events from your camera, forecasts when asked.

>>> f = Forecaster("cv")
>>> for k in range(13):
...     _ = f.update("drone-1", k / 30, (600 + 3 * k, 350, 640 + 3 * k, 380))  # x1 y1 x2 y2 px, moving right
>>> p = f.predict("drone-1", [0.4])
>>> [round(v) for v in p.boxes_xyxy_px[0]], bool(p.std_px[0, 0] > 0)
([671, 350, 711, 380], True)

A tracker's whole frame goes in one call, ``update_frame(t_s, ids, boxes_xyxy_px)``, the same as
``update`` per row in order; ``remove(track_id)`` forgets a track, ``reset()`` everything.

Rules, per track (``track_id``: any hashable), on one stream clock. Every time is in seconds except
those of events and event frames, in int µs as event cameras count them: ``event_time_s(t_us)`` =
``t_us / 1e6`` is the same instant in seconds.

- every input is checked before it changes anything (a tracker's frame: all its rows first). A box
  is 4 finite numbers with x1 <= x2 and y1 <= y2 that overlap the frame (zero size is allowed: FRED
  has a point box); a frame's track ids are distinct; events are four equal-length integer arrays
  inside the sensor (0 <= x < width, 0 <= y < height), polarity 0/1, times in int64 µs that do not
  decrease and do not precede the stored ones; an event frame is [2,H,W] finite masks in [0, 1] of
  the sensor's size, later than the previous one; horizons are finite, positive and non-decreasing,
  ``now_s`` finite. A bad input raises :class:`~dronecast.errors.DronecastError` for that call (naming
  a frame's bad row) and leaves the forecaster as it was;
- the stream clock is the newest time seen (boxes, events, frames). The first input sets it; after
  that an input more than ``StreamConfig.max_jump_s`` (60 s) from it, ahead or behind, is an error:
  it is on another clock (µs given as s, another epoch), and taking it would drop every live track
  and refuse every later event;
- a forecast uses the newest ``history_boxes`` boxes (13) of the track's current *segment*, the last
  one its anchor, exactly as an offline window of FRED does;
- a track's *typical step* is the lower quartile of its last ``rate_steps`` (32) steps between
  boxes (a missed box only lengthens a step), pooled with the stream's last 32 steps until it has 32
  of its own (one tracker, one rate: a track that starts or comes back with missed boxes is not
  taken for a slower one), and at most ``max_period_s`` (0.2 s: 5 Hz, the slowest tracker served;
  also its value before the stream has a step). A step longer than ``gap_factor`` (1.5) typical
  steps starts a new segment, and so does a box at the same time as the previous one: on FRED's
  30 Hz labels these are FRED's own segments (unless the stream's very first step misses a label).
  Trackers from 5 to 120 Hz keep their history; trackers of different rates are best given a
  forecaster each. A warning says when most of a track's boxes start a new segment;
- a box older than the track's last is dropped and counted (``stats["late"]``), with a warning when
  most boxes are; streams in time order therefore give what the offline windows give;
- between boxes a track *coasts*: ``predict(..., now_s=t)`` forecasts for t + horizons from its last box;
- a track whose last box is more than ``drop_after_s`` behind the stream clock is dropped. The
  tracks wait in a heap by last box time, so an update costs the same with 10 or 10,000 live tracks;
- the box filters (cv, ca, last_four) forecast from one box on (last_four holds a lone box still); a
  trained row needs a full history and, until it has one, answers with its CV filter
  (``Prediction.method`` says which);
- a trained row forecasts on its label grid after the last box (FRED: 30 Hz): a requested time takes
  the nearest step, 1 to the trained horizon's count, and ``Prediction.t_s`` is that step's time, not
  the one asked. The filters forecast at any time;
- a trained row is behind the *outcome gate* (``StreamConfig.outcome_gate``, on by default): each of
  its forecasts of a track is scored, with the CV filter's beside it, as the track's labels arrive,
  and the row forecasts that track only once one such forecast of the track's current segment has
  been scored and the row's summed error there is below the filter's; until then the filter
  forecasts (``Prediction.method`` says so; the filter's own, uncalibrated spread). Only the
  forecasts asked for are scored: ask after every box, as the offline windows are, and the decisions
  are those of ``dronecast evaluate``'s gated row.

A CNN row reads the event stream (``add_events``, CSTR rows) or event frames (``add_frame``, EF
rows); the cutout is taken at the anchor as ``dronecast prepare`` takes it.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
import operator
import warnings
from collections import deque
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dronecast.boxes import to_centre_size
from dronecast.constants import HISTORY_BOXES, LABEL_PERIOD_S
from dronecast.datasets.root import FRED_SENSOR_PX
from dronecast.errors import DronecastError
from dronecast.filters.incremental import (
    box_forecast_px,
    corners_px,
    filter_forecast_windows,
    filter_noise,
    filter_windows,
)
from dronecast.filters.params import DEFAULT_PRESET, KalmanParams, load_kalman_params
from dronecast.metrics.uncertainty import Calibration, load_calibration
from dronecast.residual.gate import TrackOutcomes, forecast_gain_px

if TYPE_CHECKING:  # loaded when events arrive: the readers stay out of a filter's import
    from dronecast.datasets.fred.events import Events

BOX_METHODS = ("cv", "ca", "last_four")  # what a Forecaster runs without a trained row
NOT_AHEAD = "not ahead of the filter on this track segment"  # why the outcome gate gave a track the filter
_NOT_AFTER = "forecast times must lie after each track's last box"
_INT64 = np.iinfo(np.int64)
_MAX_SENSOR_PX = np.iinfo(np.uint16).max  # events are stored as uint16 coordinates
# update_frame checks and normalizes a frame of this many boxes or more as arrays, fewer one by one:
# numpy's cost per call (some 20 to 40 µs a frame on a shared 2-core machine) equals theirs at about 32 boxes
ROWS_CHECKED_AS_ARRAYS = 32


@dataclass(frozen=True)
class StreamConfig:
    history_boxes: int = HISTORY_BOXES  # boxes a forecast uses, the newest of the current segment
    gap_factor: float = 1.5  # a step longer than this many typical steps starts a new segment (FRED: 1.5 periods)
    rate_steps: int = 32  # a track's typical step is the lower quartile of its last this many steps
    max_period_s: float = 0.2  # the slowest tracker served (5 Hz): the longest a typical step can be
    drop_after_s: float = 1.0  # a track this far behind the stream clock is dropped
    max_jump_s: float = 60.0  # an input this far from the stream clock is on another clock: refused
    outcome_gate: bool = True  # a trained row forecasts a track only once it has been ahead of the filter there

    def __post_init__(self) -> None:
        if self.history_boxes < 2 or self.rate_steps < 1:
            raise DronecastError(f"history_boxes must be at least 2 and rate_steps at least 1, got "
                                 f"{self.history_boxes} and {self.rate_steps}")
        if not self.gap_factor >= 1:
            raise DronecastError(f"gap_factor must be at least 1 (a regular step is no gap), got {self.gap_factor!r}")
        for name in ("max_period_s", "drop_after_s", "max_jump_s"):
            if not getattr(self, name) > 0:  # NaN fails too
                raise DronecastError(f"{name} must be positive, got {getattr(self, name)!r}")


@dataclass
class Prediction:
    """One track's forecast: times ``t_s`` [T] on the stream clock (those forecast: a trained row's
    nearest label steps), boxes (x1, y1, x2, y2) [T,4]
    and the std of each corner coordinate [T,4] in px (None: no spread), by ``method``. Except for
    last-four, a forecast centre stays inside the frame (the protocol's clamp): a drone leaving the
    frame is forecast stopped on its edge."""

    t_s: np.ndarray
    boxes_xyxy_px: np.ndarray
    std_px: np.ndarray | None
    method: str


class _Track:
    """A live track: its newest boxes (normalized cx, cy, w, h) and times, the last ``count`` of the
    current segment, and its recent steps (its rate). The boxes are kept twice in a ring of 2S rows, so
    that the newest S are always one contiguous view and a box costs two row writes, not a shift."""

    def __init__(self, history_boxes: int, rate_steps: int):
        self._boxes, self._t_s = np.zeros((2 * history_boxes, 4)), np.zeros(2 * history_boxes)
        self._newest = history_boxes - 1  # the newest row's index in the ring's first half
        self.recent_steps_s: deque[float] = deque(maxlen=rate_steps)  # its newest steps > 0
        self.sorted_steps_s: list[float] = []  # the same steps, sorted
        self.count = 0  # boxes of the current segment held (at most S)
        self.last_t_s = -math.inf
        self.boxes_seen = 0
        self.segment_starts = 0
        self.outcomes: TrackOutcomes | None = None  # a gated row's score against the filter in the current segment

    @property
    def boxes(self) -> np.ndarray:
        """[S,4] the newest boxes, newest last (a view)."""
        k = self._newest + 1
        return self._boxes[k : k + len(self._boxes) // 2]

    @property
    def t_s(self) -> np.ndarray:
        """[S] their times (a view)."""
        k = self._newest + 1
        return self._t_s[k : k + len(self._t_s) // 2]

    def push(self, t_s: float, box: tuple[float, float, float, float]) -> None:
        s = len(self._t_s) // 2
        k = self._newest = (self._newest + 1) % s
        self._boxes[k] = self._boxes[k + s] = box
        self._t_s[k] = self._t_s[k + s] = t_s
        self.count = min(self.count + 1, s)
        self.last_t_s = t_s

    def add_step(self, step_s: float) -> None:
        recent, ordered = self.recent_steps_s, self.sorted_steps_s
        if len(recent) == recent.maxlen:
            del ordered[bisect.bisect_left(ordered, recent[0])]
        recent.append(step_s)
        bisect.insort(ordered, step_s)


class EventBuffer:
    """The newest events, enough for a CSTR cutout at any anchor still being forecast (``x``, ``y``, ``p``,
    ``t_us``: views, oldest first). New events are written in place after the stored ones and the oldest
    are let go by moving a start index; the arrays are compacted (and grown) only when full, so a step's
    events cost their own copy rather than the whole buffer's (1.4 s of events; measured on the 16-channel
    cnn-cstr row, one track: 4.50 against 4.73 ms a step, p50, median of 3 interleaved runs)."""

    FIELDS = (("x", np.uint16), ("y", np.uint16), ("p", np.uint8), ("t_us", np.int64))

    def __init__(self) -> None:
        self._arrays = {name: np.zeros(0, dtype) for name, dtype in self.FIELDS}
        self._start = self._end = 0

    x = property(lambda self: self._arrays["x"][self._start : self._end])
    y = property(lambda self: self._arrays["y"][self._start : self._end])
    p = property(lambda self: self._arrays["p"][self._start : self._end])
    t_us = property(lambda self: self._arrays["t_us"][self._start : self._end])

    def append(self, new: dict[str, np.ndarray], keep_from_us: int) -> None:
        """Let go the events before ``keep_from_us``, then add ``new`` (checked arrays by field name)."""
        self._start += int(np.searchsorted(self.t_us, keep_from_us))
        n, kept = len(new["t_us"]), self._end - self._start
        if self._end + n > len(self._arrays["t_us"]):
            capacity = max(2 * (kept + n), 4096)
            for name, dtype in self.FIELDS:
                grown = np.empty(capacity, dtype)
                grown[:kept] = self._arrays[name][self._start : self._end]
                self._arrays[name] = grown
            self._start, self._end = 0, kept
        for name, _ in self.FIELDS:
            self._arrays[name][self._end : self._end + n] = new[name]
        self._end += n


def _integers(name: str, values, low: int, high: int, kinds: str = "iu") -> np.ndarray:
    """``values`` as a 1-D integer array with every value in [low, high], or a DronecastError."""
    a = np.asarray(values)
    if a.ndim != 1:
        raise DronecastError(f"{name} must be a 1-D array, got shape {a.shape}")
    if a.size and a.dtype.kind not in kinds:
        raise DronecastError(f"{name} must be integers, got dtype {a.dtype}")
    if a.size and (a.min() < low or a.max() > high):
        bad = int(np.flatnonzero((a < low) | (a > high))[0])
        raise DronecastError(f"{name} must lie in [{low}, {high}], got {a[bad]} at index {bad}")
    return a


def event_time_s(t_us):
    """An event or event-frame time (int µs, or an array of them) in seconds on the same stream clock:
    ``t_us / 1e6``. Events and frames keep the µs that event cameras and
    :class:`~dronecast.datasets.fred.events.Events` count; every other time of a Forecaster is seconds."""
    return t_us / 1e6


def _normalized(x1, y1, x2, y2, width: int, height: int) -> tuple:
    """Corners x1 y1 x2 y2 px as (cx, cy, w, h) in units of the width x height frame."""
    return (x1 + x2) / 2 / width, (y1 + y2) / 2 / height, (x2 - x1) / width, (y2 - y1) / height


def _checked_frame_ids(ids) -> list:
    """``ids`` as a list of distinct hashable track ids (an array's items as Python scalars)."""
    if isinstance(ids, str | bytes) or (isinstance(ids, np.ndarray) and ids.ndim != 1):
        raise DronecastError(f"ids is a 1-D sequence of track ids, got {type(ids).__name__} {ids!r}")
    try:
        ids = ids.tolist() if isinstance(ids, np.ndarray) else list(ids)
    except TypeError:
        raise DronecastError(f"ids is a sequence of track ids, got {type(ids).__name__} {ids!r}") from None
    try:
        if len(set(ids)) == len(ids):
            return ids
    except TypeError:  # unhashable: the rows say which
        pass
    first_row: dict[Hashable, int] = {}
    for row, track_id in enumerate(ids):
        try:
            first = first_row.setdefault(track_id, row)
        except TypeError:
            raise DronecastError(f"row {row}: a track id must be hashable, got {type(track_id).__name__} "
                                 f"{track_id!r}") from None
        if first != row:
            raise DronecastError(f"track id {track_id!r} appears twice in one frame, in rows {first} and {row}")
    return ids


def _check_hashable(track_id) -> None:
    try:
        hash(track_id)
    except TypeError:
        raise DronecastError(f"a track id must be hashable, got {type(track_id).__name__} {track_id!r}") from None


class Forecaster:
    """Per-track online forecaster over a box filter (``method``: cv | ca | last_four, with
    ``params``: a preset, a parameter file or :class:`KalmanParams`) or a trained run
    (:meth:`from_run`). ``calibration`` scales a filter's spread as in
    :func:`dronecast.forecast_boxes` (a :class:`Calibration` or a baselines calibration file)."""

    def __init__(self, method: str = "cv", params: KalmanParams | str = DEFAULT_PRESET,
                 config: StreamConfig = StreamConfig(), calibration: Calibration | str | Path | None = None,
                 frame_size_px: tuple[int, int] = FRED_SENSOR_PX):
        if method not in BOX_METHODS:
            raise DronecastError(f"unknown method {method!r}; expected one of {', '.join(BOX_METHODS)} "
                                 "(a trained row: Forecaster.from_run)")
        if len(frame_size_px) != 2 or not all(isinstance(v, int | np.integer) and 0 < v <= _MAX_SENSOR_PX
                                              for v in frame_size_px):
            raise DronecastError(f"frame_size_px is (width, height), integers in [1, {_MAX_SENSOR_PX}], got "
                                 f"{frame_size_px!r}")
        self.method, self.config, self.row, self._fused = method, config, None, None
        filter_model = "cv" if method == "last_four" else method
        chosen = params if isinstance(params, KalmanParams) else load_kalman_params(params).get(filter_model)
        if chosen is None or chosen.model != filter_model:
            raise DronecastError(f"no {filter_model} Kalman parameters in {params}")
        self.kalman, self.noise = chosen, filter_noise(chosen)
        key = "last_four" if method == "last_four" else f"{method}_kalman"
        self.calibration = None if calibration is None else load_calibration(calibration, key)
        self.frame_size_px = (int(frame_size_px[0]), int(frame_size_px[1]))
        self.scale = np.array([*self.frame_size_px, *self.frame_size_px], dtype=np.float64)
        self._start_stream()
        self._load_kernels()

    def _load_kernels(self) -> None:
        """Run the numba kernels of a forecast once on a made-up window, with the argument types of a real
        one: numba loads a kernel at its first call in a process (0.3 to 1 s from its cache, seconds when it
        compiles after an install), and that is now, not at the first forecast."""
        boxes, t_rel = np.full((1, self.config.history_boxes, 4), 0.5), np.zeros((1, self.config.history_boxes))
        t_rel[0] = np.arange(-self.config.history_boxes + 1, 1) * LABEL_PERIOD_S
        mean, std = np.full((1, 1, 4), 0.5), np.ones((1, 1, 4))
        corners_px(mean, std, self.scale, np.empty_like(mean), np.empty_like(std), np.empty(1, np.bool_))
        if self.row is None:
            filter_windows(boxes, np.array([self.config.history_boxes]), t_rel, np.array([[0.4]]), self.noise)
            box_forecast_px(self.method == "last_four", boxes, np.array([self.config.history_boxes]), t_rel,
                             np.zeros(1), math.nan, np.array([0.4]), *self.noise, self.scale, np.empty((1, 1)),
                             np.empty_like(mean), np.empty_like(std), np.empty(1, np.bool_))
            return
        _, cv_std, state = filter_windows(boxes, np.array([self.config.history_boxes]), t_rel, self._grid_s[None],
                                          self.noise)
        if self._fused is not None:
            image = None if self.row.image is None else np.zeros((1, 3, 64, 64), np.float32)
            self._fused.forecast(boxes, t_rel, self._grid_s, state, cv_std, image)
        if self.config.outcome_gate:
            forecast_gain_px(self._grid_s, np.zeros((len(self._grid_s), 2)), np.zeros((len(self._grid_s), 2)),
                             np.zeros((1, 3)), 0.5)

    def _start_stream(self) -> None:
        """Everything a stream changes, as before its first input."""
        self.tracks: dict[Hashable, _Track] = {}
        # (a last box time of the track, tie-break, id, track): one entry per live track (and, until they
        # reach the front, entries of removed tracks), oldest first. An entry is refreshed only when it
        # reaches the front, so updates never touch the heap.
        self._by_last_box: list[tuple[float, int, Hashable, _Track]] = []
        self._tie_break = itertools.count()
        self._recent_steps_s: deque[float] = deque(maxlen=self.config.rate_steps)  # any track's: a young track's too
        self.events = EventBuffer()
        self.frames: list[tuple[int, np.ndarray]] = []  # (label time µs, [2,H,W] masks), newest last
        self.now_s = -np.inf
        self.stats = {"boxes": 0, "late": 0, "segments": 0, "dropped": 0}
        self._warned: set[str] = set()

    @classmethod
    def from_run(cls, run: str | Path, config: StreamConfig = StreamConfig(), device: str = "cpu",
                 frame_size_px: tuple[int, int] | None = None) -> Forecaster:
        """A forecaster over a finished training run (its row, calibrated spread, and CV filter), for boxes
        on a ``frame_size_px`` sensor (default: the one it learned on)."""
        from dronecast.residual.run import TrainedRow

        return cls.from_row(TrainedRow.load(run, device), config, frame_size_px)

    @classmethod
    def from_pretrained(cls, name: str, config: StreamConfig = StreamConfig(), device: str = "cpu",
                        frame_size_px: tuple[int, int] | None = None) -> Forecaster:
        """A forecaster over a pretrained row shipped with dronecast (``dronecast pretrained`` lists them), for
        boxes on a ``frame_size_px`` sensor (default: the one it learned on)."""
        from dronecast.deploy.pretrained import pretrained_run

        return cls.from_run(pretrained_run(name), config, device, frame_size_px)

    @classmethod
    def from_row(cls, row, config: StreamConfig = StreamConfig(), frame_size_px: tuple[int, int] | None = None
                 ) -> Forecaster:
        """A forecaster over a loaded :class:`~dronecast.residual.run.TrainedRow`, for boxes on a
        ``frame_size_px`` sensor (default: the one it learned on; another is normalized by its own size,
        as ``dronecast evaluate --data`` does)."""
        from dronecast.residual.fused import FusedRow
        from dronecast.residual.fused_sequence import FusedSequenceRow

        size = tuple(row.frame.sensor_px) if frame_size_px is None else tuple(frame_size_px)
        if row.image is not None and size != tuple(row.frame.sensor_px):
            raise DronecastError(f"a {row.model.config.name} row reads the events of its own "
                                 f"{row.frame.sensor_px[0]}x{row.frame.sensor_px[1]} sensor; got frame_size_px {size}")
        if config.history_boxes != row.history_boxes:
            raise DronecastError(f"a {row.model.config.name} row reads {row.history_boxes} history boxes; the stream's "
                                 f"config keeps {config.history_boxes}")
        out = cls("cv", row.kalman, config, frame_size_px=size)
        out.row, out.method = row, row.model.config.name
        out.noise = filter_noise(row.kalman)
        # a row on the CPU runs as numba kernels where they are faster than PyTorch (docs/online.md, Latency);
        # a GPU row, and cnn-transformer, through PyTorch
        out._fused = (FusedRow.from_row(row) or FusedSequenceRow.from_row(row)) if row.device == "cpu" else None
        out._grid_s = np.arange(1, row.horizon_steps + 1) * row.frame.label_period_s  # the row's forecast times
        name = out.method
        out._methods = (name, f"cv ({name}: inputs outside its training range)", f"cv ({name}: {NOT_AHEAD})",
                        f"cv (short history for {name})")  # what Prediction.method says
        out._load_kernels()
        return out

    # -- input: each method checks everything first, then changes state ------------------------
    def update(self, track_id: Hashable, t_s: float, box_xyxy_px: Sequence[float]) -> bool:
        """Add a box (x1, y1, x2, y2 px) of a track at ``t_s`` (s); False when it was dropped as late."""
        _check_hashable(track_id)
        x1, y1, x2, y2 = self._checked_box(box_xyxy_px)
        t_s = self._checked_time_s(t_s, "box time")
        self._advance(t_s)
        width, height = self.frame_size_px
        return self._add_box(track_id, t_s, _normalized(x1, y1, x2, y2, width, height))

    def update_frame(self, t_s: float, ids: Sequence[Hashable] | np.ndarray, boxes_xyxy_px) -> np.ndarray:
        """Add one frame of a tracker: the boxes ``boxes_xyxy_px`` [N,4] (x1 y1 x2 y2 px) of the tracks
        ``ids`` [N] (distinct; an array's items are taken as Python scalars), all at ``t_s`` (s).

        The same as ``update(ids[i], t_s, boxes_xyxy_px[i])`` for i = 0 .. N-1 in order, except that
        every row is checked before any is taken: a bad row is an error naming it, and changes nothing.
        An empty frame (N = 0) moves the stream clock too, so that tracks the tracker lost are dropped
        on time. Returns [N] bool: False where a box was dropped as late."""
        ids = _checked_frame_ids(ids)
        normalized = self._checked_frame_boxes(ids, boxes_xyxy_px)
        t_s = self._checked_time_s(t_s, "box time")
        self._advance(t_s)
        taken = np.empty(len(ids), dtype=bool)
        for row, (track_id, box) in enumerate(zip(ids, normalized, strict=True)):  # each track's state, in order
            taken[row] = self._add_box(track_id, t_s, box)
        return taken

    def remove(self, track_id: Hashable) -> bool:
        """Forget a track (say, its tracker ended it): True if it was live; False, and nothing done, if it
        is unknown (never seen, removed, or dropped after silence). Its steps stay in the stream's rate
        estimate; a later box of the id starts a new track."""
        _check_hashable(track_id)
        return self.tracks.pop(track_id, None) is not None

    def reset(self) -> None:
        """Forget every track, buffered event and frame, the stream clock, the counts and the warnings
        given: the forecaster is as new (its method, parameters, row and configuration stay), say for
        the next video or a new clock."""
        self._start_stream()

    def warm_up(self) -> None:
        """Run one whole forecast on a throwaway track, then reset (the constructor already loaded the
        numba kernels; this also makes PyTorch's first call for the rows that use it): call it on a
        forecaster with no tracks yet, so that no latency a caller measures includes a one-off cost. A
        CNN row's whole forecast is not run (it needs events or frames): its filter path is, and the
        constructor has run its network once on an empty cutout."""
        if self.tracks or self.now_s > -np.inf or len(self.events.t_us) or self.frames:
            raise DronecastError("warm_up() is for a new forecaster (it resets it); call it before the first box")
        width, height = self.frame_size_px
        boxes = self.config.history_boxes if self.row is None or self.row.image is None else 2
        # one label period of the row (any rate the stream accepts for a filter) between boxes and ahead
        step_s = min(self.row.frame.label_period_s if self.row else LABEL_PERIOD_S, self.config.max_period_s)
        box = (0.45 * width, 0.45 * height, 0.55 * width, 0.55 * height)
        try:
            for k in range(boxes):
                self.update("warm-up", k * step_s, box)
            self.predict("warm-up", [step_s])
        finally:
            self.reset()

    def _add_box(self, track_id: Hashable, t_s: float, box) -> bool:
        """Take a checked box (normalized cx, cy, w, h) of a track at ``t_s``, the clock already there;
        False when it is late."""
        track = self.tracks.get(track_id)
        if track is None:
            track = self._new_track(track_id, t_s)
        elif t_s < track.last_t_s:
            self.stats["late"] += 1
            self._warn_if_most_late()
            return False
        step_s = t_s - track.last_t_s  # inf for the track's first box
        if not 0 < step_s <= self._longest_joining_step_s(track):  # a gap, a duplicate time, the first box
            track.count = 0
            track.segment_starts += 1
            self.stats["segments"] += 1
            if self.row is not None and self.config.outcome_gate:  # the gate scores each segment afresh
                track.outcomes = TrackOutcomes(self.row.frame.label_period_s)
        if 0 < step_s < math.inf:
            track.add_step(step_s)
            self._recent_steps_s.append(step_s)
        track.push(t_s, box)
        if track.outcomes is not None:
            track.outcomes.observe(t_s, box[0] * self.frame_size_px[0], box[1] * self.frame_size_px[1])
        track.boxes_seen += 1
        self.stats["boxes"] += 1
        if track.count == 1:
            self._warn_if_most_start_segments(track_id, track)
        return True

    def add_events(self, events: Events) -> None:
        """Append :class:`~dronecast.datasets.fred.events.Events` (``dronecast.Events(x, y, p, t_us)``: [E]
        pixel x, y, polarity 0/1 and time ``t_us``, int µs on the stream clock, as event cameras count;
        :func:`event_time_s` gives seconds), in time order. Those older than any cutout still needs are
        let go."""
        from dronecast.datasets.fred.events import Events
        from dronecast.inputs.cstr import CutoutConfig

        if not isinstance(events, Events):
            raise DronecastError(f"add_events takes an Events (dronecast.Events(x, y, p, t_us)), got "
                                 f"{type(events).__name__}")
        width, height = self.frame_size_px
        x, y = _integers("event x", events.x, 0, width - 1), _integers("event y", events.y, 0, height - 1)
        p = _integers("event polarity", events.p, 0, 1, kinds="iub")
        t_us = _integers("event t_us", events.t_us, _INT64.min, _INT64.max)
        if not len(x) == len(y) == len(p) == len(t_us):
            raise DronecastError(f"events' x, y, p and t_us must have equal lengths, got {len(x)}, {len(y)}, "
                                 f"{len(p)} and {len(t_us)}")
        if len(t_us) == 0:
            return
        t_us = t_us.astype(np.int64)
        back = np.flatnonzero(t_us[1:] < t_us[:-1])
        if len(back):
            raise DronecastError(f"event times must not decrease: event {back[0] + 1} at {t_us[back[0] + 1]} µs "
                                 f"follows {t_us[back[0]]} µs")
        ev = self.events
        if len(ev.t_us) and t_us[0] < ev.t_us[-1]:
            raise DronecastError(f"events must follow the stored ones: the first is at {t_us[0]} µs, the newest "
                                 f"stored at {ev.t_us[-1]} µs")
        self._checked_time_s(event_time_s(t_us[0]), "first event time")
        newest_s = self._checked_time_s(event_time_s(t_us[-1]), "last event time")
        keep_from = t_us[-1] - CutoutConfig().window_us - round(self.config.drop_after_s * 1e6)
        ev.append({"x": x, "y": y, "p": p, "t_us": t_us}, keep_from)
        self._advance(newest_s)

    def add_frame(self, t_us: int, frame: np.ndarray | str | Path) -> None:
        """Add a FRED event frame (a PNG path or its [2,H,W] negative/positive masks) whose label
        time is ``t_us`` (int µs on the stream clock: the end of its accumulation; :func:`event_time_s`
        gives seconds), for EF rows."""
        from dronecast.datasets.fred.frames import read_event_frame

        try:
            t_us = operator.index(t_us)
        except TypeError:
            raise DronecastError(f"a frame's time is an integer (µs), got {t_us!r}") from None
        if not _INT64.min <= t_us <= _INT64.max:
            raise DronecastError(f"a frame's time must fit int64 µs, got {t_us}")
        if self.frames and t_us <= self.frames[-1][0]:
            raise DronecastError(f"frames must arrive in time order: {t_us} µs after {self.frames[-1][0]} µs")
        t_s = self._checked_time_s(event_time_s(t_us), "frame time")
        width, height = self.frame_size_px
        # a copy of an array: the caller may reuse its buffer for the next frame
        masks = read_event_frame(frame, width, height) if isinstance(frame, str | Path) else np.array(frame)
        if masks.shape != (2, height, width):
            raise DronecastError(f"an event frame is [2, {height}, {width}] negative/positive masks, got shape "
                                 f"{masks.shape}")
        if masks.dtype.kind not in "biuf" or not np.isfinite(masks).all() or masks.min() < 0 or masks.max() > 1:
            raise DronecastError(f"an event frame's masks must be finite values in [0, 1], got dtype {masks.dtype}"
                                 + (f", values {masks.min()} to {masks.max()}" if masks.dtype.kind in "biuf" else ""))
        self.frames = [f for f in self.frames if f[0] >= t_us - round(self.config.drop_after_s * 1e6)]
        self.frames.append((t_us, masks))
        self._advance(t_s)

    def _checked_box(self, box_xyxy_px) -> tuple[float, float, float, float]:
        if type(box_xyxy_px) in (tuple, list) and len(box_xyxy_px) == 4 and all(
                type(v) in (float, int) for v in box_xyxy_px):  # a tracker's usual box: no array made
            return self._checked_corners([float(v) for v in box_xyxy_px], box_xyxy_px)
        try:
            box = np.asarray(box_xyxy_px, dtype=np.float64)
        except (TypeError, ValueError):
            box = None
        return self._checked_corners(box.tolist() if box is not None and box.shape == (4,) else None, box_xyxy_px)

    def _checked_corners(self, values: list[float] | None, given=None) -> tuple[float, float, float, float]:
        """``values``, 4 floats x1 y1 x2 y2 px (None: ``given`` is not 4 numbers), if they are a box to take."""
        if values is None or not all(map(math.isfinite, values)):
            shown = values if given is None else given
            raise DronecastError(f"a box is 4 finite numbers x1 y1 x2 y2 (px), got {shown!r}")
        x1, y1, x2, y2 = values
        if x2 < x1 or y2 < y1:
            raise DronecastError(f"a box has x1 <= x2 and y1 <= y2, got ({x1:g}, {y1:g}, {x2:g}, {y2:g})")
        width, height = self.frame_size_px
        if x2 <= 0 or y2 <= 0 or x1 >= width or y1 >= height:  # as read_coordinates refuses an off-frame line
            raise DronecastError(f"a box must overlap the {width}x{height} frame, got ({x1:g}, {y1:g}, {x2:g}, "
                                 f"{y2:g})")
        return x1, y1, x2, y2

    def _checked_frame_boxes(self, ids: list, boxes_xyxy_px) -> np.ndarray | list:
        """A frame's boxes ``boxes_xyxy_px`` [N,4] x1 y1 x2 y2 px, N = len(ids), as normalized (cx, cy, w, h)
        rows, if every row is a box ``update`` takes; else an error naming the first row that is not."""
        try:
            boxes = np.asarray(boxes_xyxy_px, dtype=np.float64)
        except (TypeError, ValueError):  # ragged, or not numbers
            boxes = None
        if boxes is None or boxes.shape != (len(ids), 4):  # the rows, one by one, say what is wrong
            return self._checked_rows(ids, boxes_xyxy_px, self._checked_box)
        if len(ids) >= ROWS_CHECKED_AS_ARRAYS and self._all_taken(boxes):
            with np.errstate(over="ignore"):  # a box 1e308 px wide is inf wide, as with Python's floats
                return to_centre_size(boxes) / self.scale  # _normalized's numbers
        return self._checked_rows(ids, boxes.tolist(), self._checked_corners)

    def _all_taken(self, boxes: np.ndarray) -> bool:
        """Whether ``_checked_corners`` takes every row of [N,4] boxes: its rules on all rows at once."""
        lo, hi = boxes[:, :2], boxes[:, 2:]
        return bool(((lo <= hi) & (hi > 0) & (lo < self.scale[:2])).all() and np.isfinite(boxes).all())  # NaN fails

    def _checked_rows(self, ids: list, boxes_xyxy_px, check_box) -> list:
        """The frame's boxes as normalized rows, each checked by ``check_box``; an error names the row."""
        as_array = isinstance(boxes_xyxy_px, np.ndarray) and boxes_xyxy_px.ndim > 0
        try:
            rows = boxes_xyxy_px.tolist() if as_array else list(boxes_xyxy_px)
        except TypeError:  # not a sequence
            rows = None
        if rows is None or len(rows) != len(ids):
            got = f"{len(rows)} rows" if rows is not None else f"{type(boxes_xyxy_px).__name__} {boxes_xyxy_px!r}"
            raise DronecastError(f"boxes_xyxy_px must be [N,4] x1 y1 x2 y2 px, a row for each of the {len(ids)} "
                                 f"ids; got {got}")
        normalized = []
        for row, box in enumerate(rows):
            try:
                normalized.append(_normalized(*check_box(box), *self.frame_size_px))
            except DronecastError as error:
                raise DronecastError(f"row {row} (track {ids[row]!r}): {error}") from None
        return normalized

    def _checked_time_s(self, t_s, what: str) -> float:
        """``t_s`` as a float, if finite and within ``max_jump_s`` of the stream clock (once it is set)."""
        try:
            t_s = float(t_s)
        except (TypeError, ValueError):
            raise DronecastError(f"{what} must be a number (s), got {t_s!r}") from None
        if not math.isfinite(t_s):
            raise DronecastError(f"{what} must be finite, got {t_s}")
        if self.now_s > -math.inf and abs(t_s - self.now_s) > self.config.max_jump_s:
            raise DronecastError(f"{what} {t_s:.6g} s is {t_s - self.now_s:+.6g} s from the stream clock "
                                 f"({self.now_s:.6g} s); an input more than max_jump_s = "
                                 f"{self.config.max_jump_s:g} s away is on another clock (µs given as s?)")
        return t_s

    def _longest_joining_step_s(self, track: _Track) -> float:
        """``gap_factor`` typical steps: the lower quartile of the track's recent steps (with the
        stream's, until it has ``rate_steps``), at most ``max_period_s``."""
        own = track.sorted_steps_s
        steps = own if len(own) == self.config.rate_steps else sorted([*own, *self._recent_steps_s])
        typical_s = steps[len(steps) // 4] if steps else self.config.max_period_s
        return self.config.gap_factor * min(typical_s, self.config.max_period_s)

    def _new_track(self, track_id: Hashable, t_s: float) -> _Track:
        track = self.tracks[track_id] = _Track(self.config.history_boxes, self.config.rate_steps)
        heapq.heappush(self._by_last_box, (t_s, next(self._tie_break), track_id, track))
        return track

    def _advance(self, t_s: float) -> None:
        """Move the stream clock to ``t_s`` (if later) and drop the tracks it leaves silent."""
        if t_s <= self.now_s:
            return
        self.now_s = t_s
        heap, drop_after_s = self._by_last_box, self.config.drop_after_s
        while heap and t_s - heap[0][0] > drop_after_s:
            _, _, track_id, track = heap[0]
            if self.tracks.get(track_id) is not track:  # removed (and perhaps started anew) since
                heapq.heappop(heap)
            elif t_s - track.last_t_s > drop_after_s:
                heapq.heappop(heap)
                del self.tracks[track_id]
                self.stats["dropped"] += 1
            else:  # it had boxes since the entry was made: back in, at its last box
                heapq.heapreplace(heap, (track.last_t_s, next(self._tie_break), track_id, track))

    def _warn_if_most_start_segments(self, track_id: Hashable, track: _Track) -> None:
        if ("segments" in self._warned or track.boxes_seen < self.config.history_boxes
                or 2 * track.segment_starts <= track.boxes_seen):
            return
        self._warned.add("segments")
        warnings.warn(f"track {track_id!r}: {track.segment_starts} of its {track.boxes_seen} boxes started a new "
                      f"segment (a step over {self._longest_joining_step_s(track):.3g} s is a gap for it), so "
                      f"its forecasts see few boxes; trackers slower than {1 / self.config.max_period_s:g} Hz or "
                      "with irregular steps need a larger StreamConfig.max_period_s or gap_factor", stacklevel=4)

    def _warn_if_most_late(self) -> None:
        late, seen = self.stats["late"], self.stats["late"] + self.stats["boxes"]
        if "late" in self._warned or seen < self.config.history_boxes or 2 * late <= seen:
            return
        self._warned.add("late")
        warnings.warn(f"{late} of {seen} boxes were older than their track's last and were dropped as late: are "
                      "the boxes in time order, on one clock?", stacklevel=4)

    # -- output --------------------------------------------------------------------------------
    def predict(self, track_id: Hashable, horizons_s: Sequence[float], now_s: float | None = None) -> Prediction:
        """The forecast of one track for the times ``now_s`` (default: its last box's) + ``horizons_s``."""
        _check_hashable(track_id)
        if track_id not in self.tracks:
            raise DronecastError(f"no track {track_id!r} (never seen, or dropped after "
                                 f"{self.config.drop_after_s:g} s of silence)")
        return self.predict_all(horizons_s, now_s, [track_id])[track_id]

    def predict_all(self, horizons_s: Sequence[float], now_s: float | None = None,
                    track_ids: Sequence[Hashable] | None = None) -> dict[Hashable, Prediction]:
        """Forecasts of every live track (or of ``track_ids``), computed in one batch."""
        horizons = self._checked_horizons(horizons_s)
        if now_s is not None:
            try:
                now_s = float(now_s)
            except (TypeError, ValueError):
                raise DronecastError(f"now_s must be a number (s), got {now_s!r}") from None
            if not math.isfinite(now_s):
                raise DronecastError(f"now_s must be finite, got {now_s}")
        ids = [k for k in (self.tracks if track_ids is None else track_ids) if k in self.tracks]
        if not ids:
            return {}
        tracks = [self.tracks[k] for k in ids]
        n = len(tracks)
        if self.row is None and self.calibration is None:  # the whole forecast in one kernel call
            return self._box_forecasts(ids, tracks, horizons, now_s)
        last = np.array([tr.last_t_s for tr in tracks])
        times = (last if now_s is None else np.full(n, now_s))[:, None] + horizons
        lead = times - last[:, None]
        if lead[:, 0].min() <= 0:  # horizons are non-decreasing: the first is the nearest
            raise DronecastError(_NOT_AFTER)
        boxes = tracks[0].boxes[None] if n == 1 else np.stack([tr.boxes for tr in tracks])
        t_rel = (tracks[0].t_s[None] if n == 1 else np.stack([tr.t_s for tr in tracks])) - last[:, None]
        if self.row is None:  # a filter forecasts every track
            mean, std = self._filters(boxes, np.array([tr.count for tr in tracks]), t_rel, lead)
            method = [self.method] * n
        else:
            mean, std, times, method = self._row_or_filter(tracks, boxes, t_rel, lead, last, times)
        xyxy, spread, no_spread = np.empty_like(mean), np.empty_like(std), np.empty(n, np.bool_)
        corners_px(mean, std, self.scale, xyxy, spread, no_spread)
        return {k: Prediction(times[i], xyxy[i], None if no_spread[i] else spread[i], method[i])
                for i, k in enumerate(ids)}

    def _box_forecasts(self, ids, tracks, horizons, now_s) -> dict[Hashable, Prediction]:
        """:meth:`predict_all` of a filter or last-four without a calibration: one kernel call."""
        n, t = len(tracks), len(horizons)
        if n == 1:
            track = tracks[0]
            boxes, t_s, count, last = track.boxes[None], track.t_s[None], np.array([track.count]), np.array(
                [track.last_t_s])
        else:
            boxes, t_s = np.stack([tr.boxes for tr in tracks]), np.stack([tr.t_s for tr in tracks])
            count, last = np.array([tr.count for tr in tracks]), np.array([tr.last_t_s for tr in tracks])
        times, xyxy, spread = np.empty((n, t)), np.empty((n, t, 4)), np.empty((n, t, 4))
        no_spread = np.empty(n, np.bool_)
        init, proc, meas = self.noise
        if box_forecast_px(self.method == "last_four", boxes, count, t_s, last, math.nan if now_s is None else now_s,
                            horizons, init, proc, meas, self.scale, times, xyxy, spread, no_spread) <= 0:
            raise DronecastError(_NOT_AFTER)
        method = self.method
        if n == 1:
            return {ids[0]: Prediction(times[0], xyxy[0], None if no_spread[0] else spread[0], method)}
        return {k: Prediction(times[i], xyxy[i], None if no_spread[i] else spread[i], method)
                for i, k in enumerate(ids)}

    def _row_or_filter(self, tracks, boxes, t_rel, lead, last, times):
        """(boxes, std, forecast times, method per track) of a trained row: the row forecasts the tracks
        with a full history (behind its range guard and the outcome gate), the filter the others."""
        count = np.array([tr.count for tr in tracks])
        full = count >= self.config.history_boxes
        if full.all():  # a stream's usual case: no track to leave to the filter
            mean, std, gated, outside, steps = self._trained(boxes, t_rel, lead, last, tracks)
            return mean, std, last[:, None] + steps * self.row.frame.label_period_s, self._row_methods(outside, gated)
        mean, std = np.empty((*lead.shape, 4)), np.empty((*lead.shape, 4))
        short = np.flatnonzero(~full)
        mean[short], std[short] = self._filters(boxes[short], count[short], t_rel[short], lead[short])
        method = [self._methods[3]] * len(tracks)
        if full.any():
            rows = np.flatnonzero(full)
            mean[rows], std[rows], gated, outside, steps = self._trained(
                boxes[rows], t_rel[rows], lead[rows], last[rows], [tracks[i] for i in rows])
            times[rows] = last[rows, None] + steps * self.row.frame.label_period_s
            for i, name in zip(rows.tolist(), self._row_methods(outside, gated), strict=True):
                method[i] = name
        return mean, std, times, method

    def _row_methods(self, outside: np.ndarray, gated: np.ndarray) -> list[str]:
        """``Prediction.method`` of full-history tracks: the row, or the filter and why."""
        row, outside_method, gated_method, _ = self._methods
        return [outside_method if o else gated_method if g else row
                for o, g in zip(outside.tolist(), gated.tolist(), strict=True)]

    def _filters(self, boxes, count, t_rel, lead):
        """(boxes, std) of the box filter for these tracks (std NaN: last-four without a calibration)."""
        if self.method == "last_four":
            from dronecast.filters.extrapolate import last_four_forecast

            if count.min() >= 4:  # every track has its four points (a stream's usual case: one call)
                mean = last_four_forecast(boxes, t_rel, lead)
            else:
                mean = np.empty((*lead.shape, 4))
                points = np.minimum(count, 4)
                mean[points == 1] = boxes[points == 1, -1:]  # one box: no line yet, the box is held
                for n_points in np.unique(points[points > 1]):  # at most 3 groups: 2, 3 or 4 points
                    rows = np.flatnonzero(points == n_points)
                    mean[rows] = last_four_forecast(boxes[rows], t_rel[rows], lead[rows], points=int(n_points))
            std = np.full_like(mean, np.nan)
        else:
            mean, std = filter_forecast_windows(boxes, count, t_rel, lead, self.noise)
        if self.calibration is not None:
            return mean, self.calibration.apply_at_leads(std, lead)
        return mean, std  # last-four's NaN: no spread

    def _trained(self, boxes, t_rel, lead, anchor_s, tracks):
        """(boxes, std) at the asked leads, which tracks the outcome gate gave the filter [B] bool, which
        the range guard abstained on [B] bool (the filter's forecast), and the label steps forecast [B,T]."""
        row = self.row
        period_s = row.frame.label_period_s
        steps = np.rint(lead / period_s).astype(np.int64)
        if steps.min() < 1 or steps.max() > row.horizon_steps:
            raise DronecastError(f"{self.method} forecasts 1 to {row.horizon_steps} label periods after the last "
                                 f"box; asked for up to {lead.max():.3f} s")
        grid = self._grid_s
        future = grid[None] if len(boxes) == 1 else np.repeat(grid[None], len(boxes), 0)
        # the head's base, the CV filter's std on the grid, from the kernel (the same numbers as the torch path)
        cv_mean, cv_std, state = filter_windows(boxes, np.full(len(boxes), boxes.shape[1]), t_rel, future, self.noise)
        image = None if row.image is None else self._cutouts(boxes, anchor_s)
        if self._fused is not None and len(boxes) <= self._fused.max_batch:
            mean, std, abstained = self._fused.forecast(boxes, t_rel, grid, state, cv_std, image)
        else:  # PyTorch: FRED's cnn-transformer, a row on a GPU, or more windows than its kernels beat it at
            f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
            mean, std = row.forecast(f32(boxes), f32(t_rel), f32(future), None if image is None else f32(image),
                                     torch.from_numpy(cv_std), torch.from_numpy(state))
            mean, std = mean.double().numpy(), std.double().numpy()
            abstained = getattr(row.model, "last_abstained", None)  # the range guard's: the filter's forecast
            abstained = np.zeros(len(boxes), bool) if abstained is None else abstained.cpu().numpy()
        gated = np.zeros(len(boxes), bool)
        if self.config.outcome_gate:
            cv_px = cv_mean[..., :2] * self.scale[:2]  # [B,T,2]
            row_px = mean[..., :2] * self.scale[:2]
            row_px[abstained] = cv_px[abstained]
            times_s = anchor_s[:, None] + grid
            for i, track in enumerate(tracks):  # decided on the forecasts scored so far; this one is scored later
                gated[i] = not track.outcomes.use_row
                track.outcomes.expect(times_s[i], row_px[i], cv_px[i])
            if gated.any():
                mean[gated], std[gated] = cv_mean[gated], cv_std[gated]
        rows = np.arange(len(boxes))[:, None]
        return mean[rows, steps - 1], std[rows, steps - 1], gated, abstained, steps

    def _cutouts(self, boxes: np.ndarray, anchor_s: np.ndarray) -> np.ndarray:
        """[B,3,64,64] cutouts in [0, 1] at each anchor, quantized to 8 bits as prepared inputs are."""
        from dronecast.datasets.fred.events import Events
        from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts
        from dronecast.inputs.event_frames import event_frame_cutouts
        from dronecast.inputs.prepare import quantize_cutouts

        cut = CutoutConfig()
        anchors = np.rint(anchor_s * 1e6).astype(np.int64)
        centre = boxes[:, -1, :2] * self.scale[:2]
        if self.row.image == "cstr":
            ev = self.events
            a, b = np.searchsorted(ev.t_us, [anchors.min() - cut.window_us, anchors.max()], side="left")
            b = int(np.searchsorted(ev.t_us, anchors.max(), side="right"))
            recent = Events(ev.x[a:b], ev.y[a:b], ev.p[a:b], ev.t_us[a:b], *self.frame_size_px)
            out = cstr_cutouts(recent, anchors, centre, cut)
        else:
            if not self.frames:
                raise DronecastError(f"{self.method} reads event frames: add them with add_frame")
            t = np.array([f[0] for f in self.frames])
            out, found = event_frame_cutouts(t, [f[1] for f in self.frames], anchors, centre, cut)
            if not found.all():
                raise DronecastError(f"{self.method}: no event frame ending by the anchor of some tracks")
        return quantize_cutouts(out).astype(np.float32) / 255.0

    @staticmethod
    def _checked_horizons(horizons_s) -> np.ndarray:
        if isinstance(horizons_s, tuple | list) and 0 < len(horizons_s) <= 8 and all(
                type(h) is float and 0 < h < math.inf for h in horizons_s) and all(
                a <= b for a, b in itertools.pairwise(horizons_s)):
            return np.array(horizons_s)  # a few floats, as most callers ask: checked without NumPy's per-call cost
        try:
            horizons = np.asarray(horizons_s, dtype=np.float64)
        except (TypeError, ValueError):
            raise DronecastError(f"horizons are seconds after now, got {horizons_s!r}") from None
        if horizons.ndim != 1 or len(horizons) == 0:
            raise DronecastError(f"horizons must be a non-empty 1-D sequence of seconds, got shape {horizons.shape}")
        if not (np.isfinite(horizons).all() and (horizons > 0).all() and (np.diff(horizons) >= 0).all()):
            raise DronecastError(f"horizons must be finite, positive and non-decreasing seconds, got "
                                 f"{horizons.tolist()}")
        return horizons
