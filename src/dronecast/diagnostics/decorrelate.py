"""Greedy decorrelation (docs/protocol.md, Greedy decorrelation; the paper's "Greedy Decorrelation").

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

import numba
import numpy as np

from dronecast.configs import DecorrelationConfig
from dronecast.errors import DronecastError


@numba.njit(cache=True)
def _score(count, total, products, w, n_feat, alpha, beta, ridge):
    """Score of the subset whose statistics are ``total - w`` and ``products - w wᵀ`` over ``count``
    windows (features first, then targets; ``w`` = 0 scores the statistics as they are).

    Plain loops and a 6×6 Cholesky factorization: numba's ``np.linalg`` and ``@`` need scipy's
    BLAS at run time, and at this size loops are faster than a library call."""
    d = total.shape[0]
    n_tgt = d - n_feat
    mean = np.empty(d)
    for k in range(d):
        mean[k] = (total[k] - w[k]) / count
    cov = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            cov[i, j] = (products[i, j] - w[i] * w[j]) / count - mean[i] * mean[j]
    std = np.empty(d)
    for k in range(d):
        std[k] = np.sqrt(cov[k, k]) if cov[k, k] > 0 else 0.0
    # Cholesky factor L of the ridge Gram matrix of the subset-standardized features
    chol = np.zeros((n_feat, n_feat))
    for i in range(n_feat):
        for j in range(i + 1):
            g = count * cov[i, j] / (std[i] * std[j]) if std[i] > 0 and std[j] > 0 else 0.0
            if i == j:
                g += ridge
            for k in range(j):
                g -= chol[i, k] * chol[j, k]
            chol[i, j] = np.sqrt(g) if i == j else g / chol[j, j]
    rho_sum = 0.0
    r2_sum = 0.0
    half = np.empty(n_feat)
    sol = np.empty(n_feat)
    for t in range(n_tgt):
        ty = n_feat + t
        for f in range(n_feat):
            if std[f] > 0 and std[ty] > 0:
                rho_sum += abs(cov[f, ty] / (std[f] * std[ty]))
        ss_tot = count * cov[ty, ty]
        if ss_tot <= 0:
            continue
        for i in range(n_feat):  # L half = rhs, then Lᵀ sol = half
            acc = count * cov[i, ty] / std[i] if std[i] > 0 else 0.0
            for k in range(i):
                acc -= chol[i, k] * half[k]
            half[i] = acc / chol[i, i]
        fit, norm = 0.0, 0.0
        for i in range(n_feat - 1, -1, -1):
            acc = half[i]
            for k in range(i + 1, n_feat):
                acc -= chol[k, i] * sol[k]
            sol[i] = acc / chol[i, i]
            fit += half[i] * half[i]  # solᵀ rhs = ‖half‖²
            norm += sol[i] * sol[i]
        # Σ (y − ȳ − x̃·β)² = ss_tot − βᵀ rhs − λ βᵀβ, since (x̃ᵀx̃ + λI) β = rhs
        r2 = 1.0 - (ss_tot - fit - ridge * norm) / ss_tot
        if r2 > 0:
            r2_sum += r2
    return alpha * rho_sum / (n_feat * n_tgt) + beta * r2_sum / n_tgt


@numba.njit(cache=True)
def greedy_removals(z, n_feat, uniforms, alpha, beta, ridge):
    """Remove one window per row of ``uniforms`` [steps, candidates] from the pool ``z`` [N, D] (pooled-
    standardized features, their first ``n_feat`` columns, then targets), each step the candidate whose
    removal lowers the score most; returns (kept [N − steps] unordered, removed [steps] in order, scores
    [steps + 1], the first the whole pool's)."""
    n, d = z.shape
    total = np.zeros(d)
    products = np.zeros((d, d))
    for r in range(n):
        for i in range(d):
            total[i] += z[r, i]
            for j in range(d):
                products[i, j] += z[r, i] * z[r, j]
    remaining = np.arange(n)
    m = n
    scores = np.empty(uniforms.shape[0] + 1)
    scores[0] = _score(n, total, products, np.zeros(d), n_feat, alpha, beta, ridge)
    removed = np.empty(uniforms.shape[0], dtype=np.int64)
    for step in range(uniforms.shape[0]):
        c = min(uniforms.shape[1], m)
        best, best_pos = np.inf, -1
        for j in range(c):  # partial Fisher–Yates: candidates are remaining[0:c]
            k = j + int(uniforms[step, j] * (m - j))
            remaining[j], remaining[k] = remaining[k], remaining[j]
            s = _score(m - 1, total, products, z[remaining[j]], n_feat, alpha, beta, ridge)
            if s < best:
                best, best_pos = s, j
        w_index = remaining[best_pos]
        for i in range(d):
            total[i] -= z[w_index, i]
            for j in range(d):
                products[i, j] -= z[w_index, i] * z[w_index, j]
        remaining[best_pos] = remaining[m - 1]
        m -= 1
        removed[step] = w_index
        scores[step + 1] = best
    return remaining[:m].copy(), removed, scores


def pooled_standardize(a: np.ndarray) -> np.ndarray:
    """Each column of ``a`` [N, D] minus its mean over the pool, over its population std (ddof 0); a column
    whose std is exactly 0 is only centred (a float constant's std may come out a few ulps above 0)."""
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
    z = np.column_stack([pooled_standardize(np.asarray(features, np.float64)),
                         pooled_standardize(np.asarray(targets, np.float64))])
    kept, _, scores = greedy_removals(z, features.shape[1], removal_uniforms(len(z), config), config.alpha,
                                      config.beta, config.ridge)
    return np.sort(kept), scores


def random_subset(n: int, size: int, seed: int = 0) -> np.ndarray:
    """The reference subset: ``size`` windows drawn uniformly from the same pool (sorted indices)."""
    return np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))
