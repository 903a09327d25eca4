"""Event-frame cutouts (docs/protocol.md, Event inputs): the FRED event frame at the anchor (the latest one whose events
all lie at or before t0, whichever end of its accumulation its name marks: see
:func:`dronecast.datasets.fred.frames.frame_at`), as three channels [negative, either, positive] (binary),
halved to 640×360 by 2×2 means and cut to 64×64 around the final history box, zero outside the frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dronecast.datasets.fred.frames import frame_at, read_event_frame
from dronecast.inputs.cstr import CutoutConfig, cutout_origin


def cutout_region(image: np.ndarray, origin: np.ndarray, config: CutoutConfig) -> np.ndarray:
    """The full-resolution region [C, size·scale, size·scale] of a cutout whose top-left is ``origin``
    (reduced-scale pixels), zero outside the image; only that part of the image is read."""
    c, h, w = image.shape
    s, side = config.scale, config.size * config.scale
    region = np.zeros((c, side, side), dtype=np.float32)
    ox, oy = int(origin[0]) * s, int(origin[1]) * s
    x0, y0, x1, y1 = max(ox, 0), max(oy, 0), min(ox + side, w), min(oy + side, h)
    if x1 > x0 and y1 > y0:
        region[:, y0 - oy : y1 - oy, x0 - ox : x1 - ox] = image[:, y0:y1, x0:x1]
    return region


def halve(region: np.ndarray, config: CutoutConfig) -> np.ndarray:
    """Reduce a [C, size·scale, size·scale] region by scale×scale means."""
    s, n = config.scale, config.size
    return region.reshape(region.shape[0], n, s, n, s).mean((2, 4))


def event_frame_cutouts(
    frame_label_t_us: np.ndarray, frame_paths: list[Path | np.ndarray], anchor_t_us: np.ndarray,
    center_px: np.ndarray, config: CutoutConfig = CutoutConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Cutouts [N,3,size,size] float32 and a mask [N] of windows that had a frame ending by t0.
    A frame is a PNG path or its [2,H,W] negative/positive masks, already read.

    Frames are decoded once each, however many windows use them."""
    index = frame_at(frame_label_t_us, np.asarray(anchor_t_us))
    origins = cutout_origin(center_px, config)
    out = np.zeros((len(index), 3, config.size, config.size), dtype=np.float32)
    for frame in np.unique(index[index >= 0]):
        source = frame_paths[frame]
        masks = source if isinstance(source, np.ndarray) else read_event_frame(source)
        for w in np.flatnonzero(index == frame):
            neg, pos = cutout_region(masks, origins[w], config)
            out[w] = halve(np.stack([neg, np.maximum(neg, pos), pos]), config)
    return out, index >= 0
