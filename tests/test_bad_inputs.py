"""Bad input that used to corrupt memory or pass silently: claimed sensor geometry, kernel inputs
beyond the frame, impossible CSTR windows. Each case is a one-line DronecastError, or a one-line
error and exit status 2 from the command."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dronecast.datasets.fred.events import Events, read_hdf5_events
from dronecast.datasets.fred.evt3 import decode_evt3, encode_evt3
from dronecast.errors import DronecastError
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts
from helpers import run_cli, synthetic_fred


def _events(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n),
            np.sort(rng.integers(0, 500_000, n)))


@pytest.mark.parametrize(("width", "height"), [(100_000, 720), (60_000, 720), (1280, 1_000_000), (0, 0), (1280, 0)])
def test_evt3_header_geometry_is_checked(tmp_path, width, height):
    path = tmp_path / "events.raw"
    path.write_bytes(encode_evt3(*_events(), width=width, height=height))
    with pytest.raises(DronecastError, match=rf"sensor geometry {width}x{height} is not plausible") as err:
        decode_evt3(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_evt3_largest_plausible_geometry_decodes(tmp_path):
    path = tmp_path / "events.raw"
    x, y, p, t = _events()
    path.write_bytes(encode_evt3(x, y, p, t, width=4096, height=4096))
    decoded = decode_evt3(path)
    assert decoded.width == 4096 and np.array_equal(decoded.x, x) and np.array_equal(decoded.t_us, t)


@pytest.mark.parametrize(("geometry", "message"), [("banana", "expected WIDTHxHEIGHT"), ("1280x", "expected WIDTH"),
                                                   ("1000000x1000000", "not plausible"), ("0x0", "not plausible")])
def test_hdf5_geometry_attribute_is_checked(tmp_path, geometry, message):
    path = tmp_path / "events.hdf5"
    rows = np.zeros(3, dtype=[("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    with h5py.File(path, "w") as h5:
        h5.attrs["geometry"] = geometry
        h5.create_dataset("CD/events", data=rows)
    with pytest.raises(DronecastError, match=message):
        read_hdf5_events(path)


def test_cstr_kernel_inputs_beyond_the_frame_are_refused():
    x, y, p, t = _events()
    anchors, centres = np.array([400_000]), np.array([[640.0, 360.0]])
    reference = cstr_cutouts(Events(x, y, p, t), anchors, centres)
    assert reference.shape == (1, 3, 64, 64)
    x_far = x.copy()
    x_far[5] = 5000  # beyond the frame: the kernel would write out of bounds (it segfaulted)
    with pytest.raises(DronecastError, match="outside the 1280x720 sensor"):
        cstr_cutouts(Events(x_far, y, p, t), anchors, centres)
    with pytest.raises(DronecastError, match="not plausible"):
        cstr_cutouts(Events(x, y, p, t, width=100_000), anchors, centres)
    with pytest.raises(DronecastError, match="polarities must be 0 or 1"):
        cstr_cutouts(Events(x, y, p + 1, t), anchors, centres)
    with pytest.raises(DronecastError, match="finite"):
        cstr_cutouts(Events(x, y, p, t), anchors, np.array([[np.nan, 360.0]]))


def test_cstr_at_a_large_sensor_matches_the_same_events_at_fred_size():
    """Coordinates up to 4095 pack into the kernel's 12 bits: the same events on a 4096-wide sensor
    give the same cutout as on FRED's."""
    x, y, p, t = _events(2000, seed=3)
    anchors, centres = np.array([450_000]), np.array([[600.0, 300.0]])
    small = cstr_cutouts(Events(x, y, p, t), anchors, centres)
    large = cstr_cutouts(Events(x, y, p, t, 4096, 4096), anchors, centres)
    np.testing.assert_array_equal(small, large)
    shifted = cstr_cutouts(Events(x + 2800, y + 3000, p, t, 4096, 4096), anchors, centres + [2800, 3000])
    np.testing.assert_array_equal(small, shifted)


@pytest.mark.parametrize("window_s", [0.0, -0.4, 1e9])
def test_impossible_cstr_window(window_s):
    with pytest.raises(DronecastError, match=r"CSTR window must be in \(0, 60\] s"):
        CutoutConfig(window_s=window_s)


