"""Real box-track datasets → a root in FRED's layout that every dronecast command reads.

An imported root holds ``<id>/coordinates.txt`` (FRED's line format, ``time: x1, y1, x2, y2, id``,
at each label's true time, frame / rate), the split lists ``dataset_splits/canonical/`` —
``train_split.txt``, ``test_split.txt`` and, where the source has a validation part,
``train_eval_split.txt`` — and ``dronecast_root.json``, the root's description (read by
:class:`~dronecast.datasets.root.Root`): the source, the sensor
size in px, the label rate and which sequence each id is.

- Anti-UAV410 (:func:`import_anti_uav`): ``SRC/{train,val,test}/<sequence>.txt``, one ``x,y,w,h`` line
  per video frame (top-left corner and size, px); ``0,0,0,0`` (or any zero size) is a frame where the
  drone is not visible. Or the release's ``SRC/{train,val,test}/<sequence>/IR_label.json`` (``exist``
  and ``gt_rect`` per frame). One drone per sequence. Thermal 640×512, 25 fps.
- MOT-style ground truth (:func:`import_mot`): one folder per sequence holding ``gt/gt.txt`` or
  ``gt.txt``, lines ``frame,id,x,y,w,h[,conf,...]`` (frame from 1, or from 0 in a file with a frame 0;
  a row with conf 0 is MOT's "ignore" and is skipped; whitespace instead of commas is read too). Parts
  from ``SRC/{train,val,test}/`` when present, else every sequence is train. A sequence's
  ``seqinfo.ini`` (MOTChallenge's ``frameRate``, ``imWidth``, ``imHeight``) gives the rate and sensor
  where they are not given, and is checked against them where they are.
"""

from __future__ import annotations

import configparser
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from dronecast.constants import HORIZONS_S
from dronecast.datasets.root import ROOT_FILE, ROOT_FORMAT, Frame
from dronecast.errors import DronecastError

PARTS = {"train": "train_split.txt", "val": "train_eval_split.txt", "test": "test_split.txt"}
OWNED = (ROOT_FILE, "dataset_splits", "[0-9]*")


@dataclass(frozen=True)
class Sequence:
    """One sequence's boxes: frame [M] (0-based video frame), track [M], corners [M,4] px (x1, y1, x2, y2),
    each read from line ``line`` [M] of ``path`` (None: a file without lines, JSON)."""

    name: str
    part: str
    frame: np.ndarray
    track: np.ndarray
    xyxy_px: np.ndarray
    path: Path
    line: np.ndarray | None
    info: SequenceInfo | None = None  # MOT's seqinfo.ini, where the sequence has one


@dataclass(frozen=True)
class SequenceInfo:
    """A MOT sequence's ``seqinfo.ini``: its frame rate (Hz) and image size (px)."""

    path: Path
    fps: float
    size_px: tuple[int, int]


def read_seqinfo(path: Path) -> SequenceInfo:
    """MOTChallenge's ``seqinfo.ini``: ``frameRate``, ``imWidth`` and ``imHeight`` of its [Sequence]."""
    parser = configparser.ConfigParser()
    try:
        parser.read_string(path.read_text(encoding="utf-8-sig"))
        section = parser["Sequence"]
        fps, width, height = float(section["frameRate"]), int(section["imWidth"]), int(section["imHeight"])
    except (configparser.Error, KeyError, ValueError, UnicodeDecodeError) as exc:
        raise DronecastError(f"expected a [Sequence] section with frameRate, imWidth and imHeight ({exc})".replace(
            "\n", " "), path) from None
    if not (math.isfinite(fps) and fps > 0 and width > 0 and height > 0):
        raise DronecastError(f"frameRate, imWidth and imHeight must be positive, got {fps:g}, {width}, {height}", path)
    return SequenceInfo(path, fps, (width, height))


