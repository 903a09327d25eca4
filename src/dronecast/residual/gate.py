"""The outcome gate: a learned row is used on a track only while, on that track, its forecasts have
been closer to the labels than the CV filter's.

The range guard (:mod:`dronecast.residual.model`) looks at inputs and cannot tell a camera whose
drones move within the training range but differently. The gate looks at outcomes, causally: a
forecast made at anchor *a* counts once its last label (at *a* + horizon) has arrived, and the
forecast at anchor *t* uses the row iff at least one earlier forecast of the same track *segment*
(FRED's rule: a step longer than 1.5 label periods, or a repeated time, starts a new one) has counted
and the row's summed window error over them (ADE_C, px) is below the filter's. Before that, and
wherever the row has not been ahead, the forecast is the filter's. Where the row abstains (its range
guard) its forecast is the filter's and scores exactly 0. No parameter: a running sum over the
segment, not a forgetting one (docs/real.md: forgetting was no better in domain and worse out of it).

:func:`outcome_gate` gives the decisions for whole windows at once (the scoring protocol);
:class:`TrackOutcomes` keeps one track segment's score as labels arrive (the online forecaster): fed the
same windows, both decide alike.
"""

from __future__ import annotations

from collections import deque

import numba
import numpy as np
import torch

from dronecast.errors import DronecastError
from dronecast.filters.kalman import kalman_forecast
from dronecast.filters.params import KalmanParams
from dronecast.metrics.accuracy import window_ade_center_px
from dronecast.windows import Windows

CHUNK_WINDOWS = 32_768  # windows whose filter forecasts are held at once


def track_segments(recording: np.ndarray, track: np.ndarray, anchor_t_us: np.ndarray, reach_us: np.ndarray | int
                   ) -> np.ndarray:
    """A segment number per window [N] int64. A window continues the segment of the one before it (the
    same recording and track, the next anchor) when its anchor lies within that window's ``reach_us``
    (µs after its anchor; a scalar or [N]): the window's own labels run gap-free to there, so no gap
    lies between the two. With each window's last future label as its reach (what the gate passes),
    this is exact for every window of a segment (anchors on either side of a gap lie farther apart than
    a window reaches) and for any part of them whose neighbours lie within a horizon of each other (a
    capped or drawn part); farther apart, a new segment starts, as it would at a gap. With the root's
    gap rule (:attr:`~dronecast.datasets.root.Frame.max_step_us`) as the reach, it cuts only between
    anchors a gap apart, as the windows' labels are cut."""
    anchor = np.asarray(anchor_t_us, dtype=np.int64)
    if len(anchor) == 0:
        return np.zeros(0, np.int64)
    recording, track = np.asarray(recording, np.int64), np.asarray(track, np.int64)
    reach = np.broadcast_to(np.asarray(reach_us, dtype=np.int64), anchor.shape)
    order = np.lexsort((anchor, track, recording))
    r, t, a = recording[order], track[order], anchor[order]
    new = np.ones(len(a), bool)
    new[1:] = (r[1:] != r[:-1]) | (t[1:] != t[:-1]) | (np.diff(a) > reach[order][:-1])
    segment = np.empty(len(a), np.int64)
    segment[order] = np.cumsum(new) - 1
    return segment