def test_prepare_with_zero_window_is_a_one_line_error(tmp_path):
    out = run_cli("prepare", "--data", tmp_path, "--out", tmp_path / "p", "--window-s", "0")
    assert out.returncode == 2 and "--window-s must be a finite number of seconds > 0 and ≤ 60, got 0.0" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_bom_is_accepted_and_off_frame_boxes_are_bad_lines(real_root):
    from dronecast.datasets.fred.annotations import read_coordinates

    path = real_root / "132" / "coordinates.txt"
    plain = read_coordinates(path)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    with_bom = read_coordinates(path)
    assert np.array_equal(with_bom.t_us, plain.t_us) and np.array_equal(with_bom.boxes_px, plain.boxes_px)
    lines = path.read_text(encoding="utf-8-sig").splitlines(keepends=True)
    lines[9] = "10.3332: 1300.0, 100.0, 1340.0, 130.0\n"  # right of the frame
    lines[10] = "10.3665: -80.0, -50.0, -10.0, -5.0\n"  # above and left of it
    path.write_text("".join(lines))
    with pytest.raises(DronecastError, match=r":10: box \(1300.0, 100.0, 1340.0, 130.0\) does not overlap the"):
        read_coordinates(path)
    skipped = read_coordinates(path, skip_bad_lines=True)
    assert skipped.skipped == {"off frame": 2} and len(skipped) == len(plain) - 2
    # FRED's own boxes that pass the border (recording 0: x1 = −29, x2 = 1287) stay as they are
    rec0 = read_coordinates(real_root / "0" / "coordinates.txt")
    assert rec0.boxes_px[:, 0].min() == -29 and rec0.boxes_px[:, 2].max() == 1287


def test_annotation_parser_memory_stays_near_the_file_size(tmp_path):
    import tracemalloc

    from dronecast.datasets.fred.annotations import read_coordinates

    n = 200_000
    t = np.arange(n) * 0.033333
    text = "".join(f"{a:.6f}: {600 + i % 50}.5, 300.25, {640 + i % 50}.5, 330.75\n" for i, a in enumerate(t))
    path = tmp_path / "coordinates.txt"
    path.write_text(text)
    size = path.stat().st_size
    del text
    tracemalloc.start()
    ann = read_coordinates(path)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(ann) == n and ann.boxes_px[7, 0] == 607.5
    # packed arrays hold 56 bytes a box for the file's ~55 bytes a line, plus the final arrays' copies
    # (~2× in all); the list-of-tuples parser this replaced peaked at 9.5× on this file
    assert peak < 4 * size, f"peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB file"


def test_subset_keys_hold_track_ids_of_any_size():
    from dronecast.subsets import row_ids

    here = np.array([[0, 256, 1_000_000], [1, 0, 1_000_000], [0, 0, 1_000_000], [3, 70_000, 5]])
    wanted = np.array([[0, 256, 1_000_000]])
    ids, wanted_ids = row_ids(here, wanted)
    assert (ids == wanted_ids[0]).tolist() == [True, False, False, False]  # bit packing made rows 0 and 1 equal
    assert len(set(ids.tolist())) == 4


def test_empty_parts_and_a_one_recording_train_list_are_errors(real_root):
    out = run_cli("train", "--model", "linear", "--data", real_root, "--out", real_root.parent / "run", "--epochs", "1")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1
    assert "train-eval part of the canonical split has no recordings" in out.stderr and "two" in out.stderr
    assert "a train list of 1 recording is empty" in out.stderr
    (real_root / "dataset_splits" / "canonical" / "test_split.txt").write_text("")
    out = run_cli("baselines", "--data", real_root)
    assert out.returncode == 2 and "the test part of the canonical split has no recordings" in out.stderr
    assert "canonical/test_split.txt lists none" in out.stderr and "--split train-eval" in out.stderr


