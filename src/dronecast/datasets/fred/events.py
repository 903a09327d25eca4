"""FRED event files → one event structure on the label clock (docs/protocol.md, Dataset).

Three forms are read: ``Event/events.raw`` (EVT3; raw time − ``ts_shift_us`` of
``events.raw.tmp_index`` = label time), ``Event/output_events.npz`` (key ``data``, [N,4]; column
order and whether the shift is already applied are detected) and ``Event/events.hdf5``
(``CD/events``, ECF-compressed or plain). Decoded recordings are cached as ``.npy`` files in a cache
folder of the user's choice (never inside the dataset) and memory-mapped, so time windows are
read with a binary search instead of decoding the file again. A recording without an event file
raises :class:`DronecastError` for the caller to report.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronecast.constants import SENSOR_HEIGHT_PX, SENSOR_WIDTH_PX
from dronecast.datasets.fred.ecf import ERR_OVERRUN, decode_chunks
from dronecast.datasets.fred.evt3 import (
    MAX_SHIFT_US,
    check_sensor_geometry,
    check_sorted,
    decode_evt3,
    decode_evt3_range,
    read_header,
    read_tmp_index,
)
from dronecast.errors import DronecastError

ECF_FILTER_ID = 36559
CD_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
@dataclass
class Events:
    """Events sorted by time: x, y uint16 (px), p uint8 (0 negative, 1 positive), t_us int64 on the
    label clock. ``clock`` says how the sensor clock was mapped to it."""

    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    t_us: np.ndarray
    width: int = SENSOR_WIDTH_PX
    height: int = SENSOR_HEIGHT_PX
    clock: str = ""
    warning: str = ""  # set when the clock mapping was guessed: the caller prints it

    def __len__(self) -> int:
        return len(self.t_us)

    def window(self, t_start_us: int, t_end_us: int) -> Events:
        """The events with t in [t_start_us, t_end_us)."""
        a, b = np.searchsorted(self.t_us, [t_start_us, t_end_us], side="left")
        return Events(self.x[a:b], self.y[a:b], self.p[a:b], self.t_us[a:b], self.width, self.height, self.clock,
                      self.warning)


def _check_geometry(x, y, width, height, path) -> None:
    if len(x) and (int(x.max()) >= width or int(y.max()) >= height):
        bad = int(np.flatnonzero((x >= width) | (y >= height))[0])
        raise DronecastError(f"event {bad} at ({int(x[bad])}, {int(y[bad])}) lies outside the {width}x{height} "
                             "sensor", path)


Clock = str | int  # "auto", "label" (already on the label clock) or a known ts_shift_us


def parse_clock(text: str) -> Clock:
    """``--clock``: ``auto`` (the index's ts_shift_us for EVT3; detected for npz; as stored for HDF5),
    ``label`` (the event times are already on the label clock) or an integer shift N in µs
    (label time = stored time − N)."""
    if text in ("auto", "label"):
        return text
    try:
        shift = int(text)
    except ValueError:
        raise DronecastError(f"--clock must be auto, label or a shift in µs, got {text!r}") from None
    if abs(shift) > MAX_SHIFT_US:
        raise DronecastError(f"--clock shift {shift} µs is not plausible (at most {MAX_SHIFT_US} µs)")
    return shift


def _shifted(t_us: np.ndarray, shift: int) -> np.ndarray:
    return t_us - np.int64(shift) if shift else t_us


def read_evt3_events(raw_path: str | Path, index_path: str | Path | None = None, clock: Clock = "auto") -> Events:
    """An EVT3 file on the label clock: shifted by the index's ``ts_shift_us`` (``clock="auto"``; a
    missing index is then an error, since the sensor clock can be seconds off the labels), not
    shifted (``"label"``), or shifted by a given number of µs."""
    raw_path = Path(raw_path)
    if clock == "auto" and (index_path is None or not Path(index_path).is_file()):
        raise DronecastError("no events.raw.tmp_index beside it, so its sensor clock cannot be mapped to the label "
                             "clock; pass --clock label if the file is on the label clock already, or --clock N "
                             "with the recording's ts_shift_us", raw_path)
    decoded = decode_evt3(raw_path)
    if clock == "label":
        shift, description = 0, "label clock (--clock label)"
    elif clock != "auto":
        shift, description = int(clock), f"label = sensor − {int(clock)} µs (--clock)"
    else:
        shift, records = read_tmp_index(index_path)
        _check_index_fits(index_path, records, raw_path)
        description = f"label = sensor − {shift} µs (ts_shift_us of {Path(index_path).name})"
    return Events(decoded.x, decoded.y, decoded.p, _shifted(decoded.t_us, shift), decoded.width, decoded.height,
                  description)


def _check_index_fits(index_path: Path, records: np.ndarray, raw_path: Path) -> None:
    if len(records) and int(records["offset"].max()) > raw_path.stat().st_size:
        raise DronecastError(f"index points at byte {int(records['offset'].max())} past the end of "
                             f"{raw_path.name} ({raw_path.stat().st_size} bytes): it belongs to another file",
                             index_path)


def _open_hdf5(path: Path):
    """The open h5py file of a Prophesee HDF5 event file (with a ``CD/events`` dataset)."""
    import h5py

    if not path.is_file():
        raise DronecastError("HDF5 event file not found", path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise DronecastError(f"not a readable HDF5 file ({exc})", path) from None
    if "CD/events" not in h5:
        h5.close()
        raise DronecastError("no CD/events dataset (expected Prophesee's HDF5 layout)", path)
    return h5


def read_hdf5_events(path: str | Path, t_start_us: int | None = None, t_end_us: int | None = None) -> Events:
    """``CD/events`` of a Prophesee HDF5 file, decoding only the chunks that overlap
    [t_start_us, t_end_us) when given (sensor clock): found with the ``CD/indexes`` bookmarks when
    the file has them, else from the first timestamp each ECF chunk starts with."""
    path = Path(path)
    with _open_hdf5(path) as h5:
        dset = h5["CD/events"]
        if dset.dtype.names is None or not {"x", "y", "p", "t"} <= set(dset.dtype.names):
            raise DronecastError(f"CD/events has fields {dset.dtype.names}, expected x, y, p, t", path)
        width, height = _hdf5_geometry(h5, path)
        filters = dset._filters
        total = dset.shape[0]
        if str(ECF_FILTER_ID) not in filters:
            rows = dset[...]
            events = _from_rows(rows, path)
        else:
            bookmarks = h5["CD/indexes"][...] if "CD/indexes" in h5 else None
            events = _read_ecf(path, dset, total, t_start_us, t_end_us, bookmarks)
    x, y, p, t = events
    check_sorted(t, path, "CD/events must be sorted by time")
    _check_geometry(x, y, width, height, path)
    out = Events(x, y, p, t, width, height, "sensor clock")
    if t_start_us is not None and t_end_us is not None:
        out = out.window(t_start_us, t_end_us)
    return out


def _hdf5_head(path: Path) -> tuple[int, int, int | None]:
    """Sensor width, height and the first event time of a Prophesee HDF5 file, without decoding it."""
    with _open_hdf5(path) as h5:
        dset = h5["CD/events"]
        width, height = _hdf5_geometry(h5, path)
        if dset.shape[0] == 0:
            return width, height, None
        if str(ECF_FILTER_ID) not in dset._filters:
            return width, height, int(dset[0]["t"])
        info = dset.id.get_chunk_info(0)
    with path.open("rb") as f:
        f.seek(info.byte_offset + (4 if info.filter_mask == 0 else 6))  # ECF: count, then the first t; plain: x y p t
        raw = f.read(8)
    return width, height, int(np.frombuffer(raw, "<i8")[0]) if len(raw) == 8 else None


def _hdf5_geometry(h5, path: Path) -> tuple[int, int]:
    geometry = h5.attrs.get("geometry")
    if geometry is None:
        return SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX
    text = geometry.decode("latin-1") if isinstance(geometry, bytes) else str(geometry)
    m = re.fullmatch(r"\s*(\d{1,9})\s*x\s*(\d{1,9})\s*", text)
    if m is None:
        raise DronecastError(f"root attribute geometry is {text[:40]!r}, expected WIDTHxHEIGHT such as 1280x720",
                             path)
    width, height = int(m.group(1)), int(m.group(2))
    check_sensor_geometry(width, height, path)
    return width, height


def _from_rows(rows: np.ndarray, path: Path):
    for name in ("x", "y", "p", "t"):
        if rows.dtype[name].kind == "f" and not np.isfinite(rows[name]).all():
            raise DronecastError(f"CD/events field {name} holds NaN or infinite values", path)
    return (rows["x"].astype(np.uint16), rows["y"].astype(np.uint16), (rows["p"] > 0).astype(np.uint8),
            rows["t"].astype(np.int64))


def _bookmark_chunks(path: Path, bookmarks: np.ndarray, total: int, chunk_len: int, t_start_us: int,
                     t_end_us: int) -> tuple[int, int]:
    """Chunk range [lo, hi) holding [t_start_us, t_end_us) from ``CD/indexes`` (fields id, ts: the
    index of the first event at or after each bookmark time)."""
    if bookmarks.dtype.names is None or not {"id", "ts"} <= set(bookmarks.dtype.names):
        raise DronecastError(f"CD/indexes has fields {bookmarks.dtype.names}, expected id and ts", path)
    ids, ts = bookmarks["id"].astype(np.int64), bookmarks["ts"].astype(np.int64)
    valid = ids >= 0
    ids, ts = ids[valid], ts[valid]
    if len(ids) and (ids.max() > total or (np.diff(ids) < 0).any() or (np.diff(ts) < 0).any()):
        raise DronecastError(f"CD/indexes does not match CD/events ({total} events): bookmarks out of order or "
                             "past the end", path)
    k0 = int(np.searchsorted(ts, t_start_us, side="right")) - 1
    k1 = int(np.searchsorted(ts, t_end_us, side="left"))
    first_event = int(ids[k0]) if k0 >= 0 else 0
    end_event = int(ids[k1]) if k1 < len(ids) else total
    return first_event // chunk_len, -(-end_event // chunk_len)


def _read_ecf(path: Path, dset, total: int, t_start_us, t_end_us, bookmarks: np.ndarray | None = None):
    chunk_len = dset.chunks[0]
    infos = []
    dset.id.chunk_iter(lambda info: infos.append((info.chunk_offset[0], info.byte_offset, info.size,
                                                  info.filter_mask)))
    infos.sort()
    first = np.array([i[0] for i in infos], dtype=np.int64)
    starts = np.array([i[1] for i in infos], dtype=np.int64)
    sizes = np.array([i[2] for i in infos], dtype=np.int64)
    raw_mask = np.array([i[3] for i in infos], dtype=np.int64) != 0  # filter skipped: stored plain
    if len(first) != -(-total // chunk_len) or (len(first) and (first != np.arange(len(first)) * chunk_len).any()):
        raise DronecastError(f"CD/events has {len(first)} stored chunks for {total} events: file incomplete", path)
    buf = np.memmap(path, dtype=np.uint8, mode="r")
    if len(starts) and int((starts + sizes).max()) > len(buf):
        raise DronecastError("a CD/events chunk lies past the end of the file: file truncated", path)
    keep = np.ones(len(first), dtype=bool)
    if t_start_us is not None and t_end_us is not None:
        if bookmarks is not None:
            lo, hi = _bookmark_chunks(path, bookmarks, total, chunk_len, t_start_us, t_end_us)
        elif not raw_mask.any():  # no index: every ECF chunk starts with its first timestamp
            t0 = np.array([int(np.frombuffer(buf[s + 4 : s + 12], "<i8")[0]) for s in starts], dtype=np.int64)
            lo = max(int(np.searchsorted(t0, t_start_us, side="right")) - 1, 0)
            hi = int(np.searchsorted(t0, t_end_us, side="left"))
        else:
            lo, hi = 0, len(first)
        keep[:] = False
        keep[lo:hi] = True
    expected = np.minimum(chunk_len, total - first)
    sel = np.flatnonzero(keep & ~raw_mask)
    n = int(expected[keep].sum())
    x = np.empty(n + chunk_len, np.uint16)
    y = np.empty(n + chunk_len, np.uint16)
    p = np.empty(n + chunk_len, np.uint8)
    t = np.empty(n + chunk_len, np.int64)
    if raw_mask.any():  # rare: decode chunk by chunk in file order
        out = 0
        for k in np.flatnonzero(keep):
            if raw_mask[k]:
                rows = np.frombuffer(buf[starts[k] : starts[k] + sizes[k]], dtype=CD_DTYPE)[: expected[k]]
                x[out : out + len(rows)], y[out : out + len(rows)], p[out : out + len(rows)], \
                    t[out : out + len(rows)] = _from_rows(rows, path)
            else:
                _ecf_or_raise(path, buf, starts[k : k + 1], sizes[k : k + 1], expected[k : k + 1],
                              x[out:], y[out:], p[out:], t[out:])
            out += int(expected[k])
    else:
        _ecf_or_raise(path, buf, starts[sel], sizes[sel], expected[sel], x, y, p, t)
    return x[:n], y[:n], p[:n], t[:n]


def _ecf_or_raise(path, buf, starts, sizes, expected, x, y, p, t) -> None:
    bad, code = decode_chunks(buf, starts, sizes, expected, x, y, p, t)
    if bad >= 0:
        what = "ends before its events do" if code == ERR_OVERRUN else "holds more events than it should"
        raise DronecastError(f"ECF chunk at byte {int(starts[bad])} ({int(sizes[bad])} bytes) {what}: corrupt data",
                             path)


def read_npz_events(path: str | Path, index_path: str | Path | None = None, clock: Clock = "auto") -> Events:
    """``output_events.npz`` (key ``data``, [N,4]): columns found by their values. With
    ``clock="auto"`` shifted to the label clock unless its times already match the index's shifted
    bounds (as stored, with a warning, when there is no index); ``"label"``: as stored; an integer:
    shifted by that many µs."""
    path = Path(path)
    try:
        data = np.load(path)["data"]
    except (OSError, ValueError, KeyError) as exc:
        raise DronecastError(f"cannot read an events array under key 'data' ({exc})", path) from None
    if data.ndim != 2 or data.shape[1] != 4:
        raise DronecastError(f"'data' has shape {data.shape}, expected (N, 4)", path)
    if len(data) == 0:
        raise DronecastError("'data' holds no events", path)
    if not np.isfinite(data).all():
        raise DronecastError("'data' holds NaN or infinite values", path)
    cols = _npz_columns(data, path)
    t = data[:, cols["t"]].astype(np.int64)
    description, warning = "as stored (no .tmp_index)", ""
    if clock == "label":
        description = "label clock (--clock label)"
    elif clock != "auto":
        t, description = _shifted(t, int(clock)), f"label = stored − {int(clock)} µs (--clock)"
    elif index_path is not None and Path(index_path).is_file():
        shift, records = read_tmp_index(index_path)
        first_raw = int(records["t_us"][0]) if len(records) else None
        if first_raw is not None and abs(int(t[0]) - first_raw) > abs(int(t[0]) - (first_raw - shift)):
            description = "already on the label clock (matches the index's shifted bounds)"
        else:
            t = _shifted(t, shift)
            description = f"label = stored − {shift} µs"
    else:
        warning = ("no events.raw.tmp_index: times taken as stored, on the label clock; pass --clock N if they are "
                   "on the sensor clock")
    x = data[:, cols["x"]].astype(np.uint16)
    y = data[:, cols["y"]].astype(np.uint16)
    p = (data[:, cols["p"]] > 0).astype(np.uint8)
    order = np.argsort(t, kind="stable") if len(t) > 1 and (np.diff(t) < 0).any() else slice(None)
    _check_geometry(x, y, SENSOR_WIDTH_PX, SENSOR_HEIGHT_PX, path)
    return Events(x[order], y[order], p[order], t[order], clock=description, warning=warning)


def _npz_columns(data: np.ndarray, path: Path) -> dict[str, int]:
    """Which column is x, y, p, t: p has at most two values, t is the non-decreasing one with the
    largest range, x reaches past 720 where y cannot (x before y if both stay below)."""
    if len(data) < 3:  # too few rows to tell the columns apart: FRED's usual order
        return {"x": 0, "y": 1, "p": 2, "t": 3}
    n_unique = [len(np.unique(data[: 100_000, c])) for c in range(4)]
    p_col = [c for c in range(4) if n_unique[c] <= 2]
    if not p_col:
        raise DronecastError("no polarity column (one with at most two values) in 'data'", path)
    rest = [c for c in range(4) if c != p_col[-1]]
    t_col = max(rest, key=lambda c: (bool((np.diff(data[:100_000, c]) >= 0).all()), np.ptp(data[:, c])))
    xy = [c for c in rest if c != t_col]
    x_col = max(xy, key=lambda c: (data[:, c].max() >= SENSOR_HEIGHT_PX, -c))
    return {"x": x_col, "y": next(c for c in xy if c != x_col), "p": p_col[-1], "t": t_col}


def find_event_file(folder: str | Path) -> Path | None:
    """The event file of a recording folder (events.raw, events.hdf5 or output_events.npz), or None."""
    event_dir = Path(folder) / "Event"
    for name in ("events.raw", "events.hdf5", "output_events.npz"):
        if (event_dir / name).is_file():
            return event_dir / name
    return None


class RecordingEvents:
    """The events of one recording folder, read a time range at a time, on the label clock
    (``clock``: see :func:`parse_clock`).

    EVT3 with its ``.tmp_index`` decodes only the bytes between two index records, HDF5 only the
    chunks its ``CD/indexes`` bookmarks (or chunk start times) point at, so memory grows with the
    range read, not with the recording. An EVT3 file without index (``--clock label`` or ``N``) and
    ``output_events.npz`` (compressed: no seeking) are read whole once and kept. A guessed clock
    mapping is named in :attr:`warning`; a folder without an event file is a DronecastError.
    """

    def __init__(self, folder: str | Path, clock: Clock = "auto") -> None:
        path = find_event_file(folder)
        if path is None:
            raise DronecastError("no event file (Event/events.raw, events.hdf5 or output_events.npz)", folder)
        self.path, self.clock_option = path, clock
        index = path.parent / "events.raw.tmp_index"
        self._whole: Events | None = None
        self._records = None
        self.shift, self.warning = 0, ""
        if path.suffix == ".raw" and index.is_file() and clock == "auto":
            self.shift, self._records = read_tmp_index(index)
            _check_index_fits(index, self._records, path)
            header = read_header(path, path.open("rb").read(1 << 16))
            self.width, self.height = header.width, header.height
            self.clock = f"label = sensor − {self.shift} µs (ts_shift_us of {index.name})"
        elif path.suffix == ".hdf5":
            self._init_hdf5(clock)
        else:
            self._whole = read_evt3_events(path, index, clock) if path.suffix == ".raw" else \
                read_npz_events(path, index, clock)
            self.width, self.height, self.clock, self.warning = (self._whole.width, self._whole.height,
                                                                 self._whole.clock, self._whole.warning)

    def _init_hdf5(self, clock: Clock) -> None:
        self.width, self.height, first_t = _hdf5_head(self.path)
        if clock == "label":
            self.clock = "label clock (--clock label)"
        elif clock != "auto":
            self.shift, self.clock = int(clock), f"label = sensor − {int(clock)} µs (--clock)"
        else:
            # the HF release has no index and does not document its clock. Shifting by a guess would
            # move events earlier when the guess is wrong (inputs would then see the future), so none is made
            self.clock = "as stored (HDF5 has no ts_shift_us): taken as the label clock"
            if first_t is not None and first_t > 1_000_000:
                self.warning = (f"events start at {first_t / 1e6:.3f} s: taken as the label clock; if they "
                                "are on the sensor clock, pass --clock N with the recording's ts_shift_us")

    def window(self, t_start_us: int, t_end_us: int) -> Events:
        """The events with label time in [t_start_us, t_end_us)."""
        if self._whole is not None:
            return self._whole.window(t_start_us, t_end_us)
        a, b = t_start_us + self.shift, t_end_us + self.shift
        if self._records is not None:
            d = decode_evt3_range(self.path, self._records, a, b)
            x, y, p, t = d.x, d.y, d.p, d.t_us
        else:
            ev = read_hdf5_events(self.path, a, b)
            x, y, p, t = ev.x, ev.y, ev.p, ev.t_us
        return Events(x, y, p, _shifted(t, self.shift), self.width, self.height, self.clock, self.warning)

    def all(self) -> Events:
        """Every event of the recording (decodes the whole file)."""
        if self._whole is not None:
            return self._whole
        if self._records is not None:
            return read_evt3_events(self.path, self.path.parent / "events.raw.tmp_index", self.clock_option)
        ev = read_hdf5_events(self.path)
        return Events(ev.x, ev.y, ev.p, _shifted(ev.t_us, self.shift), self.width, self.height, self.clock,
                      self.warning)


def read_recording_events(folder: str | Path, clock: Clock = "auto") -> Events:
    """All events of a recording folder on the label clock (``clock``: see :func:`parse_clock`);
    DronecastError when it has no event file. A guessed mapping is named in ``Events.warning``.
    To read time ranges of a long recording, use :class:`RecordingEvents`."""
    return RecordingEvents(folder, clock).all()


def fingerprint(path: Path) -> str:
    """A short hash of a file's resolved path, size and modification time."""
    stat = path.stat()
    return hashlib.sha1(f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()).hexdigest()[:16]
