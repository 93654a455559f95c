"""
Benchmark: cost of the model estimators on the paper's cart-pole transfer setting (PD-MIS, 5 source tasks x 10
policies x 10 episodes, SGD 1e-3, n_min 3, ESS_min 20; the variants of the cartpole-models scenario).

For each model estimator: construction time (source models, first fit), wall time per iteration, its computations
(everything but stepping the env: the runs collect different batches) next to the ideal run's (as a ratio), the
part spent estimating the model (``update`` + recomputing the target column of
the cache) in the first and last quarter of the run, and that part per 1000 stored trajectories: the fit itself is
bounded (capped GP, ``n_sim`` simulated trajectories), but the target column covers every stored trajectory, so
the estimation time grows linearly with the data (a constant time per 1000 trajectories).

    python benchmarks/model_estimators.py                       # 40 iterations each, default BLAS threads
    python benchmarks/model_estimators.py --threads 1 --iterations 20 --variants pd-mis-ideal pd-mis-gp
"""

import argparse
import os
import sys


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=40, help="gradient steps per run (default 40)")
    parser.add_argument("--threads", type=int, default=None, help="BLAS/OpenMP threads (default: library default)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sources and the runs (default 0)")
    parser.add_argument("--gp-only", action="store_true", help="only time the GP fit and prediction at the caps")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=["pd-mis-ideal", "pd-mis-discrete", "pd-mis-gp", "pd-mis-rkhs", "pd-mis-estimated-sources"],
        help="cart-pole variants of the cartpole-models scenario to time (default: the five of Fig. 2 left)",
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
from sb3_mistransfer import collect_dataset  # noqa: E402
from sb3_mistransfer.experiments.scenarios import CARTPOLE_ENV, MINIGOLF_ENV, MINIGOLF_POLICIES, MINIGOLF_POLICY  # noqa: E402
from sb3_mistransfer.experiments.unknown_dynamics import make_model, make_sources  # noqa: E402
from sb3_mistransfer.models.base import ModelContext  # noqa: E402
from sb3_mistransfer.models.gp import GPSettings, fit_gp_model, fit_kernel  # noqa: E402


def gp_timing() -> None:
    """Fit (noise by marginal likelihood) and prediction times of the GP at the paper's caps."""
    import gymnasium as gym

    print("| GP | inputs x outputs | fit (s) | fit with hyper-parameters (s) | predict 100k transitions (s) |")
    print("|---|---|---|---|---|")
    # Two behaviour policies of middling quality per env: cart-pole gains, minigolf's fixed source policies 5 and 6.
    cartpole_gains = [[0.05, 0.25, 1.5, 0.5], [0.06, 0.3, 1.8, 0.6]]
    for env, env_id, gains, cap, policy_kwargs in (
        ("cartpole", CARTPOLE_ENV, cartpole_gains, 250, None),
        ("minigolf", MINIGOLF_ENV, MINIGOLF_POLICIES[4:6], 1000, MINIGOLF_POLICY),
    ):
        data = collect_dataset(env_id, [{}], gains, 60, seed=0, policy_kwargs=policy_kwargs)
        mask = data.mask
        obs, actions, next_obs = data.observations[mask], data.actions[mask], data.next_observations[mask]
        made = gym.make(env_id)
        unwrapped = made.unwrapped
        context = ModelContext(
            env_id,
            unwrapped.task,
            made.observation_space,
            made.action_space,
            20,
            0.99,
            np.random.default_rng(0),
            stochastic_coordinates=unwrapped.stochastic_coordinates,
            transition_noise=unwrapped.transition_noise,
        )
        settings = GPSettings(max_gp_samples=cap)
        likelihood = settings.make_likelihood(context)
        train = (obs[-cap:], actions[-cap:], next_obs[-cap:])
        start = time.perf_counter()
        model = fit_gp_model(*train, likelihood, settings, context)
        fit = time.perf_counter() - start
        start = time.perf_counter()
        fit_kernel(*train, likelihood, settings, context)
        hyper = time.perf_counter() - start
        queries = np.resize(np.arange(obs.shape[0]), 100_000)
        start = time.perf_counter()
        model.log_prob(obs[queries], actions[queries], next_obs[queries])
        predict = time.perf_counter() - start
        shape = f"{obs.shape[1] + actions.shape[1]} x {likelihood.n_modelled + likelihood.n_auxiliary}"
        print(f"| {env}, {cap} samples | {shape} | {fit:.3f} | {hyper:.2f} | {predict:.3f} |")
    print()