def test_evt3_time_stepping_back_names_the_file(tmp_path):
    x, y, p, t = _events()
    data = bytearray(encode_evt3(x, y, p, t))
    words = np.frombuffer(bytes(data[44:]), dtype="<u2").copy()
    kinds = words >> 12
    high = np.flatnonzero((kinds[:-1] == 0x8) & (kinds[1:] != 0x8))  # TIME_HIGHs that events follow
    k = high[len(high) // 2]
    words[k] = 0x8000 | max(int(words[k] & 0xFFF) - 20, 0)  # 20 × 4 ms back
    path = tmp_path / "events.raw"
    path.write_bytes(bytes(data[:44]) + words.tobytes())
    with pytest.raises(DronecastError, match="event times go back at event") as err:
        decode_evt3(path)
    assert str(path) in str(err.value)


def test_unsorted_hdf5_is_refused(tmp_path):
    rows = np.zeros(4, dtype=[("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    rows["t"] = [10, 30, 20, 40]
    path = tmp_path / "events.hdf5"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("CD/events", data=rows)
    with pytest.raises(DronecastError, match=r"event times go back at event 2 \(30 → 20 µs"):
        read_hdf5_events(path)


def test_full_disk_while_training_is_a_one_line_error(tmp_path, monkeypatch):
    import torch

    from dronecast.configs import TrainConfig
    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.residual.data import ForecastData
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.train import train_model
    from dronecast.windows import split_windows

    root = synthetic_fred(tmp_path / "fred", recordings=5, duration_s=4.0, events=False)
    train, held = (ForecastData(split_windows(root, part)[0].horizon(12)) for part in ("train", "train-eval"))

    def full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:626] . PytorchStreamWriter failed writing file "
                           "data/0: file write failed")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(DronecastError, match="could not write best.pt .*disk full.*--resume") as err:
        train_model(tmp_path / "run", ResidualConfig.from_name("linear"), FRED_PAPER_CV, train, held,
                    TrainConfig(epochs=1, horizon_steps=12), progress=False)
    assert "\n" not in str(err.value) and not list((tmp_path / "run").glob("*.tmp"))


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("fuzz") / "fred", recordings=2, duration_s=5.0, seed=2,
                          test_fraction=0.5)


_MUTATED = st.sampled_from(["header", "index header", "index records", "data"])


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_prepare_on_mutated_headers_indexes_and_data(tiny_root, tmp_path_factory, data):
    """prepare on a recording whose EVT3 header, index header, index records or event words are
    corrupted: it finishes or stops with a DronecastError, never another exception or a crash."""
    import shutil

    from dronecast.inputs.prepare import PrepareConfig, prepare

    work = tmp_path_factory.mktemp("case")
    root = work / "fred"
    shutil.copytree(tiny_root, root)
    (rec,) = [r.name for r in root.iterdir() if r.name.isdigit() and
              f"{r.name}/" in (root / "dataset_splits" / "canonical" / "test_split.txt").read_text()]
    raw_path = root / rec / "Event" / "events.raw"
    index_path = root / rec / "Event" / "events.raw.tmp_index"
    target = data.draw(_MUTATED)
    path = index_path if target.startswith("index") else raw_path
    blob = bytearray(path.read_bytes())
    header_end = blob.find(b"% end\n") + 6
    lo, hi = (0, header_end) if target in ("header", "index header") else (header_end, len(blob))
    for _ in range(data.draw(st.integers(1, 8))):
        if hi > lo:
            blob[data.draw(st.integers(lo, hi - 1))] = data.draw(st.sampled_from([0, 0x25, 0x30, 0x39, 0x78, 0x0A,
                                                                                 0xFF, 0x80, 0x60]))
    path.write_bytes(bytes(blob))
    try:
        manifest = prepare(root, work / "p", PrepareConfig(part="test"), workers=1, progress=False)
    except DronecastError as exc:
        assert "\n" not in str(exc)
    else:
        assert manifest["complete"]


def test_tiny_empty_and_non_finite_event_arrays(tmp_path):
    from dronecast.datasets.fred.events import read_npz_events

    path = tmp_path / "output_events.npz"
    np.savez(path, data=np.array([[700, 300, 1, 5_000], [12, 600, 0, 6_000]]))  # 2 rows: FRED's x, y, p, t
    ev = read_npz_events(path)
    assert ev.x.tolist() == [700, 12] and ev.y.tolist() == [300, 600] and ev.t_us.tolist() == [5_000, 6_000]
    assert "tmp_index" in ev.warning
    np.savez(path, data=np.zeros((0, 4)))
    with pytest.raises(DronecastError, match="holds no events"):
        read_npz_events(path)
    np.savez(path, data=np.array([[1.0, 2.0, 1.0, np.nan]] * 5))
    with pytest.raises(DronecastError, match="NaN or infinite"):
        read_npz_events(path)
    rows = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("p", "<i2"), ("t", "<f8")])
    rows["t"] = [1.0, np.nan, 3.0]
    with h5py.File(tmp_path / "events.hdf5", "w") as h5:
        h5.create_dataset("CD/events", data=rows)
    with pytest.raises(DronecastError, match="events.hdf5: CD/events field t holds NaN"):
        read_hdf5_events(tmp_path / "events.hdf5")
