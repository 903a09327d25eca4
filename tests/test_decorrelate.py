from __future__ import annotations

import numpy as np
import pytest

from dronecast.configs import DecorrelationConfig
from dronecast.diagnostics.decorrelate import (
    greedy_decorrelate,
    greedy_removals,
    pooled_standardize,
    random_subset,
    removal_uniforms,
)
from dronecast.diagnostics.motion_prior import predictability
from dronecast.errors import DronecastError


def direct_score(x, y, cfg):
    p = predictability(x, y, cfg.ridge)
    return cfg.alpha * p["mean_abs_rho"] + cfg.beta * p["mean_r2"]


def direct_greedy(x, y, cfg):
    """The same procedure, recomputing every candidate's score from its whole subset."""
    uniforms = removal_uniforms(len(x), cfg)
    remaining = list(range(len(x)))
    removed, scores = [], [direct_score(x, y, cfg)]
    for u in uniforms:
        m = len(remaining)
        c = min(len(u), m)
        best, best_pos = np.inf, -1
        for j in range(c):
            k = j + int(u[j] * (m - j))
            remaining[j], remaining[k] = remaining[k], remaining[j]
            subset = [r for q, r in enumerate(remaining) if q != j]
            s = direct_score(x[subset], y[subset], cfg)
            if s < best:
                best, best_pos = s, j
        removed.append(remaining[best_pos])
        remaining[best_pos] = remaining[-1]
        remaining.pop()
        scores.append(best)
    return sorted(remaining), removed, scores


@pytest.mark.parametrize("seed", [0, 1])
def test_downdates_make_the_same_choices_as_direct_recomputation(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(60, 6)) * [1, 2, 30, 40, 0.1, 50]
    y = np.column_stack([0.5 * x[:, 0] + rng.normal(size=60), 0.02 * x[:, 3] + rng.normal(size=60)])
    cfg = DecorrelationConfig(candidates=8, seed=seed)
    kept, scores = greedy_decorrelate(x, y, cfg)
    ref_kept, ref_removed, ref_scores = direct_greedy(x, y, cfg)
    assert kept.tolist() == ref_kept
    np.testing.assert_allclose(scores, ref_scores, rtol=1e-9, atol=1e-12)
    z = np.column_stack([pooled_standardize(x), pooled_standardize(y)])
    _, removed, _ = greedy_removals(z, 6, removal_uniforms(60, cfg), 1.0, 1.0, 1e-3)
    assert removed.tolist() == ref_removed
    assert scores[-1] < scores[0]


def test_score_falls_by_an_order_of_magnitude_on_fred_like_data():
    rng = np.random.default_rng(3)
    n = 4000
    x = rng.normal(size=(n, 6))
    y = np.column_stack([-0.6 * x[:, 0] + rng.normal(size=n), -0.5 * x[:, 1] + rng.normal(size=n)])
    kept, scores = greedy_decorrelate(x, y, DecorrelationConfig())
    assert len(kept) == n // 2 and len(np.unique(kept)) == n // 2
    assert scores[-1] < scores[0] / 10
    ref = random_subset(n, n // 2, seed=1)
    assert direct_score(x[ref], y[ref], DecorrelationConfig()) > 5 * scores[-1]


def test_pool_too_small_and_bad_fraction():
    with pytest.raises(DronecastError, match="too small"):
        greedy_decorrelate(np.zeros((2, 6)), np.zeros((2, 2)), DecorrelationConfig(keep_fraction=0.5))
    with pytest.raises(DronecastError, match=r"keep fraction must be in \(0, 1\]"):
        greedy_decorrelate(np.zeros((30, 6)), np.zeros((30, 2)), DecorrelationConfig(keep_fraction=1.5))


def test_decorrelate_analyze_and_train_on_a_subset(tmp_path):
    import json

    from dronecast.cli import main
    from helpers import synthetic_fred

    root = synthetic_fred(tmp_path / "fred", recordings=6, duration_s=15.0, seed=9, events=False)
    subsets = tmp_path / "subsets"
    for part in ("train", "test"):
        assert main(["decorrelate", "--data", str(root), "--split", part, "--out", str(subsets / part),
                     "--candidates", "16"]) == 0
    stats = json.loads((subsets / "train" / "stats.json").read_text())
    assert stats["score_after"] < stats["score_before"]
    subset = json.loads((subsets / "train" / "decorrelated.json").read_text())
    assert subset["part"] == "train" and len(subset["windows"]) > 10
    assert main(["analyze", "--data", str(root), "--subsets", str(subsets), "--out", str(tmp_path / "an")]) == 0
    table = (tmp_path / "an" / "table2.md").read_text()
    assert "| train |" in table and "→" in table
    assert (tmp_path / "an" / "acceleration_by_position_train.png").stat().st_size > 10_000
    run = tmp_path / "run"
    assert main(["train", "--model", "linear", "--data", str(root), "--out", str(run), "--epochs", "1",
                 "--subset", str(subsets / "train" / "decorrelated.json")]) == 0
    assert main(["evaluate", str(run), "--subset", str(subsets / "test" / "decorrelated.json"),
                 "--json", str(tmp_path / "e.json")]) == 0
    n_test = json.loads((tmp_path / "e.json").read_text())["0.8"]["linear"]["windows"]
    assert n_test == len(json.loads((subsets / "test" / "decorrelated.json").read_text())["windows"])
    # a subset of the test part cannot select training windows
    assert main(["train", "--model", "linear", "--data", str(root), "--out", str(tmp_path / "bad"), "--epochs", "1",
                 "--subset", str(subsets / "test" / "decorrelated.json")]) == 2


def test_runs_without_scipy(tmp_path):
    """numba's np.linalg and @ load scipy's BLAS at run time; scipy is not a dependency of dronecast."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['scipy'] = None\n"
            "import numpy as np\n"
            "from dronecast.diagnostics.decorrelate import greedy_decorrelate\n"
            "rng = np.random.default_rng(0); x = rng.normal(size=(50, 6)); y = x[:, :2] + rng.normal(size=(50, 2))\n"
            "kept, scores = greedy_decorrelate(x, y)\n"
            "print(len(kept), scores[-1] < scores[0])\n")
    env = {**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path)}  # compile afresh, no cached code
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["25", "True"]
