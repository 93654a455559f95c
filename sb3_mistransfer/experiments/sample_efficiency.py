"""
Sample efficiency on the paper's LQR transfer setting: mean +- s.e. of |theta - K*| after 250/500/1000 target
episodes for each estimator over several seeds (each seed draws its own 5 source tasks), and the episodes each
needs to reach |theta - K*| < 0.2.

    python -m sb3_mistransfer.experiments.sample_efficiency --seeds 8 --jobs 2
"""

import argparse
import multiprocessing
from collections.abc import Sequence

import numpy as np

from sb3_mistransfer.experiments.lqg import RunResult, paper_sources, run

ESTIMATORS = ("PDCV", "CV", "PD-MIS", "MIS", "PD-IS", "IS", "GPOMDP")
CHECKPOINTS = (250, 500, 1000)
TOLERANCE = 0.2


def _one(job: tuple[str, int, int]) -> RunResult:
    estimator, seed, episodes = job
    return run(estimator, seed, episodes, sources=paper_sources(seed=seed))


def run_all(estimators: Sequence[str], seeds: Sequence[int], episodes: int, jobs: int = 1) -> dict[str, list[RunResult]]:
    """
    :param estimators: estimator names
    :param seeds: run seeds (also the source seeds)
    :param episodes: target-episode budget per run
    :param jobs: worker processes
    :return: results per estimator
    """
    work = [(estimator, seed, episodes) for estimator in estimators for seed in seeds]
    if jobs > 1:
        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            results = pool.map(_one, work)
    else:
        results = [_one(job) for job in work]
    out: dict[str, list[RunResult]] = {name: [] for name in estimators}
    for (estimator, _, _), result in zip(work, results, strict=True):
        out[estimator].append(result)
    return out


def summary(results: Sequence[RunResult], n_episodes: int) -> tuple[float, float]:
    """:return: mean and standard error of the distance after ``n_episodes``."""
    values = np.array([r.distance_at(n_episodes) for r in results])
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(values.shape[0])) if values.shape[0] > 1 else 0.0


def table(results: dict[str, list[RunResult]], checkpoints: Sequence[int] = CHECKPOINTS) -> str:
    """:return: a markdown table of mean +- s.e. distances and episodes to reach the tolerance."""
    header = "| estimator | " + " | ".join(f"{c} episodes" for c in checkpoints) + f" | episodes to < {TOLERANCE} |"
    lines = [header, "|" + "---|" * (len(checkpoints) + 2)]
    for name, runs in results.items():
        cells = []
        for c in checkpoints:
            mean, se = summary(runs, c)
            cells.append(f"{mean:.3f} ± {se:.3f}")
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
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=max(CHECKPOINTS))
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS))
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args(argv)
    results = run_all(args.estimators, list(range(args.seeds)), args.episodes, args.jobs)
    print(table(results))


if __name__ == "__main__":
    main()
