"""Watch forecasts: a recording streamed through :class:`~dronecast.deploy.online.Forecaster`, as a video or live.

:func:`stream_recording` plays a recording's labels (and, for CNN rows, its events or event frames)
through one forecaster per method, in time order, as a tracker and a camera would deliver them.
:func:`render` draws one label time over the event frame of that moment (FRED's PNG, or the
events of the last label period when a recording has none): the history (blue), the ground-truth
future (green), the CV filter's forecast (cyan) and each trained row's (yellow, then other
colours), with a legend and the time; :func:`write_video` writes MP4 (PyAV) or GIF (Pillow).
:func:`replay` streams at the recording's own pace and prints the latency and running ADE.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from dronecast.boxes import to_centre_size
from dronecast.constants import HISTORY_BOXES, HORIZONS_S, VIDEO_SUFFIXES
from dronecast.datasets.fred.annotations import read_coordinates
from dronecast.datasets.fred.events import RecordingEvents, find_event_file
from dronecast.datasets.fred.frames import BACKGROUND_RGB, NEGATIVE_RGB, POSITIVE_RGB, frame_at, frames_on_label_clock
from dronecast.datasets.root import FRED_FRAME, Frame
from dronecast.deploy.online import Forecaster, Prediction
from dronecast.errors import DronecastError
from dronecast.windows import TrackSegments

HISTORY, TRUTH, CV, RESIDUAL = "#3b6fd8", "#2bb34b", "#1fd3e0", "#f2d21b"  # the paper's colours
ROW_COLOURS = (RESIDUAL, "#ff7f0e", "#e377c2", "#ffffff")  # the trained rows, in the order given
SHOWN_S = max(HORIZONS_S)  # drawn and scored ahead (a row: its own horizon, at most)
VIDEO_WIDTH_PX = 640  # every sensor's video has this width: FRED's 1280×720 at half size, Anti-UAV410's 640×512 whole


def row_label(f, run: Path, taken: dict) -> str:
    """A trained row's name in show's legend: the model and its horizon, and the run folder where that
    tells it apart ("mlp 0.8 s", "mlp 0.4 s (runs/short)")."""
    label = f"{f.method} {f.row.horizon_steps * f.row.frame.label_period_s:.1f} s"
    candidates = [label if run.name == f.method else f"{label} ({run.name})",
                  f"{label} ({run.parent.name}/{run.name})"]
    for candidate in candidates:
        if candidate not in taken:
            return candidate
    return f"{candidates[-1]} #{sum(k.startswith(candidates[-1]) for k in taken) + 1}"


def shown_forecasters(runs: list[Path], kalman_params: str, frame: Frame, device: str = "cpu"
                      ) -> dict[str, Forecaster]:
    """What ``show`` streams, by legend name: the CV filter (``kalman_params``) and each trained run, on
    ``frame``'s sensor."""
    forecasters = {"CV Kalman": Forecaster("cv", kalman_params, frame_size_px=frame.sensor_px)}
    for run in runs:
        f = Forecaster.from_run(run, device=device, frame_size_px=frame.sensor_px)
        forecasters[row_label(f, run, forecasters)] = f
    return forecasters


@dataclass
class Moment:
    """One label time of a stream: the boxes that arrived, each method's forecasts, and the seconds
    each forecaster took for its updates and forecasts."""

    t_us: int
    boxes: dict[int, np.ndarray]  # track → x1 y1 x2 y2 px
    forecasts: dict[str, dict[int, Prediction]]
    seconds: dict[str, float]


