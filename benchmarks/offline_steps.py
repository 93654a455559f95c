"""
Cost of offline steps: CPU time of a 500-episode PDCV run on the paper's LQR transfer setting with ``offline_steps``
= 1 (the paper's algorithm), 5, 20 and ``"auto"``, as a ratio to the one-step run, with the final |theta - K*| of
each (one seed: a cost measurement, not a comparison of learners; the scenario ``lqr-offline-steps`` compares them).
Runs are interleaved and repeated, and the median CPU time is reported, so that a busy machine affects every
variant alike.

    python benchmarks/offline_steps.py [--episodes 500] [--repeats 3] [--seed 0] [--learning-rate 1e-4]
"""

import argparse
import statistics
import time
import warnings
from typing import Any

from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.common.threads import single_threaded_blas
from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, optimal_gain, paper_sources

VARIANTS: dict[str, Any] = {"1 step": 1, "<= 5 steps": 5, "<= 20 steps": 20, "auto": "auto"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=500, help="target episodes per run (default 500)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per variant (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sources and the learner (default 0)")
    parser.add_argument("--learning-rate", type=float, default=1e-4, help="SGD step size (default 1e-4)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    sources = paper_sources(seed=args.seed)
    k_star = optimal_gain()
    times: dict[str, list[float]] = {name: [] for name in VARIANTS}
    distances: dict[str, float] = {}
    settings = {**PAPER_HYPERPARAMETERS, "learning_rate": args.learning_rate}
    with single_threaded_blas():
        for _ in range(args.repeats):
            for name, steps in VARIANTS.items():
                model = MISGPOMDP(
                    "LinearPolicy", ENV_ID, sources=sources, estimator="PDCV", policy_kwargs={"theta_init": [THETA_0]},
                    seed=args.seed, offline_steps=steps, **settings,
                )  # fmt: skip
                start = time.process_time()
                model.learn(args.episodes * 20)
                times[name].append(time.process_time() - start)
                distances[name] = abs(float(model.get_policy_params()[0]) - k_star)
    base = statistics.median(times["1 step"])
    print(f"PDCV, {args.episodes} target episodes, SGD {args.learning_rate:g}, seed {args.seed}; median of {args.repeats}")
    print("| offline_steps | CPU s | ratio to 1 step | final abs(theta - K*) |")
    print("|---|---|---|---|")
    for name in VARIANTS:
        median = statistics.median(times[name])
        print(f"| {name} | {median:.2f} | {median / base:.2f} | {distances[name]:.4f} |")


if __name__ == "__main__":
    main()
