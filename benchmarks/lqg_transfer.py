"""
Benchmark on the paper's 1-D LQG transfer setting (mistransfer/LQG1D-v0; Tirinzoni et al. 2019, Section 6.1 and
Table 1: 5 source tasks x 8 behaviour gains x 20 episodes, SGD 1e-5, n_min 5, ESS_min 20): ITERATIONS iterations
of PDCV against ITERATIONS iterations of GPOMDP (batch 10), then the cost of one PDCV estimate against the number
of stored trajectories n and components M.

    python benchmarks/lqg_transfer.py                  # default BLAS threads
    python benchmarks/lqg_transfer.py --threads 1      # single-threaded BLAS (set before numpy is imported)
    python benchmarks/lqg_transfer.py --iterations 10 --no-scaling   # a quick look

Prints wall times, their ratio, per-iteration timings and log-log growth exponents.
"""

import argparse
import os
import sys


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default in its help."""


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=_HelpFormatter)
    parser.add_argument("--iterations", type=_positive, default=100, help="iterations of each learner")
    parser.add_argument(
        "--threads", type=_positive, default=None, help="BLAS/OpenMP threads; None keeps the library's default"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the source tasks, their data and the learners")
    parser.add_argument(
        "--cv-groups",
        default="task",
        choices=["task", "component"],
        help="PDCV control variates: one per source task and target group, or the paper's one per component",
    )
    parser.add_argument("--no-scaling", action="store_true", help="skip the n x M scaling sweep")
    return parser.parse_args()


ARGS = _parse()
if ARGS.threads is not None:
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = str(ARGS.threads)

import time  # noqa: E402

import numpy as np  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402

from sb3_mistransfer import MISGPOMDP, TrajectoryDataset  # noqa: E402
from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, paper_sources  # noqa: E402


class StopAfterIterations(BaseCallback):
    """Stops at the first step after ``n`` completed iterations (that batch is discarded, as on any early stop)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.completed = 0

    def _on_rollout_end(self) -> None:
        self.completed += 1

    def _on_step(self) -> bool:
        return self.completed < self.n


def make_model(estimator: str, sources: TrajectoryDataset | None, cv_groups: str) -> MISGPOMDP:
    return MISGPOMDP(
        "LinearPolicy",
        ENV_ID,
        sources=sources,
        estimator=estimator,
        policy_kwargs={"theta_init": [THETA_0]},
        seed=ARGS.seed,
        cv_groups=cv_groups,
        **PAPER_HYPERPARAMETERS,
    )


def timed_run(estimator: str, sources: TrajectoryDataset | None) -> tuple[float, list[tuple[int, int, float, float]]]:
    """:return: wall time of the run and per-iteration (n, M, train seconds, collect seconds)."""
    model = make_model(estimator, sources, ARGS.cv_groups)
    records: list[tuple[int, int, float, float]] = []
    train, collect = model.train, model.collect_rollouts
    last_collect = [0.0]

    def timed_train() -> None:
        start = time.perf_counter()
        train()
        buffer = model.trajectory_buffer
        assert buffer is not None
        records.append((len(buffer), buffer.n_components, time.perf_counter() - start, last_collect[0]))

    def timed_collect(*args, **kwargs):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        result = collect(*args, **kwargs)
        last_collect[0] = time.perf_counter() - start
        return result

    model.train = timed_train  # type: ignore[method-assign]
    model.collect_rollouts = timed_collect  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(total_timesteps=10**9, callback=StopAfterIterations(ARGS.iterations))
    return time.perf_counter() - start, records


def slope(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def scaling_sweep(sources: TrajectoryDataset) -> None:
    """PDCV estimator time on buffers of growing size: sources replicated into more components."""
    print("\nEstimator (train step) time vs stored data, PDCV, cv_groups =", ARGS.cv_groups)
    print(f"{'n':>7} {'M':>5} {'estimate ms':>12} {'add batch ms':>13} {'us / n':>8} {'ns / (n M)':>11}")
    rows = []
    for copies in (1, 2, 4, 8):
        data = sources.merge(*[sources] * (copies - 1)) if copies > 1 else sources
        model = make_model("PDCV", data, ARGS.cv_groups)
        buffer = model.trajectory_buffer
        assert buffer is not None
        model.estimate_gradient()  # warm caches of this theta
        model.set_policy_params([THETA_0 - 1e-3])
        start = time.perf_counter()
        repeats = 3
        for k in range(repeats):
            model.set_policy_params([THETA_0 - 1e-3 * (k + 2)])
            model.estimate_gradient()
        estimate = (time.perf_counter() - start) / repeats
        batch = data.select_components([0])
        start = time.perf_counter()
        buffer.add_dataset(batch)
        add = time.perf_counter() - start
        n, m = len(buffer), buffer.n_components
        rows.append((n, m, estimate))
        print(
            f"{n:>7} {m:>5} {1e3 * estimate:>12.1f} {1e3 * add:>13.1f} {1e6 * estimate / n:>8.1f} "
            f"{1e9 * estimate / (n * m):>11.1f}"
        )
    n_arr, m_arr, t_arr = (np.array(v, dtype=float) for v in zip(*rows, strict=True))
    print(f"growth exponent of estimate time in n*M: {slope(n_arr * m_arr, t_arr):.2f} (<= 1 means no faster than n*M)")


def main() -> None:
    threads = ARGS.threads if ARGS.threads is not None else "default"
    print(
        f"1-D LQG transfer benchmark ({ENV_ID}): {ARGS.iterations} iterations, BLAS threads = {threads}, "
        f"cv_groups = {ARGS.cv_groups}"
    )
    start = time.perf_counter()
    sources = paper_sources(seed=ARGS.seed)
    print(f"sources: {sources} collected in {time.perf_counter() - start:.2f} s")
    make_model("GPOMDP", None, ARGS.cv_groups)  # warm-up: torch's first optimizer import costs ~2 s
    pdcv_time, pdcv_records = timed_run("PDCV", sources)
    gpomdp_time, gpomdp_records = timed_run("GPOMDP", None)
    print(f"\nPDCV   : {pdcv_time:6.2f} s for {len(pdcv_records)} iterations")
    print(f"GPOMDP : {gpomdp_time:6.2f} s for {len(gpomdp_records)} iterations")
    print(f"ratio PDCV / GPOMDP = {pdcv_time / gpomdp_time:.2f} (target <= 3)")
    train_times = np.array([r[2] for r in pdcv_records])
    collect_times = np.array([r[3] for r in pdcv_records])
    print(f"PDCV per iteration: train {1e3 * train_times.mean():.1f} ms, collect {1e3 * collect_times.mean():.1f} ms (mean)")
    print("\nPDCV estimator time along the run:")
    print(f"{'iteration':>9} {'n':>6} {'M':>5} {'train ms':>9} {'collect ms':>11}")
    last = len(pdcv_records) - 1
    for k in sorted({k for k in (0, 9, 24, 49, 74) if k < last} | {last}):
        n, m, train, collect = pdcv_records[k]
        print(f"{k + 1:>9} {n:>6} {m:>5} {1e3 * train:>9.1f} {1e3 * collect:>11.1f}")
    if not ARGS.no_scaling:
        scaling_sweep(sources)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