def stream_recording(folder: Path, forecasters: dict[str, Forecaster], start_s: float = 0.0,
                     end_s: float = np.inf, clock: str | int = "auto", frame: Frame = FRED_FRAME) -> Iterator[Moment]:
    """Every label time of a recording in [start_s, end_s) (s on the label clock), in order, after
    feeding each forecaster the boxes of that time (and the events or frames its row reads). The
    second before ``start_s`` is fed too, without forecasts, so that tracks have their history.
    ``frame``: the root's label rate (forecasts reach 0.8 s, or a row's horizon, at it)."""
    from dronecast.inputs.cstr import CutoutConfig

    ann = read_coordinates(folder / "coordinates.txt", sensor_px=frame.sensor_px)
    inside = (ann.t_us >= start_s * 1e6) & (ann.t_us < end_s * 1e6)
    if not inside.any():
        span = f"{ann.t_us.min() / 1e6:.2f} to {ann.t_us.max() / 1e6:.2f} s" if len(ann.t_us) else "none"
        raise DronecastError(f"no label times in [{start_s:g}, {end_s:g}) s: nothing to show (the labels span "
                             f"{span})", folder / "coordinates.txt")
    order = np.argsort(ann.t_us, kind="stable")
    reads = {name: f.row.image for name, f in forecasters.items() if f.row is not None and f.row.image}
    events = RecordingEvents(folder, clock) if "cstr" in reads.values() else None
    frames = frames_on_label_clock(folder, ann.t_us, clock)[:2] if "ef" in reads.values() else None
    if frames is not None and not frames[1]:
        raise DronecastError("an EF row needs the recording's event frames (Event/Frames)", folder)
    # a trained row forecasts only the steps it was trained for (a 0.4 s run at 30 Hz: 12); the filters any
    grids = {name: np.arange(1, forecast_steps(f, frame) + 1) * frame.label_period_s for name, f in forecasters.items()}
    start_us, end_us = round(start_s * 1e6), end_s * 1e6
    warm_us = start_us - 1_000_000
    fed_us = warm_us - CutoutConfig().window_us
    next_frame = dict.fromkeys(reads, int(np.searchsorted(frames[0], warm_us)) if frames is not None else 0)
    for group in np.split(order, np.flatnonzero(np.diff(ann.t_us[order])) + 1):
        t_us = int(ann.t_us[group[0]])
        if t_us < warm_us:
            continue
        if t_us >= end_us:
            break
        boxes = {int(ann.track_id[i]): ann.boxes_px[i] for i in group}
        ev = events.window(fed_us, t_us + 1) if events is not None else None
        fed_us = t_us + 1
        forecasts, seconds = {}, {}
        for name, f in forecasters.items():
            t0 = time.perf_counter()
            if reads.get(name) == "cstr":
                f.add_events(ev)
            while reads.get(name) == "ef" and next_frame[name] < len(frames[0]) and frames[0][next_frame[name]] <= t_us:
                f.add_frame(int(frames[0][next_frame[name]]), frames[1][next_frame[name]])
                next_frame[name] += 1
            for track, box in boxes.items():
                f.update(track, t_us / 1e6, box)
            if t_us >= start_us:
                forecasts[name] = f.predict_all(grids[name])
            seconds[name] = time.perf_counter() - t0
        if t_us >= start_us:
            yield Moment(t_us, boxes, forecasts, seconds)


def forecast_steps(forecaster: Forecaster, frame: Frame = FRED_FRAME) -> int:
    """Label periods of ``frame`` ahead that ``forecaster`` is shown and scored over: 0.8 s, or a trained
    row's horizon where shorter (a row trained at another label rate: as far as its horizon reaches)."""
    shown = frame.periods_in(SHOWN_S)
    if forecaster.row is None:
        return shown
    reach_s = forecaster.row.horizon_steps * forecaster.row.frame.label_period_s
    return min(shown, max(1, math.floor((reach_s + 1e-3) / frame.label_period_s)))  # FRED's 12 periods: 0.399996 s


