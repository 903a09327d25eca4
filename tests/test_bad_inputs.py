"""Bad input that used to corrupt memory or pass silently: claimed sensor geometry, kernel inputs
beyond the frame, impossible CSTR windows. Each case is a one-line DronecastError, or a one-line
error and exit status 2 from the command."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest

from dronecast.errors import DronecastError
from dronecast.fred.events import read_hdf5_events
from dronecast.fred.evt3 import decode_evt3, encode_evt3
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts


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
    reference = cstr_cutouts(x, y, p, t, anchors, centres)
    assert reference.shape == (1, 3, 64, 64)
    x_far = x.copy()
    x_far[5] = 5000  # beyond the frame: the kernel would write out of bounds (it segfaulted)
    with pytest.raises(DronecastError, match="outside the 1280x720 sensor"):
        cstr_cutouts(x_far, y, p, t, anchors, centres)
    with pytest.raises(DronecastError, match="not plausible"):
        cstr_cutouts(x, y, p, t, anchors, centres, width=100_000)
    with pytest.raises(DronecastError, match="polarities must be 0 or 1"):
        cstr_cutouts(x, y, p + 1, t, anchors, centres)
    with pytest.raises(DronecastError, match="finite"):
        cstr_cutouts(x, y, p, t, anchors, np.array([[np.nan, 360.0]]))


def test_cstr_at_a_large_sensor_matches_the_same_events_at_fred_size():
    """Coordinates up to 4095 pack into the kernel's 12 bits: the same events on a 4096-wide sensor
    give the same cutout as on FRED's."""
    x, y, p, t = _events(2000, seed=3)
    anchors, centres = np.array([450_000]), np.array([[600.0, 300.0]])
    small = cstr_cutouts(x, y, p, t, anchors, centres)
    large = cstr_cutouts(x, y, p, t, anchors, centres, width=4096, height=4096)
    np.testing.assert_array_equal(small, large)
    shifted = cstr_cutouts(x + 2800, y + 3000, p, t, anchors, centres + [2800, 3000], width=4096, height=4096)
    np.testing.assert_array_equal(small, shifted)


@pytest.mark.parametrize("window_s", [0.0, -0.4, 1e9])
def test_impossible_cstr_window(window_s):
    with pytest.raises(DronecastError, match=r"CSTR window must be in \(0, 60\] s"):
        CutoutConfig(window_s=window_s)


def test_prepare_with_zero_window_is_a_one_line_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "dronecast.cli", "prepare", "--data", str(tmp_path), "--out",
                          str(tmp_path / "p"), "--window-s", "0"], capture_output=True, text=True)
    assert out.returncode == 2 and "CSTR window must be in (0, 60] s" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
