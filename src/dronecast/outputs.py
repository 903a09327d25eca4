"""Output folders a command owns, one writer at a time, and workers that die with their parent.

A command writes only into a folder it created, an empty one, or one whose marker file says it is
that command's output (then it resumes). Any other non-empty folder is refused; ``force`` removes
the entries that command writes (and nothing else) and takes the folder. A lock file holding the
writer's pid refuses a second concurrent writer; a lock whose process is gone is taken over.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from dronecast.errors import DronecastError

MARKER = ".dronecast-output.json"
LOCK = ".dronecast.lock"


def claim_output_folder(folder: str | Path, command: str, owned: Iterable[str] = (), force: bool = False) -> Path:
    """Make ``folder`` the output folder of ``command`` (e.g. ``"prepare"``); ``owned`` are the names
    (files, folders, or ``*`` patterns) that command writes there, the only ones ``force`` removes."""
    folder = Path(folder)
    marker = folder / MARKER
    if folder.exists() and not folder.is_dir():
        raise DronecastError("exists and is not a folder", folder)
    mine = marker.is_file() and _marked_by(marker) == command
    if folder.is_dir() and not mine:
        others = [p.name for p in folder.iterdir() if p.name not in (MARKER, LOCK)]
        if marker.is_file() and not force:
            raise DronecastError(f"holds the output of 'dronecast {_marked_by(marker)}'; choose another folder "
                                 f"for 'dronecast {command}'", folder)
        if others and not force:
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


@contextmanager
def output_lock(folder: str | Path) -> Iterator[None]:
    """Hold ``folder``'s lock while writing: a second writer gets a one-line error naming the first."""
    path = Path(folder) / LOCK
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _alive(pid):
                raise DronecastError(f"another dronecast process (pid {pid}) is writing here; wait for it to finish "
                                     f"or stop it (a stale {LOCK} is taken over)", folder) from None
            path.unlink(missing_ok=True)  # its writer is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    else:
        raise DronecastError(f"could not take the lock {LOCK}", folder)
    try:
        yield
    finally:
        path.unlink(missing_ok=True)


def die_with_parent(parent_pid: int) -> None:
    """Initializer of worker processes: on Linux the kernel kills a worker when the process that
    started it dies (even by SIGKILL), so no orphan goes on writing into an output folder."""
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)
