"""Figures: the acceleration fields of the motion-prior analysis (the paper's Figure 3)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from dronecast.boxes import to_corners
from dronecast.constants import HISTORY_BOXES
from dronecast.datasets.root import FRED_SENSOR_PX
from dronecast.outputs import replacing
from dronecast.report.tables import METHOD_ROWS


def binned_field(keys: np.ndarray, acc: np.ndarray, edges_x: np.ndarray, edges_y: np.ndarray):
    """Mean acceleration [By,Bx,2] and sample count [By,Bx] per bin of the 2-D ``keys`` [N,2]."""
    bx = np.clip(np.digitize(keys[:, 0], edges_x) - 1, 0, len(edges_x) - 2)
    by = np.clip(np.digitize(keys[:, 1], edges_y) - 1, 0, len(edges_y) - 2)
    shape = (len(edges_y) - 1, len(edges_x) - 1)
    flat = by * shape[1] + bx
    count = np.bincount(flat, minlength=shape[0] * shape[1]).reshape(shape)
    sums = np.stack([np.bincount(flat, acc[:, k], minlength=count.size) for k in range(2)], -1).reshape(*shape, 2)
    mean = np.divide(sums, np.maximum(count, 1)[..., None])
    return mean, count


def _reference_length(largest: float) -> float:
    """A round arrow length (1, 2 or 5 × 10^k) not above ``largest``, for the arrow key."""
    if not largest > 0:
        return 1.0
    power = 10 ** np.floor(np.log10(largest))
    return float(max(m * power for m in (1, 2, 5) if m * power <= largest))


def _field_plot(path: Path, edges_x, edges_y, mean, count, xlabel, ylabel, title, invert_y: bool) -> None:
    fig, ax = plt.subplots(figsize=(8, 5.2), dpi=120)
    shade = ax.pcolormesh(edges_x, edges_y, count, cmap="Greys", shading="flat")
    fig.colorbar(shade, ax=ax, label="windows per cell", pad=0.02)
    cx, cy = (edges_x[:-1] + edges_x[1:]) / 2, (edges_y[:-1] + edges_y[1:]) / 2
    gx, gy = np.meshgrid(cx, cy)
    ok = count > 0
    magnitude = np.linalg.norm(mean, axis=-1)
    largest = float(magnitude[ok].max()) if ok.any() else 1.0
    cell = min(edges_x[1] - edges_x[0], edges_y[1] - edges_y[0])
    # the longest arrow spans 90 % of a cell around its centre, so every arrow stays in its cell and
    # in the axes; angles="xy" draws the vectors in data coordinates (they follow an inverted y axis)
    scale = largest / (0.9 * cell) if largest > 0 else 1.0
    arrows = ax.quiver(gx[ok], gy[ok], mean[..., 0][ok], mean[..., 1][ok], magnitude[ok], cmap="viridis",
                       angles="xy", scale_units="xy", scale=scale, pivot="middle", width=0.004)
    fig.colorbar(arrows, ax=ax, label="mean |a| (px/s²)", pad=0.02)
    reference = _reference_length(largest)
    ax.quiverkey(arrows, X=0.82, Y=1.03, U=reference, label=f"arrow length: {reference:g} px/s²", labelpos="E",
                 coordinates="axes", fontproperties={"size": 8})
    ax.set_xlim(edges_x[0], edges_x[-1])
    ax.set_ylim(edges_y[0], edges_y[-1])
    if invert_y:
        ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10, loc="left")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def acceleration_fields(c0_px: np.ndarray, v0_px_s: np.ndarray, acc_px_s2: np.ndarray, out_dir: str | Path,
                        label: str = "", bins: tuple[int, int] = (16, 9), dataset: str = "",
                        sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> list[Path]:
    """Write the two acceleration fields as PNG: mean fitted acceleration per bin of anchor position
    and per bin of anchor velocity (arrows: direction and magnitude, with a length key; shading:
    sample count). ``label`` names the windows (e.g. ``train_decorrelated``), ``dataset`` the data,
    ``sensor_px`` the frame (W, H) the positions lie in."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = f"_{label}" if label else ""
    what = " ".join(x for x in (dataset, label.replace("_", ", ")) if x)
    n = f"{len(c0_px):,} windows"
    ex, ey = np.linspace(0, sensor_px[0], bins[0] + 1), np.linspace(0, sensor_px[1], bins[1] + 1)
    mean, count = binned_field(c0_px, acc_px_s2, ex, ey)
    position = out_dir / f"acceleration_by_position{suffix}.png"
    _field_plot(position, ex, ey, mean, count, "anchor x (px)", "anchor y (px)",
                f"{what} ({n})\nmean fitted acceleration by anchor position".strip(), invert_y=True)
    limit = float(np.percentile(np.abs(v0_px_s), 98)) if len(v0_px_s) else 1.0
    ev = np.linspace(-limit, limit, 13)
    mean_v, count_v = binned_field(v0_px_s, acc_px_s2, ev, ev)
    velocity = out_dir / f"acceleration_by_velocity{suffix}.png"
    _field_plot(velocity, ev, ev, mean_v, count_v, "anchor vx (px/s)", "anchor vy (px/s)",
                f"{what} ({n})\nmean fitted acceleration by anchor velocity (central 98 %)".strip(), invert_y=False)
    return [position, velocity]


