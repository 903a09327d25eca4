from __future__ import annotations

import shutil

import pytest

from dronecast.datasets.fred.layout import find_recordings, read_split_list, split_recordings, validation_holdout
from dronecast.errors import DronecastError
from helpers import make_root


def test_official_split_lists(sample, tmp_path):
    shutil.copytree(sample / "dataset_splits", tmp_path / "dataset_splits")
    train = read_split_list(tmp_path, "canonical", "train")
    test = read_split_list(tmp_path, "canonical", "test")
    assert len(train) == 184 and len(test) == 47
    assert set(train).isdisjoint(test) and set(train) | set(test) == set(range(231))
    ctrain = read_split_list(tmp_path, "challenging", "train")
    ctest = read_split_list(tmp_path, "challenging", "test")  # no final newline in the file
    assert len(ctrain) == 172 and len(ctest) == 59 and ctest[-1] == 195


@pytest.mark.parametrize("layout", ["flat", "split"])
def test_both_layouts(tmp_path, sample, layout):
    root = make_root(tmp_path, sample, train=[0], test=[132], layout=layout)
    found = find_recordings(root)
    assert sorted(found) == [0, 132]
    assert split_recordings(root, "canonical", "test") == {132: found[132]}


def test_listed_id_without_folder(tmp_path, sample):
    root = make_root(tmp_path, sample, train=[0], test=[132])
    (root / "dataset_splits/canonical/train_split.txt").write_text("0/\n7/\n")
    with pytest.raises(DronecastError, match=r"train_split.txt: 1 listed recording\(s\) have no folder.*: 7"):
        split_recordings(root, "canonical", "train")


def test_bad_split_line(tmp_path, sample):
    root = make_root(tmp_path, sample, train=[0], test=[132])
    (root / "dataset_splits/canonical/test_split.txt").write_text("132/\nabc/\n")
    with pytest.raises(DronecastError, match=r"test_split.txt:2: expected a recording id"):
        read_split_list(root, "canonical", "test")


def test_holdout_is_folder_level_and_seeded():
    ids = list(range(184))
    train, held = validation_holdout(ids, 0.2, seed=3)
    assert len(held) == 37 and set(train).isdisjoint(held) and sorted(train + held) == ids
    assert validation_holdout(list(reversed(ids)), 0.2, seed=3) == (train, held)
    assert validation_holdout(ids, 0.2, seed=4)[1] != held


def test_a_folder_of_recordings_without_split_lists(sample, tmp_path):
    """The sample's bare recordings folder: the canonical split is refused in one line that offers
    --split-list none; with it every recording trains (train-eval: a folder holdout), and the test
    part is refused by name."""
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.windows import SplitConfig, annotation_windows, split_windows

    root = tmp_path / "recordings"
    shutil.copytree(sample / "recordings", root)
    with pytest.raises(DronecastError, match="--split-list none"):
        split_windows(root, "train")
    none = SplitConfig(split="none", train_cap=None, train_eval_cap=None)
    assert list(split_recordings(root, "none", "train")) == [0, 132]
    # one of the two recordings is held out for train-eval, the other trains: their windows, whole
    train, held = split_windows(root, "train", none)[0], split_windows(root, "train-eval", none)[0]
    by_recording = {r: len(annotation_windows(read_coordinates(root / str(r) / "coordinates.txt"), r)[0])
                    for r in (0, 132)}
    assert sorted({int(train.recording[0]), int(held.recording[0])}) == [0, 132]
    assert len(train) == by_recording[int(train.recording[0])] and len(held) == by_recording[int(held.recording[0])]
    with pytest.raises(DronecastError, match="no test part"):
        split_windows(root, "test", none)


def test_the_root_knows_its_recordings_and_split_lists(tmp_path, sample):
    """``Root.recordings`` and ``Root.split`` give the folders the layout functions find, on a root with a
    train-eval list and one without."""
    from dronecast.datasets.root import Root

    path = make_root(tmp_path / "fred", sample, train=[0], test=[132])
    root = Root.open(path)
    assert root.recordings() == find_recordings(path) and set(root.recordings()) == {0, 132}
    assert list(root.split("train")) == [0] and list(root.split("test")) == [132]
    assert root.split("train-eval") is None  # no list: the train-eval part is a folder holdout
    assert list(root.split("train", "none")) == [0, 132]
    (path / "dataset_splits" / "canonical" / "train_eval_split.txt").write_text("132\n")
    with pytest.raises(DronecastError, match="132"):  # a train-eval recording that is also a test one
        root.split("train-eval")


def test_a_root_of_linked_recordings_all_in_the_test_list(tmp_path, sample):
    """docs/data.md's recipe: links to two real recordings, both in the test list, an empty train list.
    The test part is both recordings' windows (each counted in a root of its own), and train-eval is
    refused by name."""
    from dronecast.windows import split_windows

    root = tmp_path / "fred-few"
    (root / "dataset_splits" / "canonical").mkdir(parents=True)
    for rec in (0, 132):
        (root / str(rec)).symlink_to(sample / "recordings" / str(rec), target_is_directory=True)
    (root / "dataset_splits" / "canonical" / "test_split.txt").write_text("0/\n132/\n")
    (root / "dataset_splits" / "canonical" / "train_split.txt").write_text("")
    alone = [len(split_windows(make_root(tmp_path / str(rec), sample, train=[], test=[rec]), "test")[0])
             for rec in (0, 132)]
    windows, _ = split_windows(root, "test")
    assert len(windows) == sum(alone) and min(alone) > 0
    with pytest.raises(DronecastError, match="a train list of 0 recordings is empty"):
        split_windows(root, "train-eval")
    with pytest.raises(DronecastError, match="canonical/train_split.txt lists none: training needs"):
        split_windows(root, "train")
    (root / "dataset_splits" / "canonical" / "train_eval_split.txt").write_text("")
    with pytest.raises(DronecastError, match="canonical/train_eval_split.txt lists none"):
        split_windows(root, "train-eval")


def test_an_empty_test_list_is_named_by_its_file_and_the_train_list_is_not_read(tmp_path, sample):
    """The challenging split's files have their own names; a root with no train list at all still gets the
    empty test part's error, not a missing train list's."""
    from dronecast.windows import SplitConfig, split_windows

    root = make_root(tmp_path / "fred", sample, train=[0], test=[132])
    lists = root / "dataset_splits"
    (lists / "challenging").mkdir()
    (lists / "challenging" / "challenging_train_split.txt").write_text("0/\n")
    (lists / "challenging" / "challenging_test_split.txt").write_text("")
    with pytest.raises(DronecastError, match="challenging/challenging_test_split.txt lists none"):
        split_windows(root, "test", SplitConfig(split="challenging"))
    (lists / "canonical" / "train_split.txt").unlink()
    (lists / "canonical" / "test_split.txt").write_text("")
    with pytest.raises(DronecastError, match="the test part of the canonical split has no recordings"):
        split_windows(root, "test")
