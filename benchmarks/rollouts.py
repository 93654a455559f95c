"""
Benchmark: the cost of simulation around the estimators, against a bare Python loop of ``env.step``.

1. ``MISGPOMDP.learn()`` with plain GPOMDP (fixed batches of 10) for 500 LQG episodes (10 000 steps), against the
   same 500 episodes stepped by hand in ``gym.make("mistransfer/LQG1D-v0")`` with a numpy linear-Gaussian policy
   (target: at most 1.3x). Variants: the env id (a single env: Monitor + a one-env VecEnv), ``envs.make_vec_env``
   with 1 copy and with 10 copies (``n_envs >= n_0``: the whole batch in one array pass per time step).
2. ``collect_dataset`` on the paper's source sets against the same episodes stepped by hand (target: at least 5x
   faster): LQG 5 tasks x 8 gains x 20 episodes, cart-pole 5 tasks x 10 policies x 10 episodes (T = 200), minigolf
   5 tasks x 10 policies x 40 episodes, and a small set (cart-pole 2 tasks x the config's first 3 policies x 10
   episodes: few copies, short episodes and a long tail, where the fixed cost of a vectorised step weighs most); and
   against collect_dataset's own per-episode loop (the one used for envs without a batched version, and before
   batched simulation existed).

Each variant runs once per round, ``--repeats`` rounds; times are the minimum over rounds and ratios the median
over rounds of the ratio within a round (the machine is shared: a load burst slows every variant of a round).
Run from the repository root:

    python benchmarks/rollouts.py                        # this checkout
    python benchmarks/rollouts.py --root ../other-tree   # another checkout (variants it lacks are skipped)
    python benchmarks/rollouts.py --parts collect        # only part 2
"""

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=str(Path(__file__).resolve().parents[1]), help="checkout to benchmark")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP threads (set before numpy is imported)")
    parser.add_argument("--parts", nargs="+", choices=("learn", "collect"), default=["learn", "collect"])
    return parser.parse_args()


ARGS = _parse()
for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[variable] = str(ARGS.threads)
sys.path.insert(0, str(Path(ARGS.root).resolve()))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from sb3_mistransfer import MISGPOMDP, collect_dataset  # noqa: E402
from sb3_mistransfer import dataset as dataset_module  # noqa: E402

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
POLICY_STD = float(np.sqrt(0.1))  # the paper's sigma_pi^2 = 0.1
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
HAS_BATCHED = hasattr(dataset_module, "batching_problem")


def interleaved(functions: dict[str, Callable[[], float]], repeats: int) -> dict[str, list[float]]:
    """Times of every function in ``repeats`` rounds, one call of each per round (so load bursts hit all alike)."""
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(repeats):
        for name, function in functions.items():
            times[name].append(function())
    return times


def paired_ratio(times: dict[str, list[float]], name: str, reference: str) -> float:
    """Median over rounds of ``name``'s time over ``reference``'s time in the same round."""
    return float(np.median(np.array(times[name]) / np.array(times[reference])))


# -- bare loops -----------------------------------------------------------------------------------------------------


def identity(obs: np.ndarray) -> np.ndarray:
    return obs


def cubic(obs: np.ndarray) -> np.ndarray:
    s = obs[0] / 20.0
    return np.array([1.0, s, s * s, s * s * s])


def bare_loop(env_id: str, tasks: list[dict[str, Any]], gains: list[list[float]], episodes: int, features: Callable) -> float:
    """Every (task, gain) pair's episodes stepped by hand: ``a = theta . phi(s) + N(0, 0.1)``, clipped."""
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for task in tasks:
        env = gym.make(env_id, **task)
        low, high = env.action_space.low, env.action_space.high
        for theta in np.asarray(gains, dtype=np.float64):
            for _ in range(episodes):
                obs, _ = env.reset(seed=int(rng.integers(2**31)))
                done = False
                while not done:
                    action = np.array([theta @ features(obs) + POLICY_STD * rng.standard_normal()])
                    obs, _, terminated, truncated, _ = env.step(np.clip(action, low, high).astype(np.float32))
                    done = terminated or truncated
        env.close()
    return time.perf_counter() - start