def outcome_gate(gain_px: np.ndarray, segment: np.ndarray, anchor_t_us: np.ndarray,
                 resolved_t_us: np.ndarray) -> np.ndarray:
    """Which windows the row forecasts [N] bool: window i does iff some window j of the same
    ``segment`` (any integer key per window: :func:`track_segments`) resolved by i's anchor
    (``resolved_t_us[j] <= anchor_t_us[i]``) and the ``gain_px`` (row's ADE_C − filter's, px) of all
    such j sums below 0. Windows in any order; batched (one sort and two searches, no loop over
    windows or segments)."""
    gain = np.asarray(gain_px, dtype=np.float64)
    anchor, resolved = (np.asarray(a, dtype=np.int64) for a in (anchor_t_us, resolved_t_us))
    n = len(gain)
    if not all(len(a) == n for a in (segment, anchor, resolved)):
        raise DronecastError("outcome_gate: every array needs one value per window")
    if n == 0:
        return np.zeros(0, bool)
    if (resolved < anchor).any():
        raise DronecastError("outcome_gate: a window resolves before its anchor")
    _, group = np.unique(np.asarray(segment, np.int64), return_inverse=True)
    group = group.ravel().astype(np.int64)
    # one sortable key per (segment, time): times from the segment's first anchor, segments one span apart
    start = np.full(group.max() + 1, np.iinfo(np.int64).max)
    np.minimum.at(start, group, anchor)
    span = int((resolved - start[group]).max()) + 1
    if span * (int(group.max()) + 1) >= 2**62:
        raise DronecastError("outcome_gate: segments too long or too many to key in 64 bits")
    resolved_key = group * span + (resolved - start[group])
    order = np.argsort(resolved_key, kind="stable")
    keys = resolved_key[order]
    summed = np.concatenate([[0.0], np.cumsum(gain[order])])
    upto = np.searchsorted(keys, group * span + (anchor - start[group]), side="right")
    first = np.searchsorted(keys, group * span, side="left")
    return (upto > first) & (summed[upto] - summed[first] < 0)


def gated_forecasts(row_boxes: torch.Tensor, windows: Windows, cv: KalmanParams,
                    abstained: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray]:
    """The row's forecasts [N,T,4] (normalized, at the windows' T future times) behind the outcome gate:
    (boxes [N,T,4], the row where :func:`outcome_gate` uses it and the ``cv`` filter (the one the row
    corrects) elsewhere; which windows use the row [N] bool). Every window is scored over its T steps;
    ``abstained`` [N] bool: windows where the row gave the filter's forecast (scored 0, not its float
    noise). The gate sees only these windows: on a subset or a capped part, fewer earlier forecasts than a
    stream would, and a new segment wherever two neighbours lie farther apart than a window reaches."""
    steps = row_boxes.shape[1]
    gain, resolved, filtered = [], [], []
    with torch.no_grad():
        for start in range(0, len(windows), CHUNK_WINDOWS):
            part = windows.take(slice(start, start + CHUNK_WINDOWS)).horizon(steps)
            hb, ht, ft, fb = (torch.from_numpy(np.ascontiguousarray(a)) for a in
                              (part.history_boxes, part.history_t_s, part.future_t_s, part.future_boxes))
            cv_boxes = kalman_forecast(hb, ht, ft, cv).to(row_boxes.dtype)
            row = row_boxes[start : start + CHUNK_WINDOWS]
            sensor = windows.frame.sensor_px
            gain.append((window_ade_center_px(row.double(), fb.double(), sensor)
                         - window_ade_center_px(cv_boxes.double(), fb.double(), sensor)).numpy())
            resolved.append(part.anchor_t_us + np.rint(part.future_t_s[:, -1] * 1e6).astype(np.int64))
            filtered.append(cv_boxes)
    if not gain:
        return row_boxes, np.zeros(0, bool)
    gain = np.concatenate(gain)
    if abstained is not None:
        gain[np.asarray(abstained, bool)] = 0.0
    resolved = np.concatenate(resolved)
    segment = track_segments(windows.recording, windows.track, windows.anchor_t_us, resolved - windows.anchor_t_us)
    use = outcome_gate(gain, segment, windows.anchor_t_us, resolved)
    return torch.where(torch.from_numpy(use)[:, None, None], row_boxes, torch.cat(filtered)), use


