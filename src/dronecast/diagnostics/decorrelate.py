"""Greedy decorrelation (SPEC §6; the paper's "Greedy Decorrelation").

score(S) = α·mean|corr(X_S, Y_S)| + β·mean(max(R², 0)) for the prior features X and fitted
accelerations Y of a window subset S, with R² the ridge fit of :func:`predictability`. Starting from
the whole pool, each step draws ``candidates`` windows of S and removes the one whose removal
lowers the score most, until ``keep_fraction`` of the pool is left.

The score is computed from the sufficient statistics of S (count, sums and the 8×8 matrix of
products of the pooled-standardized features and targets), so removing a window is a rank-one
downdate and a candidate costs a 6×6 solve, not a pass over S. Candidates are drawn by a partial
Fisher–Yates shuffle of the remaining windows, driven by pre-drawn uniforms, so the procedure is
reproducible (and replayable by a slow reference) for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from dronecast.errors import DronecastError


@dataclass(frozen=True)
class DecorrelationConfig:
    keep_fraction: float = 0.5
    candidates: int = 64
    alpha: float = 1.0
    beta: float = 1.0
    ridge: float = 1e-3
    seed: int = 0


@numba.njit(cache=True)
def _score(n, total, products, n_feat, alpha, beta, ridge):
    """Score from the count, sums [D] and products [D,D] of a subset (features first, then targets)."""
    d = total.shape[0]
    mean = total / n
    cov = products / n - np.outer(mean, mean)
    std = np.zeros(d)
    for k in range(d):
        std[k] = np.sqrt(cov[k, k]) if cov[k, k] > 0 else 0.0
    n_tgt = d - n_feat
    rho_sum = 0.0
    gram = np.zeros((n_feat, n_feat))
    for i in range(n_feat):
        for j in range(n_feat):
            if std[i] > 0 and std[j] > 0:
                gram[i, j] = n * cov[i, j] / (std[i] * std[j])
        gram[i, i] += ridge
    r2_sum = 0.0
    for t in range(n_tgt):
        ty = n_feat + t
        rhs = np.zeros(n_feat)
        for f in range(n_feat):
            if std[f] > 0 and std[ty] > 0:
                rho_sum += abs(cov[f, ty] / (std[f] * std[ty]))
            if std[f] > 0:
                rhs[f] = n * cov[f, ty] / std[f]
        ss_tot = n * cov[ty, ty]
        if ss_tot > 0:
            sol = np.linalg.solve(gram, rhs)  # ridge weights on the subset-standardized features
            # Σ (y − ȳ − x̃·β)² with x̃ᵀx̃ = gram − λI
            ss_res = ss_tot - 2 * np.dot(sol, rhs) + np.dot(sol, gram @ sol) - ridge * np.dot(sol, sol)
            r2 = 1.0 - ss_res / ss_tot
            if r2 > 0:
                r2_sum += r2
    return alpha * rho_sum / (n_feat * n_tgt) + beta * r2_sum / n_tgt


@numba.njit(cache=True)
def _greedy(z, n_feat, uniforms, alpha, beta, ridge):
    """Remove one window per row of ``uniforms``; returns (kept, removed in order, scores)."""
    n = z.shape[0]
    total = z.sum(0)
    products = z.T @ z
    remaining = np.arange(n)
    m = n
    scores = np.empty(uniforms.shape[0] + 1)
    scores[0] = _score(n, total, products, n_feat, alpha, beta, ridge)
    removed = np.empty(uniforms.shape[0], dtype=np.int64)
    for step in range(uniforms.shape[0]):
        c = min(uniforms.shape[1], m)
        best, best_pos = np.inf, -1
        for j in range(c):  # partial Fisher–Yates: candidates are remaining[0:c]
            k = j + int(uniforms[step, j] * (m - j))
            remaining[j], remaining[k] = remaining[k], remaining[j]
            w = z[remaining[j]]
            s = _score(m - 1, total - w, products - np.outer(w, w), n_feat, alpha, beta, ridge)
            if s < best:
                best, best_pos = s, j
        w_index = remaining[best_pos]
        w = z[w_index]
        total = total - w
        products = products - np.outer(w, w)
        remaining[best_pos] = remaining[m - 1]
        m -= 1
        removed[step] = w_index
        scores[step + 1] = best
    return remaining[:m].copy(), removed, scores


def _pooled_standardize(a: np.ndarray) -> np.ndarray:
    std = a.std(0)
    return (a - a.mean(0)) / np.where(std > 0, std, 1.0)


def removal_uniforms(n: int, config: DecorrelationConfig) -> np.ndarray:
    """The uniforms [steps, candidates] that drive the candidate draws for a pool of ``n`` windows."""
    keep = keep_count(n, config)
    return np.random.default_rng(config.seed).random((n - keep, config.candidates))


def keep_count(n: int, config: DecorrelationConfig) -> int:
    if not 0 < config.keep_fraction <= 1:
        raise DronecastError(f"keep fraction must be in (0, 1], got {config.keep_fraction}")
    keep = round(config.keep_fraction * n)
    if keep < 2 or n < 3:
        raise DronecastError(f"a pool of {n} windows is too small to keep {config.keep_fraction:g} of it "
                             "(at least 2 windows must remain)")
    return keep


def greedy_decorrelate(
    features: np.ndarray, targets: np.ndarray, config: DecorrelationConfig = DecorrelationConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the windows kept (sorted) and the score after each step ([steps + 1], the first
    being the whole pool's)."""
    if len(features) != len(targets):
        raise DronecastError(f"{len(features)} feature rows for {len(targets)} target rows")
    z = np.column_stack([_pooled_standardize(np.asarray(features, np.float64)),
                         _pooled_standardize(np.asarray(targets, np.float64))])
    kept, _, scores = _greedy(z, features.shape[1], removal_uniforms(len(z), config), config.alpha, config.beta,
                              config.ridge)
    return np.sort(kept), scores


def random_subset(n: int, size: int, seed: int = 0) -> np.ndarray:
    """The reference subset: ``size`` windows drawn uniformly from the same pool (sorted indices)."""
    return np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))
