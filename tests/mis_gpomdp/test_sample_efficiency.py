"""
Slow: sample efficiency on the paper's 1-D LQG transfer setting (5 random source tasks per seed, paper
hyper-parameters, 12 seeds, 500 target episodes). Run with ``python -m pytest -m slow``.
"""

import numpy as np
import pytest

from sb3_mistransfer.experiments.sample_efficiency import run_all, table

SEEDS = list(range(12))
BUDGET = 500


@pytest.fixture(scope="module")
def results():  # type: ignore[no-untyped-def]
    out = run_all(["PDCV", "MIS", "PD-MIS", "GPOMDP"], SEEDS, BUDGET, jobs=2)
    print("\n" + table(out, checkpoints=(250, 500)))
    return out


def distances(runs, n_episodes: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array([r.distance_at(n_episodes) for r in runs])


def gap(better: np.ndarray, worse: np.ndarray) -> tuple[float, float]:
    """Mean and standard error of the difference of two independent samples of runs."""
    diff = float(better.mean() - worse.mean())
    se = float(np.sqrt(better.var(ddof=1) / better.shape[0] + worse.var(ddof=1) / worse.shape[0]))
    return diff, se


@pytest.mark.slow
def test_pdcv_is_clearly_better_than_gpomdp_after_500_episodes(results) -> None:  # type: ignore[no-untyped-def]
    diff, se = gap(distances(results["PDCV"], BUDGET), distances(results["GPOMDP"], BUDGET))
    assert diff + 3.0 * se < 0.0, f"PDCV - GPOMDP distance after {BUDGET} episodes: {diff:.3f} +- {se:.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["MIS", "PD-MIS"])
def test_mis_is_not_worse_than_gpomdp_per_episode(results, estimator: str) -> None:  # type: ignore[no-untyped-def]
    for n_episodes in (250, BUDGET):
        diff, se = gap(distances(results[estimator], n_episodes), distances(results["GPOMDP"], n_episodes))
        assert diff < 2.0 * se, f"{estimator} - GPOMDP after {n_episodes} episodes: {diff:.3f} +- {se:.3f}"
