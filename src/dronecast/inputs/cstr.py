"""CSTR cutouts (docs/protocol.md, Event inputs; El Shair et al., IEEE Access 2023) around each window's final box.

Over the trailing window [t0 − W, t0] (both ends included, never an event after t0), with
t̃ = (t − (t0 − W)) / W: channel 0 is the mean t̃ of the negative events of each pixel, channel 1
the event count of both polarities divided by the largest count in the image, channel 2 the mean
t̃ of the positive events; pixels without events are 0. The image is then halved (1280×720 →
640×360; a 2×2 mean, which is what bilinear resizing to exactly half size computes) and a 64×64
cutout centred on the final history box is taken (128×128 px of the sensor), zero outside.

"The image" whose largest count normalizes channel 1 is the cutout's own 128×128 px region: a
full-frame maximum would need every event of the frame per window (about a million at FRED's
rates), while the cutout needs only the events of its region. Events are bucketed into 32×32 px
tiles in time order (packed one per 64-bit word), block by block of anchors, so each cutout reads
only the events of the tiles it overlaps within its time window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from dronecast.constants import CSTR_WINDOW_S
from dronecast.datasets.fred.events import Events
from dronecast.datasets.fred.evt3 import check_sensor_geometry
from dronecast.errors import DronecastError


@dataclass(frozen=True)
class CutoutConfig:
    """Input geometry: trailing window, downscale factor, cutout side (at the reduced scale)."""

    window_s: float = CSTR_WINDOW_S
    scale: int = 2
    size: int = 64

    def __post_init__(self) -> None:
        # the kernel packs event times relative to a block of anchors into 38 bits: a minute is plenty
        if not 0 < self.window_s <= 60:
            raise DronecastError(f"CSTR window must be in (0, 60] s, got {self.window_s:g} s")
        if self.scale < 1 or self.size < 1:
            raise DronecastError(f"cutout scale and size must be positive, got {self.scale} and {self.size}")

    @property
    def window_us(self) -> int:
        return round(self.window_s * 1e6)


def cutout_origin(center_px: np.ndarray, config: CutoutConfig) -> np.ndarray:
    """[N,2] integer top-left corner (reduced-scale pixels) of each window's cutout."""
    return np.round(np.asarray(center_px, dtype=np.float64) / config.scale).astype(np.int64) - config.size // 2


TILE_SHIFT = 5  # 32×32 px tiles
BLOCK_US = 2_000_000  # anchors handled per tiling pass
# an event packed in one int64, time first so that packed values sort by time:
# (t − block origin) << 25 | x << 13 | y << 1 | p, with x, y < 4096 (MAX_SENSOR_PX) in 12 bits each
T_SHIFT, X_SHIFT, Y_SHIFT, XY_MASK = 25, 13, 1, 0xFFF


