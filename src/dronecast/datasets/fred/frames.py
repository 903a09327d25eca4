"""FRED event frames: ``Event/Frames/Video_<id>_frame_<t_us>.png``, ternary images from Prophesee's
frame generator (33 ms of events): background (30, 37, 52), negative events (64, 126, 200),
positive events (255, 255, 255). Which colour is which polarity is not documented; we take the
darker blue for OFF (negative) and white for ON, as Prophesee's dark palette draws them.

The ``<t_us>`` in the names is meant to be the label clock; as public FRED readers do, a constant
offset (the difference of the first frame time and the first label time) is kept when it makes
more frame names match label times (docs/protocol.md, Dataset). Whether a name marks the start or the end of its
frame's 33 ms is not documented either; :func:`frame_at` picks frames that are safe under both.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from PIL import Image

from dronecast.constants import FRAME_PERIOD_US, SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.errors import DronecastError

BACKGROUND_RGB = (30, 37, 52)
NEGATIVE_RGB = (64, 126, 200)
POSITIVE_RGB = (255, 255, 255)
FRAME_NAME = re.compile(r"Video_(\d+)_frame_(\d+)\.png$")
MATCH_TOLERANCE_US = 1_000


def read_event_frame(path: str | Path, width: int = SENSOR_WIDTH_PX, height: int = SENSOR_HEIGHT_PX) -> np.ndarray:
    """[2, H, W] uint8 polarity masks (0: negative, 1: positive) of a FRED event frame PNG."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            if im.size != (width, height):
                raise DronecastError(f"event frame is {im.size[0]}x{im.size[1]}, expected {width}x{height}", path)
            if im.mode == "P":  # indexed colour: classify the palette entries, then look pixels up
                index = np.asarray(im)
                palette = np.array(im.getpalette()[: 3 * (int(index.max()) + 1)], dtype=np.int32).reshape(-1, 3)
                kind = np.array([_KINDS.get(tuple(c), -1) for c in palette], dtype=np.int8)
                classes = kind[index]
            else:
                classes = _classify_rgb(np.asarray(im.convert("RGB")))
    except (OSError, ValueError) as exc:
        raise DronecastError(f"not a readable PNG ({exc})", path) from None
    if (classes < 0).any():
        y, x = np.argwhere(classes < 0)[0]
        raise DronecastError(f"pixel ({x}, {y}) has a colour that is not one of FRED's event-frame palette", path)
    return np.stack([classes == 1, classes == 2]).astype(np.uint8)


_KINDS = {BACKGROUND_RGB: 0, NEGATIVE_RGB: 1, POSITIVE_RGB: 2}


def _classify_rgb(rgb: np.ndarray) -> np.ndarray:
    """[H,W] int8: 0 background, 1 negative, 2 positive, −1 any other colour."""
    out = np.full(rgb.shape[:2], -1, dtype=np.int8)
    for colour, kind in _KINDS.items():
        match = (rgb[..., 0] == colour[0]) & (rgb[..., 1] == colour[1]) & (rgb[..., 2] == colour[2])
        out[match] = kind
    return out


def write_event_frame(path: str | Path, polarity: np.ndarray) -> None:
    """Write a [H, W] uint8 image (0: no event, 1: negative, 2: positive) as a PNG in FRED's
    palette; an indexed-colour PNG, which decodes to the same RGB as FRED's and writes faster."""
    image = Image.fromarray(np.asarray(polarity, dtype=np.uint8), mode="P")
    image.putpalette([*BACKGROUND_RGB, *NEGATIVE_RGB, *POSITIVE_RGB])
    image.save(path, compress_level=1)


def list_event_frames(folder: str | Path) -> tuple[np.ndarray, list[Path]]:
    """Times in the names (µs, as written) and paths of a recording's event frames, sorted by time."""
    frame_dir = Path(folder) / "Event" / "Frames"
    if not frame_dir.is_dir():
        return np.zeros(0, dtype=np.int64), []
    found = []
    for path in frame_dir.iterdir():
        m = FRAME_NAME.search(path.name)
        if m:
            found.append((int(m.group(2)), path))
    found.sort()
    return np.array([t for t, _ in found], dtype=np.int64), [p for _, p in found]


def frame_clock_offset(frame_t_us: np.ndarray, label_t_us: np.ndarray) -> int:
    """Offset (µs) to add to frame-name times to reach the label clock: the difference of the
    first times when it makes clearly more names match a label time (within 1 ms), else 0."""
    if len(frame_t_us) == 0 or len(label_t_us) == 0:
        return 0
    labels = np.unique(label_t_us)

    def matches(offset: int) -> int:
        shifted = frame_t_us + offset
        pos = np.clip(np.searchsorted(labels, shifted), 1, len(labels) - 1)
        nearest = np.minimum(np.abs(labels[pos] - shifted), np.abs(labels[pos - 1] - shifted))
        return int((nearest <= MATCH_TOLERANCE_US).sum())

    candidate = int(labels[0] - frame_t_us[0])
    # a clear gain only: with frames and labels on one grid, shifting by one period gains an end frame
    return candidate if matches(candidate) > matches(0) + max(2, len(frame_t_us) // 100) else 0


def frames_on_label_clock(folder: str | Path, label_t_us: np.ndarray,
                          clock: str | int = "auto") -> tuple[np.ndarray, list[Path], int, str]:
    """A recording's frame times moved onto the label clock, their paths, the offset used (µs) and a
    warning when it was guessed. ``clock="auto"`` guesses the offset with :func:`frame_clock_offset`
    against the recording's label times, but never a negative one: moving names earlier would, if
    the guess were wrong, give a window a frame from after its anchor; a refused guess leaves inputs
    at worst stale. ``"label"`` takes the names as label times."""
    frame_t, paths = list_event_frames(folder)
    if clock == "label" or not paths:
        return frame_t, paths, 0, ""
    guess = frame_clock_offset(frame_t, np.asarray(label_t_us))
    if guess < 0:
        return frame_t, paths, 0, (f"frame names would match the labels {-guess} µs earlier; not shifted earlier (a "
                                   "wrong guess would show frames from after t0), so EF inputs may be stale; pass "
                                   "--clock label if the names are label times")
    warning = f"frame names shifted by +{guess} µs onto the label clock (guessed from the first times)" if guess else ""
    return frame_t + guess, paths, guess, warning


def frame_period_us(frame_t_us: np.ndarray) -> int:
    """The accumulation period of a recording's frames: the median step between frame names (µs),
    FRED's 33,333 µs when there are fewer than two frames."""
    steps = np.diff(np.asarray(frame_t_us, dtype=np.int64))
    steps = steps[steps > 0]
    return int(np.median(steps)) if len(steps) else FRAME_PERIOD_US


def frame_at(frame_label_t_us: np.ndarray, anchor_t_us: np.ndarray) -> np.ndarray:
    """Index of the latest frame that holds no event after each anchor (−1 where there is none).

    FRED does not say whether a frame's name marks the start or the end of its accumulation. If it
    were the start, the frame named at or just before t0 would hold up to one period of events after
    t0. So a frame is usable only once its name plus one period is at or before t0: under the start
    convention that is the newest frame that has ended; under the end convention it is one frame
    older than necessary (≤ 33 ms staler), and under neither does an input see the future."""
    frame_label_t_us = np.asarray(frame_label_t_us, dtype=np.int64)
    ends = frame_label_t_us + frame_period_us(frame_label_t_us)
    return np.searchsorted(ends, np.asarray(anchor_t_us, dtype=np.int64), side="right") - 1
