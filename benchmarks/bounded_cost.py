"""
Benchmark: cost per iteration on long runs, with and without a cap on the stored data.

PDCV on the paper's LQG transfer setting (5 source tasks x 8 gains x 20 episodes = 800 source trajectories in 40
components; SGD 1e-5, n_min 5, ESS_min 20). Without a cap every target batch is kept, so the stored data and the
cost of an iteration grow linearly (a run costs quadratic time); with ``max_trajectories`` the oldest target
batches are evicted and the cost per iteration stays flat. Each configuration runs in its own process so that its
memory is measured alone.

    python benchmarks/bounded_cost.py                              # 1000 iterations, cap 1000 trajectories
    python benchmarks/bounded_cost.py --iterations 300 --max-trajectories 1200 --max-components 80

Prints, per configuration, the mean time of an iteration (collect + store + evict + gradient step) and of its
gradient step around iteration 100 and at the end, their ratio (flat: about 1), the stored data, the bytes held by
the buffer and the process's resident memory at iteration 100 and at the end. Times are CPU times of the
process with single-threaded BLAS (``--threads``), which a busy machine disturbs far less than wall-clock times;
the whole-run wall time is printed too.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repository's packages first (tests/envs would shadow `envs`)


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--max-trajectories", type=int, default=1000, help="cap of the capped run (default 1000)")
    parser.add_argument("--max-components", type=int, default=None, help="component cap of the capped run")
    parser.add_argument("--window", type=int, default=50, help="iterations summarised at each measurement point")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads of each run (default 1)")
    parser.add_argument("--single", choices=["uncapped", "capped"], help=argparse.SUPPRESS)
    return parser.parse_args()


def resident_bytes() -> int:
    """Current resident set size of this process (Linux), 0 where unavailable."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return 0
    return pages * os.sysconf("SC_PAGE_SIZE")


def run_single(args: argparse.Namespace) -> dict[str, Any]:
    """One configuration in this process: per-iteration records and memory."""
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_mistransfer import MISGPOMDP
    from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, paper_sources

    cap: dict[str, Any] = {}
    if args.single == "capped":
        cap = {"max_trajectories": args.max_trajectories, "max_components": args.max_components}
    sources = paper_sources(seed=args.seed)
    model = MISGPOMDP(
        "LinearPolicy",
        ENV_ID,
        sources=sources,
        estimator="PDCV",
        policy_kwargs={"theta_init": [THETA_0]},
        seed=args.seed,
        **PAPER_HYPERPARAMETERS,
        **cap,
    )
    buffer = model.trajectory_buffer
    assert buffer is not None
    records: list[dict[str, float]] = []
    memory: dict[str, int] = {}
    train = model.train

    def timed_train() -> None:
        start = time.process_time()
        train()
        records[-1]["train"] = time.process_time() - start

    class Recorder(BaseCallback):
        """Times whole iterations (rollout start to rollout start) and stops after ``args.iterations``."""

        def __init__(self) -> None:
            super().__init__()
            self.last_start: float | None = None

        def _on_rollout_start(self) -> None:
            now = time.process_time()
            if self.last_start is not None:
                records[-1]["iteration"] = now - self.last_start
            self.last_start = now

        def _on_rollout_end(self) -> None:
            records.append({"n": len(buffer), "M": buffer.n_components})
            if len(records) in (100, args.iterations):
                memory[f"buffer_bytes_{len(records)}"] = buffer.nbytes
                memory[f"resident_bytes_{len(records)}"] = resident_bytes()

        def _on_step(self) -> bool:
            return len(records) < args.iterations

    model.train = timed_train  # type: ignore[method-assign]
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=10**9, callback=Recorder())
    total, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    recomputed = 0 if buffer.mixture is None else buffer.mixture.n_recomputed_rows
    return {
        "records": records,
        "total": total,
        "cpu": cpu,
        "memory": memory,
        "evicted": buffer.n_evicted_components,
        "recomputed_rows": recomputed,
    }


def window(records: list[dict[str, float]], end: int, size: int, key: str) -> float:
    """Median of ``key`` over the ``size`` iterations ending at ``end`` (robust to other processes' bursts)."""
    values = [r[key] for r in records[max(0, end - size) : end] if key in r]
    return statistics.median(values) if values else float("nan")


def main() -> None:
    args = _parse()
    if args.single:
        print(json.dumps(run_single(args)))
        return
    cap = f"max_trajectories={args.max_trajectories}" + (
        f", max_components={args.max_components}" if args.max_components is not None else ""
    )
    print(
        f"Bounded cost benchmark: PDCV, paper LQG sources, {args.iterations} iterations; capped run: {cap}; "
        f"BLAS threads {args.threads}; median CPU ms over the {args.window} iterations up to each point"
    )
    results = {}
    threads = {name: str(args.threads) for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    for name in ("uncapped", "capped"):
        command = [sys.executable, __file__, "--single", name, *sys.argv[1:]]
        environment = {**os.environ, **threads}
        output = subprocess.run(command, check=True, capture_output=True, text=True, cwd=ROOT, env=environment).stdout
        results[name] = json.loads(output.strip().splitlines()[-1])
    early, late, size = min(100, args.iterations), args.iterations, args.window
    print(
        f"\n{'run':>9} {'iteration':>9} {'n':>6} {'M':>5} {'iteration ms':>13} {'train ms':>9} {'buffer MB':>10} {'RSS MB':>7}"
    )
    for name, result in results.items():
        records, memory = result["records"], result["memory"]
        for point in (early, late):
            r = records[point - 1]
            iteration, train = (1e3 * window(records, point, size, key) for key in ("iteration", "train"))
            buffer_mb, resident_mb = (memory.get(f"{key}_{point}", 0) / 1e6 for key in ("buffer_bytes", "resident_bytes"))
            print(
                f"{name:>9} {point:>9} {int(r['n']):>6} {int(r['M']):>5} {iteration:>13.1f} {train:>9.1f} "
                f"{buffer_mb:>10.1f} {resident_mb:>7.0f}"
            )
    print()
    for name, result in results.items():
        records = result["records"]
        growth = window(records, late, size, "iteration") / window(records, early, size, "iteration")
        print(
            f"{name}: {result['total']:.1f} s wall in total; CPU time per iteration at {late} / at {early} = {growth:.2f}; "
            f"{result['evicted']} components evicted, {result['recomputed_rows']} rows recomputed exactly"
        )
    ratio = results["uncapped"]["cpu"] / results["capped"]["cpu"]
    late_ratio = window(results["uncapped"]["records"], late, size, "iteration") / window(
        results["capped"]["records"], late, size, "iteration"
    )
    memory_ratio = results["uncapped"]["memory"][f"buffer_bytes_{late}"] / results["capped"]["memory"][f"buffer_bytes_{late}"]
    print(
        f"uncapped / capped: whole run {ratio:.2f}x (CPU), iteration {late} {late_ratio:.2f}x, buffer memory at {late} "
        f"{memory_ratio:.2f}x"
    )


if __name__ == "__main__":
    main()
