"""
What ``MISGPOMDP(env)`` reaches with its default hyper-parameters (sample reuse, no sources), next to other Adam
step sizes: the mean return of the initial and of the final policy on fresh evaluation episodes (the LQG: its exact
expected return), per env::

    python -m sb3_mistransfer.experiments.defaults                      # every shipped env and Pendulum-v1, ~10 min
    python -m sb3_mistransfer.experiments.defaults --envs Pendulum-v1 --episodes 2000 --learning-rates 0.03
"""

import argparse
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.mis_gpomdp import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.mis_gpomdp import DEFAULT_LEARNING_RATE

#: target episodes per env (the budgets of docs/mis_gpomdp.md, "Defaults")
BUDGETS = {
    "mistransfer/LQG1D-v0": 500,
    "mistransfer/LQR-v0": 500,
    "mistransfer/ContinuousCartPole-v0": 300,
    "mistransfer/Minigolf-v0": 600,
    "Pendulum-v1": 300,
}


def _score(env_id: str, model: MISGPOMDP, episodes: int, seed: int) -> float:
    """Mean return of the model's (stochastic) policy: exact on the LQG, else on fresh episodes."""
    if env_id == "mistransfer/LQG1D-v0":
        std = float(np.exp(model.policy.get_log_std())[0])
        return float(gym.make(env_id).unwrapped.expected_return(model.get_policy_params(), std))  # type: ignore[attr-defined]
    env = Monitor(gym.make(env_id))
    env.reset(seed=seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=False)
    return float(mean)  # type: ignore[arg-type]


def one_run(env_id: str, learning_rate: float, seed: int, episodes: int, evaluations: int) -> dict[str, Any]:
    """:return: the initial and final scores of one default run with Adam at ``learning_rate``"""
    warnings.simplefilter("ignore")
    start = time.process_time()
    model = MISGPOMDP(env_id, learning_rate=learning_rate, seed=seed)
    before = _score(env_id, model, evaluations, 10_000 + seed)
    model.learn(episodes * model.trajectory_buffer.horizon)  # type: ignore[union-attr]
    after = _score(env_id, model, evaluations, 10_000 + seed)
    return {
        "env": env_id,
        "lr": learning_rate,
        "seed": seed,
        "before": before,
        "after": after,
        "cpu": time.process_time() - start,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """:param argv: command-line arguments"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(BUDGETS), help="env ids (default: the shipped ones, Pendulum-v1)")
    parser.add_argument("--learning-rates", type=float, nargs="+", default=[DEFAULT_LEARNING_RATE, 0.05, 0.1])
    parser.add_argument("--seeds", type=int, default=4, help="seeds per env and step (default 4)")
    parser.add_argument("--episodes", type=int, default=None, help="target episodes per run (default: per env)")
    parser.add_argument("--eval-episodes", type=int, default=100, help="fresh evaluation episodes (default 100)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    args = parser.parse_args(argv)
    jobs = [
        (env_id, lr, seed, args.episodes or BUDGETS.get(env_id, 300), args.eval_episodes)
        for env_id in args.envs
        for lr in args.learning_rates
        for seed in range(args.seeds)
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one_run, *zip(*jobs, strict=True)))
    print(f"MISGPOMDP(env, learning_rate=...) (Adam, PDCV sample reuse), {args.seeds} seeds; mean return before -> after")
    print("| env | target episodes | theta_0 | " + " | ".join(f"Adam {lr:g}" for lr in args.learning_rates) + " |")
    print("|---|---|---|" + "---|" * len(args.learning_rates))
    for env_id in args.envs:
        mine = [r for r in rows if r["env"] == env_id]
        cells = []
        for lr in args.learning_rates:
            after = np.array([r["after"] for r in mine if r["lr"] == lr])
            spread = after.std(ddof=1) / np.sqrt(after.size) if after.size > 1 else 0.0
            cells.append(f"{after.mean():.1f} ± {spread:.1f}")
        before = np.mean([r["before"] for r in mine])
        budget = args.episodes or BUDGETS.get(env_id, 300)
        print(f"| {env_id} | {budget} | {before:.1f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
