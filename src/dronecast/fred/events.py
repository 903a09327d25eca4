"""FRED event files → one event structure on the label clock (SPEC §1).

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
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronecast.errors import DronecastError
from dronecast.fred.ecf import ERR_OVERRUN, decode_chunks
from dronecast.fred.evt3 import DEFAULT_HEIGHT, DEFAULT_WIDTH, check_sensor_geometry, decode_evt3, read_tmp_index

ECF_FILTER_ID = 36559
CD_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
FIELDS = ("x", "y", "p", "t_us")


@dataclass
class Events:
    """Events sorted by time: x, y uint16 (px), p uint8 (0 negative, 1 positive), t_us int64 on the
    label clock. ``clock`` says how the sensor clock was mapped to it."""

    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    t_us: np.ndarray
    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    clock: str = ""

    def __len__(self) -> int:
        return len(self.t_us)

    def window(self, t_start_us: int, t_end_us: int) -> Events:
        """The events with t in [t_start_us, t_end_us)."""
        a, b = np.searchsorted(self.t_us, [t_start_us, t_end_us], side="left")
        return Events(self.x[a:b], self.y[a:b], self.p[a:b], self.t_us[a:b], self.width, self.height, self.clock)


def _check_geometry(x, y, width, height, path) -> None:
    if len(x) and (int(x.max()) >= width or int(y.max()) >= height):
        bad = int(np.flatnonzero((x >= width) | (y >= height))[0])
        raise DronecastError(f"event {bad} at ({int(x[bad])}, {int(y[bad])}) lies outside the {width}x{height} "
                             "sensor", path)


def read_evt3_events(raw_path: str | Path, index_path: str | Path | None = None) -> Events:
    """An EVT3 file on the label clock, shifted by the index's ``ts_shift_us`` (none without an index)."""
    raw_path = Path(raw_path)
    decoded = decode_evt3(raw_path)
    shift, clock = 0, "sensor clock (no .tmp_index: not shifted)"
    if index_path is not None and Path(index_path).is_file():
        shift, records = read_tmp_index(index_path)
        if len(records) and int(records["offset"].max()) > raw_path.stat().st_size:
            raise DronecastError(f"index points at byte {int(records['offset'].max())} past the end of "
                                 f"{raw_path.name} ({raw_path.stat().st_size} bytes): it belongs to another file",
                                 index_path)
        clock = f"label = sensor − {shift} µs (ts_shift_us of {Path(index_path).name})"
    return Events(decoded.x, decoded.y, decoded.p, decoded.t_us - shift, decoded.width, decoded.height, clock)


def read_hdf5_events(path: str | Path, t_start_us: int | None = None, t_end_us: int | None = None) -> Events:
    """``CD/events`` of a Prophesee HDF5 file, decoding only the chunks that overlap
    [t_start_us, t_end_us) when given (sensor clock): found with the ``CD/indexes`` bookmarks when
    the file has them, else from the first timestamp each ECF chunk starts with."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DronecastError("HDF5 event file not found", path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise DronecastError(f"not a readable HDF5 file ({exc})", path) from None
    with h5:
        if "CD/events" not in h5:
            raise DronecastError("no CD/events dataset (expected Prophesee's HDF5 layout)", path)
        dset = h5["CD/events"]
        if dset.dtype.names is None or not {"x", "y", "p", "t"} <= set(dset.dtype.names):
            raise DronecastError(f"CD/events has fields {dset.dtype.names}, expected x, y, p, t", path)
        width, height = _hdf5_geometry(h5, path)
        filters = dset._filters
        total = dset.shape[0]
        if str(ECF_FILTER_ID) not in filters:
            rows = dset[...]
            events = _from_rows(rows)
        else:
            bookmarks = h5["CD/indexes"][...] if "CD/indexes" in h5 else None
            events = _read_ecf(path, dset, total, t_start_us, t_end_us, bookmarks)
    x, y, p, t = events
    _check_geometry(x, y, width, height, path)
    out = Events(x, y, p, t, width, height, "sensor clock")
    if t_start_us is not None and t_end_us is not None:
        out = out.window(t_start_us, t_end_us)
    return out


def _hdf5_geometry(h5, path: Path) -> tuple[int, int]:
    geometry = h5.attrs.get("geometry")
    if geometry is None:
        return DEFAULT_WIDTH, DEFAULT_HEIGHT
    text = geometry.decode("latin-1") if isinstance(geometry, bytes) else str(geometry)
    m = re.fullmatch(r"\s*(\d{1,9})\s*x\s*(\d{1,9})\s*", text)
    if m is None:
        raise DronecastError(f"root attribute geometry is {text[:40]!r}, expected WIDTHxHEIGHT such as 1280x720",
                             path)
    width, height = int(m.group(1)), int(m.group(2))
    check_sensor_geometry(width, height, path)
    return width, height


def _from_rows(rows: np.ndarray):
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
                    t[out : out + len(rows)] = _from_rows(rows)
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


def read_npz_events(path: str | Path, index_path: str | Path | None = None) -> Events:
    """``output_events.npz`` (key ``data``, [N,4]): columns found by their values; shifted to the
    label clock unless its times already match the index's shifted bounds."""
    path = Path(path)
    try:
        data = np.load(path)["data"]
    except (OSError, ValueError, KeyError) as exc:
        raise DronecastError(f"cannot read an events array under key 'data' ({exc})", path) from None
    if data.ndim != 2 or data.shape[1] != 4:
        raise DronecastError(f"'data' has shape {data.shape}, expected (N, 4)", path)
    cols = _npz_columns(data, path)
    t = data[:, cols["t"]].astype(np.int64)
    clock = "as stored (no .tmp_index)"
    if index_path is not None and Path(index_path).is_file() and len(t):
        shift, records = read_tmp_index(index_path)
        first_raw = int(records["t_us"][0]) if len(records) else None
        if first_raw is not None and abs(int(t[0]) - first_raw) > abs(int(t[0]) - (first_raw - shift)):
            clock = "already on the label clock (matches the index's shifted bounds)"
        else:
            t = t - shift
            clock = f"label = stored − {shift} µs"
    x = data[:, cols["x"]].astype(np.uint16)
    y = data[:, cols["y"]].astype(np.uint16)
    p = (data[:, cols["p"]] > 0).astype(np.uint8)
    order = np.argsort(t, kind="stable") if len(t) > 1 and (np.diff(t) < 0).any() else slice(None)
    _check_geometry(x, y, DEFAULT_WIDTH, DEFAULT_HEIGHT, path)
    return Events(x[order], y[order], p[order], t[order], clock=clock)


