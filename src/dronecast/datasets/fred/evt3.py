"""Prophesee EVT 3.0 decoding (numba), with OpenEB's ``.tmp_index`` side file.

EVT3 is a stream of little-endian 16-bit words; the top 4 bits give the type:
ADDR_Y (0x0: y), ADDR_X (0x2: x, polarity → one event), VECT_BASE_X (0x3: x base, polarity),
VECT_12 / VECT_8 (0x4 / 0x5: bit masks of events at x base + i, then the base advances),
TIME_LOW / TIME_HIGH (0x6 / 0x8: the low and high 12 bits of a 24-bit µs clock), EXT_TRIGGER (0xA),
OTHERS (0xE) and CONTINUED (0x7, 0xF). The 24-bit clock wraps every 2²⁴ µs: a TIME_HIGH that
falls by more than half its range starts a new wrap, counted once. Types 0x1, 0x9, 0xB, 0xC and 0xD
do not exist and mean a corrupt file.

The header is the leading lines that start with ``%``: FRED's ``% format EVT3;height=720;width=1280``
form (with ``% end``) and the older ``% evt 3.0`` form without it are both accepted.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from dronecast.constants import SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.errors import DronecastError

MAX_SENSOR_PX = 4096  # a side; above any event sensor made, and what the CSTR kernel's packing holds


def check_sensor_geometry(width: int, height: int, source: str | Path | None = None) -> None:
    """Refuse a claimed sensor geometry that no event camera has (FRED's is 1280x720): a header's
    width or height sizes the decoders' and kernels' arrays, so it is checked before any is made."""
    if not (0 < width <= MAX_SENSOR_PX and 0 < height <= MAX_SENSOR_PX):
        raise DronecastError(f"sensor geometry {width}x{height} is not plausible: expected 1 to {MAX_SENSOR_PX} px "
                             f"a side (FRED: {SENSOR_WIDTH_PX}x{SENSOR_HEIGHT_PX})", source)
MAX_SHIFT_US = 10**12  # 11.6 days: far above any real shift, far below int64 overflow
INDEX_RECORD = np.dtype([("t_us", "<i8"), ("offset", "<i8"), ("count", "<i4")])


@dataclass(frozen=True)
class RawHeader:
    """What the ``%`` lines say, and where the data starts (byte offset)."""

    data_offset: int
    width: int
    height: int


def read_header(path: Path, raw: bytes | np.ndarray) -> RawHeader:
    """Parse the leading ``%`` lines of an EVT3 file (``raw``: its first bytes or the whole file)."""
    pos = 0
    lines = []
    view = memoryview(raw).cast("B") if not isinstance(raw, bytes) else raw
    while pos < len(view) and view[pos] == ord("%"):
        end = bytes(view[pos : pos + 4096]).find(b"\n")
        if end < 0:
            raise DronecastError(f"header line at byte {pos} has no end of line", path)
        text = bytes(view[pos : pos + end]).decode("latin-1").rstrip("\r")
        lines.append(text)
        pos += end + 1
        if text.strip() == "% end":
            break
    fmt = next((ln for ln in lines if ln.startswith("% format")), None)
    evt = next((ln for ln in lines if ln.startswith("% evt")), None)
    if fmt is not None and "EVT3" not in fmt.upper():
        raise DronecastError(f"not an EVT3 file: header says {fmt!r}", path)
    if fmt is None and (evt is None or "3.0" not in evt):
        raise DronecastError("not an EVT3 file: no '% format EVT3' or '% evt 3.0' header line", path)
    width, height = SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX
    for line in lines:
        if m := re.search(r"width=(\d+)", line):
            width = int(m.group(1))
        if m := re.search(r"height=(\d+)", line):
            height = int(m.group(1))
        if m := re.match(r"% geometry (\d+)x(\d+)", line):
            width, height = int(m.group(1)), int(m.group(2))
    check_sensor_geometry(width, height, path)
    return RawHeader(pos, width, height)


@numba.njit(cache=True)
def _decode(words, width, height, xs, ys, ps, ts, resume, t_ref, t_stop):
    """One pass over the words into xs, ys, ps, ts (sized for every event the words can hold).

    A whole file starts with no clock and row 0 (``resume`` False). A read that starts inside the
    stream (``resume`` True) drops events until it has seen a TIME_HIGH and an ADDR_Y (and a
    VECT_BASE_X before vectors), takes the wrap count that puts the first TIME_HIGH nearest ``t_ref``
    (µs, the index record's time), and stops at the first clock word at or after ``t_stop``.

    Returns (events, outside_geometry, dropped, bad_word_index or -1, first_high_t, last_dropped_t,
    first_back): the clock of the first TIME_HIGH and of the last event dropped after it for want of
    context (-1 if none), so that the caller can check that no event it wants was dropped, and the
    first event whose time is before its predecessor's (-1 if none: the events are sorted)."""
    n = 0
    outside = 0
    early = 0
    y = 0
    base_x = 0
    vect_pol = 0
    time_high = 0
    have_high = False
    have_y = not resume
    have_base = not resume
    wraps = 0
    t = 0
    first_high_t = -1
    last_dropped_t = -1
    first_back = -1
    last_t = -(1 << 62)
    row_ok = False  # clock and row known, row inside the sensor, clock not behind the last event
    for i in range(words.shape[0]):
        w = words[i]
        kind = w >> 12
        if kind == 0x2 and row_ok and (w & 0x7FF) < width:  # the most frequent word, kept as it is
            xs[n] = w & 0x7FF
            ys[n] = y
            ps[n] = (w >> 11) & 1
            ts[n] = t
            n += 1
            last_t = t
            continue
        if kind == 0x2 or kind == 0x4 or kind == 0x5:
            if kind == 0x2:
                first, mask, span, pol = w & 0x7FF, 1, 1, (w >> 11) & 1
                known = have_high and have_y
            elif kind == 0x4:
                first, mask, span, pol = base_x, w & 0xFFF, 12, vect_pol
                base_x += 12
                known = have_high and have_y and have_base
            else:
                first, mask, span, pol = base_x, w & 0xFF, 8, vect_pol
                base_x += 8
                known = have_high and have_y and have_base
            for b in range(span):
                if (mask >> b) & 1:
                    x = first + b
                    if not known:
                        early += 1
                        if have_high:
                            last_dropped_t = t
                    elif x >= width or y >= height:
                        outside += 1
                    else:
                        if t < last_t and first_back < 0:
                            first_back = n
                        last_t = t
                        xs[n] = x
                        ys[n] = y
                        ps[n] = pol
                        ts[n] = t
                        n += 1
        elif kind == 0x0:
            y = w & 0x7FF
            have_y = True
        elif kind == 0x3:
            base_x = w & 0x7FF
            vect_pol = (w >> 11) & 1
            have_base = True
        elif kind == 0x6:
            t = (wraps << 24) | (time_high << 12) | (w & 0xFFF)
            if resume and have_high and t >= t_stop:
                return n, outside, early, -1, first_high_t, last_dropped_t, first_back
        elif kind == 0x8:
            high = w & 0xFFF
            if not have_high and resume:
                wraps = (t_ref - (high << 12) + (1 << 23)) >> 24  # the wrap nearest the record's time
            elif have_high and high < time_high and time_high - high > 2048:
                wraps += 1
            time_high = high
            have_high = True
            t = (wraps << 24) | (time_high << 12)
            if first_high_t < 0:
                first_high_t = t
            if resume and t >= t_stop:
                return n, outside, early, -1, first_high_t, last_dropped_t, first_back
        elif kind == 0xA or kind == 0xE or kind == 0x7 or kind == 0xF:
            pass
        else:
            return n, outside, early, i, first_high_t, last_dropped_t, first_back
        row_ok = have_high and have_y and y < height and t >= last_t
    return n, outside, early, -1, first_high_t, last_dropped_t, first_back


@dataclass
class DecodedEVT3:
    """Events of one EVT3 file on the sensor clock: x, y (uint16), p (uint8: 0 off, 1 on), t_us (int64)."""

    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    t_us: np.ndarray
    width: int
    height: int
    outside_geometry: int
    before_first_time: int


def open_body(path: Path) -> tuple[RawHeader, np.ndarray]:
    """The header and the memory-mapped 16-bit words after it (checked whole)."""
    if not path.is_file():
        raise DronecastError("EVT3 file not found", path)
    raw = np.memmap(path, dtype=np.uint8, mode="r") if path.stat().st_size else np.zeros(0, np.uint8)
    header = read_header(path, raw[: 1 << 16].tobytes())
    body = raw[header.data_offset :]
    if len(body) == 0:
        raise DronecastError(f"header ends at byte {header.data_offset} and no event data follows", path)
    if len(body) % 2:
        raise DronecastError(
            f"truncated: {len(body)} data bytes after the header at byte {header.data_offset} is not a whole "
            f"number of 16-bit words (the last word, at byte {len(raw) - 1}, is cut)", path)
    return header, body.view("<u2")


@numba.njit(cache=True)
def _event_bound(words):
    """Upper bound of the events the words hold: one per ADDR_X word, one per set bit of the vector masks."""
    n = 0
    for i in range(words.shape[0]):
        w = words[i]
        kind = w >> 12
        if kind == 0x2:
            n += 1
        elif kind == 0x4 or kind == 0x5:
            m = w & (0xFFF if kind == 0x4 else 0xFF)
            while m:
                m &= m - 1
                n += 1
    return n


def decode_words(path: Path, header: RawHeader, words: np.ndarray, first_word: int, resume: bool = False,
                 t_ref: int = 0, t_stop: int = 2**62) -> tuple[DecodedEVT3, int, int]:
    """(events, first TIME_HIGH time, last dropped time) of ``words``, word ``first_word`` of the body (for
    error offsets). A whole file (``resume`` False) decodes every word. A range read (``resume`` True)
    starts inside the stream: it drops events until it has seen a TIME_HIGH, an ADDR_Y and a VECT_BASE_X,
    takes the wrap count that puts its first TIME_HIGH nearest ``t_ref`` (µs), and stops at the first
    clock word at or after ``t_stop``. The two times (µs) are -1 where there is none; the dropped one is
    that of the last event dropped for want of that context after the first TIME_HIGH, so that the caller
    can tell whether an event it wants was lost. Bad words and backward times are errors naming the byte."""
    bound = _event_bound(words)
    x, y = np.empty(bound, np.uint16), np.empty(bound, np.uint16)
    p, t = np.empty(bound, np.uint8), np.empty(bound, np.int64)
    count, outside, early, bad, first_high_t, last_dropped_t, back = _decode(
        words, header.width, header.height, x, y, p, t, resume, t_ref, t_stop)
    if bad >= 0:
        offset = header.data_offset + 2 * (first_word + bad)
        raise DronecastError(f"invalid EVT3 word 0x{int(words[bad]):04x} (type 0x{int(words[bad]) >> 12:x}) "
                             f"at byte {offset}", path)
    x, y, p, t = x[:count], y[:count], p[:count], t[:count]
    if back >= 0:
        raise DronecastError(f"event times go back at event {back} ({int(t[back - 1])} → {int(t[back])} µs): a "
                             "TIME_HIGH or TIME_LOW word stepped back without a wrap: corrupt data", path)
    decoded = DecodedEVT3(x, y, p, t, header.width, header.height, int(outside), int(early))
    return decoded, int(first_high_t), int(last_dropped_t)


def decode_evt3(path: str | Path) -> DecodedEVT3:
    """Decode a whole EVT3 file. Events outside the header's geometry and events before the first
    TIME_HIGH word (no clock yet) are dropped and counted; truncated data or a word of a
    nonexistent type is an error naming the byte offset."""
    path = Path(path)
    header, words = open_body(path)
    return decode_words(path, header, words, 0)[0]


def decode_evt3_range(path: str | Path, records: np.ndarray, t_start_us: int, t_end_us: int) -> DecodedEVT3:
    """The events with sensor time in [t_start_us, t_end_us), decoding only the bytes between two
    records of the file's ``.tmp_index`` (``records``: t_us, byte offset, count): memory and time
    grow with the range, not with the file. The read starts at a record at least two TIME_HIGH
    periods before ``t_start_us`` and moves earlier until its row, vector base and clock are known
    before ``t_start_us``."""
    path = Path(path)
    header, words = open_body(path)
    t_rec, offset = records["t_us"], records["offset"]  # views: checked once by read_tmp_index
    stop = int(np.searchsorted(t_rec, t_end_us + 2 * 4096, side="right"))
    last_word = (int(offset[stop]) - header.data_offset) // 2 if stop < len(offset) else len(words)
    margin = 2 * 4096
    while True:
        k = int(np.searchsorted(t_rec, t_start_us - margin, side="right")) - 1
        first_word = max((int(offset[k]) - header.data_offset) // 2, 0) if k >= 0 else 0
        ref = int(t_rec[k]) if k >= 0 else t_start_us
        part = words[first_word:max(last_word, first_word)]
        decoded, first_high_t, last_dropped_t = decode_words(path, header, part, first_word, resume=k >= 0,
                                                             t_ref=ref, t_stop=t_end_us)
        complete = k < 0 or (0 <= first_high_t <= t_start_us and last_dropped_t < t_start_us)
        if complete or first_word == 0:
            break
        margin *= 4  # the context came late: start further back
    a, b = np.searchsorted(decoded.t_us, [t_start_us, t_end_us], side="left")
    return DecodedEVT3(decoded.x[a:b], decoded.y[a:b], decoded.p[a:b], decoded.t_us[a:b], header.width,
                       header.height, decoded.outside_geometry, decoded.before_first_time)


def check_sorted(t_us: np.ndarray, path: Path, why: str) -> None:
    """Every reader hands on events sorted by time: time windows are binary searches."""
    back = np.flatnonzero(np.diff(t_us) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise DronecastError(f"event times go back at event {k} ({int(t_us[k - 1])} → {int(t_us[k])} µs; "
                             f"{len(back)} such steps): {why}", path)


def read_tmp_index(path: str | Path) -> tuple[int, np.ndarray]:
    """OpenEB's ``events.raw.tmp_index``: (ts_shift_us, records of (t_us, offset, count)).

    Header lines start with ``%`` and must include ``% ts_shift_us <int>``; 20-byte records follow.
    """
    path = Path(path)
    if not path.is_file():
        raise DronecastError("index file not found", path)
    raw = path.read_bytes()
    pos, shift = 0, None
    while pos < len(raw) and raw[pos : pos + 1] == b"%":
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DronecastError(f"index header line at byte {pos} has no end of line", path)
        line = raw[pos:end].decode("latin-1").strip()
        if m := re.match(r"% ts_shift_us (-?\d+)$", line):
            shift = int(m.group(1))
        pos = end + 1
    if shift is None:
        raise DronecastError("index header has no '% ts_shift_us <int>' line", path)
    if abs(shift) > MAX_SHIFT_US:
        raise DronecastError(f"ts_shift_us {shift} is not plausible: a recording's clock shift is under "
                             f"{MAX_SHIFT_US} µs", path)
    body = len(raw) - pos
    if body % INDEX_RECORD.itemsize:
        raise DronecastError(f"index data of {body} bytes after byte {pos} is not a whole number of "
                             f"{INDEX_RECORD.itemsize}-byte records", path)
    records = np.frombuffer(raw, dtype=INDEX_RECORD, offset=pos).copy()
    back = np.flatnonzero((np.diff(records["t_us"]) < 0) | (np.diff(records["offset"]) < 0))
    if len(back) or (len(records) and records["offset"].min() < 0):
        k = int(back[0]) + 1 if len(back) else int(np.argmin(records["offset"]))
        raise DronecastError(f"index record {k} (at byte {pos + k * INDEX_RECORD.itemsize}) goes back in time or "
                             "offset, or points before the file: a corrupt index", path)
    return shift, records


@numba.njit(cache=True)
def _encode(x, y, p, t, words, first_word):
    """Time-ordered events → EVT3 words (TIME_HIGH for every 4096 µs period the clock passes, as a
    sensor writes them, TIME_LOW when the clock moves, ADDR_Y when the row changes, one ADDR_X per
    event); returns the word count. first_word[i]: where event i starts."""
    n = 0
    last_high = -1
    last_low = -1
    last_y = -1
    for i in range(t.shape[0]):
        low = t[i] & 0xFFF
        coarse = t[i] >> 12
        first_word[i] = n
        if coarse != last_high:
            # one TIME_HIGH per period passed, so that every decoder sees each 24-bit wrap, even
            # between two events whose clocks agree modulo 2^24
            start = coarse if last_high < 0 else last_high + 1
            for period in range(start, coarse + 1):
                words[n] = 0x8000 | (period & 0xFFF)
                n += 1
            last_high = coarse
            last_low = -1
        if low != last_low:
            words[n] = 0x6000 | low
            n += 1
            last_low = low
        if y[i] != last_y:
            words[n] = 0x0000 | y[i]
            n += 1
            last_y = y[i]
        words[n] = 0x2000 | (np.uint16(p[i] & 1) << 11) | x[i]
        n += 1
    return n


def encode_evt3(x: np.ndarray, y: np.ndarray, p: np.ndarray, t_us: np.ndarray, width: int = SENSOR_WIDTH_PX,
                height: int = SENSOR_HEIGHT_PX, with_offsets: bool = False):
    """EVT3 bytes (FRED's header form) of events sorted by time, t_us >= 0 on the sensor clock.

    A TIME_HIGH is written for every 4096 µs period the clock passes, as a sensor writes them, so
    every decoder sees each wrap of the 24-bit clock (also between two events 2²⁴ µs apart, whose
    TIME_HIGH values are equal). With ``with_offsets``,
    returns (bytes, index of each event's first word, header size in bytes).
    """
    if len(t_us) and ((np.diff(t_us) < 0).any() or t_us[0] < 0):
        raise DronecastError("events to encode must have non-negative, non-decreasing times")
    periods = np.asarray(t_us, dtype=np.int64) >> 12
    passed = int(np.maximum(np.diff(periods) - 1, 0).sum()) if len(periods) else 0  # TIME_HIGHs between events
    words = np.empty(4 * len(t_us) + passed, dtype=np.uint16)
    first_word = np.empty(len(t_us), dtype=np.int64)
    count = _encode(x.astype(np.uint16), y.astype(np.uint16), p.astype(np.uint16), t_us.astype(np.int64), words,
                    first_word)
    header = f"% format EVT3;height={height};width={width}\n% end\n".encode()
    data = header + words[:count].tobytes()
    return (data, first_word, len(header)) if with_offsets else data
