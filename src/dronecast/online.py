"""Online forecasting: boxes arrive from your tracker, events from your camera, forecasts when asked.

>>> f = Forecaster("cv")
>>> for k in range(13):
...     _ = f.update("drone-1", k / 30, (600 + 3 * k, 350, 640 + 3 * k, 380))  # x1 y1 x2 y2 px, moving right
>>> p = f.predict("drone-1", [0.4])
>>> [round(v) for v in p.boxes_xyxy_px[0]], bool(p.std_px[0, 0] > 0)
([671, 350, 711, 380], True)

Rules, per track (``track_id``: any hashable), on one stream clock (seconds; events in µs on it):

- a forecast uses the newest ``StreamConfig.history_boxes`` boxes (13) of the track's current
  *segment*, the last one its anchor, exactly as an offline window of FRED does;
- a box more than ``max_step_s`` after the previous one (FRED's windows: 1.5 label periods) starts a
  new segment, and so does a box at the same time as the previous one (FRED cuts its tracks there:
  the label is ambiguous);
- a box older than the track's last is dropped and counted (``stats["late"]``); streams in time
  order therefore give what the offline windows give;
- between boxes a track *coasts*: ``predict(..., now_s=t)`` forecasts for t + horizons from its last box;
- a track whose last box is more than ``drop_after_s`` behind the newest time the stream has seen
  (boxes or events) is dropped;
- the box filters (cv, ca, last_four) forecast from one box on (last_four holds a lone box still); a
  trained row needs a full history and, until it has one, answers with its CV filter
  (``Prediction.method`` says which);
- a trained row forecasts on the 30 Hz label grid after the last box: a requested time takes the
  nearest step, 1 to the trained horizon's count. The filters forecast at any time.

A CNN row reads the event stream (``add_events``, CSTR rows) or event frames (``add_frame``, EF
rows); the cutout is taken at the anchor as ``dronecast prepare`` takes it.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dronecast.constants import HISTORY_BOXES, LABEL_PERIOD_S, SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.errors import DronecastError
from dronecast.filters.online import filter_forecast_windows, filter_noise
from dronecast.filters.params import KalmanParams, load_kalman_params
from dronecast.fred.annotations import MAX_STEP_US
from dronecast.uncertainty import Calibration, load_calibration

FILTERS = ("cv", "ca", "last_four")
_SCALE = np.array([SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX], dtype=np.float64)


@dataclass(frozen=True)
class StreamConfig:
    history_boxes: int = HISTORY_BOXES  # boxes a forecast uses, the newest of the current segment
    max_step_s: float = MAX_STEP_US / 1e6  # a longer gap between boxes starts a new segment
    drop_after_s: float = 1.0  # a track this far behind the stream clock is dropped

    def __post_init__(self) -> None:
        if self.history_boxes < 2 or self.max_step_s <= 0 or self.drop_after_s <= 0:
            raise DronecastError("history_boxes must be at least 2, max_step_s and drop_after_s positive")


@dataclass
class Prediction:
    """One track's forecast: times ``t_s`` [T] on the stream clock, boxes (x1, y1, x2, y2) [T,4]
    and the std of each corner coordinate [T,4] in px (None: no spread), by ``method``."""

    t_s: np.ndarray
    boxes_xyxy_px: np.ndarray
    std_px: np.ndarray | None
    method: str


@dataclass
class _Track:
    boxes: np.ndarray  # [S,4] normalized cx, cy, w, h, newest last
    t_s: np.ndarray  # [S]
    count: int = 0  # boxes of the current segment held (at most S)
    last_t_s: float = -np.inf

    def push(self, t_s: float, box: np.ndarray) -> None:
        self.boxes[:-1], self.t_s[:-1] = self.boxes[1:], self.t_s[1:]
        self.boxes[-1], self.t_s[-1] = box, t_s
        self.count = min(self.count + 1, len(self.t_s))
        self.last_t_s = t_s


@dataclass
class _Events:
    """The newest events, enough for a CSTR cutout at any anchor still being forecast."""

    x: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))
    y: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))
    p: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))
    t_us: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class Forecaster:
    """Per-track online forecaster over a box filter (``method``: cv | ca | last_four, with
    ``params``: a preset, a parameter file or :class:`KalmanParams`) or a trained run
    (:meth:`from_run`). ``calibration`` scales a filter's spread as in
    :func:`dronecast.forecast_boxes` (a :class:`Calibration` or a baselines calibration file)."""

    def __init__(self, method: str = "cv", params: KalmanParams | str = "fred-paper",
                 config: StreamConfig = StreamConfig(), calibration: Calibration | str | Path | None = None,
                 frame_size_px: tuple[int, int] = (SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX)):
        if method not in FILTERS:
            raise DronecastError(f"unknown method {method!r}; expected one of {', '.join(FILTERS)} "
                                 "(a trained row: Forecaster.from_run)")
        self.method, self.config, self.row = method, config, None
        filter_model = "cv" if method == "last_four" else method
        chosen = params if isinstance(params, KalmanParams) else load_kalman_params(params).get(filter_model)
        if chosen is None or chosen.model != filter_model:
            raise DronecastError(f"no {filter_model} Kalman parameters in {params}")
        self.kalman, self.noise = chosen, filter_noise(chosen)
        key = "last_four" if method == "last_four" else f"{method}_kalman"
        self.calibration = None if calibration is None else load_calibration(calibration, key)
        self.scale = np.array([*frame_size_px, *frame_size_px], dtype=np.float64)
        self.tracks: dict[Hashable, _Track] = {}
        self.events = _Events()
        self.frames: list[tuple[int, np.ndarray]] = []  # (label time µs, [2,H,W] masks), newest last
        self.now_s = -np.inf
        self.stats = {"boxes": 0, "late": 0, "segments": 0, "dropped": 0}

    @classmethod
    def from_run(cls, run: str | Path, config: StreamConfig = StreamConfig(), device: str = "cpu") -> Forecaster:
        """A forecaster over a finished training run (its row, calibrated spread, and CV filter)."""
        from dronecast.residual.scale import TrainedRow

        return cls.from_row(TrainedRow.load(run, device), config)

    @classmethod
    def from_row(cls, row, config: StreamConfig = StreamConfig()) -> Forecaster:
        """A forecaster over a loaded :class:`~dronecast.residual.scale.TrainedRow`."""
        out = cls("cv", row.kalman, config)
        out.row, out.method = row, row.model.config.name
        out.noise = filter_noise(row.kalman)
        return out

    # -- input ---------------------------------------------------------------------------------
    def update(self, track_id: Hashable, t_s: float, box_xyxy_px: Sequence[float]) -> bool:
        """Add a box (x1, y1, x2, y2 px) of a track at ``t_s``; False when it was dropped as late."""
        t_s = float(t_s)
        box = np.asarray(box_xyxy_px, dtype=np.float64)
        if box.shape != (4,) or not (np.isfinite(box).all() and np.isfinite(t_s)):
            raise DronecastError(f"a box is 4 finite numbers x1 y1 x2 y2 at a finite time, got {box_xyxy_px!r} "
                                 f"at {t_s!r}")
        self._advance(t_s)
        track = self.tracks.get(track_id)
        if track is None:
            s = self.config.history_boxes
            track = self.tracks[track_id] = _Track(np.zeros((s, 4)), np.zeros(s))
        if t_s < track.last_t_s:
            self.stats["late"] += 1
            return False
        if not 0 < t_s - track.last_t_s <= self.config.max_step_s:  # a gap, a duplicate time, or the first box
            track.count = 0
            self.stats["segments"] += 1
        x1, y1, x2, y2 = box
        track.push(t_s, np.array([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]) / self.scale)
        self.stats["boxes"] += 1
        return True

    def add_events(self, x: np.ndarray, y: np.ndarray, p: np.ndarray, t_us: np.ndarray) -> None:
        """Append events (pixel x, y, polarity 0/1, time µs on the stream clock, in time order);
        those older than any cutout still needs are let go."""
        from dronecast.inputs.cstr import CutoutConfig

        t_us = np.asarray(t_us, dtype=np.int64)
        if len(t_us) == 0:
            return
        if (np.diff(t_us) < 0).any() or (len(self.events.t_us) and t_us[0] < self.events.t_us[-1]):
            raise DronecastError("events must arrive in time order")
        ev = self.events
        keep_from = t_us[-1] - CutoutConfig().window_us - round(self.config.drop_after_s * 1e6)
        start = int(np.searchsorted(ev.t_us, keep_from))
        self.events = _Events(*(np.concatenate([old[start:], np.asarray(new, dtype=old.dtype)]) for old, new in
                                ((ev.x, x), (ev.y, y), (ev.p, p), (ev.t_us, t_us))))
        self._advance(t_us[-1] / 1e6)

    def add_frame(self, t_us: int, frame: np.ndarray | str | Path) -> None:
        """Add a FRED event frame (a PNG path or its [2,H,W] negative/positive masks) whose label
        time is ``t_us`` (µs: the end of its accumulation), for EF rows."""
        from dronecast.fred.frames import read_event_frame

        masks = read_event_frame(frame) if isinstance(frame, str | Path) else np.asarray(frame)
        self.frames = [f for f in self.frames if f[0] >= t_us - round(self.config.drop_after_s * 1e6)]
        self.frames.append((int(t_us), masks))
        self._advance(t_us / 1e6)

    def _advance(self, t_s: float) -> None:
        if t_s <= self.now_s:
            return
        self.now_s = t_s
        silent = [k for k, tr in self.tracks.items() if t_s - tr.last_t_s > self.config.drop_after_s]
        for k in silent:
            del self.tracks[k]
        self.stats["dropped"] += len(silent)

    # -- output --------------------------------------------------------------------------------
    def predict(self, track_id: Hashable, horizons_s: Sequence[float], now_s: float | None = None) -> Prediction:
        """The forecast of one track for the times ``now_s`` (default: its last box's) + ``horizons_s``."""
        if track_id not in self.tracks:
            raise DronecastError(f"no track {track_id!r} (never seen, or dropped after "
                                 f"{self.config.drop_after_s:g} s of silence)")
        return self.predict_all(horizons_s, now_s, [track_id])[track_id]

    def predict_all(self, horizons_s: Sequence[float], now_s: float | None = None,
                    track_ids: Sequence[Hashable] | None = None) -> dict[Hashable, Prediction]:
        """Forecasts of every live track (or of ``track_ids``), computed in one batch."""
        ids = [k for k in (self.tracks if track_ids is None else track_ids) if k in self.tracks]
        if not ids:
            return {}
        tracks = [self.tracks[k] for k in ids]
        horizons = np.asarray(horizons_s, dtype=np.float64)
        last = np.array([tr.last_t_s for tr in tracks])
        times = (last if now_s is None else np.full(len(ids), float(now_s)))[:, None] + horizons[None]
        lead = times - last[:, None]
        if (lead <= 0).any():
            raise DronecastError("forecast times must lie after each track's last box")
        boxes = np.stack([tr.boxes for tr in tracks])
        t_rel = np.stack([tr.t_s for tr in tracks]) - last[:, None]
        count = np.array([tr.count for tr in tracks])
        # a trained row forecasts the tracks with a full history; the others, and every track of a
        # filter, get the filter
        full = np.zeros(len(ids), bool) if self.row is None else count >= self.config.history_boxes
        mean, std = np.empty((*lead.shape, 4)), np.empty((*lead.shape, 4))
        if not full.all():
            short = ~full
            mean[short], short_std = self._filters(boxes[short], count[short], t_rel[short], lead[short])
            if short_std is None:  # last-four without calibration (a filter forecaster: every track is short)
                std = None
            else:
                std[short] = short_std
        if full.any():
            rows = np.flatnonzero(full)
            mean[rows], std[rows] = self._trained(boxes[rows], t_rel[rows], lead[rows], last[rows])
        method = np.full(len(ids), self.method, dtype=object) if self.row is None else \
            np.where(full, self.method, f"cv (short history for {self.method})")
        return {k: self._prediction(times[i], mean[i], None if std is None else std[i], str(method[i]))
                for i, k in enumerate(ids)}

    def _filters(self, boxes, count, t_rel, lead):
        """(boxes, std or None) of the box filter for these tracks."""
        if self.method == "last_four":
            from dronecast.filters.extrapolate import last_four_forecast

            mean = np.empty((*lead.shape, 4))
            points = np.minimum(count, 4)
            mean[points == 1] = boxes[points == 1, -1:]  # one box: no line yet, the box is held
            for n_points in np.unique(points[points > 1]):  # at most 3 groups: 2, 3 or 4 points
                rows = np.flatnonzero(points == n_points)
                mean[rows] = last_four_forecast(*(torch.from_numpy(np.ascontiguousarray(a[rows])) for a in
                                                  (boxes, t_rel, lead)), points=int(n_points)).numpy()
            std = np.full_like(mean, np.nan)
        else:
            mean, std = filter_forecast_windows(boxes, count, t_rel, lead, self.noise)
        if self.calibration is not None:
            return mean, self.calibration.apply_at_leads(std, lead)
        return mean, None if self.method == "last_four" else std

    def _trained(self, boxes, t_rel, lead, anchor_s):
        row = self.row
        steps = np.rint(lead / LABEL_PERIOD_S).astype(np.int64)
        if (steps < 1).any() or (steps > row.horizon_steps).any():
            raise DronecastError(f"{self.method} forecasts 1 to {row.horizon_steps} label periods after the last "
                                 f"box; asked for up to {lead.max():.3f} s")
        grid = np.arange(1, row.horizon_steps + 1) * LABEL_PERIOD_S
        f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        image = None if row.image is None else f32(self._cutouts(boxes, anchor_s))
        future = np.broadcast_to(grid, (len(boxes), len(grid)))
        # the head's base, the CV filter's std on the grid, from the kernel (the same numbers as the torch path)
        cv_std = filter_forecast_windows(boxes, np.full(len(boxes), boxes.shape[1]), t_rel, future, self.noise)[1]
        mean, std = row.forecast(f32(boxes), f32(t_rel), f32(future), image, torch.from_numpy(cv_std))
        pick = np.take_along_axis
        idx = (steps - 1)[..., None].repeat(4, -1)
        return pick(mean.double().numpy(), idx, 1), pick(std.double().numpy(), idx, 1)

    def _cutouts(self, boxes: np.ndarray, anchor_s: np.ndarray) -> np.ndarray:
        """[B,3,64,64] cutouts in [0, 1] at each anchor, quantized to 8 bits as prepared inputs are."""
        from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts
        from dronecast.inputs.event_frames import event_frame_cutouts
        from dronecast.inputs.prepare import quantize_cutouts

        cut = CutoutConfig()
        anchors = np.rint(anchor_s * 1e6).astype(np.int64)
        centre = boxes[:, -1, :2] * np.array([SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX])
        if self.row.image == "cstr":
            ev = self.events
            a, b = np.searchsorted(ev.t_us, [anchors.min() - cut.window_us, anchors.max()], side="left")
            b = int(np.searchsorted(ev.t_us, anchors.max(), side="right"))
            out = cstr_cutouts(ev.x[a:b], ev.y[a:b], ev.p[a:b], ev.t_us[a:b], anchors, centre, cut, SENSOR_WIDTH_PX,
                               SENSOR_HEIGHT_PX)
        else:
            if not self.frames:
                raise DronecastError(f"{self.method} reads event frames: add them with add_frame")
            t = np.array([f[0] for f in self.frames])
            out, found = event_frame_cutouts(t, [f[1] for f in self.frames], anchors, centre, cut)
            if not found.all():
                raise DronecastError(f"{self.method}: no event frame ending by the anchor of some tracks")
        return quantize_cutouts(out).astype(np.float32) / 255.0

    def _prediction(self, t_s, mean, std, method) -> Prediction:
        c = mean * self.scale
        half = c[:, 2:] / 2
        xyxy = np.concatenate([c[:, :2] - half, c[:, :2] + half], -1)
        if std is None or np.isnan(std).any():
            return Prediction(t_s, xyxy, None, method)
        corner = np.sqrt(std[:, :2] ** 2 + std[:, 2:] ** 2 / 4) * self.scale[:2]
        return Prediction(t_s, xyxy, np.concatenate([corner, corner], -1), method)
