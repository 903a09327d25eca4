"""Code several test modules share: FRED roots and their split lists, synthetic roots and small
trained runs, dronecast's command line in a new process, EVT3 recordings with an index, windows as
tensors, and a plain EVT3 decoder. Imported as ``from helpers import ...``; dronecast is imported
inside each helper, so that importing this module never fails on its own."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

CLI = [sys.executable, "-m", "dronecast.cli"]  # dronecast's command line, in a new Python process


# ---------------------------------------------------------------- FRED roots, synthetic roots, runs


def write_split_lists(root: Path, train: Iterable[int], test: Iterable[int]) -> None:
    """The canonical split lists under ``root``: one ``id/`` line for each id of ``train`` and of ``test``."""
    splits = root / "dataset_splits" / "canonical"
    splits.mkdir(parents=True, exist_ok=True)
    (splits / "train_split.txt").write_text("".join(f"{r}/\n" for r in train))
    (splits / "test_split.txt").write_text("".join(f"{r}/\n" for r in test))


def make_root(dest: Path, sample: Path, train: list[int], test: list[int], layout: str = "flat",
              copies: dict[int, int] | None = None) -> Path:
    """A FRED root holding the sample's real annotations, with split lists naming train/test ids;
    ``copies`` maps further ids to the sample recording they copy (the sample has two, and a
    recording may be listed in one part only)."""
    copies = copies or {}
    for rec, part in [(r, "train") for r in train] + [(r, "test") for r in test]:
        folder = dest / str(rec) if layout == "flat" else dest / part / str(rec)
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copy(sample / "recordings" / str(copies.get(rec, rec)) / "coordinates.txt", folder / "coordinates.txt")
    write_split_lists(dest, train, test)
    return dest


def synthetic_fred(dest: Path, workers: int | None = None, **config) -> Path:
    """A synthetic FRED root at ``dest``: ``write_synthetic_fred(dest, SynthConfig(**config), workers)``."""
    from dronecast.synth.write import SynthConfig, write_synthetic_fred

    return write_synthetic_fred(dest, SynthConfig(**config), workers=workers)


def train_args(root: Path, run: Path, model: str, *extra) -> list[str]:
    """The arguments of a one-epoch ``dronecast train`` of ``model`` at 0.4 s on ``root`` into ``run``."""
    return ["train", "--data", str(root), "--model", model, "--horizon", "0.4", "--epochs", "1", "--out", str(run),
            *map(str, extra)]


def train_run(root: Path, run: Path, model: str, *extra) -> Path:
    """``train_args``'s training in this process, which must succeed; returns ``run``."""
    from dronecast.cli import main

    assert main(train_args(root, run, model, *extra)) == 0
    return run


def tiny_trained_run(tmp_path_factory, model: str, name: str, workers: int, **synth) -> tuple[Path, Path]:
    """A small synthetic root without events and a ``train_run`` of ``model`` on it, named ``name``: (root, run)."""
    root = synthetic_fred(tmp_path_factory.mktemp("synth"), workers, events=False, **synth)
    return root, train_run(root, tmp_path_factory.mktemp("runs") / name, model)


# ---------------------------------------------------------------- processes


def run_cli(*args, **kwargs) -> subprocess.CompletedProcess:
    """``dronecast ARGS`` in a new process, its stdout and stderr captured as text."""
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, **kwargs)


@contextmanager
def lock_held_elsewhere(folder: Path) -> Iterator[int]:
    """Another process holding ``folder``'s dronecast lock for the block; yields its pid."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\n"
                               "from dronecast.outputs import output_lock\n"
                               "with output_lock(sys.argv[1]):\n"
                               "    print('held', flush=True)\n"
                               "    time.sleep(60)\n", str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()


def traced_peak(fn) -> int:
    """Peak bytes allocated (numpy arrays included) while ``fn`` runs."""
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


# ---------------------------------------------------------------- event files


def write_tmp_index(event_dir: Path, shift: int, records: np.ndarray) -> None:
    """``events.raw.tmp_index`` in ``event_dir`` as OpenEB's: the ts_shift_us header, then ``records``."""
    (event_dir / "events.raw.tmp_index").write_bytes(f"% ts_shift_us {shift}\n% end\n".encode() + records.tobytes())


