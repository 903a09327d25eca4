"""Motion-prior diagnostics (docs/protocol.md, Motion-prior diagnostics): how much of a window's
acceleration its anchor position and velocity predict, vectorized over windows.

Per window, c(t) ≈ c0 + v0 (t − t0) + ½ a (t − t0)² is fitted by least squares to the box centres
(px) of history and future; the prior features are [c0x/W − 0.5, c0y/H − 0.5, v0x, v0y,
‖c0/size − 0.5‖₂, ‖v0‖₂] (W×H: the root's sensor, FRED's 1280×720) and the targets a = [ax, ay]
(px/s²). Predictability is the mean |Pearson ρ|
over the 6×2 feature/target pairs and the ridge-linear R² (λ = 1e-3 on standardized features,
with intercept) per target, averaged as mean(max(R², 0)).
"""

from __future__ import annotations

import numpy as np

from dronecast.datasets.root import FRED_SENSOR_PX
from dronecast.windows import Windows


def fit_constant_acceleration(windows: Windows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares c0 [N,2] (px), v0 [N,2] (px/s), a [N,2] (px/s²) of every window's centres, in
    pixels of the windows' sensor."""
    t = np.concatenate([windows.history_t_s, windows.future_t_s], 1)  # relative to t0
    centers = np.concatenate([windows.history_boxes[..., :2], windows.future_boxes[..., :2]], 1) * np.array(
        windows.frame.sensor_px, dtype=np.float64)
    return quadratic_fit(t, centers)


def quadratic_fit(t_s: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row, the least-squares p0 + v·t + ½a·t² through ``points`` [N,K,D] at times ``t_s`` [N,K]:
    (p0, v, a), each [N,D]."""
    design = np.stack([np.ones_like(t_s), t_s, 0.5 * t_s * t_s], -1)  # [N, K, 3]
    if len(t_s) and (t_s == t_s[:1]).all():  # one time grid: one pseudo-inverse for all rows
        coef = np.einsum("jk,nkc->njc", np.linalg.pinv(design[0]), points)
    else:
        gram = np.einsum("nkj,nki->nji", design, design)
        coef = np.linalg.solve(gram, np.einsum("nkj,nkc->njc", design, points))
    return coef[:, 0], coef[:, 1], coef[:, 2]


def prior_features(c0_px: np.ndarray, v0_px_s: np.ndarray, sensor_px: tuple[int, int] = FRED_SENSOR_PX) -> np.ndarray:
    """[N,6] features of the anchor position and velocity on a ``sensor_px`` (W, H) frame."""
    centred = c0_px / np.array(sensor_px, dtype=np.float64) - 0.5
    return np.column_stack([centred, v0_px_s, np.linalg.norm(centred, axis=1), np.linalg.norm(v0_px_s, axis=1)])


def predictability(features: np.ndarray, targets: np.ndarray, ridge: float = 1e-3) -> dict[str, float | list]:
    """Mean |ρ| over feature/target pairs and ridge R² per target (and their mean of max(R², 0))."""
    x = _standardize(features)
    y = targets - targets.mean(0)
    n = len(x)
    y_std = y.std(0)
    rho = (x.T @ y) / n / np.where(y_std > 0, y_std, np.inf)  # x has unit variance
    design = np.column_stack([x, np.ones(n)])
    penalty = ridge * np.eye(design.shape[1])
    penalty[-1, -1] = 0.0  # the intercept is not shrunk
    beta = np.linalg.solve(design.T @ design + penalty, design.T @ targets)
    residual = targets - design @ beta
    ss_tot = ((targets - targets.mean(0)) ** 2).sum(0)
    r2 = 1.0 - (residual**2).sum(0) / np.where(ss_tot > 0, ss_tot, np.inf)
    return {"mean_abs_rho": float(np.abs(rho).mean()), "r2": r2.tolist(),
            "mean_r2": float(np.maximum(r2, 0.0).mean())}


def _standardize(a: np.ndarray) -> np.ndarray:
    std = a.std(0)
    return (a - a.mean(0)) / np.where(std > 0, std, 1.0)


def window_predictability(windows: Windows) -> dict[str, float | list]:
    """:func:`predictability` of the prior features for the fitted accelerations of ``windows``."""
    c0, v0, acc = fit_constant_acceleration(windows)
    return predictability(prior_features(c0, v0, windows.frame.sensor_px), acc)
