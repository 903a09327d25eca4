"""Prophesee HDF5 (ECF) fixtures written by the official codec, decoded exactly (SPEC §9)."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dronecast.datasets.fred.events import read_hdf5_events
from dronecast.errors import DronecastError

FIXTURES = ["ecf_n1", "ecf_n16384", "ecf_n16385", "ecf_runs_edges", "ecf_xs_ps_packed", "ecf_big_t0"]


@pytest.mark.parametrize("name", FIXTURES)
def test_fixture_decodes_exactly(sample, name):
    truth = np.load(sample / "hdf5" / f"{name}.truth.npy")
    events = read_hdf5_events(sample / "hdf5" / f"{name}.hdf5")
    assert len(events) == len(truth)
    for ours, theirs in (("x", "x"), ("y", "y"), ("p", "p"), ("t_us", "t")):
        assert np.array_equal(getattr(events, ours).astype(np.int64), truth[theirs].astype(np.int64)), ours


def test_windowed_read_equals_slice(sample):
    path = sample / "hdf5" / "ecf_xs_ps_packed.hdf5"
    full = read_hdf5_events(path)
    lo, hi = int(full.t_us[40_000]), int(full.t_us[150_000])
    part = read_hdf5_events(path, lo, hi)
    mask = (full.t_us >= lo) & (full.t_us < hi)
    assert np.array_equal(part.t_us, full.t_us[mask]) and np.array_equal(part.x, full.x[mask])


def test_uncompressed_hdf5(tmp_path, sample):
    truth = np.load(sample / "hdf5" / "ecf_runs_edges.truth.npy")
    path = tmp_path / "plain.hdf5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("CD/events", data=truth, chunks=(16384,))
    events = read_hdf5_events(path)
    assert np.array_equal(events.t_us, truth["t"]) and np.array_equal(events.y, truth["y"])


def test_not_hdf5_and_missing_dataset(tmp_path):
    bad = tmp_path / "events.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    with pytest.raises(DronecastError, match="not a readable HDF5 file"):
        read_hdf5_events(bad)
    with h5py.File(tmp_path / "other.hdf5", "w") as h5:
        h5.create_dataset("EXT/events", data=np.zeros(3))
    with pytest.raises(DronecastError, match="no CD/events dataset"):
        read_hdf5_events(tmp_path / "other.hdf5")


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_corrupt_chunks_raise_only_our_error(tmp_path, sample, data):
    source = sample / "hdf5" / "ecf_n16385.hdf5"
    path = tmp_path / "fuzz.hdf5"
    shutil.copy(source, path)
    raw = bytearray(path.read_bytes())
    with h5py.File(source, "r") as h5:
        info = h5["CD/events"].id.get_chunk_info(0)
    start, size = info.byte_offset, info.size
    for _ in range(data.draw(st.integers(1, 16))):
        raw[start + data.draw(st.integers(0, size - 1))] = data.draw(st.integers(0, 255))
    path.write_bytes(bytes(raw))
    try:
        events = read_hdf5_events(path)
    except DronecastError as exc:
        assert str(exc).startswith(str(path))
    else:
        assert len(events) == 16385


def test_windowed_read_with_cd_indexes(sample, tmp_path):
    path = tmp_path / "indexed.hdf5"
    shutil.copy(sample / "hdf5" / "ecf_xs_ps_packed.hdf5", path)
    truth = np.load(sample / "hdf5" / "ecf_xs_ps_packed.truth.npy")
    marks = np.arange(0, int(truth["t"].max()) + 2000, 2000)
    ids = np.searchsorted(truth["t"], marks, side="left")
    with h5py.File(path, "r+") as h5:
        h5.create_dataset("CD/indexes", data=np.array(list(zip(ids, marks)), dtype=[("id", "<i8"), ("ts", "<i8")]))
    lo, hi = 50_111, 120_777
    part = read_hdf5_events(path, lo, hi)
    mask = (truth["t"] >= lo) & (truth["t"] < hi)
    assert np.array_equal(part.t_us, truth["t"][mask]) and np.array_equal(part.x, truth["x"][mask])
    with h5py.File(path, "r+") as h5:
        del h5["CD/indexes"]
        h5.create_dataset("CD/indexes", data=np.array([(10**9, 0)], dtype=[("id", "<i8"), ("ts", "<i8")]))
    with pytest.raises(DronecastError, match="CD/indexes does not match CD/events"):
        read_hdf5_events(path, lo, hi)
