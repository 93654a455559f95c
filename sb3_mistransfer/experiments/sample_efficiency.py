"""
Sample efficiency on the paper's 1-D LQG transfer setting (mistransfer/LQG1D-v0, Section 6.1): mean +- s.e. of
|theta - K*| after 250/500/1000 target episodes for each estimator over several seeds (each seed draws its own 5
source tasks), and the episodes each needs to reach |theta - K*| < 0.2. A checkpoint past the episode budget
shows "n/a"; with a single seed the standard error is "n/a".

    python -m sb3_mistransfer.experiments.sample_efficiency --seeds 8 --jobs 2
    python -m sb3_mistransfer.experiments.sample_efficiency --seeds 2 --episodes 100 --estimators PDCV GPOMDP
"""

import argparse
import multiprocessing
from collections.abc import Iterator, Sequence

import numpy as np

from sb3_mistransfer.experiments.lqg import RunResult, paper_sources, run
from sb3_mistransfer.mis_gpomdp.config import normalize_estimator

ESTIMATORS = ("PDCV", "CV", "PD-MIS", "MIS", "PD-IS", "IS", "GPOMDP")
CHECKPOINTS = (250, 500, 1000)
TOLERANCE = 0.2


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default in its help."""


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _estimator(text: str) -> str:
    try:
        return normalize_estimator(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _one(job: tuple[str, int, int]) -> RunResult:
    estimator, seed, episodes = job
    return run(estimator, seed, episodes, sources=paper_sources(seed=seed))


def _progress(results: Iterator[RunResult], total: int, show: bool) -> list[RunResult]:
    """Collect ``results``, with a progress bar over runs when ``show`` and tqdm is installed."""
    if show:
        try:
            from tqdm import tqdm
        except ImportError:
            show = False
        else:
            return list(tqdm(results, total=total, desc="runs", unit="run"))
    return list(results)


def run_all(
    estimators: Sequence[str], seeds: Sequence[int], episodes: int, jobs: int = 1, progress: bool = False
) -> dict[str, list[RunResult]]:
    """
    :param estimators: estimator names
    :param seeds: run seeds (also the source seeds)
    :param episodes: target-episode budget per run
    :param jobs: worker processes
    :param progress: show a progress bar over runs (needs tqdm)
    :return: results per estimator
    """
    work = [(estimator, seed, episodes) for estimator in estimators for seed in seeds]
    if jobs > 1:
        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            results = _progress(pool.imap(_one, work), len(work), progress)
    else:
        results = _progress(map(_one, work), len(work), progress)
    out: dict[str, list[RunResult]] = {name: [] for name in estimators}
    for (estimator, _, _), result in zip(work, results, strict=True):
        out[estimator].append(result)
    return out


def summary(results: Sequence[RunResult], n_episodes: int) -> tuple[float, float]:
    """:return: mean and standard error of the distance after ``n_episodes`` (s.e. NaN for a single run)."""
    values = np.array([r.distance_at(n_episodes) for r in results])
    se = float(values.std(ddof=1) / np.sqrt(values.shape[0])) if values.shape[0] > 1 else float("nan")
    return float(values.mean()), se


def _cell(runs: Sequence[RunResult], checkpoint: int, budget: int | None) -> str:
    if budget is not None and checkpoint > budget:
        return "n/a"  # past the episode budget: the runs never got there
    mean, se = summary(runs, checkpoint)
    return f"{mean:.3f} ± {se:.3f}" if np.isfinite(se) else f"{mean:.3f} ± n/a"


def table(results: dict[str, list[RunResult]], checkpoints: Sequence[int] = CHECKPOINTS, budget: int | None = None) -> str:
    """
    :param results: runs per estimator
    :param checkpoints: target-episode counts of the columns
    :param budget: the runs' episode budget: later checkpoints show "n/a"
    :return: a markdown table of mean +- s.e. distances and episodes to reach the tolerance
    """
    header = "| estimator | " + " | ".join(f"{c} episodes" for c in checkpoints) + f" | episodes to < {TOLERANCE} |"
    lines = [header, "|" + "---|" * (len(checkpoints) + 2)]
    for name, runs in results.items():
        cells = [_cell(runs, c, budget) for c in checkpoints]
        reached = [r.episodes_to_reach(TOLERANCE) for r in runs]
        hits = [v for v in reached if v is not None]
        if len(hits) == len(runs):
            reach = f"{np.mean(hits):.0f} (mean)"
        elif hits:
            reach = f"{len(hits)}/{len(runs)} runs, mean {np.mean(hits):.0f}"
        else:
            reach = "not within the budget"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {reach} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command-line arguments
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--seeds", type=_positive, default=8, help="runs per estimator (seeds 0 .. SEEDS-1)")
    parser.add_argument("--episodes", type=_positive, default=max(CHECKPOINTS), help="target-episode budget per run")
    parser.add_argument("--estimators", nargs="+", type=_estimator, default=list(ESTIMATORS), help="estimators to compare")
    parser.add_argument("--jobs", type=_positive, default=1, help="worker processes")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar over runs")
    args = parser.parse_args(argv)
    results = run_all(args.estimators, list(range(args.seeds)), args.episodes, args.jobs, progress=not args.no_progress)
    # the budget gets its own column when it is not a checkpoint; later checkpoints show "n/a"
    checkpoints = sorted(set(CHECKPOINTS) | {args.episodes})
    print(table(results, checkpoints=checkpoints, budget=args.episodes))


if __name__ == "__main__":
    main()