def _numbers(path: Path, line_no: int, text: str, count: int, what: str) -> list[float]:
    """The numbers of one line, separated by commas (a trailing one allowed) or, without commas, by
    whitespace, as exporters write them."""
    text = text.strip()
    fields = text.rstrip(",").split(",") if "," in text else text.split()
    if len(fields) < count:
        raise DronecastError(f"expected {what}, got {text.strip()[:80]!r}", path, line_no)
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise DronecastError(f"expected numbers ({what}), got {text.strip()[:80]!r}", path, line_no) from None
    if not all(math.isfinite(v) for v in values):
        raise DronecastError(f"NaN or infinite value in {text.strip()[:80]!r}", path, line_no)
    return values


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DronecastError(f"not UTF-8 text (byte {exc.start})", path) from None
    for line_no, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            yield line_no, line


def read_anti_uav_sequence(path: Path, part: str) -> Sequence:
    """One Anti-UAV410 annotation file: line k is video frame k − 1; invisible frames are left out."""
    frame, xywh = [], []
    for line_no, line in _lines(path):
        x, y, w, h = _numbers(path, line_no, line, 4, "x,y,w,h")[:4]
        if w < 0 or h < 0:
            raise DronecastError(f"negative box size in {line.strip()!r}", path, line_no)
        if w > 0 and h > 0:  # 0,0,0,0 (and any zero size): the drone is not visible in this frame
            frame.append(line_no - 1)
            xywh.append((x, y, w, h))
    frame = np.array(frame, np.int64)
    return _sequence(path.stem, part, frame, np.zeros(len(frame), np.int64), xywh, path, frame + 1)


def read_anti_uav_json(path: Path, part: str) -> Sequence:
    """One sequence of the Anti-UAV release's layout, ``<sequence>/IR_label.json``: per video frame
    ``exist`` (0 or 1) and ``gt_rect`` (``[x, y, w, h]``, px, or ``[]``; some copies call it ``gt``).
    A frame is left out where it does not exist or its box is empty or of zero size (the release has
    both)."""
    try:
        label = json.loads(path.read_text(encoding="utf-8-sig"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DronecastError(f"not JSON ({exc})", path) from None
    rects = label.get("gt_rect", label.get("gt")) if isinstance(label, dict) else None
    if not isinstance(rects, list):
        raise DronecastError("expected a JSON object with a gt_rect list (per frame [x, y, w, h] or [])", path)
    exist = label.get("exist", [1] * len(rects))
    if not isinstance(exist, list) or len(exist) != len(rects):
        raise DronecastError(f"exist must be a list as long as gt_rect ({len(rects)} frames)", path)
    frame, xywh = [], []
    for k, (rect, seen) in enumerate(zip(rects, exist, strict=True)):
        if seen not in (0, 1):  # True and False are 1 and 0
            raise DronecastError(f"exist of frame {k + 1} must be 0 or 1, got {str(seen)[:20]}", path)
        if rect == [] or not seen:
            continue
        if not (isinstance(rect, list) and len(rect) == 4 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in rect)):
            raise DronecastError(f"gt_rect of frame {k + 1} must be [x, y, w, h] (finite numbers) or [], got "
                                 f"{str(rect)[:80]}", path)
        if rect[2] < 0 or rect[3] < 0:
            raise DronecastError(f"negative box size in gt_rect of frame {k + 1}: {rect}", path)
        if rect[2] > 0 and rect[3] > 0:
            frame.append(k)
            xywh.append(tuple(float(v) for v in rect))
    return _sequence(path.parent.name, part, np.array(frame, np.int64), np.zeros(len(frame), np.int64), xywh, path,
                     None)


def read_mot_sequence(path: Path, name: str, part: str) -> Sequence:
    """One MOT ``gt.txt``: frames from 1 (stored 0-based; a file with a frame 0 counts from 0), conf-0 rows
    skipped."""
    frame, track, xywh, lines = [], [], [], []
    for line_no, line in _lines(path):
        v = _numbers(path, line_no, line, 6, "frame,id,x,y,w,h[,conf,...]")
        if len(v) >= 7 and v[6] == 0:
            continue
        if v[0] < 0 or v[0] != int(v[0]) or v[1] < 0 or v[1] != int(v[1]):
            raise DronecastError(f"frame and id must be non-negative integers, got {line.strip()[:80]!r}", path,
                                 line_no)
        if v[4] <= 0 or v[5] <= 0:
            raise DronecastError(f"box width and height must be positive, got {line.strip()[:80]!r}", path, line_no)
        frame.append(int(v[0]))
        track.append(int(v[1]))
        xywh.append(v[2:6])
        lines.append(line_no)
    frame = np.array(frame, np.int64)
    frame -= 0 if (frame == 0).any() else 1  # MOT counts from 1; some exporters from 0
    return _sequence(name, part, frame, np.array(track, np.int64), xywh, path, np.array(lines, np.int64))


def _sequence(name: str, part: str, frame: np.ndarray, track: np.ndarray, xywh: list, path: Path,
              line: np.ndarray | None) -> Sequence:
    b = np.asarray(xywh, np.float64).reshape(-1, 4)
    return Sequence(name, part, frame, track, np.stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]], 1),
                    path, line)


