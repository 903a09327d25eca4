"""Output folders a command owns, one writer at a time, and workers that die with their parent.

A command writes only into a folder it created, an empty one, or one whose marker file says it is
that command's output (then it resumes); a folder holding the command's own signature file from a
dronecast without markers (e.g. ``run.json`` for ``train``) is adopted. Any other non-empty folder
is refused; ``force`` removes the entries that command writes (and nothing else) and takes the
folder. The lock is taken before anything is checked or removed: a lock file holding the writer's
pid refuses a second concurrent writer, and a lock whose process is gone is taken over.
"""

from __future__ import annotations

import ctypes
import json
import multiprocessing
import os
import shutil
import signal
import sys
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from dronecast.errors import DronecastError

MARKER = ".dronecast-output.json"
LOCK = ".dronecast.lock"
LOCK_START_S = 5.0  # a lock file still empty after this long was left by a writer killed while taking it


@contextmanager
def output_folder(folder: str | Path, command: str, owned: Iterable[str] = (), force: bool = False,
                  signature: str | None = None) -> Iterator[Path]:
    """Hold ``folder``'s lock and make it ``command``'s output folder (see :func:`claim_output_folder`)
    for the duration of the block."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise DronecastError("exists and is not a folder", folder)
    folder.mkdir(parents=True, exist_ok=True)
    with output_lock(folder):
        yield claim_output_folder(folder, command, owned, force, signature)


def claim_output_folder(folder: str | Path, command: str, owned: Iterable[str] = (), force: bool = False,
                        signature: str | None = None) -> Path:
    """Make ``folder`` the output folder of ``command`` (e.g. ``"prepare"``); ``owned`` are the names
    (files, folders, or ``*`` patterns) that command writes there, the only ones ``force`` removes;
    ``signature`` a file whose presence shows an unmarked folder to be that command's output. Call it
    while holding the folder's lock (:func:`output_folder` does both)."""
    folder = Path(folder)
    marker = folder / MARKER
    if folder.exists() and not folder.is_dir():
        raise DronecastError("exists and is not a folder", folder)
    mine = marker.is_file() and _marked_by(marker) == command
    if folder.is_dir() and not mine and not force:
        others = [p.name for p in folder.iterdir() if p.name not in (MARKER, LOCK)]
        if marker.is_file():
            raise DronecastError(f"holds the output of 'dronecast {_marked_by(marker)}'; choose another folder "
                                 f"for 'dronecast {command}'", folder)
        if others and not (signature is not None and (folder / signature).is_file()):
            shown = ", ".join(sorted(others)[:3]) + (" …" if len(others) > 3 else "")
            raise DronecastError(f"is not empty ({shown}) and was not written by 'dronecast {command}'; choose a "
                                 "new folder, or pass --force to replace what dronecast writes there (other files "
                                 "are kept)", folder)
    if force:
        for pattern in owned:
            for path in folder.glob(pattern):
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    if not mine or force:
        marker.write_text(json.dumps({"command": command}) + "\n")
    return folder


def write_json(path: str | Path, data) -> None:
    """Write JSON under a temporary name and rename it: a kill never leaves a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def read_json(path: str | Path):
    """A JSON file's content; a truncated or otherwise invalid file is a one-line error naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DronecastError(f"invalid JSON at line {exc.lineno} ({exc.msg}): truncated or not written by dronecast",
                             path, exc.lineno) from None
    except UnicodeDecodeError:
        raise DronecastError("not a text (JSON) file", path) from None


def _marked_by(marker: Path) -> str:
    try:
        return str(json.loads(marker.read_text()).get("command", "?"))
    except (OSError, ValueError, AttributeError):
        return "?"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(path: Path) -> int | None:
    """The pid in a lock file; None while it is still being written (empty and young)."""
    try:
        text = path.read_text().strip()
        age_s = time.time() - path.stat().st_mtime
    except OSError:
        return 0  # gone meanwhile
    if text.isdigit():
        return int(text)
    return None if age_s < LOCK_START_S else 0


@contextmanager
def output_lock(folder: str | Path) -> Iterator[None]:
    """Hold ``folder``'s lock while writing: a second writer gets a one-line error naming the first."""
    path = Path(folder) / LOCK
    deadline = time.monotonic() + 2 * LOCK_START_S
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            pid = _holder(path)
            if pid is None and time.monotonic() < deadline:  # its writer is between creating and writing it
                time.sleep(0.05)
                continue
            if pid and pid != os.getpid() and _alive(pid):
                raise DronecastError(f"another dronecast process (pid {pid}) is writing here; wait for it to finish "
                                     f"or stop it (a stale {LOCK} is taken over)", folder) from None
            path.unlink(missing_ok=True)  # its writer is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def die_with_parent(parent_pid: int) -> None:
    """Initializer of :func:`worker_pool`'s processes: on Linux the kernel kills a worker when the
    process that forked it dies (even by SIGKILL), so no orphan goes on writing into an output folder."""
    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """A process pool whose workers die with this process. On Linux the workers are forked from it
    directly (Python 3.14 would fork them from a forkserver, which the death signal would follow)."""
    if sys.platform.startswith("linux"):
        return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=die_with_parent, initargs=(os.getpid(),))
    return ProcessPoolExecutor(workers)