@dataclass(frozen=True)
class RecordingLabels:
    """A recording's boxes (x1 y1 x2 y2 px) and their track segments, cut by the root's gap rule as its
    windows are."""

    boxes_px: np.ndarray
    segments: TrackSegments

    @classmethod
    def read(cls, folder: Path, frame: Frame) -> RecordingLabels:
        ann = read_coordinates(folder / "coordinates.txt", sensor_px=frame.sensor_px)
        return cls(ann.boxes_px, TrackSegments.of(ann, frame))

    def around(self, track: int, t_us: int, before: int, after: int) -> tuple[np.ndarray, np.ndarray]:
        """The track's last ``before`` boxes up to t_us and next ``after`` boxes, within t_us's segment."""
        past, future = self.segments.around(track, t_us, before, after)
        return self.boxes_px[past], self.boxes_px[future]


class _Backdrop:
    """The picture behind the boxes at a label time: FRED's event frame ending by then, or the
    events of the last label period drawn in FRED's colours, or the empty sky."""

    def __init__(self, folder: Path, label_t_us: np.ndarray, clock: str | int, frame: Frame):
        self.sensor_px, self.period_us = frame.sensor_px, round(frame.label_period_s * 1e6)
        self.frame_t, self.paths = frames_on_label_clock(folder, label_t_us, clock)[:2]
        self.events = RecordingEvents(folder, clock) if not self.paths and find_event_file(folder) else None

    def at(self, t_us: int) -> Image.Image:
        if self.paths:
            k = int(frame_at(self.frame_t, np.array([t_us]))[0])
            if k >= 0:
                return Image.open(self.paths[k]).convert("RGB")
        image = np.empty((self.sensor_px[1], self.sensor_px[0], 3), np.uint8)
        image[:] = BACKGROUND_RGB
        if self.events is not None:
            ev = self.events.window(t_us - self.period_us + 1, t_us + 1)
            image[ev.y, ev.x] = np.where(ev.p[:, None] > 0, POSITIVE_RGB, NEGATIVE_RGB)
        return Image.fromarray(image)


def _centre(xyxy: np.ndarray) -> np.ndarray:
    return to_centre_size(xyxy)[..., :2]


def render(moment: Moment, labels: RecordingLabels, backdrop: _Backdrop, colours: dict[str, str], title: str,
           future_steps: int = FRED_FRAME.periods_in(SHOWN_S)) -> Image.Image:
    """One video frame, :data:`VIDEO_WIDTH_PX` wide: backdrop, per track history (13 boxes), truth (the
    next ``future_steps`` labels, 0.8 s) and each method's forecast over 0.8 s or its trained horizon
    (centre paths, and the last box of each as a rectangle), legend and time."""
    image = backdrop.at(moment.t_us)
    scale = VIDEO_WIDTH_PX / image.width
    size = (round(image.width * scale) // 2 * 2, round(image.height * scale) // 2 * 2)  # even: H.264
    image = image.resize(size)
    draw = ImageDraw.Draw(image)

    def path(points_xyxy: np.ndarray, colour: str, width: int = 2) -> None:
        if len(points_xyxy) == 0:
            return
        c = _centre(points_xyxy) * scale
        if len(c) > 1:
            draw.line([tuple(p) for p in c], fill=colour, width=width)
        draw.rectangle(tuple(points_xyxy[-1] * scale), outline=colour, width=width)

    for track in moment.boxes:
        past, future = labels.around(track, moment.t_us, HISTORY_BOXES, future_steps)
        path(past, HISTORY)
        path(future, TRUTH)
        for name, forecasts in moment.forecasts.items():
            if track in forecasts:
                path(forecasts[track].boxes_xyxy_px, colours[name])
    entries = [("history", HISTORY), ("ground truth", TRUTH)] + list(colours.items())
    draw.rectangle((4, 4, 10 + 8 * max(len(n) for n, _ in entries) + 24, 8 + 14 * len(entries)), fill=(0, 0, 0))
    for i, (name, colour) in enumerate(entries):
        y = 8 + 14 * i
        draw.line((10, y + 6, 28, y + 6), fill=colour, width=3)
        draw.text((34, y), name, fill="white")
    stamp = f"{title}  t = {moment.t_us / 1e6:.3f} s"
    draw.rectangle((size[0] - 8 - 6 * len(stamp), 4, size[0] - 4, 20), fill=(0, 0, 0))
    draw.text((size[0] - 6 - 6 * len(stamp), 6), stamp, fill="white")
    return image


def write_video(path: Path, images: Iterator[Image.Image], fps: float = FRED_FRAME.label_rate_hz) -> int:
    """Write the images as MP4 (H.264, PyAV) or GIF (Pillow), chosen by the suffix; returns the
    frame count. A run that fails keeps nothing half-written (the file appears complete or not at all)."""
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise DronecastError(f"the video must be {' or '.join(VIDEO_SUFFIXES)}", path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial" + suffix)
    count = 0
    if suffix == ".gif":
        frames = [im.convert("P", palette=Image.Palette.ADAPTIVE) for im in images]
        count = len(frames)
        if count:
            frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    else:
        import av

        with av.open(str(tmp), "w") as container:
            stream = None
            for im in images:
                if stream is None:
                    stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "h264",
                                                  rate=Fraction(fps).limit_denominator(1001))  # 12.5 Hz: 25/2
                    stream.width, stream.height, stream.pix_fmt = im.width, im.height, "yuv420p"
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.asarray(im), format="rgb24")):
                    container.mux(packet)
                count += 1
            if stream is not None:
                for packet in stream.encode():
                    container.mux(packet)
    if count == 0:
        tmp.unlink(missing_ok=True)
        raise DronecastError("no label times in that range: nothing to show", path)
    tmp.replace(path)
    return count