def _source_parts(src: Path) -> list[tuple[str, Path]]:
    if not src.is_dir():
        raise DronecastError("source folder not found", src)
    return [(part, src / part) for part in PARTS if (src / part).is_dir()]


def anti_uav_sequences(src: Path) -> list[Sequence]:
    """Every sequence of ``SRC/{train,val,test}/``: ``<sequence>.txt`` files (the annos layout) and
    ``<sequence>/IR_label.json`` folders (the release's layout)."""
    parts = _source_parts(src)
    if not parts:
        raise DronecastError("expected Anti-UAV410's layout: train/, val/ and/or test/ folders of <sequence>.txt "
                             "files or of <sequence>/IR_label.json folders", src)
    out = []
    for part, folder in parts:
        out += [read_anti_uav_sequence(p, part) for p in sorted(folder.glob("*.txt"))]
        out += [read_anti_uav_json(p, part) for p in sorted(folder.glob("*/IR_label.json"))]
    if not out:
        raise DronecastError("no <sequence>.txt or <sequence>/IR_label.json annotation in train/, val/ or test/", src)
    names = [(s.part, s.name) for s in out]
    twice = next((n for n in names if names.count(n) > 1), None)
    if twice:
        raise DronecastError(f"sequence {twice[0]}/{twice[1]} is there twice, as a .txt file and an IR_label.json "
                             "folder: keep one", src)
    return out


def mot_sequences(src: Path) -> list[Sequence]:
    parts = _source_parts(src) or [("train", src)]
    if parts[0][1] != src:  # part folders: a sequence beside them would be left out
        stray = sorted(p.name for p in src.iterdir() if p.is_dir() and p.name not in PARTS and
                       any((p / g).is_file() for g in ("gt/gt.txt", "gt.txt")))
        if stray:
            raise DronecastError(f"sequence folder(s) {', '.join(stray[:3])} beside the part folders "
                                 f"{', '.join(part for part, _ in parts)}/: put every sequence in a part folder, or "
                                 "none (then all are train)", src)
    out = []
    for part, folder in parts:
        for seq in sorted(p for p in folder.iterdir() if p.is_dir()):
            gt = next((g for g in (seq / "gt" / "gt.txt", seq / "gt.txt") if g.is_file()), None)
            if gt is not None:
                info = read_seqinfo(seq / "seqinfo.ini") if (seq / "seqinfo.ini").is_file() else None
                out.append(replace(read_mot_sequence(gt, seq.name, part), info=info))
    if not out:
        raise DronecastError("expected one folder per sequence holding gt/gt.txt or gt.txt", src)
    return out


