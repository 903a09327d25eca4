"""Event-frame cutouts (SPEC §5): the FRED event frame at the anchor (the last one at or before
t0), as three channels [negative, either, positive] (binary), halved to 640×360 by 2×2 means and
cut to 64×64 around the final history box, zero outside the frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dronecast.fred.frames import frame_at, read_event_frame
from dronecast.inputs.cstr import CutoutConfig, cutout_origin


def halve_and_cut(image: np.ndarray, origin: np.ndarray, config: CutoutConfig) -> np.ndarray:
    """[C,H,W] full-resolution image → [C,size,size] cutout at 1/scale with top-left ``origin``."""
    c, h, w = image.shape
    s = config.scale
    reduced = image.reshape(c, h // s, s, w // s, s).mean((2, 4), dtype=np.float64)
    out = np.zeros((c, config.size, config.size), dtype=np.float32)
    ox, oy = int(origin[0]), int(origin[1])
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + config.size, w // s), min(oy + config.size, h // s)
    if x1 > x0 and y1 > y0:
        out[:, y0 - oy : y1 - oy, x0 - ox : x1 - ox] = reduced[:, y0:y1, x0:x1]
    return out


def event_frame_cutouts(
    frame_label_t_us: np.ndarray, frame_paths: list[Path], anchor_t_us: np.ndarray, center_px: np.ndarray,
    config: CutoutConfig = CutoutConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Cutouts [N,3,size,size] float32 and a mask [N] of windows that had a frame at or before t0.

    Frames are decoded once each, however many windows use them."""
    index = frame_at(frame_label_t_us, np.asarray(anchor_t_us))
    origins = cutout_origin(center_px, config)
    out = np.zeros((len(index), 3, config.size, config.size), dtype=np.float32)
    for frame in np.unique(index[index >= 0]):
        masks = read_event_frame(frame_paths[frame]).astype(np.float32)
        channels = np.stack([masks[0], np.maximum(masks[0], masks[1]), masks[1]])
        for w in np.flatnonzero(index == frame):
            out[w] = halve_and_cut(channels, origins[w], config)
    return out, index >= 0
