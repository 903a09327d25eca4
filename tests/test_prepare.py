from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dronecast.datasets.fred.events import read_recording_events
from dronecast.datasets.fred.layout import read_split_list
from dronecast.errors import DronecastError
from dronecast.inputs.cstr import CutoutConfig, cstr_cutouts
from dronecast.inputs.prepare import PrepareConfig, prepare
from dronecast.inputs.store import open_prepared
from helpers import synthetic_fred, traced_peak, write_raw


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth"), recordings=4, duration_s=6.0, seed=2)


def test_prepare_matches_direct_computation(root, tmp_path):
    manifest = prepare(root, tmp_path / "p", PrepareConfig(part="train-all"), workers=2, progress=False)
    data = open_prepared(tmp_path / "p")
    assert manifest["complete"] and len(data.windows) == manifest["total_windows"] > 0
    assert data.inputs["cstr"].shape == (len(data.windows), 3, 64, 64) and data.inputs["cstr"].dtype == np.uint8
    assert data.has_events.all()
    rec = int(data.windows.recording[0])
    mine = data.windows.recording == rec
    ev = read_recording_events(root / str(rec))
    last = data.windows.history_boxes[mine, -1]
    direct = cstr_cutouts(ev, data.windows.anchor_t_us[mine], np.stack([last[:, 0] * 1280, last[:, 1] * 720], 1),
                          CutoutConfig())
    assert np.array_equal(np.asarray(data.inputs["cstr"][mine]), np.clip(np.rint(direct * 255), 0, 255))
    assert np.asarray(data.inputs["ef"]).any()


def test_resume_skips_finished_and_ignores_partial(root, tmp_path):
    out = tmp_path / "p"
    prepare(root, out, PrepareConfig(part="train-all"), workers=1, progress=False)
    first = np.asarray(open_prepared(out).inputs["cstr"]).copy()
    # a killed run: one shard never renamed from .partial, the manifest not complete
    shards = sorted((out / "shards").iterdir())
    victim = shards[0]
    victim.rename(victim.with_name(victim.name + ".partial"))
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["complete"] = False
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DronecastError, match="did not finish; rerun"):
        open_prepared(out)
    kept = shards[1] / "windows.npz"
    mtime = kept.stat().st_mtime_ns
    prepare(root, out, PrepareConfig(part="train-all"), workers=1, progress=False)
    assert kept.stat().st_mtime_ns == mtime  # finished shards are not redone
    assert np.array_equal(np.asarray(open_prepared(out).inputs["cstr"]), first)


def test_changed_configuration_is_refused(root, tmp_path):
    out = tmp_path / "p"
    prepare(root, out, PrepareConfig(part="train-all", inputs=("cstr",)), workers=1, progress=False)
    with pytest.raises(DronecastError, match="another configuration"):
        prepare(root, out, PrepareConfig(part="train-all", inputs=("cstr",), cutout=CutoutConfig(window_s=0.2)),
                workers=1, progress=False)


def test_recording_without_events_is_reported(root, tmp_path, capsys):
    copy = tmp_path / "fred"
    shutil.copytree(root, copy)
    rec = str(read_split_list(copy, "canonical", "train")[0])
    shutil.rmtree(copy / rec / "Event")
    manifest = prepare(copy, tmp_path / "p", PrepareConfig(part="train-all"), workers=1, progress=False)
    data = open_prepared(tmp_path / "p")
    assert "no event file" in manifest["notes"][rec]
    assert not data.has_events[data.windows.recording == int(rec)].any()
    assert data.has_events[data.windows.recording != int(rec)].all()
    # a model on this store skips those windows, counts them, and reads the right cutouts for the rest
    from dronecast.residual.data import load_split
    from dronecast.residual.model import ResidualConfig

    shutil.copytree(tmp_path / "p", tmp_path / "stores" / "train-all")
    loaded = load_split(ResidualConfig.from_name("cnn-cstr"), "train-all", 12, prepared=tmp_path / "stores")
    kept = data.windows.recording != int(rec)
    assert len(loaded) == int(kept.sum()) and not (loaded.windows.recording == int(rec)).any()
    batch = loaded.batch(np.arange(len(loaded)))
    np.testing.assert_array_equal(batch["image"].numpy(), data.inputs["cstr"][kept] / np.float32(255))
    assert f"skipping {int((~kept).sum())} of {len(kept)} windows" in capsys.readouterr().err
    # a subset drawn from the annotations (it names windows of that recording too) selects the rest
    from dronecast.subsets import save_subset
    from dronecast.windows import split_windows

    every, _ = split_windows(copy, "train-all")
    half = np.arange(0, len(every), 2)
    save_subset(tmp_path / "half.json", every, half, {"root": str(copy.resolve()), "split": "canonical",
                                                      "part": "train-all"})
    picked = load_split(ResidualConfig.from_name("mlp"), "train-all", 12, prepared=tmp_path / "stores",
                        subset=tmp_path / "half.json")
    expected = (np.isin(np.arange(len(every)), half)) & (every.recording != int(rec))
    assert np.array_equal(picked.windows.anchor_t_us, every.anchor_t_us[expected])