def write_root(out: Path, sequences: list[Sequence], source: str, fps: float, sensor_px: tuple[int, int],
               force: bool = False, hold_out: float = 0.0, rate_from: str = "--fps", sensor_from: str = "--size"
               ) -> dict:
    """Write the sequences as a root (see the module docstring) into ``out`` (new, empty, or an
    earlier import: ``force`` replaces it); returns the root description. ``hold_out``: the share of
    the train sequences moved to the test list (seeded, seed 0), for a source without a test part.
    ``rate_from``, ``sensor_from``: where the rate and the sensor size came from, for errors."""
    from dronecast.outputs import output_folder, write_json

    if not (math.isfinite(fps) and fps > 0):
        raise DronecastError(f"{rate_from}: the frame rate must be a positive number of frames per second, got {fps}")
    if not all(isinstance(v, int) and v > 0 for v in sensor_px):
        raise DronecastError(f"the sensor size must be two positive integers (px), got {sensor_px}")
    if not 0.0 <= hold_out < 1.0:
        raise DronecastError(f"--hold-out must be a share in [0, 1), got {hold_out}")
    width, height = sensor_px
    frame = Frame((int(width), int(height)), 1.0 / fps)
    for horizon_s in HORIZONS_S:  # every command builds 0.4 / 0.8 s windows: they must be whole label periods
        try:
            frame.horizon_steps(horizon_s)
        except DronecastError:
            horizons = " and ".join(map(str, HORIZONS_S))
            raise DronecastError(f"at {fps:g} fps ({rate_from}) the horizons {horizons} s are not whole label periods, "
                                 "which every command's windows need (e.g. 20, 25, 30, 50 or 60 fps)") from None
    for seq in sequences:  # boxes wholly outside the sensor cannot be labels of it: the sensor size is wrong
        outside = (seq.xyxy_px[:, 2] <= 0) | (seq.xyxy_px[:, 3] <= 0) | (seq.xyxy_px[:, 0] >= width) | \
                  (seq.xyxy_px[:, 1] >= height)
        if outside.any():
            first = int(np.flatnonzero(outside)[0])
            raise DronecastError(f"the box of frame {int(seq.frame[first]) + 1} lies outside the {width}x{height} "
                                 f"sensor: check the sensor size ({sensor_from})", seq.path,
                                 None if seq.line is None else int(seq.line[first]))
    order = sorted(sequences, key=lambda s: (list(PARTS).index(s.part), s.name))
    lists = {part: [rec for rec, seq in enumerate(order) if seq.part == part] for part in PARTS}
    held = _held_out(lists, hold_out)
    with output_folder(out, "import", OWNED, force, signature=ROOT_FILE):
        names = {}
        for rec, seq in enumerate(order):
            folder = out / str(rec)
            folder.mkdir(exist_ok=True)
            t_s = seq.frame / fps
            rows = np.lexsort((seq.frame, seq.track))  # per track, in time order
            text = "".join(f"{t_s[i]:.6f}: {b[0]:g}, {b[1]:g}, {b[2]:g}, {b[3]:g}, {seq.track[i]}\n"
                           for i, b in zip(rows, seq.xyxy_px[rows], strict=True))
            tmp = folder / "coordinates.txt.tmp"
            tmp.write_text(text)
            tmp.replace(folder / "coordinates.txt")
            names[str(rec)] = f"{seq.part}/{seq.name}"
        splits = out / "dataset_splits" / "canonical"
        splits.mkdir(parents=True, exist_ok=True)
        for part, file in PARTS.items():
            if part != "val" or lists[part]:
                (splits / file).write_text("".join(f"{r}/\n" for r in lists[part]))
        description = {"format": ROOT_FORMAT, "source": source, "sensor_px": [width, height],
                       "label_rate_hz": float(fps), "recordings": names,
                       "parts": {part: len(ids) for part, ids in lists.items()}}
        if held:
            description["held_out"] = {"share": hold_out, "seed": HOLD_OUT_SEED, "recordings": held}
        write_json(out / ROOT_FILE, description)  # last: a root with its description is complete
    return description


HOLD_OUT_SEED = 0


