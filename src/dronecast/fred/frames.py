"""FRED event frames: ``Event/Frames/Video_<id>_frame_<t_us>.png``, ternary images from Prophesee's
frame generator (33 ms of events): background (30, 37, 52), negative events (64, 126, 200),
positive events (255, 255, 255). Which colour is which polarity is not documented; we take the
darker blue for OFF (negative) and white for ON, as Prophesee's dark palette draws them.

The ``<t_us>`` in the names is meant to be the label clock; as public FRED readers do, a constant
offset (the difference of the first frame time and the first label time) is kept when it makes
more frame names match label times (SPEC §1).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from PIL import Image

from dronecast.errors import DronecastError

BACKGROUND_RGB = (30, 37, 52)
NEGATIVE_RGB = (64, 126, 200)
POSITIVE_RGB = (255, 255, 255)
FRAME_NAME = re.compile(r"Video_(\d+)_frame_(\d+)\.png$")
MATCH_TOLERANCE_US = 1_000


def read_event_frame(path: str | Path, width: int = 1280, height: int = 720) -> np.ndarray:
    """[2, H, W] uint8 polarity masks (0: negative, 1: positive) of a FRED event frame PNG."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as exc:
        raise DronecastError(f"not a readable PNG ({exc})", path) from None
    if rgb.shape[:2] != (height, width):
        raise DronecastError(f"event frame is {rgb.shape[1]}x{rgb.shape[0]}, expected {width}x{height}", path)
    negative = (rgb == NEGATIVE_RGB).all(-1)
    positive = (rgb == POSITIVE_RGB).all(-1)
    other = ~(negative | positive | (rgb == BACKGROUND_RGB).all(-1))
    if other.any():
        y, x = np.argwhere(other)[0]
        raise DronecastError(f"pixel ({x}, {y}) has colour {tuple(rgb[y, x])}, not one of FRED's event-frame "
                             "palette", path)
    return np.stack([negative, positive]).astype(np.uint8)


def write_event_frame(path: str | Path, negative: np.ndarray, positive: np.ndarray) -> None:
    """Write [H, W] boolean masks as a FRED palette PNG (positive drawn over negative)."""
    rgb = np.empty((*negative.shape, 3), dtype=np.uint8)
    rgb[...] = BACKGROUND_RGB
    rgb[negative.astype(bool)] = NEGATIVE_RGB
    rgb[positive.astype(bool)] = POSITIVE_RGB
    Image.fromarray(rgb).save(path, optimize=False, compress_level=1)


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
    first times when it makes more names match a label time (within 1 ms), else 0."""
    if len(frame_t_us) == 0 or len(label_t_us) == 0:
        return 0
    labels = np.unique(label_t_us)

    def matches(offset: int) -> int:
        shifted = frame_t_us + offset
        pos = np.clip(np.searchsorted(labels, shifted), 1, len(labels) - 1)
        nearest = np.minimum(np.abs(labels[pos] - shifted), np.abs(labels[pos - 1] - shifted))
        return int((nearest <= MATCH_TOLERANCE_US).sum())

    candidate = int(labels[0] - frame_t_us[0])
    return candidate if matches(candidate) > matches(0) else 0


def frame_at(frame_label_t_us: np.ndarray, anchor_t_us: np.ndarray) -> np.ndarray:
    """Index of the last frame at or before each anchor (−1 where there is none)."""
    return np.searchsorted(frame_label_t_us, anchor_t_us, side="right") - 1