def test_open_missing(tmp_path):
    with pytest.raises(DronecastError, match="run 'dronecast prepare' first"):
        open_prepared(tmp_path)


def test_stale_store_is_refused(root, tmp_path):
    copy = tmp_path / "fred"
    shutil.copytree(root, copy)
    prepare(copy, tmp_path / "p", PrepareConfig(part="test", inputs=("cstr",)), workers=1, progress=False)
    open_prepared(tmp_path / "p")
    rec = read_split_list(copy, "canonical", "test")[0]
    with open(copy / str(rec) / "coordinates.txt", "a") as f:
        f.write("\n")
    with pytest.raises(DronecastError, match=rf"stale: the source files of recording\(s\) {rec} changed"):
        open_prepared(tmp_path / "p")


def test_prepare_memory_does_not_grow_with_the_recording(tmp_path):
    """One recording's shard is computed a block of anchors at a time and written as it goes: the
    peak memory of a 160 s recording is that of a 20 s one, and far below its decoded events."""
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.inputs.prepare import prepare_recording
    from dronecast.windows import annotation_windows

    rng = np.random.default_rng(3)
    peaks = {}
    for seconds in (20, 160):
        folder = tmp_path / str(seconds)
        (folder / "Event").mkdir(parents=True)
        frames = np.arange(int(seconds / 0.033333))
        (folder / "coordinates.txt").write_text("".join(
            f"{k * 0.033333:.6f}: {300 + k * 0.1:.2f}, 300.00, {340 + k * 0.1:.2f}, 330.00\n" for k in frames))
        n = 20_000 * seconds
        t = np.sort(rng.integers(0, seconds * 1_000_000, n))
        write_raw(folder / "Event", rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.integers(0, 2, n),
                   t + 8192, 8192)
        windows, _ = annotation_windows(read_coordinates(folder / "coordinates.txt"), seconds)
        windows = windows.take(np.arange(0, len(windows), 25))  # every 25th: a few hundred cutouts
        job = (folder, windows, PrepareConfig(inputs=("cstr",)), tmp_path / "shards" / str(seconds))
        prepare_recording(job)  # numba compiled before measuring
        peaks[seconds] = traced_peak(lambda job=job: prepare_recording(job))
        decoded = n * 13  # bytes of x, y, p, t
    assert peaks[160] < 1.5 * peaks[20] + 1_000_000
    assert peaks[160] < decoded / 4


def test_two_shards_are_read_as_one_store(root, tmp_path):
    """prepare --shard 1/2 and 2/2 (two machines of a job array) give, read together, the windows and
    cutouts of one unsharded prepare."""
    from dronecast.cli import main

    whole = tmp_path / "whole"
    prepare(root, whole, PrepareConfig(part="train-all"), workers=1, progress=False)
    sharded = tmp_path / "sharded"
    assert open_prepared(whole).manifest["total_windows"] > 0
    for k in (1, 2):
        assert main(["prepare", "--data", str(root), "--split", "train-all", "--out", str(sharded),
                     "--shard", f"{k}/2", "--workers", "1"]) == 0
        if k == 1:  # one machine has finished, the other not yet
            with pytest.raises(DronecastError, match=r"shard\(s\) 2/2 missing"):
                open_prepared(sharded)
    one, two = (open_prepared(sharded / f"shard-{k}-of-2").manifest["windows"] for k in (1, 2))
    assert one and two and not set(one) & set(two)  # each machine did its own recordings
    a, b = open_prepared(whole), open_prepared(sharded)
    assert sorted(b.manifest["windows"]) == sorted(a.manifest["windows"]) and len(b.windows) == len(a.windows)
    assert {int(r) for r in a.manifest["windows"]} == set(a.windows.recording.tolist())
    key = lambda w: list(zip(w.recording.tolist(), w.track.tolist(), w.anchor_t_us.tolist(), strict=True))
    order_a, order_b = np.lexsort(np.array(key(a.windows)).T[::-1]), np.lexsort(np.array(key(b.windows)).T[::-1])
    assert np.array(key(a.windows))[order_a].tolist() == np.array(key(b.windows))[order_b].tolist()
    for name in ("cstr", "ef"):
        assert np.array_equal(np.asarray(a.inputs[name])[order_a], b.inputs[name][order_b])
    assert np.array_equal(a.has_events[order_a], b.has_events[order_b])
    assert main(["prepare", "--data", str(root), "--split", "train-all", "--out", str(sharded), "--shard", "3/2"]) == 2