def time_variant(variant: str, sources: Any, iterations: int, seed: int) -> dict[str, Any]:
    """Build and run one variant, timing every iteration, its computations and its model-estimation part."""
    start = time.perf_counter()
    model = make_model("cartpole", variant, seed, sources)
    build = time.perf_counter() - start
    estimator, buffer = model.target_model_estimator, model.trajectory_buffer
    assert estimator is not None and buffer is not None
    clocks = {"compute": 0.0, "estimation": 0.0}

    def timed(method: Any, *names: str) -> Any:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            begin = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                for name in names:
                    clocks[name] += time.perf_counter() - begin

        return wrapper

    # Everything but stepping the env: batch size, storing the batch (and estimating the model), the gradient step.
    model.next_batch_size = timed(model.next_batch_size, "compute")  # type: ignore[method-assign]
    model._add_batch = timed(model._add_batch, "compute")  # type: ignore[method-assign]
    model.train = timed(model.train, "compute")  # type: ignore[method-assign]
    if not estimator.fixed:
        estimator.update = timed(estimator.update, "estimation")  # type: ignore[method-assign]
        buffer.set_target_model = timed(buffer.set_target_model, "estimation")  # type: ignore[method-assign]
    rows: dict[str, list[float]] = {"per_iteration": [], "compute": [], "estimation": [], "stored": []}
    for k in range(iterations):
        clocks["compute"] = clocks["estimation"] = 0.0
        begin = time.perf_counter()
        model.learn(total_timesteps=1, reset_num_timesteps=k == 0)  # exactly one iteration (a whole batch)
        rows["per_iteration"].append(time.perf_counter() - begin)
        rows["compute"].append(clocks["compute"])
        rows["estimation"].append(clocks["estimation"])
        rows["stored"].append(len(buffer))
    return {"build": build, **{key: np.array(values) for key, values in rows.items()}}


def main() -> None:
    print(f"threads: {ARGS.threads or 'library default'}, iterations: {ARGS.iterations}, seed: {ARGS.seed}\n")
    gp_timing()
    if ARGS.gp_only:
        return
    start = time.perf_counter()
    sources = make_sources("cartpole", "pd-mis-ideal", ARGS.seed)  # the sources every transfer variant shares
    print(f"sources: {sources} collected in {time.perf_counter() - start:.1f} s\n")
    results = {variant: time_variant(variant, sources, ARGS.iterations, ARGS.seed) for variant in ARGS.variants}
    quarter = max(1, ARGS.iterations // 4)
    reference = results.get("pd-mis-ideal")
    print(
        "| variant | build (s) | s / iteration | compute s / iteration | compute ratio to ideal "
        "| estimation s / iteration (first, last quarter) | estimation s per 1000 stored trajectories "
        "(first, last quarter) | stored trajectories |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for variant, r in results.items():
        compute = float(r["compute"].mean())
        ratio = compute / float(reference["compute"].mean()) if reference is not None else float("nan")
        first, last = r["estimation"][:quarter].mean(), r["estimation"][-quarter:].mean()
        per_1000 = 1000 * r["estimation"] / r["stored"]
        print(
            f"| {variant} | {r['build']:.1f} | {r['per_iteration'].mean():.3f} | {compute:.3f} | {ratio:.2f} | "
            f"{first:.3f}, {last:.3f} | {per_1000[:quarter].mean():.3f}, {per_1000[-quarter:].mean():.3f} | "
            f"{r['stored'][0]} -> {r['stored'][-1]} |"
        )


if __name__ == "__main__":
    main()
