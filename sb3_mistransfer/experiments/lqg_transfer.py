"""
Main job: a short PDCV transfer run on the 1-D LQG (the paper's setting, Section 6.1), compared on the same budget
with GPOMDP as the paper runs it (batches of 10) and with GPOMDP taking as many gradient steps as PDCV (batches of
``n_min`` = 5, the fair control), then PDCV taking several steps per batch on all stored data (``offline_steps``:
at most 20 while the ESS stays above ``ess_min``, and ``"auto"``, the trust-bound line search). It prints the
transfer metrics of every run's learning curve of |theta - K*| (area, episodes until within 0.15 for good, the value
after 10 episodes and at the end) and ends with one line on what transfer bought, computed from them.

    python -m sb3_mistransfer.experiments.lqg_transfer [--episodes 500] [--seed 0] [--estimators PDCV GPOMDP]
"""

import argparse
import math
import time
from collections.abc import Sequence
from typing import Any

from sb3_mistransfer.estimators import NO_TRANSFER_ESTIMATORS
from sb3_mistransfer.experiments.lqg import PAPER_HYPERPARAMETERS, RunResult, optimal_gain, paper_sources, run
from sb3_mistransfer.experiments.metrics import RunMetrics, metric_grid, run_metrics, step_curve


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default in its help."""


#: the offline-step variants of PDCV the main job runs after the paper's learners: (label, offline_steps)
OFFLINE_VARIANTS = (("PDCV, <= 20 offline steps", 20), ("PDCV, offline steps auto", "auto"))


def learners(estimators: list[str], control_batch: int, offline: bool = True) -> list[tuple[str, str, dict[str, Any]]]:
    """
    :param estimators: estimator names, each run with the paper's settings
    :param control_batch: batch of the extra GPOMDP control (0: none)
    :param offline: add PDCV with several steps per batch (:data:`OFFLINE_VARIANTS`)
    :return: (label, estimator, MISGPOMDP overrides) of every run, in order
    """
    runs: list[tuple[str, str, dict[str, Any]]] = []
    for name in estimators:
        label = f"{name} (batch {PAPER_HYPERPARAMETERS['batch_episodes']})" if name.upper() in NO_TRANSFER_ESTIMATORS else name
        runs.append((label, name, {}))
    if control_batch > 0:
        runs.append((f"GPOMDP (batch {control_batch})", "GPOMDP", {"batch_episodes": control_batch}))
    if offline:
        runs += [(label, "PDCV", {"offline_steps": steps}) for label, steps in OFFLINE_VARIANTS]
    return runs


#: the main job's time-to-threshold band and jumpstart point (|theta - K*| starts at 0.515)
THRESHOLD, JUMPSTART = 0.15, 10


def curve_metrics(result: RunResult, episodes: int) -> RunMetrics:
    """:return: the run's transfer metrics on the curve of |theta - K*| over 0 .. ``episodes`` target episodes."""
    grid = metric_grid(episodes)
    curve = step_curve(result.episodes.astype(float), result.distances, grid)
    return run_metrics(grid, curve, (THRESHOLD,), JUMPSTART, higher_is_better=False)


def _episodes(value: float, budget: int) -> str:
    return f"{value:.0f}" if math.isfinite(value) else f"> {budget}"