def _npz_columns(data: np.ndarray, path: Path) -> dict[str, int]:
    """Which column is x, y, p, t: p has at most two values, t is the non-decreasing one with the
    largest range, x reaches past 720 where y cannot (x before y if both stay below)."""
    n_unique = [len(np.unique(data[: 100_000, c])) for c in range(4)]
    p_col = [c for c in range(4) if n_unique[c] <= 2]
    if not p_col:
        raise DronecastError("no polarity column (one with at most two values) in 'data'", path)
    rest = [c for c in range(4) if c != p_col[-1]]
    t_col = max(rest, key=lambda c: (bool((np.diff(data[:100_000, c]) >= 0).all()), np.ptp(data[:, c])))
    xy = [c for c in rest if c != t_col]
    x_col = max(xy, key=lambda c: (data[:, c].max() >= DEFAULT_HEIGHT, -c))
    return {"x": x_col, "y": next(c for c in xy if c != x_col), "p": p_col[-1], "t": t_col}


def find_event_file(folder: str | Path) -> Path | None:
    """The event file of a recording folder (events.raw, events.hdf5 or output_events.npz), or None."""
    event_dir = Path(folder) / "Event"
    for name in ("events.raw", "events.hdf5", "output_events.npz"):
        if (event_dir / name).is_file():
            return event_dir / name
    return None


def read_recording_events(folder: str | Path) -> Events:
    """All events of a recording folder on the label clock; DronecastError when it has no event file."""
    path = find_event_file(folder)
    if path is None:
        raise DronecastError("no event file (Event/events.raw, events.hdf5 or output_events.npz)", folder)
    index = path.parent / "events.raw.tmp_index"
    if path.suffix == ".raw":
        return read_evt3_events(path, index)
    if path.suffix == ".npz":
        return read_npz_events(path, index)
    events = read_hdf5_events(path)
    # the HF release has no index: its clock is not documented; events start near the label origin
    # when shifted, so a start beyond one second is taken as unshifted and moved to start at 0
    if len(events) and events.t_us[0] > 1_000_000:
        shift = int(events.t_us[0])
        events.t_us = events.t_us - shift
        events.clock = f"label = sensor − {shift} µs (first event; HDF5 has no ts_shift)"
    else:
        events.clock = "as stored (starts within 1 s of 0: taken as the label clock)"
    return events


def fingerprint(path: Path) -> str:
    """A short hash of a file's resolved path, size and modification time."""
    stat = path.stat()
    return hashlib.sha1(f"{path.resolve()}|{stat.st_size}|{stat.st_mtime_ns}".encode()).hexdigest()[:16]


def cached_recording_events(folder: str | Path, cache_dir: str | Path) -> Events:
    """:func:`read_recording_events`, decoded once into ``cache_dir`` and memory-mapped afterwards.

    The cache entry is keyed by the event file's path, size and modification time; it is written
    to a temporary name and renamed, so an interrupted run never leaves an entry that looks complete.
    """
    path = find_event_file(folder)
    if path is None:
        raise DronecastError("no event file (Event/events.raw, events.hdf5 or output_events.npz)", folder)
    entry = Path(cache_dir) / f"{Path(folder).name}-{fingerprint(path)}"
    meta_path = entry / "meta.json"
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        arrays = {f: np.load(entry / f"{f}.npy", mmap_mode="r") for f in FIELDS}
        return Events(**arrays, width=meta["width"], height=meta["height"], clock=meta["clock"])
    events = read_recording_events(folder)
    tmp = entry.with_name(entry.name + ".partial")
    tmp.mkdir(parents=True, exist_ok=True)
    for f in FIELDS:
        np.save(tmp / f"{f}.npy", getattr(events, f))
    (tmp / "meta.json").write_text(json.dumps({"width": events.width, "height": events.height,
                                               "clock": events.clock, "source": str(path)}))
    tmp.replace(entry)
    return cached_recording_events(folder, cache_dir)