HISTORY, TRUTH, KALMAN, RESIDUAL = "#3b6fd8", "#2bb34b", "#1fd3e0", "#f2d21b"  # the paper's colours


def _box_patch(ax, box, colour, width=1.2):
    x1, y1 = to_corners(np.asarray(box, dtype=np.float64))[:2]
    ax.add_patch(plt.Rectangle((x1, y1), box[2], box[3], fill=False, edgecolor=colour, linewidth=width))


def forecast_examples(path: str | Path, examples: list[dict], residual_name: str = "residual") -> Path:
    """Figure 1: forecasts over event-frame backdrops. Each example holds ``backdrop`` (RGB or None),
    boxes in px (cx, cy, w, h): ``history`` [S,4], ``truth``, ``kalman``, ``residual`` [T,4], and ``title``.
    Lines trace the box centres, rectangles are the last box of each; ``residual_name`` names the model."""
    path = Path(path)
    fig, axes = plt.subplots(1, len(examples), figsize=(4 * len(examples), 3.6), dpi=120, squeeze=False)
    labels = {"history": f"history ({HISTORY_BOXES} boxes)", "truth": "ground truth", "kalman": "CV Kalman",
              "residual": residual_name}
    for ax, ex in zip(axes[0], examples, strict=True):
        pts = np.concatenate([ex["history"], ex["truth"], ex["kalman"], ex["residual"]])[:, :2]
        lo, hi = pts.min(0) - 60, pts.max(0) + 60
        if ex["backdrop"] is not None:
            ax.imshow(ex["backdrop"])
        else:
            ax.set_facecolor((30 / 255, 37 / 255, 52 / 255))
        for key, colour in (("history", HISTORY), ("truth", TRUTH), ("kalman", KALMAN), ("residual", RESIDUAL)):
            boxes = ex[key]
            ax.plot(boxes[:, 0], boxes[:, 1], "-", color=colour, linewidth=1.5, label=labels[key])
            _box_patch(ax, boxes[-1], colour)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_title(ex["title"], fontsize=8)
        ax.set_xlabel("x (px)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_ylabel("y (px)", fontsize=8)
    handles, names = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    _save(fig, path)
    plt.close(fig)
    return path


def model_inputs(path: str | Path, frame_rgb: np.ndarray, region_px: tuple[int, int, int], ef: np.ndarray,
                 cstr: np.ndarray, title: str = "") -> Path:
    """Figure 2: the event frame of a window with its cutout region (x0, y0, side in frame px) drawn,
    beside the two 64×64 inputs the CNN rows see there: the event-frame cutout and the CSTR cutout
    ([3,S,S] in [0, 1] each, shown as RGB)."""
    path = Path(path)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), dpi=120, gridspec_kw={"width_ratios": [16 / 9 * 1.4, 1, 1]})
    axes[0].imshow(frame_rgb)
    x0, y0, side = region_px
    axes[0].add_patch(plt.Rectangle((x0, y0), side, side, fill=False, edgecolor="#f2d21b", linewidth=1.2))
    axes[0].set_title("event frame (33 ms), cutout region in yellow", fontsize=9)
    axes[0].set_xlabel("x (px)", fontsize=8)
    axes[0].set_ylabel("y (px)", fontsize=8)
    axes[1].imshow(np.clip(ef.transpose(1, 2, 0), 0, 1), interpolation="nearest")
    axes[1].set_title("EF input (R: negative, G: any, B: positive)", fontsize=8)
    axes[2].imshow(np.clip(cstr.transpose(1, 2, 0), 0, 1), interpolation="nearest")
    axes[2].set_title("CSTR input (R: mean t̃ neg., G: count / max,\nB: mean t̃ pos.)", fontsize=8)
    for ax in axes[1:]:
        ax.set_xlabel(f"input px (1 px = {side // ef.shape[-1]} frame px)", fontsize=8)
    for ax in axes:
        ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


DISTRIBUTION_LABELS = {"speed_px_s": "speed (px/s)", "acc_px_s2": "acceleration (px/s²)",
                       "jerk_px_s3": "jerk over 0.4 s (px/s³)", "turn_rate_rad_s": "turn rate over 0.4 s (rad/s)",
                       "box_size_px": "box size √(w·h) (px)"}