# -- 1. learn() ----------------------------------------------------------------------------------------------------


def learn_time(env: Any, split: dict[str, float] | None = None) -> float:
    """
    :param env: the target env
    :param split: if given, filled with the time spent in ``train()`` and in storing the batches
    :return: the wall time of ``learn()``
    """
    model = MISGPOMDP("LinearPolicy", env, estimator="GPOMDP", batch_episodes=10, seed=0, policy_kwargs={"theta_init": [-0.3]})
    if split is not None:
        for name in ("train", "_add_batch"):
            setattr(model, name, _timed(getattr(model, name), split, name))
    start = time.perf_counter()
    model.learn(10_000)
    elapsed = time.perf_counter() - start
    assert model.num_timesteps == 10_000 and model._n_updates == 50
    return elapsed


def _timed(method: Callable, totals: dict[str, float], name: str) -> Callable:
    def timed(*args: Any) -> Any:
        start = time.perf_counter()
        result = method(*args)
        totals[name] = totals.get(name, 0.0) + time.perf_counter() - start
        return result

    return timed


def benchmark_learn(repeats: int) -> dict[str, float]:
    splits: list[dict[str, float]] = []

    def learn_with_split() -> float:
        splits.append({})
        return learn_time(LQG, splits[-1])

    variants: dict[str, Callable[[], float]] = {
        "bare env.step loop": lambda: bare_loop(LQG, [{}], [[-0.3]], 500, identity),
        "learn(env id)": learn_with_split,
    }
    if hasattr(envs, "make_vec_env"):
        variants["learn(make_vec_env, 1 copy)"] = lambda: learn_time(envs.make_vec_env(LQG))
        variants["learn(make_vec_env, 10 copies)"] = lambda: learn_time(envs.make_vec_env(LQG, n_envs=10))
    times = interleaved(variants, repeats)
    print("\n1. learn(): GPOMDP, batches of 10, 500 LQG episodes (10 000 steps)")
    ratios = {name: paired_ratio(times, name, "bare env.step loop") for name in times}
    for name, values in times.items():
        print(f"   {name:<34} {min(values):7.3f} s   {ratios[name]:5.2f}x the bare loop")
    # learn(env id) = train() + storing the batches + the rest (simulation, recording, callbacks, logging), per round
    bare_times, learn_times = np.array(times["bare env.step loop"]), np.array(times["learn(env id)"])
    train = np.array([split["train"] for split in splits]) / bare_times
    storing = np.array([split["_add_batch"] for split in splits]) / bare_times
    rest = learn_times / bare_times - train - storing
    print(
        f"   learn(env id) = {np.median(train):.2f}x in train() + {np.median(storing):.2f}x storing the 50 batches "
        f"+ {np.median(rest):.2f}x simulating, recording, callbacks and logs (medians over rounds)"
    )
    ratios["rollouts only (env id)"] = float(np.median(rest))
    return ratios


# -- 2. collect_dataset ----------------------------------------------------------------------------------------------


def source_sets() -> dict[str, tuple[str, list[dict[str, Any]], list[list[float]], int, dict[str, Any] | None, Callable]]:
    """The paper's source sets (Table 1; the cart-pole and minigolf policies of zoo_configs/mis_gpomdp.yml)."""
    rng = np.random.default_rng(0)
    lqg_tasks = [{"A": float(rng.uniform(0.6, 1.4)), "B": float(rng.uniform(0.8, 1.2))} for _ in range(5)]
    cartpole_tasks = [{"masscart": float(rng.uniform(0.8, 1.2)), "length": float(rng.uniform(0.3, 0.7))} for _ in range(5)]
    minigolf_tasks = [
        {
            "putter_length": float(rng.uniform(0.7, 1.0)),
            "friction": float(rng.uniform(0.065, 0.196)),
            "hole_size": float(rng.uniform(0.10, 0.15)),
        }
        for _ in range(5)
    ]
    lqg_gains = [[-0.1 * k] for k in range(1, 9)]
    cartpole_gains = [(k / 10 * np.array([0.1, 0.5, 3.0, 1.0])).tolist() for k in range(1, 11)]
    minigolf_gains = [(k / 10 * np.array([0.734, 11.801, -12.044, 5.670])).tolist() for k in range(1, 11)]
    small_gains = cartpole_gains[:3]
    return {
        "LQG (5 x 8 x 20)": (LQG, lqg_tasks, lqg_gains, 20, None, identity),
        "cart-pole (5 x 10 x 10, T=200)": (CARTPOLE, cartpole_tasks, cartpole_gains, 10, None, identity),
        "minigolf (5 x 10 x 40)": (MINIGOLF, minigolf_tasks, minigolf_gains, 40, MINIGOLF_POLICY, cubic),
        # the config's first three gains: episodes of ~40, ~55 and ~125 steps, a long tail with few copies running
        "small cart-pole (2 x 3 x 10)": (CARTPOLE, cartpole_tasks[:2], small_gains, 10, None, identity),
    }