def show(folder: Path, forecasters: dict[str, Forecaster], out: Path, start_s: float, seconds: float,
         clock: str | int = "auto", title: str = "", progress: bool = True, frame: Frame = FRED_FRAME
         ) -> tuple[int, float]:
    """Render ``seconds`` of a recording from ``start_s`` into ``out`` (.mp4 or .gif), one video frame per
    label time at the root's rate (``frame``), :data:`VIDEO_WIDTH_PX` wide at its sensor's aspect; returns
    the frame count and the recording's last label time (s)."""
    from dronecast.progress import progress_bar

    labels = RecordingLabels.read(folder, frame)
    backdrop = _Backdrop(folder, np.sort(labels.segments.t_us), clock, frame)
    colours, others = {}, iter(ROW_COLOURS)
    for name, f in forecasters.items():
        colours[name] = CV if f.row is None and f.method == "cv" else next(others, "#ffffff")
    moments = stream_recording(folder, forecasters, start_s, start_s + seconds, clock, frame)
    t_us = np.unique(labels.segments.t_us)
    shown = int(((t_us >= start_s * 1e6) & (t_us < (start_s + seconds) * 1e6)).sum())  # one frame per label time
    bar = progress_bar(moments, desc=f"rendering {out.name}", unit="frame", disable=not progress, total=shown)
    steps = frame.periods_in(SHOWN_S)
    count = write_video(out, (render(m, labels, backdrop, colours, title, future_steps=steps) for m in bar),
                        frame.label_rate_hz)
    return count, float(t_us[-1]) / 1e6


