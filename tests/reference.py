"""Plain reference implementations for the tests: per-window loops, numpy, textbook equations.

Written from SPEC §3–4 independently of the package (no dronecast imports).
"""

from __future__ import annotations

import numpy as np

W, H = 1280.0, 720.0


def read_boxes(path):
    """coordinates.txt → list of (t_s, cx, cy, w, h normalized, id), by plain string handling."""
    out = []
    for line in open(path):
        if not line.strip():
            continue
        t, rest = line.split(":", 1)
        vals = [v.strip() for v in rest.split(",")]
        x1, y1, x2, y2 = map(float, vals[:4])
        track = int(float(vals[4])) if len(vals) > 4 else 0
        out.append((float(t), (x1 + x2) / 2 / W, (y1 + y2) / 2 / H, (x2 - x1) / W, (y2 - y1) / H, track))
    return out


def reference_windows(path, history=13, future=24, tau=0.033333):
    """Windows by walking each track's boxes one at a time (no vectorization)."""
    rows = read_boxes(path)
    windows = []
    for track in sorted({r[5] for r in rows}):
        mine = sorted((r for r in rows if r[5] == track), key=lambda r: r[0])
        run = [mine[0]]
        for prev, cur in zip(mine, mine[1:]):
            step = round(cur[0] * 1e6) - round(prev[0] * 1e6)
            if 0 < step <= 1.5 * tau * 1e6:
                run.append(cur)
            else:
                windows += _run_windows(run, history, future)
                run = [cur]
        windows += _run_windows(run, history, future)
    return windows


def _run_windows(run, history, future):
    out = []
    for i in range(history - 1, len(run) - future):
        hist = run[i - history + 1 : i + 1]
        fut = run[i + 1 : i + 1 + future]
        t0 = hist[-1][0]
        out.append((
            np.array([r[1:5] for r in hist]), np.array([r[0] - t0 for r in hist]),
            np.array([r[1:5] for r in fut]), np.array([r[0] - t0 for r in fut]),
        ))
    return out


def kalman_forecast_reference(boxes, t_s, future_t_s, params, acc=False):
    """One window through the full-matrix filter of SPEC §4, numpy, then rolled forward."""
    n = 3 if acc else 2
    dim = 4 * n
    ip, is_, iv = params["initial_pos_std"], params["initial_size_std"], params["initial_vel_std"]
    qp, qs, qv, qsv = (params[k] for k in ("process_pos_std", "process_size_std", "process_vel_std",
                                           "process_size_vel_std"))
    rp, rs = params["measurement_pos_std"], params["measurement_size_std"]
    init = [ip, ip, is_, is_, iv, iv, iv, iv]
    q = [qp, qp, qs, qs, qv, qv, qsv, qsv]
    if acc:
        init += [params["initial_acc_std"]] * 4
        q += [params["process_acc_std"]] * 4

    def F(dt):
        m = np.eye(dim)
        m[:4, 4:8] = dt * np.eye(4)
        if acc:
            m[4:8, 8:12] = dt * np.eye(4)
            m[:4, 8:12] = 0.5 * dt * dt * np.eye(4)
        return m

    def Q(dt):
        s = np.ones(dim)
        s[:4] = dt
        return np.diag((np.array(q) * s) ** 2)

    Hm = np.zeros((4, dim))
    Hm[:, :4] = np.eye(4)
    R = np.diag(np.array([rp, rp, rs, rs]) ** 2)
    x = np.zeros(dim)
    x[:4] = boxes[0]
    P = np.diag(np.array(init) ** 2)
    for j in range(len(boxes)):
        if j:
            f = F(t_s[j] - t_s[j - 1])
            x = f @ x
            P = f @ P @ f.T + Q(t_s[j] - t_s[j - 1])
        S = Hm @ P @ Hm.T + R
        K = P @ Hm.T @ np.linalg.inv(S)
        x = x + K @ (boxes[j] - Hm @ x)
        A = np.eye(dim) - K @ Hm
        P = A @ P @ A.T + K @ R @ K.T
        x[:4] = np.clip(x[:4], 0, 1)
    out, prev = [], t_s[-1]
    for t in future_t_s:
        x = F(t - prev) @ x
        prev = t
        x[:4] = np.clip(x[:4], 0, 1)
        out.append(x[:4].copy())
    return np.array(out)


def last_four_reference(boxes, t_s, future_t_s):
    slopes = [np.polyfit(t_s[-4:], boxes[-4:, c], 1)[0] for c in range(4)]
    return np.array([boxes[-1] + np.array(slopes) * (t - t_s[-1]) for t in future_t_s])


def iou_reference(a, b):
    """IoU of two (cx, cy, w, h) boxes in px."""
    ax1, ax2 = a[0] - max(a[2], 0) / 2, a[0] + max(a[2], 0) / 2
    ay1, ay2 = a[1] - max(a[3], 0) / 2, a[1] + max(a[3], 0) / 2
    bx1, bx2 = b[0] - b[2] / 2, b[0] + b[2] / 2
    by1, by2 = b[1] - b[3] / 2, b[1] + b[3] / 2
    iw = max(0.0, min(ax2, bx2) - max(ax1, bx1))
    ih = max(0.0, min(ay2, by2) - max(ay1, by1))
    inter = iw * ih
    union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter
    return inter / union if union > 0 else 0.0


def metrics_reference(pred, true, width=W, height=H):
    """ADE/FDE (box, centre) px of a width × height sensor and mIoU by loops over windows and steps."""
    scale = np.array([width, height, width, height])
    c_err, b_err, ious, c_fin, b_fin = [], [], [], [], []
    for p, t in zip(pred, true):
        p, t = p * scale, t * scale
        for k in range(len(p)):
            c_err.append(np.hypot(*(p[k, :2] - t[k, :2])))
            b_err.append(np.sqrt(((p[k] - t[k]) ** 2).sum()))
            ious.append(iou_reference(p[k], t[k]))
        c_fin.append(c_err[-1])
        b_fin.append(b_err[-1])
    return {"ade_bb_px": np.mean(b_err), "fde_bb_px": np.mean(b_fin), "ade_center_px": np.mean(c_err),
            "fde_center_px": np.mean(c_fin), "miou": np.mean(ious)}


def anti_uav_windows(path, fps=25.0, width=640.0, height=512.0, history=13, future=20):
    """Windows straight from an Anti-UAV410 file (line k: frame k−1, ``x,y,w,h``, zero size: not
    visible): runs of consecutive visible frames, boxes normalized by the sensor, times frame / fps."""
    rows = []
    for k, line in enumerate(open(path)):
        x, y, w, h = map(float, line.split(",")[:4])
        rows.append(None if w <= 0 or h <= 0 else (k / fps, (x + w / 2) / width, (y + h / 2) / height, w / width,
                                                   h / height))
    windows, run = [], []
    for row in rows + [None]:
        if row is None:
            windows += _run_windows(run, history, future)
            run = []
        else:
            run.append(row)
    return windows
