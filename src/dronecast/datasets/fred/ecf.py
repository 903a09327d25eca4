"""Decoder of Prophesee's ECF codec (HDF5 filter 0x8ECF), written from the format of the public
reference codec (prophesee-ai/hdf5_ecf), for the ``CD/events`` dataset of FRED's HDF5 release.

One HDF5 chunk (≤ 16,384 events) is one ECF buffer:
- a uint32 header: event count << 2 | ys-xs-ps packed << 1 | xs-ps packed;
- timestamps: a uint64 origin, then bytes ``t:4 | c:4``: add t to the clock and repeat it c times
  (c = 15: the count is the next little-endian uint16); a byte with t = 15 instead carries 4 bits of
  a large increment, low nibble first, continued while the next byte also has t = 15;
- then either ys, xs and ps packed 4 events per 3 uint32 (24 bits each: y:11 | x:11 | p:1 from
  bit 12, 1 and 0), or y runs (uint16 ``y:11 | c:5``, c = 31: the count is the next uint16) followed
  by xs and ps packed 4 per 3 uint16 (12 bits each: x:11 | p:1), or by x masks (uint16
  ``x:11 | m:5``: x, then x+j+1 for each set bit j of m from the top) and p runs (bytes
  ``p:1 | c:7``, c = 127: the count is the next uint16).
Events are rows of (x u2, y u2, p i2, t i8).
"""

from __future__ import annotations

import numba
import numpy as np

ERR_OVERRUN = -1  # the buffer ended before its events did
ERR_COUNT = -2  # a run or header gave more events than the chunk holds


@numba.njit(cache=True, inline="always")
def _u16(buf, pos):
    return np.int64(buf[pos]) | (np.int64(buf[pos + 1]) << 8)


@numba.njit(cache=True, inline="always")
def _u32(buf, pos):
    return _u16(buf, pos) | (_u16(buf, pos + 2) << 16)


@numba.njit(cache=True, inline="always")
def _run_count(buf, pos, end, c, escape):
    """The count of a byte run at ``pos`` whose short count is ``c``: ``escape`` means the next two
    bytes hold it (little-endian). Returns (count, position after the run) or (ERR_OVERRUN, pos)."""
    if c != escape:
        return c, pos + 1
    if pos + 2 >= end:
        return ERR_OVERRUN, pos
    return _u16(buf, pos + 1), pos + 3


@numba.njit(cache=True)
def _decode_chunk(buf, start, end, x, y, p, t, out):
    """Decode buf[start:end] into x, y, p, t from index ``out``; returns the event count or an error."""
    if end - start < 12:
        return ERR_OVERRUN
    header = _u32(buf, start)
    n = header >> 2
    packed_all = (header >> 1) & 1
    packed_xp = header & 1
    if out + n > t.shape[0]:
        return ERR_COUNT
    pos = start + 4
    clock = np.int64(0)
    for k in range(8):
        clock |= np.int64(buf[pos + k]) << (8 * k)
    pos += 8
    i = 0
    while i < n:
        if pos >= end:
            return ERR_OVERRUN
        v = np.int64(buf[pos])
        dt, c = v >> 4, v & 0xF
        if dt != 0xF:
            clock += dt
            c, pos = _run_count(buf, pos, end, c, 0xF)
            if c < 0:
                return ERR_OVERRUN
            if i + c > n:
                return ERR_COUNT
            for j in range(c):
                t[out + i + j] = clock
            i += c
        else:
            big = np.int64(0)
            shift = 0
            while dt == 0xF:
                big |= np.int64(c) << shift
                shift += 4
                pos += 1
                if pos >= end:
                    return ERR_OVERRUN
                v = np.int64(buf[pos])
                dt, c = v >> 4, v & 0xF
            clock += big
    if packed_all:
        groups = (n + 3) // 4
        if pos + 12 * groups > end:
            return ERR_OVERRUN
        for g in range(groups):
            w0, w1, w2 = _u32(buf, pos), _u32(buf, pos + 4), _u32(buf, pos + 8)
            pos += 12
            vals = (w0 >> 8, (w0 & 0xFF) | ((w1 >> 16) << 8), (w1 & 0xFFFF) | ((w2 >> 24) << 16), w2 & 0xFFFFFF)
            for j in range(4):
                k = 4 * g + j
                if k < n:
                    y[out + k] = (vals[j] >> 12) & 0x7FF
                    x[out + k] = (vals[j] >> 1) & 0x7FF
                    p[out + k] = vals[j] & 1
        return n
    i = 0
    while i < n:
        if pos + 2 > end:
            return ERR_OVERRUN
        v = _u16(buf, pos)
        row, c = v >> 5, v & 0x1F
        if c == 0x1F:
            if pos + 4 > end:
                return ERR_OVERRUN
            c = _u16(buf, pos + 2)
            pos += 2
        if i + c > n:
            return ERR_COUNT
        for j in range(c):
            y[out + i + j] = row
        i += c
        pos += 2
    if packed_xp:
        groups = (n + 3) // 4
        if pos + 6 * groups > end:
            return ERR_OVERRUN
        for g in range(groups):
            w0, w1, w2 = _u16(buf, pos), _u16(buf, pos + 2), _u16(buf, pos + 4)
            pos += 6
            vals = (w0 >> 4, (w0 & 0xF) | ((w1 >> 8) << 4), (w1 & 0xFF) | ((w2 >> 12) << 8), w2 & 0xFFF)
            for j in range(4):
                k = 4 * g + j
                if k < n:
                    x[out + k] = vals[j] >> 1
                    p[out + k] = vals[j] & 1
        return n
    i = 0
    while i < n:
        if pos + 2 > end:
            return ERR_OVERRUN
        v = _u16(buf, pos)
        col, mask = v >> 5, v & 0x1F
        x[out + i] = col
        i += 1
        for j in range(5):
            if mask & (1 << (4 - j)):
                if i >= n:
                    return ERR_COUNT
                x[out + i] = col + j + 1
                i += 1
        pos += 2
    i = 0
    while i < n:
        if pos >= end:
            return ERR_OVERRUN
        v = np.int64(buf[pos])
        pol, c = v >> 7, v & 0x7F
        c, pos = _run_count(buf, pos, end, c, 0x7F)
        if c < 0:
            return ERR_OVERRUN
        if i + c > n:
            return ERR_COUNT
        for j in range(c):
            p[out + i + j] = pol
        i += c
    return n


@numba.njit(cache=True)
def decode_chunks(buf, starts, sizes, expected, x, y, p, t):
    """Decode the chunks buf[starts[k] : starts[k] + sizes[k]] into consecutive rows of x, y, p, t,
    keeping the first ``expected[k]`` events of each (a last chunk may encode fill events after
    the dataset's end). The arrays need one chunk of slack at the end.
    Returns (-1, 0) or (index of the bad chunk, error code)."""
    out = 0
    for k in range(starts.shape[0]):
        got = _decode_chunk(buf, starts[k], starts[k] + sizes[k], x, y, p, t, out)
        if got < 0:
            return k, got
        if got < expected[k]:
            return k, ERR_COUNT
        out += expected[k]
    return -1, 0