def replay(folder: Path, forecasters: dict[str, Forecaster], start_s: float, seconds: float, speed: float = 1.0,
           clock: str | int = "auto", every_s: float = 1.0, out=print, frame: Frame = FRED_FRAME
           ) -> dict[str, dict[str, float]]:
    """Stream a recording at ``speed`` × its own pace (0: as fast as possible), printing every
    ``every_s`` of recording each method's latency (its updates and forecasts per label time, p50
    and p99 ms) and running ADE of the box centres over 0.4 and 0.8 s (NaN beyond a trained row's
    horizon), each forecast step scored when its label arrives (the next labels of the same track
    segment). The forecasters are warmed up first (:meth:`Forecaster.warm_up`). Returns the final figures."""
    segments = RecordingLabels.read(folder, frame).segments
    for f in forecasters.values():  # one-off loading and compiling stays out of the latency figures
        f.warm_up()
    pending = {name: {} for name in forecasters}  # due label time µs → [(track, step, forecast centre)]
    errors = {name: [[] for _ in range(forecast_steps(f, frame))] for name, f in forecasters.items()}  # px, per step
    scored_steps = tuple(frame.periods_in(s) for s in HORIZONS_S)
    half_period_us = frame.label_period_s * 1e6 / 2
    latency = {name: [] for name in forecasters}
    wall0, first_us, printed_us = time.perf_counter(), None, None
    for m in stream_recording(folder, forecasters, start_s, start_s + seconds, clock, frame):
        first_us = m.t_us if first_us is None else first_us
        if speed > 0:  # wait until the labels of this time would have arrived
            wait = (m.t_us - first_us) / 1e6 / speed - (time.perf_counter() - wall0)
            if wait > 0:
                time.sleep(wait)
        for name in forecasters:
            latency[name].append(m.seconds[name])
            for track, step, centre in pending[name].pop(m.t_us, []):
                if track in m.boxes:
                    errors[name][step].append(float(np.linalg.norm(_centre(m.boxes[track]) - centre)))
            for track, p in m.forecasts[name].items():
                # each step is scored against the label of its time (within half a label period) in the
                # anchor's segment: a row at another rate forecasts on its own grid, and a label may be missing
                rows = segments.track_rows(track)
                t, seg = segments.t_us[rows], segments.segment[rows]
                i = int(np.searchsorted(t, m.t_us))
                due_us = np.rint(np.asarray(p.t_s) * 1e6)
                nearest = np.searchsorted(t, due_us - half_period_us)
                for step, (k, due) in enumerate(zip(nearest.tolist(), due_us.tolist(), strict=True)):
                    if k >= len(t) or seg[k] != seg[i]:
                        break
                    if abs(t[k] - due) <= half_period_us:
                        pending[name].setdefault(int(t[k]), []).append((track, step, _centre(p.boxes_xyxy_px[step])))
        if printed_us is None or m.t_us - printed_us >= every_s * 1e6:
            printed_us = m.t_us
            out(f"t = {m.t_us / 1e6:7.2f} s  " + "  |  ".join(
                f"{name}: {s['p50_ms']:.2f} / {s['p99_ms']:.2f} ms, ADE_C {_px(s['ade_0.4_px'])} / "
                f"{_px(s['ade_0.8_px'])}" for name, s in _replay_summary(latency, errors, scored_steps).items()))
    return _replay_summary(latency, errors, scored_steps)


def replay_summary_line(final: dict[str, dict[str, float]]) -> str:
    """:func:`replay`'s final figures in one line (an ADE over a horizon a row does not reach: –)."""
    return "final: " + "; ".join(
        f"{name}: latency p50 {s['p50_ms']:.2f} ms, p99 {s['p99_ms']:.2f} ms, ADE_C {_px(s['ade_0.4_px'])} / "
        f"{_px(s['ade_0.8_px'])} over 0.4 / 0.8 s ({s['scored_forecasts']} forecasts scored)"
        for name, s in final.items())


def _px(value: float) -> str:
    return "–" if np.isnan(value) else f"{value:.1f} px"


def _replay_summary(latency: dict, errors: dict, scored_steps: tuple[int, int]) -> dict[str, dict[str, float]]:
    """p50/p99 latency (ms) and running ADE_C (px) over ``scored_steps`` (0.4 and 0.8 s: 12 and 24 at
    30 Hz), per method; forecasts scored over the method's whole horizon."""
    out = {}
    for name, times in latency.items():
        ms = np.array(times) * 1e3 if times else np.zeros(1)
        per_step = [float(np.mean(e)) for e in errors[name] if e]  # steps scored so far (the nearest first)
        ade = [float(np.mean(per_step[:k])) if len(per_step) >= k else float("nan") for k in scored_steps]
        out[name] = {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
                     "ade_0.4_px": ade[0], "ade_0.8_px": ade[1],
                     "scored_forecasts": len(errors[name][-1])}
    return out
