"""What dronecast writes: output folders a command owns, output files it wrote, one writer at a
time, and workers that die with their parent.

Folders. A command writes only into a folder it created, an empty one, or one whose marker file
says it is that command's output (then it resumes); a folder holding the command's own signature
file from a dronecast without markers (e.g. ``run.json`` for ``train``) is adopted. Any other
non-empty folder is refused; ``force`` removes the entries that command writes (and nothing else)
and takes the folder. A symbolic link where the command writes is refused (``force`` removes the
link, never its target).

Files. A command given a file to write (``baselines --json``, ``fit-kalman --out``, ``export``)
replaces only a file it wrote itself: each folder's ``.dronecast-files.json`` records the SHA-256
of every file dronecast wrote there, by command, so a file that is not recorded (or was changed
since) is foreign and refused without ``force``, and so are symbolic links (``force`` replaces the
link, never following it) and the command's own inputs. Files that belong together (a results
JSON and its curves and calibration) are written as one set: each under a temporary name, the files
it replaces kept aside (hard links), the set recorded as pending, then renamed. A rename that fails
puts the old set back at once; a kill between the renames leaves the pending record, and the next
reader or writer of the folder puts the old set back before anything else (:func:`recover_output_sets`).
So a set on disk is always the old one or the new one; a reader (:func:`read_json`) still refuses a
file whose set was mixed by hand.

Locks. The lock is taken before anything is checked or removed, and held until the command's last
file is written: an exclusive ``flock`` on the folder's lock file, which the kernel releases when
its process dies (by any signal), so a stale lock never blocks; the file names the holder's pid.
A process may take a lock it holds again (a command's stages nest).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import multiprocessing
import os
import shutil
import signal
import sys
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from dronecast.errors import DronecastError

MARKER = ".dronecast-output.json"
LOCK = ".dronecast.lock"  # held by filelock (the kernel's flock on Unix); stays in place, as filelock wants
LOCK_HOLDER = ".dronecast.lock.pid"  # the holder's pid, for the message a second writer gets
FILES = ".dronecast-files.json"  # the files dronecast wrote here: {"sets": [{command, id, files: {name: sha256}}]}
FILE_LOCK_WAIT_S = 10.0  # writing a file takes the folder's lock for a moment: a brief other writer is waited for
_held: dict[str, int] = {}  # folders whose lock this process holds → how often it took it (stages nest)


@contextmanager
def output_folder(folder: str | Path, command: str, owned: Iterable[str] = (), force: bool = False,
                  signature: str | None = None) -> Iterator[Path]:
    """Hold ``folder``'s lock and make it ``command``'s output folder (see :func:`claim_output_folder`)
    for the duration of the block."""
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
        others = [p.name for p in folder.iterdir() if p.name not in (MARKER, LOCK, LOCK_HOLDER, FILES)]
        if marker.is_file():
            raise DronecastError(f"holds the output of 'dronecast {_marked_by(marker)}'; choose another folder "
                                 f"for 'dronecast {command}'", folder)
        if others and not (signature is not None and (folder / signature).is_file()):
            shown = ", ".join(sorted(others)[:3]) + (" …" if len(others) > 3 else "")
            raise DronecastError(f"is not empty ({shown}) and was not written by 'dronecast {command}'; choose a "
                                 "new folder, or pass --force to replace what dronecast writes there (other files "
                                 "are kept)", folder)
    owned = list(owned)
    if force:
        for pattern in owned:
            for path in folder.glob(pattern):
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    else:  # writing (or appending, on resume) through a link would change a file elsewhere
        for pattern in owned:
            for path in folder.glob(pattern):
                if path.is_symlink():
                    raise DronecastError(f"is a symbolic link where 'dronecast {command}' writes; dronecast does not "
                                         "write through links: remove it, or pass --force to replace the link (its "
                                         "target is kept)", path)
    folder.mkdir(parents=True, exist_ok=True)
    if not mine or force:
        marker.write_text(json.dumps({"command": command}) + "\n")
    return folder


@contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write its new version to, renamed over ``path`` when the
    block ends (removed if it fails): a kill never leaves a half-written file. For files inside a
    folder the caller holds; a file at a path the user chose goes through :func:`write_output_files`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: str | Path, data) -> None:
    """Write JSON atomically (:func:`replacing`)."""
    with replacing(path) as tmp:
        json_file(data)(tmp)


def write_text(path: str | Path, text: str) -> None:
    """Write text atomically (:func:`replacing`)."""
    with replacing(path) as tmp:
        tmp.write_text(text)


def json_file(data) -> Callable[[Path], None]:
    """A writer for :func:`write_output_files`: ``data`` as indented JSON."""
    def write(path: Path) -> None:
        path.write_text(json.dumps(data, indent=2) + "\n")
    return write


def read_json(path: str | Path):
    """A JSON file's content; a truncated or otherwise invalid file, or one of a set of files that a
    write left mixed (:func:`check_output_set`), is a one-line error naming it."""
    path = Path(path)
    recover_output_sets(path.parent)  # before reading: a killed writer's half-renamed set is put back
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DronecastError(f"invalid JSON at line {exc.lineno} ({exc.msg}): truncated or not written by dronecast",
                             path, exc.lineno) from None
    except UnicodeDecodeError:
        raise DronecastError("not a text (JSON) file", path) from None
    check_output_set(path)
    return data


def check_output_files(paths: Iterable[str | Path], command: str, force: bool = False,
                       inputs: Iterable[str | Path] = ()) -> None:
    """Refuse (one line naming the file) to replace, without ``force``: a file that ``command`` did
    not write (not recorded as its output, nor inside a folder that is that command's output), a
    symbolic link, or one of ``inputs`` (the files the command reads). Absent files are fine; a
    folder is refused even with ``force``."""
    inputs = [Path(p) for p in inputs]
    for path in map(Path, paths):
        if path.is_dir() and not path.is_symlink():
            raise DronecastError(f"is a folder; 'dronecast {command}' expected a file name here", path)
        if force or not (path.exists() or path.is_symlink()):
            continue
        if path.is_symlink():
            raise DronecastError("is a symbolic link; dronecast does not write through links: choose another file, "
                                 "or pass --force to replace the link (its target is kept)", path)
        if any(p.exists() and path.samefile(p) for p in inputs):
            raise DronecastError(f"is an input of this 'dronecast {command}'; choose another file to write, or pass "
                                 "--force to replace it", path)
        writer = written_by(path)
        if writer != command:
            other = f" (it was written by 'dronecast {writer}')" if writer else ""
            raise DronecastError(f"exists and was not written by 'dronecast {command}'{other}; choose another file, "
                                 "or pass --force to replace it", path)


def written_by(path: str | Path) -> str | None:
    """The dronecast command that wrote the file at ``path`` as it is now, or None: the one its
    folder's file record names, else, inside a command's output folder, that command (a run's
    ``best.pt`` is ``train``'s)."""
    path = Path(path)
    if path.is_symlink() or not path.is_file():
        return None
    digest = _sha256(path)
    for entry in reversed(_read_sets(path.parent)):
        if entry["files"].get(path.name) == digest:
            return entry["command"]
    marker = path.parent / MARKER
    return _marked_by(marker) if marker.is_file() else None


def write_output_files(writers: dict[Path, Callable[[Path], object]], command: str, force: bool = False,
                       inputs: Iterable[str | Path] = ()) -> list[Path]:
    """Write a set of files in one folder as one unit: ``writers`` maps each path (in the order they
    are renamed into place: the one whose presence marks the set complete last) to a function writing
    its content to a temporary path it is given. Every path is checked first
    (:func:`check_output_files`); under the folder's lock each file is written under a temporary
    name, the new set recorded in the folder's file record, and the files renamed into place; then
    the files of the sets they replace that this set does not rewrite (e.g. a calibration the new
    run has none of) are removed. A kill part-way leaves the old set or a mixed one that
    :func:`read_json` refuses. Errors name the file. Returns the paths."""
    paths = [Path(p) for p in writers]
    folder = paths[0].parent
    if any(p.parent != folder for p in paths):
        raise ValueError("the files of one set must share a folder")
    check_output_files(paths, command, force, inputs)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DronecastError(f"cannot create its folder ({exc.strerror or exc})", paths[0]) from None
    with output_lock(folder, FILE_LOCK_WAIT_S, writing=paths[0]):
        if _roll_back_pending(folder):  # a killed writer's half-renamed set: the old one comes back first
            raise DronecastError("an interrupted earlier write here could not be undone (its old files could not be "
                                 "moved back); check the folder's permissions and rerun", paths[0])
        check_output_files(paths, command, force, inputs)  # a writer that came in between is seen now
        temps: dict[Path, Path] = {}
        try:
            for path, write in writers.items():
                for stale in [*folder.glob(_glob_escape(f".{path.name}.") + "*" + _glob_escape(f".tmp{path.suffix}")),
                              *folder.glob(_glob_escape(f".{path.name}.") + "*.old")]:
                    stale.unlink(missing_ok=True)  # a killed writer's: every live one holds the lock we hold
                temps[path] = _temp_path(path)
                try:
                    write(temps[path])
                except (OSError, RuntimeError) as exc:  # torch reports an unwritable file as a RuntimeError
                    reason = getattr(exc, "strerror", None) or str(exc).splitlines()[0][:160]
                    raise DronecastError(f"could not write it ({reason})", path) from None
            new = {"command": command, "id": uuid.uuid4().hex, "files": {p.name: _sha256(t) for p, t in temps.items()}}
            sets = _read_sets(folder)
            replaced = [s for s in sets if set(s["files"]) & set(new["files"])]
            try:
                pending = new | {"pending": _keep_aside(paths, new["id"])}
            except OSError as exc:
                raise DronecastError(f"could not keep its previous version aside ({exc.strerror or exc}; disk full?)",
                                     paths[0]) from None
            write_sets(folder, [*sets, pending])  # recorded before the renames: a kill among them is undone
            for path, tmp in temps.items():
                try:
                    os.replace(tmp, path)
                except OSError as exc:
                    back = ("the previous files are back in place" if _roll_back(folder, pending, sets) else
                            "the previous files could not all be put back yet; the next reader or writer will")
                    raise DronecastError(f"could not rename its new version into place ({exc.strerror or exc}); "
                                         f"{back}: rerun", path) from None
        finally:
            for tmp in temps.values():
                tmp.unlink(missing_ok=True)
        # the new set is in place: recorded as done before anything is removed (a kill from here on leaves it)
        write_sets(folder, [*sets, new])
        for kept in pending["pending"].values():  # the old files kept aside go
            (folder / kept).unlink(missing_ok=True)
        for old in replaced:  # what the replaced sets hold beyond the new one is stale (if still as written)
            for name, digest in old["files"].items():
                if name not in new["files"] and _sha256(folder / name) == digest:
                    (folder / name).unlink()
        write_sets(folder, [s for s in sets if s not in replaced and _any_intact(folder, s)] + [new])
    return paths


def _keep_aside(paths: list[Path], set_id: str) -> dict[str, str]:
    """Hard links to the files about to be replaced (a copy where links are not supported):
    ``{name: kept name}``, from which a set whose renames did not all happen is put back."""
    kept = {}
    for path in paths:
        if path.is_file() and not path.is_symlink():
            aside = path.with_name(f".{path.name}.{set_id}.old")
            aside.unlink(missing_ok=True)
            try:
                os.link(path, aside)
            except OSError:
                shutil.copy2(path, aside)
            kept[path.name] = aside.name
    return kept


def _roll_back(folder: Path, pending: dict, sets: list[dict]) -> bool:
    """Put back the set ``pending`` was replacing: its kept-aside files return, the files it newly
    created go, and the folder's record is ``sets`` again. False (the record left pending, for the
    next reader or writer to retry) when a file could not be moved."""
    try:
        for name, digest in pending["files"].items():
            kept = folder / pending["pending"].get(name, "")
            if name in pending["pending"] and kept.is_file():
                target = folder / name
                if target.exists() and os.path.samefile(kept, target):
                    kept.unlink()  # never renamed over: rename() between two links of one file does nothing
                else:
                    os.replace(kept, target)
            elif name not in pending["pending"] and _sha256(folder / name) == digest:
                (folder / name).unlink()
        write_sets(folder, sets)
    except (OSError, DronecastError):
        return False
    return True


def _roll_back_pending(folder: Path) -> bool:
    """Undo the sets a killed writer left pending in ``folder`` (the caller holds its lock); whether
    one is still pending (its files could not be moved)."""
    sets = _read_sets(folder)
    left = False
    for s in [s for s in sets if isinstance(s.get("pending"), dict)]:
        rest = [x for x in sets if x is not s]
        if _roll_back(folder, s, rest):
            sets = rest
        else:
            left = True
    return left


def recover_output_sets(folder: str | Path) -> None:
    """Put back the old set where a writer of ``folder`` was killed among its renames, unless a live
    writer holds the folder (then it is still writing, and readers refuse what they see)."""
    folder = Path(folder)
    if not any(isinstance(s.get("pending"), dict) for s in _read_sets(folder)):
        return
    try:
        with output_lock(folder):
            _roll_back_pending(folder)
    except (DronecastError, OSError):  # held by a live writer, or not writable here: readers refuse a mixed set
        pass


def check_output_set(path: str | Path) -> None:
    """Refuse a file that dronecast wrote as one of a set when another file of that set on disk is
    not the one written with it (a set changed since it was written). A set a killed writer left
    half renamed is put back first (:func:`recover_output_sets`). Files dronecast did not write, or
    that were changed since, pass unchecked."""
    path = Path(path)
    recover_output_sets(path.parent)
    sets = [s for s in _read_sets(path.parent) if path.name in s["files"] and len(s["files"]) > 1]
    if not sets:
        return
    digest = _sha256(path)
    ours = [s for s in sets if s["files"][path.name] == digest]
    if not ours:
        return
    for s in ours:
        mixed = [n for n, d in s["files"].items() if n != path.name and _differs(path.parent / n, d)]
        if not mixed:
            return
    raise DronecastError(f"belongs to a set of files written by 'dronecast {s['command']}' whose {', '.join(mixed)} "
                         "on disk is another version (a write was interrupted, or changed it since): rerun "
                         f"'dronecast {s['command']}' to write the set again", path)


def output_set_intact(path: str | Path) -> bool:
    """Whether :func:`check_output_set` accepts ``path``."""
    try:
        check_output_set(path)
    except DronecastError:
        return False
    return True


def _differs(path: Path, digest: str) -> bool:
    """A member of a set differs when present with other content (one never written is no conflict)."""
    return (path.exists() or path.is_symlink()) and _sha256(path) != digest


def _any_intact(folder: Path, entry: dict) -> bool:
    return any(_sha256(folder / n) == d for n, d in entry["files"].items())


def _sha256(path: Path) -> str | None:
    """The file's SHA-256; None for a link, a folder or a missing file (never dronecast's output)."""
    try:
        if path.is_symlink() or not path.is_file():
            return None
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
        return digest.hexdigest()
    except OSError:
        return None


def _read_sets(folder: Path) -> list[dict]:
    """The folder's file record; unreadable or hand-edited, it records nothing (so nothing is replaced)."""
    try:
        sets = json.loads((folder / FILES).read_text()).get("sets", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [s for s in sets if isinstance(s, dict) and isinstance(s.get("files"), dict)
            and isinstance(s.get("command"), str)]


def write_sets(folder: Path, sets: list[dict]) -> None:
    """Replace ``folder``'s record of its output sets (each a command and its files) with ``sets``: the
    journal a killed write is undone from, written atomically."""
    write_json(folder / FILES, {"written_by": "dronecast", "sets": sets})


def _temp_path(path: Path) -> Path:
    """A new, empty file beside ``path`` for its next version (created exclusively: never a link
    someone left there). It ends in ``path``'s suffix, for writers that go by it."""
    for attempt in range(1000):
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{attempt}.tmp{path.suffix}")
        try:
            os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return tmp
        except FileExistsError:
            continue
    raise DronecastError("could not create a temporary file beside it", path)


def _glob_escape(name: str) -> str:
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def _marked_by(marker: Path) -> str:
    try:
        return str(json.loads(marker.read_text()).get("command", "?"))
    except (OSError, ValueError, AttributeError):
        return "?"


def _holder(folder: Path) -> str:
    """Who holds ``folder``'s lock, as its holder file says (written right after the lock was taken)."""
    try:
        pid = (folder / LOCK_HOLDER).read_text().split()[0]
    except (OSError, IndexError):
        return "its pid not yet written"
    return f"pid {pid}"


@contextmanager
def output_lock(folder: str | Path, wait_s: float = 0.0, writing: Path | None = None) -> Iterator[None]:
    """Hold ``folder``'s lock (creating the folder) while writing: a second writer gets a one-line
    error naming the first's pid, after waiting up to ``wait_s``; a lock whose process died is free.
    Errors name ``writing`` (the file about to be written) when given, else the folder."""
    folder = Path(folder)
    where = writing or folder
    if folder.exists() and not folder.is_dir():
        raise DronecastError("exists and is not a folder", folder)
    key = os.path.realpath(folder)
    if _held.get(key):
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    import filelock  # here: importing it takes ~60 ms, which `--help` should not pay

    # 0o666 less the umask, as any new file: the lock file stays (Unix), and in a folder shared by a group
    # the next user must be able to open it too
    lock = filelock.FileLock(folder / LOCK, timeout=wait_s, mode=0o666)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # opened here first, not through a link: filelock would retry (until timeout) a folder we cannot write
        os.close(os.open(folder / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666))
        lock.acquire(poll_interval=0.05)
    except filelock.Timeout:
        raise DronecastError(f"another dronecast process ({_holder(folder)}) is writing here; wait for it to "
                             "finish or stop it", folder) from None
    # OSError: no write access; NotImplementedError (filelock 3) / RuntimeError (4): a filesystem without locks
    except (OSError, NotImplementedError, RuntimeError) as exc:
        raise DronecastError(f"cannot write in {folder} (no lock there: {getattr(exc, 'strerror', None) or exc})",
                             where) from None
    try:
        (folder / LOCK_HOLDER).write_text(f"{os.getpid()}\n")
    except OSError as exc:
        lock.release()
        raise DronecastError(f"cannot write in {folder} ({exc.strerror or exc})", where) from None
    _held[key] = 1
    try:
        yield
    finally:
        del _held[key]
        try:  # while still holding the lock: the next holder writes its own
            (folder / LOCK_HOLDER).unlink(missing_ok=True)
        except OSError:
            pass
        finally:
            lock.release()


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
