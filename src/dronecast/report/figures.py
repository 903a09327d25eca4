"""Figures: the acceleration fields of the motion-prior analysis (the paper's Figure 3)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

FRAME = (1280, 720)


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


def _field_plot(path: Path, edges_x, edges_y, mean, count, xlabel, ylabel, title, invert_y: bool) -> None:
    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    shade = ax.pcolormesh(edges_x, edges_y, count, cmap="Greys", shading="flat")
    fig.colorbar(shade, ax=ax, label="windows per cell")
    cx, cy = (edges_x[:-1] + edges_x[1:]) / 2, (edges_y[:-1] + edges_y[1:]) / 2
    gx, gy = np.meshgrid(cx, cy)
    ok = count > 0
    magnitude = np.linalg.norm(mean, axis=-1)
    # angles="xy" draws the vectors in data coordinates, so they follow the inverted image y axis
    arrows = ax.quiver(gx[ok], gy[ok], mean[..., 0][ok], mean[..., 1][ok], magnitude[ok], cmap="viridis",
                       angles="xy", pivot="middle")
    fig.colorbar(arrows, ax=ax, label="mean |a| (px/s²)")
    if invert_y:
        ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def acceleration_fields(c0_px: np.ndarray, v0_px_s: np.ndarray, acc_px_s2: np.ndarray, out_dir: str | Path,
                        label: str = "", bins: tuple[int, int] = (16, 9)) -> list[Path]:
    """Write the two acceleration fields as PNG: mean fitted acceleration per bin of anchor position
    and per bin of anchor velocity (arrows: direction and magnitude; shading: sample count)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = f"_{label}" if label else ""
    ex, ey = np.linspace(0, FRAME[0], bins[0] + 1), np.linspace(0, FRAME[1], bins[1] + 1)
    mean, count = binned_field(c0_px, acc_px_s2, ex, ey)
    position = out_dir / f"acceleration_by_position{suffix}.png"
    _field_plot(position, ex, ey, mean, count, "anchor x (px)", "anchor y (px)",
                f"Mean fitted acceleration by anchor position {label}".strip(), invert_y=True)
    limit = float(np.percentile(np.abs(v0_px_s), 98)) if len(v0_px_s) else 1.0
    ev = np.linspace(-limit, limit, 13)
    mean_v, count_v = binned_field(v0_px_s, acc_px_s2, ev, ev)
    velocity = out_dir / f"acceleration_by_velocity{suffix}.png"
    _field_plot(velocity, ev, ev, mean_v, count_v, "anchor vx (px/s)", "anchor vy (px/s)",
                f"Mean fitted acceleration by anchor velocity {label}".strip(), invert_y=False)
    return [position, velocity]


HISTORY, TRUTH, KALMAN, RESIDUAL = "#3b6fd8", "#2bb34b", "#1fd3e0", "#f2d21b"  # the paper's colours


def _box_patch(ax, box, colour, width=1.2):
    cx, cy, w, h = box
    ax.add_patch(plt.Rectangle((cx - w / 2, cy - h / 2), w, h, fill=False, edgecolor=colour, linewidth=width))


def forecast_examples(path: str | Path, examples: list[dict]) -> Path:
    """Figure 1: forecasts over event-frame backdrops. Each example holds ``backdrop`` (RGB or None),
    boxes in px (cx, cy, w, h): ``history`` [S,4], ``truth``, ``kalman``, ``residual`` [T,4], and ``title``."""
    path = Path(path)
    fig, axes = plt.subplots(1, len(examples), figsize=(4 * len(examples), 3.2), dpi=120, squeeze=False)
    for ax, ex in zip(axes[0], examples, strict=True):
        pts = np.concatenate([ex["history"], ex["truth"], ex["kalman"], ex["residual"]])[:, :2]
        lo, hi = pts.min(0) - 60, pts.max(0) + 60
        if ex["backdrop"] is not None:
            ax.imshow(ex["backdrop"])
        else:
            ax.set_facecolor((30 / 255, 37 / 255, 52 / 255))
        for key, colour in (("history", HISTORY), ("truth", TRUTH), ("kalman", KALMAN), ("residual", RESIDUAL)):
            boxes = ex[key]
            ax.plot(boxes[:, 0], boxes[:, 1], "-", color=colour, linewidth=1.5, label=key)
            _box_patch(ax, boxes[-1], colour)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_title(ex["title"], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0, 0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def frame_and_cstr(path: str | Path, frame_rgb: np.ndarray, cstr: np.ndarray, title: str = "") -> Path:
    """Figure 2: an event frame beside the CSTR [3,H,W] of the same trailing window."""
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3), dpi=120)
    axes[0].imshow(frame_rgb)
    axes[0].set_title("event frame")
    axes[1].imshow(np.clip(cstr.transpose(1, 2, 0), 0, 1))
    axes[1].set_title("CSTR (R: mean t̃ negative, G: count, B: mean t̃ positive)")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
