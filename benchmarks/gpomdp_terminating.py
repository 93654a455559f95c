"""
GPOMDP learning curves on the envs whose episodes terminate (cart-pole, minigolf), batch 10 and batch n_min.

Runs plain GPOMDP (leave-one-out optimal baseline) with the paper's step sizes for several seeds and evaluates the
policy reached after 100, 200, ... target episodes by Monte-Carlo episodes with fixed evaluation seeds (the same
episodes for every run), so curves of two versions of the code can be compared run by run. It runs on the checkout
in the current directory: to measure another version, run it from that checkout's root.

    python benchmarks/gpomdp_terminating.py [--seeds 5] [--episodes 300] [--eval-episodes 100]
"""

import argparse
import os
import sys
import time
from typing import Any

import numpy as np

sys.path.insert(0, os.getcwd())  # measure the checkout this is run from

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback

import envs  # noqa: F401
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.common.distributions import linear_density

MINIGOLF_FEATURES = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
#: env -> (learner settings of the paper's Table 1, n_min, horizon)
SETTINGS: dict[str, tuple[dict[str, Any], int, int]] = {
    "mistransfer/ContinuousCartPole-v0": ({"optimizer": "sgd", "learning_rate": 1e-3, "policy_kwargs": {}}, 3, 200),
    "mistransfer/Minigolf-v0": ({"optimizer": "adam", "learning_rate": 1e-2, "policy_kwargs": MINIGOLF_FEATURES}, 5, 20),
}


class ParameterTracker(BaseCallback):
    """Records (target episodes so far, theta) before every batch and at the end."""

    def __init__(self) -> None:
        super().__init__()
        self.history: list[tuple[int, np.ndarray]] = []
        self._episodes = 0

    def _on_rollout_start(self) -> None:
        self.history.append((self._episodes, self.model.get_policy_params()))  # type: ignore[attr-defined]

    def _on_rollout_end(self) -> None:
        self._episodes += int(self.model.batch_size_episodes)  # type: ignore[attr-defined]

    def _on_training_end(self) -> None:
        self.history.append((self._episodes, self.model.get_policy_params()))  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return True


def evaluate(env_id: str, theta: np.ndarray, policy_kwargs: dict[str, Any], n: int, horizon: int, seed: int) -> float:
    """Mean undiscounted return of ``n`` episodes of the stochastic policy ``theta`` (fixed evaluation seed)."""
    env = gym.make(env_id)
    u = env.unwrapped
    rng = np.random.default_rng(seed)
    u.np_random = rng  # type: ignore[misc]
    family = linear_density(policy_kwargs, int(env.observation_space.shape[0]), 1)  # type: ignore[index]
    state = np.stack([u._initial_state() for _ in range(n)])  # type: ignore[attr-defined]
    alive = np.ones(n, dtype=bool)
    total = np.zeros(n)
    for _ in range(horizon):
        index = np.flatnonzero(alive)
        if index.size == 0:
            break
        s = state[index]
        a = family.sample(theta, s, rng)
        s2 = u.transition_model.sample(s, a, rng)  # type: ignore[attr-defined]
        total[index] += u.reward_fn(s, a, s2)  # type: ignore[attr-defined]
        alive[index] = ~u.is_terminal(s2)  # type: ignore[attr-defined]
        state[index] = s2
    return float(total.mean())


def curve(env_id: str, batch: int, seed: int, episodes: int, checkpoints: list[int], eval_episodes: int) -> list[float]:
    settings, _, horizon = SETTINGS[env_id]
    model = MISGPOMDP("LinearPolicy", env_id, estimator="GPOMDP", batch_episodes=batch, seed=seed, **settings)
    tracker = ParameterTracker()
    first = True
    while tracker._episodes < episodes:  # one iteration per call: the budget is counted in episodes, not steps
        model.learn(total_timesteps=1, callback=tracker, reset_num_timesteps=first)
        first = False
    values = []
    for checkpoint in checkpoints:
        theta = [t for e, t in tracker.history if e <= checkpoint][-1]
        values.append(evaluate(env_id, theta, settings["policy_kwargs"], eval_episodes, horizon, seed=10_000 + checkpoint))
    return values


def main(argv: list[str] | None = None) -> None:
    """
    :param argv: command-line arguments
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5, help="runs per configuration (default: 5)")
    parser.add_argument("--episodes", type=int, default=300, help="target episodes per run (default: 300)")
    parser.add_argument("--eval-episodes", type=int, default=100, help="Monte-Carlo episodes per evaluation (default: 100)")
    args = parser.parse_args(argv)
    checkpoints = list(range(0, args.episodes + 1, 100))
    print(f"code: {os.getcwd()}; mean (s.e.) return of the iterate after k target episodes, {args.seeds} seeds")
    for env_id, (_, n_min, _) in SETTINGS.items():
        for batch in (10, n_min):
            start = time.perf_counter()
            runs = np.array(
                [curve(env_id, batch, s, args.episodes, checkpoints, args.eval_episodes) for s in range(args.seeds)]
            )
            means, errors = runs.mean(axis=0), runs.std(axis=0, ddof=1) / np.sqrt(args.seeds)
            cells = "  ".join(f"{k}: {m:7.2f} ({e:5.2f})" for k, m, e in zip(checkpoints, means, errors, strict=True))
            print(f"{env_id.split('/')[1]:>24} batch {batch:2d}  {cells}   [{time.perf_counter() - start:.0f} s]")


if __name__ == "__main__":
    main()
