"""
Main job: a short PDCV transfer run on the 1-D LQG (the paper's setting), compared with GPOMDP on the same budget.

    python -m sb3_mistransfer.experiments.lqg_transfer [--episodes 500] [--seed 0] [--estimators PDCV GPOMDP]
"""

import argparse
import time

from sb3_mistransfer.experiments.lqg import optimal_gain, paper_sources, run


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command-line arguments (default: ``sys.argv``)
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=500, help="target episodes per run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--estimators", nargs="+", default=["PDCV", "GPOMDP"])
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)

    k_star = optimal_gain()
    print(f"Target LQG1D (A = B = 1): optimal gain K* = {k_star:.6f}, initial gain theta_0 = -0.1")
    start = time.perf_counter()
    sources = paper_sources(seed=args.seed)
    print(f"Collected sources in {time.perf_counter() - start:.1f} s: {sources}")
    results = []
    for estimator in args.estimators:
        print(f"\n{estimator}: learning on {args.episodes} target episodes")
        start = time.perf_counter()
        result = run(estimator, args.seed, args.episodes, sources=sources, progress_bar=not args.no_progress)
        elapsed = time.perf_counter() - start
        results.append((estimator, result, elapsed))
        print(f"{estimator}: theta = {result.info['theta']:.4f}, |theta - K*| = {result.distances[-1]:.4f} ({elapsed:.1f} s)")
    print("\nResult after", args.episodes, "target episodes:")
    for estimator, result, elapsed in results:
        iterations = len(result.episodes) - 1
        print(f"  {estimator:>9}: |theta - K*| = {result.distances[-1]:.4f}   ({iterations} iterations, {elapsed:.1f} s)")


if __name__ == "__main__":
    main()
