"""
What the dense form of PDCV costs as the policy grows: the control-variate regressions of one gradient, fitted
(a) as ``T * d`` separate problems of ``K' + 1`` columns (``fit_residual_means``, the general solver) and (b) with the
step's shared control-variate columns projected out once per step and fold (``fit_shared_design_residual_means``,
what ``pdcv_gradient`` uses). Both give the same estimate (printed: the largest relative difference); the table
prints each one's time (minimum of ``--repeats``), the ratio, and how each scales with ``d``.

    python benchmarks/dense_control_variates.py [--episodes 200] [--horizon 200] [--repeats 3]
"""

import argparse
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sb3_mistransfer.estimators.control_variates import fit_residual_means, fit_shared_design_residual_means


def timed(function: Callable[[], np.ndarray], repeats: int) -> tuple[float, np.ndarray]:
    """:return: the minimum time of ``repeats`` calls and the last result."""
    best, value = np.inf, np.zeros(0)
    for _ in range(repeats):
        start = time.perf_counter()
        value = function()
        best = min(best, time.perf_counter() - start)
    return best, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    n, horizon, groups = args.episodes, args.horizon, 3
    rng = np.random.default_rng(0)
    component = np.repeat(np.arange(4), n // 4)
    n = component.shape[0]
    alpha = np.bincount(component) / n
    shared = rng.normal(size=(horizon, n, groups))
    print(f"{n} trajectories, T = {horizon}, {groups} control-variate columns, cross-fitted (5 folds)")
    print(f"{'d':>5} {'T*d problems':>13} {'general s':>10} {'shared s':>9} {'ratio':>6} {'max rel. diff':>14}")
    previous: tuple[int, float, float] | None = None
    for dim in (4, 16, 49, 128):
        own = rng.normal(size=(horizon, dim, n))
        targets = own * rng.normal(size=(horizon, 1, n)) + rng.normal(size=(horizon, dim, n))
        design = np.concatenate([np.broadcast_to(shared[:, None], (horizon, dim, n, groups)), own[..., None]], axis=3)
        flat_design = design.reshape(horizon * dim, n, groups + 1)
        general = partial(fit_residual_means, targets.reshape(-1, n), flat_design, component, alpha)
        shared_fit = partial(fit_shared_design_residual_means, targets, shared, own, component, alpha)
        general_time, general_value = timed(general, args.repeats)
        shared_time, fitted = timed(shared_fit, args.repeats)
        difference = np.max(np.abs(fitted.ravel() - general_value) / np.maximum(np.abs(general_value), 1e-300))
        print(
            f"{dim:>5} {horizon * dim:>13} {general_time:>10.3f} {shared_time:>9.3f} "
            f"{general_time / shared_time:>6.1f} {difference:>14.1e}"
        )
        if previous is not None:
            d0, g0, s0 = previous
            print(f"      x{dim / d0:.1f} coordinates: general x{general_time / g0:.1f}, shared x{shared_time / s0:.1f}")
        previous = (dim, general_time, shared_time)


if __name__ == "__main__":
    main()
