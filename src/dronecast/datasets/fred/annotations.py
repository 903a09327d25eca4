"""``coordinates.txt`` → boxes → track segments.

Line format (docs/protocol.md, Dataset): ``time: x1, y1, x2, y2[, id[, class]]`` with time in seconds and corners
in pixels of the 1280×720 frame. Old files have 4 columns, some 5 (id as ``1.0``), the HF release
6 (``1, DJI Mini 2``). Boxes touching or passing the frame border are valid and kept as they are
(FRED's own files have them: recording 0 has x1 = −29 and x2 = 1287); a box that does not overlap the
frame at all is a bad line.
"""

from __future__ import annotations

import math
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronecast.boxes import normalized, to_centre_size
from dronecast.datasets.root import FRED_FRAME, FRED_SENSOR_PX
from dronecast.errors import DronecastError

# A step longer than 1.5 label periods is a gap; a step <= 0 is a duplicate (at FRED's rate; a root's own: Frame).
MAX_STEP_US = FRED_FRAME.max_step_us


@dataclass
class Annotations:
    """The boxes of one ``coordinates.txt``, in file order.

    t_us [M] int64 label time in µs; boxes_px [M,4] float64 corners (x1, y1, x2, y2);
    track_id [M] int64 (0 when the file has no id column); line [M] int64 1-based line numbers;
    skipped: count of skipped bad lines per reason (only with ``skip_bad_lines``); sensor_px: the
    (width, height) the corners are pixels of.
    """

    path: Path
    t_us: np.ndarray
    boxes_px: np.ndarray
    track_id: np.ndarray
    line: np.ndarray
    skipped: Counter = field(default_factory=Counter)
    sensor_px: tuple[int, int] = FRED_SENSOR_PX

    def __len__(self) -> int:
        return len(self.t_us)

    def normalized_boxes(self) -> np.ndarray:
        """[M,4] center-size boxes normalized by the sensor (cx/W, cy/H, w/W, h/H; FRED: 1280×720)."""
        return normalized(to_centre_size(self.boxes_px), self.sensor_px)


def _parse_line(text: str, width: int, height: int) -> tuple[float, float, float, float, float, int]:
    """One line → (t_s, x1, y1, x2, y2, id); raises ValueError with the reason."""
    head, sep, rest = text.partition(":")
    if not sep:
        raise ValueError("bad format|expected 'time: x1, y1, x2, y2[, id[, class]]', found no ':'")
    fields = rest.split(",")
    if not 4 <= len(fields) <= 6:
        raise ValueError(f"column count|expected 4, 5 or 6 comma-separated values after the time, got {len(fields)}")
    try:
        t_s = float(head)
        x1, y1, x2, y2 = (float(v) for v in fields[:4])
        track = float(fields[4]) if len(fields) >= 5 else 0.0
    except ValueError:
        raise ValueError("not a number|expected numbers for time, corners and id") from None
    values = (t_s, x1, y1, x2, y2, track)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("not finite|NaN or infinite value")
    if t_s < 0:
        raise ValueError(f"negative time|time must be >= 0 s, got {t_s}")
    if x2 < x1 or y2 < y1:
        raise ValueError(f"inverted box|expected x1 <= x2 and y1 <= y2, got ({x1}, {y1}, {x2}, {y2})")
    if track != int(track) or track < 0:
        raise ValueError(f"bad id|track id must be a non-negative integer, got {fields[4].strip()!r}")
    if x2 <= 0 or y2 <= 0 or x1 >= width or y1 >= height:
        raise ValueError(f"off frame|box ({x1}, {y1}, {x2}, {y2}) does not overlap the {width}x{height} frame")
    return t_s, x1, y1, x2, y2, int(track)


def read_coordinates(path: str | Path, skip_bad_lines: bool = False,
                     sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> Annotations:
    """Parse one ``coordinates.txt`` (UTF-8, a byte-order mark allowed).

    A malformed line raises :class:`DronecastError` naming file and line; with
    ``skip_bad_lines`` it is skipped and counted per reason in ``Annotations.skipped``.
    Blank lines are ignored; corners are pixels of a ``sensor_px`` (width, height) frame. The file
    is read line by line into packed arrays (about 56 bytes a box), so memory stays near the file's
    own size however long it is.
    """
    path = Path(path)
    if not path.is_file():
        raise DronecastError("coordinates.txt not found", path)
    values = array("d")  # t_s, x1, y1, x2, y2, id per box
    lines = array("q")
    skipped: Counter = Counter()
    with open(path, "rb") as f:  # bytes, decoded line by line, so that an error names its own line
        for line_no, data in enumerate(f, start=1):
            try:
                raw = data.decode("utf-8-sig" if line_no == 1 else "utf-8")
            except UnicodeDecodeError as exc:
                raise DronecastError(f"not UTF-8 text ({exc.reason} at byte {exc.start} of the line)", path,
                                     line_no) from None
            if not raw.strip():
                continue
            try:
                values.extend(_parse_line(raw, *sensor_px))
            except ValueError as exc:
                reason, _, detail = str(exc).partition("|")
                if not skip_bad_lines:
                    raise DronecastError(f"{detail}: {raw.strip()[:80]!r}", path, line_no) from None
                skipped[reason] += 1
                continue
            lines.append(line_no)
    table = np.frombuffer(values, dtype=np.float64).reshape(-1, 6) if len(values) else np.zeros((0, 6))
    return Annotations(
        path=path,
        t_us=np.round(table[:, 0] * 1e6).astype(np.int64),
        boxes_px=table[:, 1:5].copy(),
        track_id=table[:, 5].astype(np.int64),
        line=np.frombuffer(lines, dtype=np.int64).copy() if len(lines) else np.zeros(0, np.int64),
        skipped=skipped,
        sensor_px=tuple(sensor_px),
    )


@dataclass
class Segments:
    """Track segments of one file: runs of boxes of one id with every step in (0, 1.5 τ].

    order [M] indexes the annotations sorted by (id, time); segment s covers
    ``order[start[s] : start[s] + length[s]]`` and belongs to track ``track[s]``.
    """

    order: np.ndarray
    start: np.ndarray
    length: np.ndarray
    track: np.ndarray


def segment_tracks(ann: Annotations, max_step_us: int = MAX_STEP_US) -> Segments:
    """Sort boxes per track by time (stable) and cut at duplicates (step <= 0) and gaps."""
    order = np.lexsort((ann.t_us, ann.track_id))
    t = ann.t_us[order]
    ids = ann.track_id[order]
    if len(order) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Segments(order, empty, empty, empty)
    step = np.diff(t)
    cut = (np.diff(ids) != 0) | (step <= 0) | (step > max_step_us)
    start = np.concatenate([[0], np.flatnonzero(cut) + 1])
    length = np.diff(np.concatenate([start, [len(order)]]))
    return Segments(order=order, start=start, length=length, track=ids[start])
