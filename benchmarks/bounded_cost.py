"""
Benchmark: cost per iteration on long runs, with and without a cap on the stored data.

PDCV on the paper's LQG transfer setting (5 source tasks x 8 gains x 20 episodes = 800 source trajectories in 40
components; SGD 1e-5, n_min 5, ESS_min 20). Without a cap every target batch is kept, so the stored data and the
cost of an iteration grow linearly (a run costs quadratic time); with ``max_trajectories`` the oldest target
batches are evicted and the cost per iteration stays flat.

    python benchmarks/bounded_cost.py                              # 1000 iterations, cap 1000 trajectories
    python benchmarks/bounded_cost.py --iterations 300 --max-trajectories 1200 --max-components 80

The two learners run in one process, one iteration of each in turn (collect a batch, store it, evict, one
gradient step: the body of ``learn()``), so that a busy machine slows both alike; times are CPU times with
single-threaded BLAS (``--threads``). Prints, per learner, the median time of an iteration and of its gradient
step over the iterations before iteration 100 and before the last one, their ratio (flat: about 1), the stored
data and the bytes its buffer holds (storage and caches).
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repository's packages first (tests/envs would shadow `envs`)


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--max-trajectories", type=int, default=1000, help="cap of the capped learner (default 1000)")
    parser.add_argument("--max-components", type=int, default=None, help="component cap of the capped learner")
    parser.add_argument("--window", type=int, default=50, help="iterations summarised at each measurement point")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads (default 1)")
    return parser.parse_args()


ARGS = _parse()
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = str(ARGS.threads)  # before numpy is imported

from sb3_mistransfer import MISGPOMDP  # noqa: E402
from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, paper_sources  # noqa: E402


class Learner:
    """A MISGPOMDP stepped one iteration at a time, with per-iteration CPU times and buffer sizes."""

    def __init__(self, name: str, **cap: Any) -> None:
        self.name = name
        self.model = MISGPOMDP(
            "LinearPolicy",
            ENV_ID,
            sources=paper_sources(seed=ARGS.seed),
            estimator="PDCV",
            policy_kwargs={"theta_init": [THETA_0]},
            seed=ARGS.seed,
            **PAPER_HYPERPARAMETERS,
            **cap,
        )
        _, self.callback = self.model._setup_learn(total_timesteps=10**12)
        self.records: list[dict[str, float]] = []

    def iterate(self) -> None:
        model = self.model
        start = time.process_time()
        model.collect_rollouts(model.env, self.callback)  # type: ignore[arg-type]
        collected = time.process_time()
        model.train()
        done = time.process_time()
        buffer = model.trajectory_buffer
        assert buffer is not None
        self.records.append({"iteration": done - start, "train": done - collected, "n": len(buffer), "M": buffer.n_components})
        if len(self.records) in (min(100, ARGS.iterations), ARGS.iterations):
            self.records[-1]["bytes"] = buffer.nbytes

    def median(self, end: int, key: str) -> float:
        """Median of ``key`` over the ``--window`` iterations ending at iteration ``end``."""
        return statistics.median(r[key] for r in self.records[max(0, end - ARGS.window) : end])


def main() -> None:
    cap = {"max_trajectories": ARGS.max_trajectories, "max_components": ARGS.max_components}
    shown = ", ".join(f"{key}={value}" for key, value in cap.items() if value is not None)
    print(
        f"Bounded cost benchmark: PDCV on the paper's LQG sources, {ARGS.iterations} iterations, capped learner: "
        f"{shown}; BLAS threads {ARGS.threads}; median CPU ms over the {ARGS.window} iterations up to each point"
    )
    learners = [Learner("uncapped"), Learner("capped", **cap)]
    start = time.perf_counter()
    for _ in range(ARGS.iterations):
        for learner in learners:
            learner.iterate()
    wall = time.perf_counter() - start
    early, late = min(100, ARGS.iterations), ARGS.iterations
    print(f"\n{'learner':>9} {'iteration':>9} {'n':>6} {'M':>5} {'iteration ms':>13} {'train ms':>9} {'buffer MB':>10}")
    for learner in learners:
        for point in (early, late):
            r = learner.records[point - 1]
            print(
                f"{learner.name:>9} {point:>9} {int(r['n']):>6} {int(r['M']):>5} "
                f"{1e3 * learner.median(point, 'iteration'):>13.1f} {1e3 * learner.median(point, 'train'):>9.1f} "
                f"{r['bytes'] / 1e6:>10.1f}"
            )
    print()
    for learner in learners:
        total = sum(r["iteration"] for r in learner.records)
        growth = learner.median(late, "iteration") / learner.median(early, "iteration")
        buffer = learner.model.trajectory_buffer
        assert buffer is not None
        recomputed = 0 if buffer.mixture is None else buffer.mixture.n_recomputed_rows
        print(
            f"{learner.name}: {total:.1f} s CPU for {late} iterations; time per iteration at {late} / at {early} = "
            f"{growth:.2f}; {buffer.n_evicted_components} components evicted, {recomputed} rows recomputed exactly"
        )
    uncapped, capped = learners
    totals = [sum(r["iteration"] for r in learner.records) for learner in learners]
    print(
        f"uncapped / capped: whole run {totals[0] / totals[1]:.2f}x, iteration {late} "
        f"{uncapped.median(late, 'iteration') / capped.median(late, 'iteration'):.2f}x, buffer memory at {late} "
        f"{uncapped.records[late - 1]['bytes'] / capped.records[late - 1]['bytes']:.2f}x (wall time of both: {wall:.0f} s)"
    )


if __name__ == "__main__":
    main()