@numba.njit(cache=True)
def _tile_events(x, y, p, t, first, last, origin, needed, width, height, chosen, tiles):
    """Counting sort of events [first, last) by tile, keeping time order inside each tile, for the
    tiles marked ``needed`` (the others stay empty). ``chosen`` and ``tiles`` are scratch buffers of
    at least last − first entries.

    Returns the packed events grouped by tile and the start offset of each tile [n_tiles + 1]."""
    tiles_x = (width + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT
    n_tiles = tiles_x * ((height + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT)
    offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    m = 0  # events in needed tiles so far, kept in time order in chosen / tiles
    for e in range(first, last):
        tile = (np.int32(y[e]) >> TILE_SHIFT) * tiles_x + (np.int32(x[e]) >> TILE_SHIFT)
        if needed[tile]:
            offsets[tile + 1] += 1
            chosen[m] = e - first
            tiles[m] = tile
            m += 1
    for k in range(n_tiles):
        offsets[k + 1] += offsets[k]
    fill = offsets[:-1].copy()
    packed = np.empty(m, dtype=np.int64)
    for i in range(m):
        e, tile = first + chosen[i], tiles[i]
        if i > 0 and t[e] < t[first + chosen[i - 1]]:
            return np.zeros(0, dtype=np.int64), offsets[:0]  # unsorted: reported by the caller
        packed[fill[tile]] = ((t[e] - origin) << T_SHIFT) | (np.int64(x[e]) << X_SHIFT) \
            | (np.int64(y[e]) << Y_SHIFT) | np.int64(p[e])
        fill[tile] += 1
    return packed, offsets


@numba.njit(cache=True)
def _cutout(packed, offsets, t0_rel, window_us, ox, oy, width, height, scale, size, count, rel_sum, out):
    """One CSTR cutout from tile-grouped packed events (times relative to the block origin);
    ox, oy: full-resolution top-left of the region."""
    side = size * scale
    start = t0_rel - window_us
    count[:] = 0
    rel_sum[:] = 0
    tiles_x = (width + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT
    tiles_y = (height + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT
    tx0, tx1 = max(ox, 0) >> TILE_SHIFT, min(ox + side - 1, width - 1) >> TILE_SHIFT
    ty0, ty1 = max(oy, 0) >> TILE_SHIFT, min(oy + side - 1, height - 1) >> TILE_SHIFT
    first_key = start << T_SHIFT
    for ty in range(ty0, min(ty1, tiles_y - 1) + 1):
        for tx in range(tx0, min(tx1, tiles_x - 1) + 1):
            tile = ty * tiles_x + tx
            lo, hi = offsets[tile], offsets[tile + 1]
            end = hi
            while lo < hi:  # first event with t >= start
                mid = (lo + hi) // 2
                if packed[mid] < first_key:
                    lo = mid + 1
                else:
                    hi = mid
            for e in range(lo, end):
                v = packed[e]
                te = v >> T_SHIFT
                if te > t0_rel:
                    break
                lx = ((v >> X_SHIFT) & XY_MASK) - ox
                ly = ((v >> Y_SHIFT) & XY_MASK) - oy
                if 0 <= lx < side and 0 <= ly < side:
                    pol = v & 1
                    count[pol, ly, lx] += 1
                    rel_sum[pol, ly, lx] += te - start
    top = 0
    for i in range(side):
        for j in range(side):
            top = max(top, count[0, i, j] + count[1, i, j])
    inv_block = 1.0 / (scale * scale)
    for i in range(size):
        for j in range(size):
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            for a in range(scale):
                for b in range(scale):
                    n0, n1 = count[0, i * scale + a, j * scale + b], count[1, i * scale + a, j * scale + b]
                    if n0 > 0:
                        acc0 += rel_sum[0, i * scale + a, j * scale + b] / (n0 * window_us)
                    if n1 > 0:
                        acc2 += rel_sum[1, i * scale + a, j * scale + b] / (n1 * window_us)
                    if top > 0:
                        acc1 += (n0 + n1) / top
            out[0, i, j] = acc0 * inv_block
            out[1, i, j] = acc1 * inv_block
            out[2, i, j] = acc2 * inv_block


@numba.njit(cache=True)
def _needed_tiles(origins, windows, scale, side, width, height):
    """Tiles overlapped by the regions of the given windows (origins at reduced scale)."""
    tiles_x = (width + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT
    tiles_y = (height + (1 << TILE_SHIFT) - 1) >> TILE_SHIFT
    needed = np.zeros(tiles_x * tiles_y, dtype=np.bool_)
    for w in windows:
        ox, oy = origins[w, 0] * scale, origins[w, 1] * scale
        for ty in range(max(oy, 0) >> TILE_SHIFT, (min(oy + side - 1, height - 1) >> TILE_SHIFT) + 1):
            for tx in range(max(ox, 0) >> TILE_SHIFT, (min(ox + side - 1, width - 1) >> TILE_SHIFT) + 1):
                needed[ty * tiles_x + tx] = True
    return needed


@numba.njit(cache=True)
def _cstr_kernel(x, y, p, t, order, anchors, origins, width, height, window_us, scale, size, out):
    side = size * scale
    count = np.zeros((2, side, side), dtype=np.int32)
    rel_sum = np.zeros((2, side, side), dtype=np.int64)
    chosen = np.empty(0, dtype=np.int32)
    tiles = np.empty(0, dtype=np.int32)
    k = 0
    while k < order.shape[0]:
        block_start = anchors[order[k]]
        end = k
        while end < order.shape[0] and anchors[order[end]] < block_start + BLOCK_US:
            end += 1
        origin = block_start - window_us
        first = np.searchsorted(t, origin, side="left")
        last = np.searchsorted(t, anchors[order[end - 1]], side="right")
        needed = _needed_tiles(origins, order[k:end], scale, scale * size, width, height)
        if last - first > chosen.shape[0]:
            chosen = np.empty(2 * (last - first), dtype=np.int32)
            tiles = np.empty(2 * (last - first), dtype=np.int32)
        packed, offsets = _tile_events(x, y, p, t, first, last, origin, needed, width, height, chosen, tiles)
        if offsets.shape[0] == 0:
            return False
        for m in range(k, end):
            w = order[m]
            _cutout(packed, offsets, anchors[w] - origin, window_us, origins[w, 0] * scale, origins[w, 1] * scale,
                    width, height, scale, size, count, rel_sum, out[w])
        k = end
    return True


def _check_kernel_inputs(x, y, p, t_us, center_px, n_anchors, width, height) -> None:
    """The kernel indexes arrays by x, y and tile without bounds checks: check its inputs here."""
    check_sensor_geometry(width, height)
    if not len(x) == len(y) == len(p) == len(t_us):
        raise DronecastError(f"event arrays of different lengths: x {len(x)}, y {len(y)}, p {len(p)}, t {len(t_us)}")
    if len(x) and (int(np.max(x)) >= width or int(np.max(y)) >= height or int(np.min(x)) < 0 or int(np.min(y)) < 0):
        raise DronecastError(f"events lie outside the {width}x{height} sensor (x {int(np.min(x))}…{int(np.max(x))}, "
                             f"y {int(np.min(y))}…{int(np.max(y))})")
    if len(p) and (int(np.max(p)) > 1 or int(np.min(p)) < 0):
        raise DronecastError(f"polarities must be 0 or 1, found {int(np.min(p))}…{int(np.max(p))}")
    centre = np.asarray(center_px, dtype=np.float64)
    if centre.shape != (n_anchors, 2) or not np.isfinite(centre).all():
        raise DronecastError(f"box centres must be finite, shape ({n_anchors}, 2); got shape {centre.shape}")


def cstr_cutouts(events: Events, anchor_t_us: np.ndarray, center_px: np.ndarray,
                 config: CutoutConfig = CutoutConfig()) -> np.ndarray:
    """CSTR cutouts [N,3,size,size] float32 for anchors [N] (µs, label clock) and final-box centres
    [N,2] (px). ``events`` (x, y, p ∈ {0, 1}, t_us sorted) are one recording's, on the label clock,
    on a sensor of ``events.width`` × ``events.height`` px."""
    x, y, p, t_us, width, height = events.x, events.y, events.p, events.t_us, events.width, events.height
    anchors = np.asarray(anchor_t_us, dtype=np.int64)
    out = np.zeros((len(anchors), 3, config.size, config.size), dtype=np.float32)
    if len(anchors) == 0:
        return out
    _check_kernel_inputs(x, y, p, t_us, center_px, len(anchors), width, height)
    order = np.argsort(anchors, kind="stable")
    ok = _cstr_kernel(np.asarray(x, np.uint16), np.asarray(y, np.uint16), np.asarray(p, np.uint8),
                      np.asarray(t_us, np.int64), order, anchors, cutout_origin(center_px, config), width, height,
                      config.window_us, config.scale, config.size, out)
    if not ok:
        raise DronecastError("events must be sorted by time")
    return out