class TrackOutcomes:
    """One track segment's score of a row against the filter, kept as its labels arrive (online).

    :meth:`expect` records a forecast of both at the label times ``t_s`` [T]; :meth:`observe` takes
    each new label. A forecast is scored once a label reaches its last time (within half a label
    period): each of its times by the first label within half a period of it; it counts if every
    time got one (a forecast whose future the track skipped is dropped, as a window with a gap is
    never built). :attr:`use_row`: the gate's decision for the next forecast. One object per track
    segment: the online forecaster starts a new one where a segment starts. The labels wait in one
    array, and a forecast is scored by one numba call (:func:`forecast_gain_px`): in plain Python its
    loop over T = 24 times took some 40 µs of a learned row's step.
    """

    def __init__(self, period_s: float):
        self.period_s = float(period_s)
        self.gain_px = 0.0  # summed (row − filter) window errors of the forecasts that counted
        self.counted = 0
        self._pending: deque[tuple] = deque()  # (t_s [T], row [T,2], cv [T,2] px)
        # the labels since the oldest pending forecast's first time: rows first..end of (t_s, centre x, y px)
        self._labels = np.empty((64, 3))
        self._first = self._end = 0

    @property
    def use_row(self) -> bool:
        return self.counted > 0 and self.gain_px < 0

    def expect(self, t_s: np.ndarray, row_centre_px: np.ndarray, cv_centre_px: np.ndarray) -> None:
        """Record one forecast: label times [T] (s, increasing, after every earlier forecast's first), the
        row's and the filter's centres [T,2] (px). Kept as the arrays given (a pending forecast is then three
        objects for the garbage collector to pass over, not a hundred lists)."""
        t_s, row_centre_px, cv_centre_px = (np.ascontiguousarray(a, np.float64) for a in (t_s, row_centre_px,
                                                                                         cv_centre_px))
        if self._pending and abs(self._pending[-1][0][0] - t_s[0]) < self.period_s / 2:
            self._pending.pop()  # asked again at the same anchor
        self._pending.append((t_s, row_centre_px, cv_centre_px))

    def observe(self, t_s: float, centre_x_px: float, centre_y_px: float) -> None:
        """A new label of the track (later than the previous one): its time (s) and box centre (px)."""
        if not self._pending:
            return
        half = self.period_s / 2
        if self._end == len(self._labels):  # full: keep the rows still needed at the front, or grow
            kept = self._labels[self._first : self._end]
            if 2 * len(kept) > len(self._labels):
                self._labels = np.concatenate([self._labels, np.empty_like(self._labels)])
            self._labels[: len(kept)] = kept.copy()
            self._first, self._end = 0, len(kept)
        self._labels[self._end] = (t_s, centre_x_px, centre_y_px)
        self._end += 1
        while self._pending and t_s >= self._pending[0][0][-1] - half:
            scored, gain = forecast_gain_px(*self._pending.popleft(), self._labels[self._first : self._end], half)
            if scored:  # a NaN forecast counts (and keeps the filter, as the batch gate does)
                self.gain_px += gain
                self.counted += 1
        if not self._pending:
            self._first = self._end = 0
            return
        first_s = self._pending[0][0][0]  # forecasts come in anchor order: the oldest pending's first time
        while self._first < self._end and self._labels[self._first, 0] < first_s - half:
            self._first += 1


@numba.njit(cache=True)
def forecast_gain_px(t_s, row_px, cv_px, labels, half_period_s):
    """(scored, gain): one forecast's (row − filter) mean centre error (px) against ``labels`` [L,3] (t_s,
    centre x, y px, in time order), each of the times ``t_s`` [T] (s) scored by the first label after t − half
    a period, which must come before t + half; not scored (False, NaN) where one does not. ``row_px``,
    ``cv_px`` [T,2]: the two forecasts' centres. Python's loop summed ``math.hypot``; this sums the square
    roots of the squares (the gains round differently in their last bits)."""
    j, n = 0, labels.shape[0]
    error_row = error_cv = 0.0
    for k in range(t_s.shape[0]):
        t = t_s[k]
        while j < n and labels[j, 0] <= t - half_period_s:
            j += 1
        if j == n or labels[j, 0] >= t + half_period_s:
            return False, np.nan
        x, y = labels[j, 1], labels[j, 2]
        error_row += np.sqrt((row_px[k, 0] - x) ** 2 + (row_px[k, 1] - y) ** 2)
        error_cv += np.sqrt((cv_px[k, 0] - x) ** 2 + (cv_px[k, 1] - y) ** 2)
    return True, (error_row - error_cv) / t_s.shape[0]