def _held_out(lists: dict[str, list[int]], share: float) -> list[int]:
    """Move a seeded ``share`` of ``lists["train"]`` to the (empty) test list in place; the ids moved."""
    if share == 0:
        return []
    if lists["test"]:
        raise DronecastError(f"--hold-out is for a source without a test part; this one has {len(lists['test'])} "
                             "test sequences")
    count = round(share * len(lists["train"]))
    if not 0 < count < len(lists["train"]):
        raise DronecastError(f"--hold-out {share:g} of {len(lists['train'])} train sequences holds out "
                             f"{'none' if count == 0 else 'all of them'}")
    rng = np.random.default_rng(HOLD_OUT_SEED)
    held = sorted(rng.choice(lists["train"], size=count, replace=False).tolist())
    lists["train"] = [r for r in lists["train"] if r not in held]
    lists["test"] = held
    return held


ANTI_UAV_FPS, ANTI_UAV_SENSOR_PX = 25.0, (640, 512)  # Anti-UAV410's thermal camera


def import_anti_uav(src: str | Path, out: str | Path, fps: float = ANTI_UAV_FPS, force: bool = False,
                    hold_out: float = 0.0) -> dict:
    """Anti-UAV410's ``annos`` folders (``<sequence>.txt``) or release folders (``<sequence>/IR_label.json``)
    → a root (thermal 640×512 px, ``fps`` labels per second; ``hold_out``: see :func:`write_root`)."""
    return write_root(Path(out), anti_uav_sequences(Path(src)), "Anti-UAV410", fps, ANTI_UAV_SENSOR_PX, force,
                      hold_out, sensor_from="Anti-UAV410's thermal camera, 640x512")


def _rate_and_sensor(sequences: list[Sequence], fps: float | None, size_px: tuple[int, int] | None
                     ) -> tuple[float, tuple[int, int], str, str]:
    """The rate and sensor of a MOT import, and where each came from (for errors): those given, else the
    sequences' seqinfo.ini (one for all); a seqinfo.ini that disagrees with them, or with another, is an
    error naming it."""
    infos = [s.info for s in sequences if s.info is not None]
    if len(infos) < len(sequences) and (fps is None or size_px is None):
        missing = next(s for s in sequences if s.info is None)
        folder = missing.path.parent.parent if missing.path.parent.name == "gt" else missing.path.parent
        wanted = " and ".join(o for o, v in (("--fps F", fps), ("--size W H", size_px)) if v is None)
        raise DronecastError(f"give {wanted}: sequence {missing.name} has no seqinfo.ini to read them from",
                             folder / "seqinfo.ini")
    chosen, source = {}, {}
    for option, given, key, field in (("--fps", fps, "fps", "frameRate"),
                                      ("--size", size_px, "size_px", "imWidth, imHeight")):
        want = given if given is not None else getattr(infos[0], key)
        source[key] = option if given is not None else f"{field} in {infos[0].path}"
        against = f"{option} {_shown(want)}" if given is not None else f"{_shown(want)} in {infos[0].path}"
        for info in infos:
            if getattr(info, key) != want:
                raise DronecastError(f"{field} {_shown(getattr(info, key))} against {against}: one root has one rate "
                                     "and sensor (import sequences that differ separately)", info.path)
        chosen[key] = want
    return (float(chosen["fps"]), (int(chosen["size_px"][0]), int(chosen["size_px"][1])), source["fps"],
            source["size_px"])


def _shown(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else f"{value:g}"


def import_mot(src: str | Path, out: str | Path, fps: float | None = None, size_px: tuple[int, int] | None = None,
               force: bool = False, hold_out: float = 0.0) -> dict:
    """MOT-style ``gt.txt`` folders → a root (sensor ``size_px`` (width, height), ``fps`` labels per second;
    either, where None, from the sequences' ``seqinfo.ini``)."""
    sequences = mot_sequences(Path(src))
    given_size = None if size_px is None else tuple(int(v) for v in size_px)
    fps, size_px, rate_from, sensor_from = _rate_and_sensor(sequences, fps, given_size)
    return write_root(Path(out), sequences, f"MOT-style ({Path(src).name})", fps, size_px, force, hold_out,
                      rate_from, sensor_from)