def realism_figure(path: str | Path, samples: dict[str, dict[str, np.ndarray]], autocorrelation: dict[str, list],
                   lag_s: dict[str, float]) -> Path:
    """Distributions of two or more roots side by side (empirical CDFs on a log axis, one panel per
    statistic, with each root's median) and their acceleration autocorrelation against lag (``lag_s``:
    each root's label period)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(samples)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (key, label) in zip(axes.flat, DISTRIBUTION_LABELS.items(), strict=False):
        pooled = np.concatenate([samples[n][key] for n in names])
        pooled = pooled[pooled > 0]
        for n in names:
            values = np.sort(samples[n][key])
            if len(values):
                ax.plot(values, np.arange(1, len(values) + 1) / len(values), linewidth=1.5,
                        label=f"{n} (median {np.median(values):.3g})")
        if len(pooled):
            ax.set_xscale("log")
            lo, hi = np.percentile(pooled, [1, 99.5])
            # at most three decades: a held (exactly static) label gives ~1e-12, drawn at the left edge
            ax.set_xlim(max(lo, hi * 1e-3), hi)
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of windows ≤ x")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes.flat[-1]
    for n in names:
        curve = autocorrelation[n]
        ax.plot(np.arange(len(curve)) * lag_s[n], curve, label=n)
    ax.axhline(0, color="grey", linewidth=0.5)
    ax.set_xlabel("lag (s)")
    ax.set_ylabel("acceleration autocorrelation (0.27 s local fits)")
    ax.legend(fontsize=7)
    fig.suptitle("Motion statistics side by side (per window: constant-acceleration fit over 1.2 s)", fontsize=11)
    fig.tight_layout()
    _save(fig, path, dpi=110)
    plt.close(fig)
    return path


def reliability_diagram(path: str | Path, by_horizon: dict[str, dict], title: str) -> Path:
    """A reliability diagram: for each horizon (``{"0.4": {"levels": [...], "center": [...]}}``), the
    share of true future centres inside the nominal p-region of the forecast against p, all steps
    pooled; on the diagonal the regions mean what they say, above it they are too wide."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(4.6, 4.6), dpi=120)
    ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8, linestyle="--", label="ideal: inside = nominal")
    for (h, rel), colour in zip(sorted(by_horizon.items(), key=lambda kv: float(kv[0])), ("#3b6fd8", "#d8553b"),
                                strict=False):
        ax.plot(rel["levels"], rel["center"], "o-", color=colour, markersize=3.5, linewidth=1.4,
                label=f"{float(h) * 1000:.0f} ms horizon")
    ax.axvline(0.9, color="#2bb34b", linewidth=0.6, alpha=0.6, label="calibrated level (90 %)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("nominal level of the centre region")
    ax.set_ylabel("share of true centres inside")
    ax.set_title(title, fontsize=9, loc="left")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def reliability_title(method: str, part: str = "test", calibrated_on: str | None = "train-eval") -> str:
    """A diagram's title: the method's Table 1 name, its inputs apart, and what it was scored on."""
    label, inputs = METHOD_ROWS.get(method, (method, ""))
    name = f"{label} (inputs: {inputs})" if inputs else label
    how = f"calibrated on {calibrated_on}, scored on {part}" if calibrated_on else f"uncalibrated, scored on {part}"
    return f"{name}\n{how}"


def reliability_methods(results: dict[str, dict[str, dict]]) -> list[str]:
    """The methods of ``{horizon: {method: metrics}}`` that have a reliability curve at every horizon."""
    return [m for m in next(iter(results.values())) if all("reliability" in r.get(m, {}) for r in results.values())]


def reliability_writers(results: dict[str, dict[str, dict]], json_out: Path, part: str = "test",
                        calibrated_on: str | None = "train-eval", own: dict[str, str] | None = None
                        ) -> dict[Path, object]:
    """Writers (for :func:`dronecast.outputs.write_output_files`) of one reliability diagram per method
    with an uncertainty, beside a results JSON: ``<stem>_reliability_<method>.png``. ``own``: methods
    calibrated elsewhere (a trained run, on its own train-eval) and where."""
    json_out, own = Path(json_out), own or {}
    return {json_out.with_name(f"{json_out.stem}_reliability_{m}.png"):
            (lambda path, m=m: reliability_diagram(path, {h: r[m]["reliability"] for h, r in results.items()},
                                                   reliability_title(m, part, own.get(m, calibrated_on))))
            for m in reliability_methods(results)}


def _save(fig, path: Path, **kwargs) -> None:
    """``fig.savefig`` under a temporary name (ending in the format's suffix), renamed into place."""
    with replacing(path) as tmp:
        fig.savefig(tmp, **kwargs)
