"""The orderings our own LQR measurements support (slow: 40 runs of 500 target episodes)."""

from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments.report import diverged
from sb3_mistransfer.experiments.results import load_results, value_at
from sb3_mistransfer.experiments.runner import run_scenario

SEEDS = 8
VARIANTS = ("pdcv@sgd-1e-04", "pdcv@sgd-3e-04", "gpomdp-5@sgd-1e-04", "gpomdp-5@sgd-3e-04", "mis@sgd-1e-04")


@pytest.mark.slow
def test_control_variates_keep_larger_steps_stable(tmp_path: Path) -> None:
    """
    At step sizes above the paper's, PDCV with the paper's random sources stays stable where GPOMDP with the same
    number of gradient steps (batch n_min = 5) and MIS without control variates diverge, and its final distance
    spreads less. What is *not* asserted, because our runs do not support it: that PDCV beats GPOMDP at the paper's
    step size (1e-5), or at each one's best step size.

    Measured with ``python -m sb3_mistransfer.experiments run lqr-step-sizes --seeds 8 --variants pdcv@sgd-1e-04
    pdcv@sgd-3e-04 gpomdp-5@sgd-1e-04 gpomdp-5@sgd-3e-04 mis@sgd-1e-04`` (the seeds of this test; 500 target
    episodes; final |theta - K*| per seed; diverged = ended more than twice as far from K* as theta_0 = -0.1, i.e.
    above 1.03):

    - SGD 3e-4: GPOMDP (batch 5) 0.004 ... 5.73, mean 1.73 ± 1.9 (Student-t 95%), 2/8 diverged (5.16, 5.73);
      PDCV 0.012 ... 0.771, mean 0.189 ± 0.23, 0/8 diverged.
    - SGD 1e-4: MIS 0.074 ... 86.6, 2/8 diverged (86.6, 39.3); PDCV 0.050 ... 0.151, mean 0.094 ± 0.028,
      s.d. 0.034, 0/8 diverged; GPOMDP (batch 5) 0.027 ... 0.278, mean 0.113 ± 0.077, s.d. 0.092.
    - Not asserted: best step sizes PDCV 1e-4 (0.094 ± 0.028) vs GPOMDP (batch 5) 1e-4 (0.113 ± 0.077), and at
      3e-5 PDCV 0.170 ± 0.020 vs GPOMDP (batch 5) 0.121 ± 0.065 -- no significant difference either way.
    """
    cache = tmp_path / "cache"
    summary = run_scenario(
        "lqr-step-sizes", tmp_path / "results", seeds=SEEDS, variants=list(VARIANTS), cache_dir=cache, progress=False
    )
    assert summary.ok, summary.failed
    _, runs = load_results(tmp_path / "results")
    final = {key: np.array([value_at(r, "distance", 500) for r in runs[key]]) for key in VARIANTS}
    divergences = {key: sum(diverged(r) for r in runs[key]) for key in VARIANTS}
    assert all(len(values) == SEEDS for values in final.values())
    # Larger steps: GPOMDP with batch n_min and MIS diverge in some runs, PDCV in none.
    assert divergences["gpomdp-5@sgd-3e-04"] >= 1 and divergences["mis@sgd-1e-04"] >= 1
    assert divergences["pdcv@sgd-3e-04"] == 0 and divergences["pdcv@sgd-1e-04"] == 0
    assert final["pdcv@sgd-3e-04"].mean() < final["gpomdp-5@sgd-3e-04"].mean()
    # Same step size, same number of gradient steps: PDCV's final distance spreads less than GPOMDP's.
    assert final["pdcv@sgd-1e-04"].std(ddof=1) < final["gpomdp-5@sgd-1e-04"].std(ddof=1)
