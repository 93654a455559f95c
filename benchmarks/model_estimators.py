"""
Benchmark: cost of the model estimators on the paper's cart-pole transfer setting (PD-MIS, 5 source tasks x 10
policies x 10 episodes, SGD 1e-3, n_min 3, ESS_min 20; the variants of sb3_mistransfer.experiments.unknown_dynamics).

For each model estimator: construction time (source models, first fit), wall time per iteration next to the
ideal run's (as a ratio), the part of it spent estimating the model (``update`` + recomputing the target column of
the cache), and how that part grows with the iteration count (log-log slope against the number of stored
trajectories: the target column covers every stored trajectory, so about 1 is expected once the GP is full).

    python benchmarks/model_estimators.py                       # 40 iterations each, default BLAS threads
    python benchmarks/model_estimators.py --threads 1 --iterations 20 --variants ideal gp
"""

import argparse
import os
import sys


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=40, help="gradient steps per run (default 40)")
    parser.add_argument("--threads", type=int, default=None, help="BLAS/OpenMP threads (default: library default)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sources and the runs (default 0)")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=["ideal", "discrete", "gp", "rkhs", "estimated_sources"],
        help="cart-pole variants to time (default: ideal discrete gp rkhs estimated_sources)",
    )
    args = parser.parse_args()
    if args.iterations < 4:
        parser.error("--iterations must be at least 4 (the first and last quarters are compared)")
    return args


ARGS = _parse()
if ARGS.threads is not None:
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = str(ARGS.threads)

import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from sb3_mistransfer.experiments.unknown_dynamics import make_model, make_sources  # noqa: E402


def time_variant(variant: str, sources: Any, iterations: int, seed: int) -> dict[str, Any]:
    """Build and run one variant, timing every iteration and its model-estimation part."""
    start = time.perf_counter()
    model = make_model("cartpole", variant, seed, sources)
    build = time.perf_counter() - start
    estimator, buffer = model.target_model_estimator, model.trajectory_buffer
    assert estimator is not None and buffer is not None
    spent = [0.0]

    def timed(method: Any) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            begin = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - begin

        return wrapper

    if not estimator.fixed:
        estimator.update = timed(estimator.update)  # type: ignore[method-assign]
        buffer.set_target_model = timed(buffer.set_target_model)  # type: ignore[method-assign]
    per_iteration, estimation, stored = [], [], []
    for k in range(iterations):
        spent[0] = 0.0
        begin = time.perf_counter()
        model.learn(total_timesteps=1, reset_num_timesteps=k == 0)  # exactly one iteration (a whole batch)
        per_iteration.append(time.perf_counter() - begin)
        estimation.append(spent[0])
        stored.append(len(buffer))
    return {
        "build": build,
        "per_iteration": np.array(per_iteration),
        "estimation": np.array(estimation),
        "stored": np.array(stored),
    }


def slope(x: np.ndarray, y: np.ndarray) -> float:
    """Log-log slope of y against x (``nan`` when y is zero)."""
    if np.any(y <= 0):
        return float("nan")
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def main() -> None:
    print(f"threads: {ARGS.threads or 'library default'}, iterations: {ARGS.iterations}, seed: {ARGS.seed}")
    start = time.perf_counter()
    sources = make_sources("cartpole", ARGS.seed)
    print(f"sources: {sources} collected in {time.perf_counter() - start:.1f} s\n")
    results = {variant: time_variant(variant, sources, ARGS.iterations, ARGS.seed) for variant in ARGS.variants}
    quarter = max(1, ARGS.iterations // 4)
    reference = results.get("ideal")
    print(
        "| variant | build (s) | s / iteration | ratio to ideal | estimation s / iteration (first, last quarter) "
        "| estimation share | estimation growth (slope vs stored trajectories) | stored trajectories |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for variant, r in results.items():
        mean = float(r["per_iteration"].mean())
        ratio = mean / float(reference["per_iteration"].mean()) if reference is not None else float("nan")
        first, last = r["estimation"][:quarter].mean(), r["estimation"][-quarter:].mean()
        share = r["estimation"].sum() / r["per_iteration"].sum()
        growth = slope(r["stored"][quarter:], r["estimation"][quarter:]) if last > 0 else float("nan")
        print(
            f"| {variant} | {r['build']:.1f} | {mean:.3f} | {ratio:.2f} | {first:.3f}, {last:.3f} | {share:.0%} | "
            f"{growth:.2f} | {r['stored'][0]} -> {r['stored'][-1]} |"
        )


if __name__ == "__main__":
    main()