def write_raw(event_dir, x, y, p, t_sensor, shift, period_us=10_000):
    """events.raw and an index as OpenEB's: a record every ``period_us`` with the byte offset of the
    first event at or after its time."""
    from dronecast.datasets.fred.evt3 import INDEX_RECORD, encode_evt3

    raw, first_word, header = encode_evt3(x, y, p, t_sensor, with_offsets=True)
    (event_dir / "events.raw").write_bytes(raw)
    marks = np.arange(t_sensor[0], t_sensor[-1], period_us)
    first = np.searchsorted(t_sensor, marks)
    records = np.zeros(len(marks), dtype=INDEX_RECORD)
    records["t_us"], records["offset"], records["count"] = marks, header + 2 * first_word[first], first
    write_tmp_index(event_dir, shift, records)


def reference_decode(path):
    """Word by word in plain Python, from the EVT 3.0 format description."""
    data = open(path, "rb").read()
    pos = 0
    while data[pos : pos + 1] == b"%":
        pos = data.index(b"\n", pos) + 1
    words = [int.from_bytes(data[i : i + 2], "little") for i in range(pos, len(data) - 1, 2)]
    out, y, base, vpol, high, wraps, t, seen = [], 0, 0, 0, 0, 0, 0, False
    for w in words:
        kind, v = w >> 12, w & 0xFFF
        if kind == 0:
            y = w & 0x7FF
        elif kind == 2 and seen:
            out.append((w & 0x7FF, y, (w >> 11) & 1, t))
        elif kind == 3:
            base, vpol = w & 0x7FF, (w >> 11) & 1
        elif kind in (4, 5):
            bits = 12 if kind == 4 else 8
            out += [(base + b, y, vpol, t) for b in range(bits) if seen and v >> b & 1]
            base += bits
        elif kind == 6:
            t = wraps * 2**24 + high * 4096 + v
        elif kind == 8:
            if seen and v < high and high - v > 2048:
                wraps += 1
            high, seen = v, True
            t = wraps * 2**24 + high * 4096
    return out


# ---------------------------------------------------------------- trained rows


def row_with_random_weights(name: str, steps: int = 24):
    """A :class:`~dronecast.residual.run.TrainedRow` of ``name`` (FRED's CV filter, ``steps`` future
    steps, calibration 1) whose residual head's last layer is random (created zero, the row would be the
    CV filter itself): forecasts that need not be good, only the same everywhere, and that the outcome
    gate has something to decide on."""
    import torch

    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.metrics.uncertainty import Calibration
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import TrainedRow, build_forecaster
    from dronecast.residual.scale import ScaleHead

    torch.manual_seed(0)
    model = build_forecaster(ResidualConfig.from_name(name), FRED_PAPER_CV, steps).eval()
    if isinstance(getattr(model, "head", None), torch.nn.Sequential):
        torch.nn.init.normal_(model.head[-1].weight, std=0.01)
    return TrainedRow(model, ScaleHead(steps).eval(), Calibration(np.ones((steps, 4)), np.full((steps, 4), np.nan), 1),
                      FRED_PAPER_CV, steps)


# ---------------------------------------------------------------- windows as tensors


def window_tensors(win, future_boxes: bool = True) -> list:
    """The windows' history boxes, history times, future times (and future boxes) as torch tensors."""
    import torch

    names = ("history_boxes", "history_t_s", "future_t_s") + (("future_boxes",) if future_boxes else ())
    return [torch.from_numpy(np.ascontiguousarray(getattr(win, name))) for name in names]


def sample_window_tensors(sample: Path, rec: int) -> list:
    """``window_tensors`` of every window of the FRED sample's recording ``rec``."""
    from dronecast.datasets.fred.annotations import read_coordinates
    from dronecast.windows import annotation_windows

    return window_tensors(annotation_windows(read_coordinates(sample / f"recordings/{rec}/coordinates.txt"), rec)[0])


