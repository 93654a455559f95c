"""The orderings our own LQR measurements support (slow: 32 runs of 500 target episodes)."""

from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments.report import diverged
from sb3_mistransfer.experiments.results import load_results, value_at
from sb3_mistransfer.experiments.runner import run_scenario

SEEDS = 8
VARIANTS = ("pdcv@sgd-1e-04", "pdcv@sgd-3e-04", "gpomdp-5@sgd-3e-04", "mis@sgd-1e-04")


@pytest.mark.slow
def test_control_variates_keep_larger_steps_stable(tmp_path: Path) -> None:
    """
    At step sizes above the paper's, PDCV with the paper's random sources stays stable where GPOMDP with the same
    number of gradient steps (batch n_min = 5) diverges, and it ends closer to K* than MIS (no control variates)
    at the same step. What is *not* asserted, because our runs do not support it: that PDCV beats GPOMDP at the
    paper's step size (1e-5), or at each one's best step size.

    Measured with ``python -m sb3_mistransfer.experiments run lqr-step-sizes --seeds 8 --variants pdcv@sgd-1e-04
    pdcv@sgd-3e-04 gpomdp-5@sgd-1e-04 gpomdp-5@sgd-3e-04 mis@sgd-1e-04`` (the seeds of this test; 500 target
    episodes; final |theta - K*| per seed; diverged = ended more than twice as far from K* as theta_0 = -0.1, i.e.
    above 1.03), twice: (a) with per-episode source collection, (b) with the batched ``collect_dataset`` (other
    source data for the same seeds; GPOMDP, which uses no sources, is unchanged):

    - SGD 3e-4: GPOMDP (batch 5) 0.004 ... 5.73, mean 1.73, 2/8 diverged (5.16, 5.73), in (a) and (b);
      PDCV (a) 0.012 ... 0.771, mean 0.189; (b) 0.010 ... 0.116, mean 0.058; 0/8 diverged in both.
    - SGD 1e-4: MIS (a) 0.074 ... 86.6, mean 15.9, 2/8 diverged; (b) 0.193 ... 0.758, mean 0.442, 0/8 diverged;
      PDCV (a) 0.050 ... 0.151, mean 0.094; (b) 0.020 ... 0.182, mean 0.105; 0/8 diverged in both.
    - Not asserted: MIS diverging (2/8 in (a), 0/8 in (b)); PDCV's final distance spreading less than GPOMDP's at
      1e-4 (s.d. 0.034 and 0.063 against 0.092: not significant with 8 seeds); best step sizes, PDCV 1e-4 (0.094)
      against GPOMDP (batch 5) 1e-4 (0.113 ± 0.077), and 3e-5: PDCV 0.170 ± 0.020 against GPOMDP 0.121 ± 0.065
      in (a) -- no significant difference either way.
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
    # SGD 3e-4: GPOMDP with batch n_min diverges in some runs, PDCV in none, and PDCV ends closer on average.
    assert divergences["gpomdp-5@sgd-3e-04"] >= 1 and divergences["pdcv@sgd-3e-04"] == 0
    assert final["pdcv@sgd-3e-04"].mean() < final["gpomdp-5@sgd-3e-04"].mean()
    # SGD 1e-4, the same sources and steps: the control variates end closer to K* than plain MIS.
    assert divergences["pdcv@sgd-1e-04"] == 0
    assert final["pdcv@sgd-1e-04"].mean() < final["mis@sgd-1e-04"].mean()