def collect_time(env_id: str, tasks: list, gains: list, episodes: int, policy_kwargs: Any, per_episode: bool) -> float:
    original = getattr(dataset_module, "batching_problem", None)
    if per_episode and original is not None:
        dataset_module.batching_problem = lambda env: "per-episode loop forced"  # type: ignore[attr-defined]
    try:
        start = time.perf_counter()
        data = collect_dataset(env_id, tasks, gains, episodes, seed=0, policy_kwargs=policy_kwargs)
        elapsed = time.perf_counter() - start
    finally:
        if original is not None:
            dataset_module.batching_problem = original  # type: ignore[attr-defined]
    assert data.n_trajectories == len(tasks) * len(gains) * episodes
    return elapsed


def benchmark_collect(repeats: int) -> dict[str, float]:
    print("\n2. collect_dataset on the paper's source sets")
    speedups = {}
    for name, (env_id, tasks, gains, episodes, policy_kwargs, features) in source_sets().items():
        variants: dict[str, Callable[[], float]] = {
            "bare": lambda: bare_loop(env_id, tasks, gains, episodes, features),  # noqa: B023
            "collect": lambda: collect_time(env_id, tasks, gains, episodes, policy_kwargs, per_episode=False),  # noqa: B023
        }
        if HAS_BATCHED:
            variants["per-episode"] = lambda: collect_time(env_id, tasks, gains, episodes, policy_kwargs, per_episode=True)  # noqa: B023
        times = interleaved(variants, repeats)
        speedups[name] = 1.0 / paired_ratio(times, "collect", "bare")
        line = f"   {name:<32} bare loop {min(times['bare']):6.3f} s   collect_dataset {min(times['collect']):6.3f} s   "
        line += f"{speedups[name]:6.1f}x faster than the bare loop"
        if "per-episode" in times:
            line += f", {paired_ratio(times, 'per-episode', 'collect'):5.1f}x faster than its per-episode loop"
        print(line)
    return speedups


def main() -> None:
    print(f"checkout: {Path(ARGS.root).resolve()}   repeats: {ARGS.repeats}   BLAS threads: {ARGS.threads}")
    ratios = benchmark_learn(ARGS.repeats) if "learn" in ARGS.parts else {}
    speedups = benchmark_collect(ARGS.repeats) if "collect" in ARGS.parts else {}
    print("\nTargets")
    if ratios:
        single = ratios["learn(env id)"]
        line = f"   learn() with a single env <= 1.3x the bare loop: {single:.2f}x with the env id"
        if "learn(make_vec_env, 1 copy)" in ratios:
            line += f" ({ratios['learn(make_vec_env, 1 copy)']:.2f}x with make_vec_env)"
        print(f"{line}  -> {'met' if single <= 1.3 else 'NOT met'}")
        rollouts = ratios["rollouts only (env id)"]
        verdict = "met" if rollouts <= 1.3 else "NOT met"
        print(f"   the rollouts alone (learn() without train() and storing): {rollouts:.2f}x -> {verdict}")
    for name, speedup in speedups.items():
        verdict = "met" if speedup >= 5 else "NOT met"
        print(f"   collect_dataset >= 5x faster than the bare loop, {name}: {speedup:.1f}x -> {verdict}")


if __name__ == "__main__":
    main()
