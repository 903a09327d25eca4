from __future__ import annotations

import numpy as np
import pytest

from dronecast.datasets.fred.annotations import read_coordinates, segment_tracks
from dronecast.errors import DronecastError


def test_reads_real_integer_style(sample):
    ann = read_coordinates(sample / "recordings/0/coordinates.txt")
    assert len(ann) == 1790
    # first line "13.533198: 1253.0, 413.0, 1280.0, 455.0" (x2 touches the border)
    assert ann.t_us[0] == 13_533_198
    assert ann.boxes_px[0].tolist() == [1253.0, 413.0, 1280.0, 455.0]
    # last line "111.065556: 371, 690, 453, 721" passes the bottom border and is valid
    assert ann.boxes_px[-1].tolist() == [371, 690, 453, 721]
    assert ann.line[-1] == 1790
    assert set(ann.track_id.tolist()) == {0}


def test_reads_real_float_style(sample):
    ann = read_coordinates(sample / "recordings/132/coordinates.txt")
    assert len(ann) == 2637
    assert ann.boxes_px[0].tolist() == [0.094451904296875, 136.88836669921875, 195.81427001953125, 234.2215576171875]
    norm = ann.normalized_boxes()[0]
    assert norm == pytest.approx([(0.094451904296875 + 195.81427001953125) / 2560, (136.88836669921875
                                  + 234.2215576171875) / 1440, 195.719818115234375 / 1280, 97.33319091796875 / 720])


def test_five_and_six_columns_and_several_drones(tmp_path):
    path = tmp_path / "coordinates.txt"
    path.write_text(
        "0.0: 10, 20, 30, 40, 1.0\n"
        "0.0: 100.5, 200, 130, 240, 2.0\n"
        "0.033333: 11, 21, 31, 41, 1, DJI Mini 2\n"
        "\n"
        "0.033333: 101, 201, 131, 241, 2, DJI Mini 2\n"
    )
    ann = read_coordinates(path)
    assert ann.track_id.tolist() == [1, 2, 1, 2]
    assert ann.line.tolist() == [1, 2, 3, 5]
    seg = segment_tracks(ann)
    assert seg.track.tolist() == [1, 2] and seg.length.tolist() == [2, 2]


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("1.0: 1, 2, 3\n", "column count"),
        ("1.0: 1, 2, 3, 4, 5, x, 7\n", "column count"),
        ("1.0: 1, two, 3, 4\n", "not a number"),
        ("abc: 1, 2, 3, 4\n", "not a number"),
        ("1.0: nan, 2, 3, 4\n", "not finite"),
        ("1.0: 1, 2, inf, 4\n", "not finite"),
        ("1.0: 30, 2, 10, 4\n", "inverted box"),
        ("1.0 1, 2, 3, 4\n", "bad format"),
        ("1.0: 1, 2, 3, 4, 1.5\n", "bad id"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path, line, reason):
    path = tmp_path / "coordinates.txt"
    path.write_text("0.0: 1, 2, 3, 4\n" + line + "0.066666: 1, 2, 3, 4\n")
    with pytest.raises(DronecastError) as err:
        read_coordinates(path)
    assert str(err.value).startswith(f"{path}:2: ")
    assert "\n" not in str(err.value)
    ann = read_coordinates(path, skip_bad_lines=True)
    assert len(ann) == 2 and ann.line.tolist() == [1, 3]
    assert dict(ann.skipped) == {reason: 1}


def test_missing_file(tmp_path):
    with pytest.raises(DronecastError, match="coordinates.txt not found"):
        read_coordinates(tmp_path / "nope" / "coordinates.txt")


def _segments_by_hand(path):
    """Segment lengths by walking the file once (it is sorted by time, one track)."""
    times = [round(float(line.split(":")[0]) * 1e6) for line in open(path) if line.strip()]
    lengths, run = [], 1
    for a, b in zip(times, times[1:]):
        if 0 < b - a <= 49_999:
            run += 1
        else:
            lengths.append(run)
            run = 1
    return lengths + [run]


@pytest.mark.parametrize("rec", [0, 132])
def test_segments_match_hand_count(sample, rec):
    path = sample / f"recordings/{rec}/coordinates.txt"
    seg = segment_tracks(read_coordinates(path))
    assert seg.length.tolist() == _segments_by_hand(path)
    # 132 has duplicate timestamps: each one cuts a segment
    if rec == 132:
        t = read_coordinates(path).t_us
        assert (np.diff(t) == 0).sum() == 12