def random_windows(n, seed, shared_steps=True, near_border=True):
    """Random trajectories, some crossing the frame border so the [0, 1] clamp binds."""
    import torch

    g = torch.Generator().manual_seed(seed)
    steps = 13
    if shared_steps:
        dt = torch.full((n, steps - 1), 0.033333, dtype=torch.float64)
    else:
        dt = 0.02 + 0.03 * torch.rand(n, steps - 1, generator=g, dtype=torch.float64)
    ht = torch.cat([torch.zeros(n, 1, dtype=torch.float64), dt.cumsum(1)], 1)
    ht = ht - ht[:, -1:]
    lo, hi = (-0.05, 1.05) if near_border else (0.3, 0.7)
    start = lo + (hi - lo) * torch.rand(n, 1, 4, generator=g, dtype=torch.float64)
    vel = 0.6 * torch.randn(n, 1, 4, generator=g, dtype=torch.float64)
    boxes = start + vel * (ht[..., None] - ht[:, :1, None]) + 0.01 * torch.randn(n, steps, 4, generator=g,
                                                                                   dtype=torch.float64)
    boxes[..., 2:] = boxes[..., 2:].abs()
    ft = 0.033333 * torch.arange(1, 25, dtype=torch.float64).expand(n, 24)
    return boxes, ht, ft


def same_forecasts_streamed(sample: Path, first, second, boxes: int) -> set:
    """Real FRED recording 0's first ``boxes`` labels streamed box by box into two forecasters of one row
    (say, one on its kernels and one through PyTorch), asking both for every track at 0.2 and 0.8 s after
    every box: the same boxes taken, the same methods and times, boxes within 0.01 px and spreads within
    1e-3 px. Returns the methods seen."""
    from dronecast.datasets.fred.annotations import read_coordinates

    ann = read_coordinates(sample / "recordings/0/coordinates.txt")
    methods = set()
    for k in np.argsort(ann.t_us, kind="stable")[:boxes]:
        t_s, track, box = ann.t_us[k] / 1e6, int(ann.track_id[k]), ann.boxes_px[k]
        if first.update(track, t_s, box) != second.update(track, t_s, box):
            raise AssertionError("the two forecasters took different boxes")
        got, want = first.predict_all([0.2, 0.8]), second.predict_all([0.2, 0.8])
        assert got.keys() == want.keys()
        for track_id, p in got.items():
            q = want[track_id]
            assert p.method == q.method and np.array_equal(p.t_s, q.t_s)
            np.testing.assert_allclose(p.boxes_xyxy_px, q.boxes_xyxy_px, rtol=0, atol=0.01)
            np.testing.assert_allclose(p.std_px, q.std_px, rtol=1e-4, atol=1e-3)
            methods.add(p.method)
    return methods


def row_parts_with_random_layers(name: str, steps: int = 24):
    """(model, scale head, calibration) of a ``name`` row for FRED's CV filter: every linear layer at
    PyTorch's default random weights (seed 1; created, the last ones are zero), and a calibration with a
    temperature per step and channel (seed 2). The caller scales what it needs and fits the inputs."""
    import torch

    from dronecast.filters.params import FRED_PAPER_CV
    from dronecast.metrics.uncertainty import Calibration
    from dronecast.residual.model import ResidualConfig
    from dronecast.residual.run import build_forecaster
    from dronecast.residual.scale import ScaleHead

    torch.manual_seed(1)
    model = build_forecaster(ResidualConfig.from_name(name), FRED_PAPER_CV, steps).eval()
    head = ScaleHead(steps).eval()
    for layer in [*model.modules(), *head.modules()]:
        if isinstance(layer, torch.nn.Linear):
            layer.reset_parameters()
    rng = np.random.default_rng(2)
    return model, head, Calibration(rng.uniform(0.5, 2.0, (steps, 4)), np.full((steps, 4), np.nan), 100)
