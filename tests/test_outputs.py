"""Output folders: never written into when foreign, one writer at a time, workers that die with
their parent, and truncated files of a run or store as one-line errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dronecast.errors import DronecastError
from dronecast.outputs import LOCK, LOCK_HOLDER, MARKER, claim_output_folder, output_lock
from helpers import CLI, lock_held_elsewhere, run_cli, synthetic_fred


def test_claim_new_empty_own_and_foreign_folders(tmp_path):
    assert claim_output_folder(tmp_path / "new", "prepare") == tmp_path / "new"
    assert json.loads((tmp_path / "new" / MARKER).read_text()) == {"command": "prepare"}
    claim_output_folder(tmp_path / "new", "prepare")  # its own: accepted again (resume)
    with pytest.raises(DronecastError, match="holds the output of 'dronecast prepare'"):
        claim_output_folder(tmp_path / "new", "train")
    (tmp_path / "empty").mkdir()
    claim_output_folder(tmp_path / "empty", "train")
    user = tmp_path / "user"
    (user / "shards").mkdir(parents=True)
    (user / "notes.txt").write_text("mine")
    (user / "windows.npz").write_bytes(b"old")
    with pytest.raises(DronecastError, match=r"is not empty \(notes.txt, shards, windows.npz\).*--force") as err:
        claim_output_folder(user, "prepare", ("windows.npz*", "shards"))
    assert "\n" not in str(err.value) and (user / "windows.npz").read_bytes() == b"old"
    claim_output_folder(user, "prepare", ("windows.npz*", "shards"), force=True)
    assert sorted(p.name for p in user.iterdir()) == [MARKER, "notes.txt"]  # only what prepare writes went


def test_lock_refuses_a_second_writer_and_takes_over_a_stale_one(tmp_path):
    with lock_held_elsewhere(tmp_path) as pid:
        with pytest.raises(DronecastError, match=f"another dronecast process \\(pid {pid}\\)"):
            with output_lock(tmp_path):
                pass
    # its holder was killed: the kernel released its lock, and the files it left are taken over
    assert (tmp_path / LOCK).exists() and (tmp_path / LOCK_HOLDER).read_text().strip() == str(pid)
    with output_lock(tmp_path):
        assert (tmp_path / LOCK_HOLDER).read_text().strip() == str(os.getpid())
        with output_lock(tmp_path):  # the same process again (a command's stages nest)
            pass
    assert not (tmp_path / LOCK_HOLDER).exists()  # released: no pid names a holder
    with lock_held_elsewhere(tmp_path) as other:  # and another process takes it at once
        assert (tmp_path / LOCK_HOLDER).read_text().strip() == str(other)


def test_synth_refuses_an_existing_fred_root(real_root):
    before = (real_root / "0" / "coordinates.txt").read_text()
    out = run_cli("synth", real_root, "--recordings", "2", "--seconds", "3", "--annotations-only")
    assert out.returncode == 2 and "is not empty" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert (real_root / "0" / "coordinates.txt").read_text() == before


def test_decorrelate_and_train_refuse_foreign_folders(sample, tmp_path):
    from helpers import make_root

    real_root = make_root(tmp_path / "fred", sample, train=[0, 132], test=[1132], copies={1132: 132})
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "stats.json").write_text("{}")
    out = run_cli("decorrelate", "--data", real_root, "--split", "train-all", "--out", foreign)
    assert out.returncode == 2 and "is not empty (stats.json)" in out.stderr
    assert (foreign / "stats.json").read_text() == "{}"
    (foreign / "metrics.jsonl").write_text('{"epoch": 1}\n')
    out = run_cli("train", "--model", "linear", "--data", real_root, "--out", foreign, "--epochs", "1")
    assert out.returncode == 2 and "not written by 'dronecast train'" in out.stderr
    assert (foreign / "metrics.jsonl").read_text() == '{"epoch": 1}\n'


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    return synthetic_fred(tmp_path_factory.mktemp("synth") / "fred", workers=2, recordings=4, duration_s=30.0, seed=4)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal is Linux's")
def test_prepare_workers_die_with_a_killed_parent(synth_root, tmp_path):
    proc = subprocess.Popen([*CLI, "prepare", "--data", str(synth_root), "--split", "train-all", "--out",
                             str(tmp_path / "p"), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline and len(workers) < 2 and proc.poll() is None:
        workers = _children(proc.pid)
        time.sleep(0.05)
    assert len(workers) >= 2, "the workers did not start"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{w}").exists() and
                                         "Z" not in Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1][:3]
                                         for w in workers if Path(f"/proc/{w}/stat").exists()):
        time.sleep(0.1)
    alive = [w for w in workers if Path(f"/proc/{w}/stat").exists()
             and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert alive == []
    # the killed run left a stale lock: an immediate rerun takes it over and finishes
    out = run_cli("prepare", "--data", synth_root, "--split", "train-all", "--out", tmp_path / "p", "--workers", "2")
    assert out.returncode == 0, out.stderr
    assert "windows of 3 recordings prepared" in out.stdout or "prepared in" in out.stdout


def test_a_second_prepare_into_the_same_folder_is_refused(synth_root, tmp_path):
    claim_output_folder(tmp_path / "p", "prepare")
    with lock_held_elsewhere(tmp_path / "p"):  # a first writer is running
        out = run_cli("prepare", "--data", synth_root, "--split", "test", "--out", tmp_path / "p")
    assert out.returncode == 2 and "is writing here" in out.stderr


def test_truncated_run_and_store_files_are_one_line_errors(synth_root, tmp_path):
    from dronecast.inputs.prepare import PrepareConfig, prepare
    from dronecast.inputs.store import open_prepared
    from dronecast.residual.run import load_model

    prepare(synth_root, tmp_path / "p", PrepareConfig(part="test", inputs=("cstr",)), workers=1, progress=False)
    manifest = tmp_path / "p" / "manifest.json"
    manifest.write_text(manifest.read_text()[:40])
    with pytest.raises(DronecastError, match="invalid JSON.*truncated"):
        open_prepared(tmp_path / "p")
    run = tmp_path / "run"
    assert run_cli("train", "--model", "linear", "--data", synth_root, "--out", run, "--epochs", "1").returncode == 0
    best = run / "best.pt"
    best.write_bytes(best.read_bytes()[:100])
    with pytest.raises(DronecastError, match="unreadable checkpoint"):
        load_model(run)
    (run / "run.json").write_text('{"version": 1, "mod')
    out = run_cli("evaluate", run)
    assert out.returncode == 2 and "run.json:1: invalid JSON" in out.stderr and "Traceback" not in out.stderr
    np.testing.assert_equal(len(out.stderr.strip().splitlines()), 1)


def test_force_removes_nothing_while_another_writer_holds_the_lock(tmp_path):
    from dronecast.outputs import output_folder

    folder = claim_output_folder(tmp_path / "p", "prepare")
    (folder / "manifest.json").write_text("{}")
    with lock_held_elsewhere(folder):  # a live writer
        with pytest.raises(DronecastError, match="is writing here"):
            with output_folder(folder, "prepare", ("manifest.json",), force=True):
                pass
    assert (folder / "manifest.json").read_text() == "{}"


def test_a_failed_reproduce_leaves_its_folder_usable(synth_root, tmp_path):
    from dronecast.pipeline.reproduce import reproduce

    with pytest.raises(DronecastError, match="not found"):
        reproduce(tmp_path / "typo", tmp_path / "r", "demo", progress=False)
    assert not (tmp_path / "r").exists()


def test_utf8_error_names_its_own_line(tmp_path):
    from dronecast.datasets.fred.annotations import read_coordinates

    lines = [f"{k * 0.033333:.6f}: 10.0, 20.0, 30.0, 40.0\n".encode() for k in range(3000)]
    lines[1500] = b"50.000000: 10.0, 20.0, 30.0, \xff40.0\n"
    path = tmp_path / "coordinates.txt"
    path.write_bytes(b"".join(lines))
    with pytest.raises(DronecastError, match=r"coordinates.txt:1501: not UTF-8 text"):
        read_coordinates(path)


def test_a_pid_file_that_cannot_be_written_is_one_line_and_frees_the_lock(tmp_path):
    import fcntl

    (tmp_path / LOCK_HOLDER).mkdir()  # where the holder's pid goes: not a file
    with pytest.raises(DronecastError, match="cannot write in") as err:
        with output_lock(tmp_path):
            raise AssertionError("the block must not run")
    assert "\n" not in str(err.value)
    with open(tmp_path / LOCK, "r+") as f:  # the lock was let go: a new flock on the file is granted at once
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