def transfer_line(rows: Sequence[tuple[str, bool, RunMetrics]], budget: int) -> str:
    """
    :param rows: (label, uses source data, metrics) of every run
    :param budget: target episodes
    :return: one line: what the best transfer run bought over the best run without sources (both by area)
    """
    transfer = [r for r in rows if r[1]]
    others = [r for r in rows if not r[1]]
    if not transfer or not others:
        return "What transfer bought: nothing to compare (no run with sources, or none without)."
    label, _, best = min(transfer, key=lambda r: r[2].area)
    base_label, _, base = min(others, key=lambda r: r[2].area)
    ratio = base.area / best.area if best.area > 0 else math.inf
    t, t_base = best.times[THRESHOLD], base.times[THRESHOLD]
    verb = "bought" if best.area < base.area else "did not buy anything"
    return (
        f"What transfer {verb} (one seed): {label} averages |theta - K*| = {best.area:.3f} over the "
        f"{budget} target episodes against {base.area:.3f} for {base_label}, the best run without sources "
        f"({ratio:.2f}x), and stays within {THRESHOLD} of K* after {_episodes(t, budget)} target episodes against "
        f"{_episodes(t_base, budget)}."
    )


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command-line arguments (default: ``sys.argv``)
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--episodes", type=int, default=500, help="target episodes per run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimators", nargs="+", default=["PDCV", "GPOMDP"])
    parser.add_argument(
        "--control-batch",
        type=int,
        default=int(PAPER_HYPERPARAMETERS["n_min"]),
        help="batch of an extra GPOMDP run with as many gradient steps as the MIS learners (0: none)",
    )
    parser.add_argument("--no-offline", action="store_true", help="leave out the PDCV runs with offline steps")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.control_batch < 0:
        parser.error("--episodes must be positive and --control-batch non-negative")

    k_star = optimal_gain()
    print(f"Target LQG1D (A = B = 1): optimal gain K* = {k_star:.6f}, initial gain theta_0 = -0.1")
    start = time.perf_counter()
    sources = paper_sources(seed=args.seed)
    print(f"Collected sources in {time.perf_counter() - start:.1f} s: {sources}")
    results = []
    runs = learners(args.estimators, args.control_batch, not args.no_offline)
    for label, estimator, overrides in runs:
        print(f"\n{label}: learning on {args.episodes} target episodes")
        start = time.perf_counter()
        result = run(estimator, args.seed, args.episodes, sources=sources, progress_bar=not args.no_progress, **overrides)
        elapsed = time.perf_counter() - start
        results.append((label, result, elapsed))
        print(f"{label}: theta = {result.info['theta']:.4f}, |theta - K*| = {result.distances[-1]:.4f} ({elapsed:.1f} s)")
    print("\nResult after", args.episodes, "target episodes (one seed):")
    width = max(len(label) for label, _, _ in results)
    for label, result, elapsed in results:
        iterations = len(result.episodes) - 1
        print(f"  {label:>{width}}: |theta - K*| = {result.distances[-1]:.4f}   ({iterations} iterations, {elapsed:.1f} s)")
    print(
        f"\nTransfer metrics on the curve of |theta - K*| over 0-{args.episodes} target episodes (lower is better; "
        f"area = mean over the episode counts; time = target episodes until within {THRESHOLD} of K* for good):"
    )
    rows = []
    for (label, result, _), (_, estimator, _) in zip(results, runs, strict=True):
        metrics = curve_metrics(result, args.episodes)
        rows.append((label, estimator.upper() not in NO_TRANSFER_ESTIMATORS, metrics))
        print(
            f"  {label:>{width}}: area {metrics.area:.3f}, within {THRESHOLD} after "
            f"{_episodes(metrics.times[THRESHOLD], args.episodes):>5} episodes, after {JUMPSTART} episodes "
            f"{metrics.jumpstart:.3f}, final {metrics.final:.3f}"
        )
    if args.control_batch > 0:
        print(
            f"\nGPOMDP (batch {args.control_batch}) takes one gradient step per {args.control_batch} episodes, as the "
            "MIS learners do once their ESS is met: comparing with it separates the effect of the source data from "
            "that of taking more steps. One seed is one draw; docs/results.md compares 40 seeds (lqr-transfer)."
        )
    if not args.no_offline:
        print(
            "The offline-step runs take several steps per batch on all stored data (sources and past batches), at the "
            "same step size and on the same episodes budget. At this small step (the paper's SGD 1e-5) one step per "
            "batch is step-limited, so they gain much; docs/results.md (lqr-curves) compares every learner on its whole "
            "learning curve at its own best step size, over several seeds."
        )
    print("\n" + transfer_line(rows, args.episodes))


if __name__ == "__main__":
    main()
