"""The paper's 1-D LQG transfer setting (Section 6.1, Table 1): source presets and a runner that tracks |theta - K*|."""

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import TrajectoryDataset, collect_dataset
from sb3_mistransfer.estimators.table import is_on_policy_estimator
from sb3_mistransfer.mis_gpomdp import MISGPOMDP

ENV_ID = "mistransfer/LQG1D-v0"
#: behaviour gains of the source policies (Table 1: theta in {-0.1, ..., -0.8})
SOURCE_GAINS = [[-0.1 * k] for k in range(1, 9)]
THETA_0 = -0.1
#: paper hyper-parameters (Table 1, LQR transfer): SGD 1e-5, adaptive batch n_min 5, ESS_min 20; GPOMDP batch 10
PAPER_HYPERPARAMETERS: dict[str, Any] = {
    "optimizer": "sgd",
    "learning_rate": 1e-5,
    "n_min": 5,
    "ess_min": 20,
    "batch_episodes": 10,
}


def sample_source_tasks(n_tasks: int = 5, seed: int = 0) -> list[dict[str, float]]:
    """
    Source tasks of the LQR transfer experiment: ``A ~ U[0.6, 1.4]``, ``B ~ U[0.8, 1.2]``.

    :param n_tasks: number of tasks
    :param seed: sampler seed
    :return: ``gym.make`` kwargs per task
    """
    rng = np.random.default_rng(seed)
    return [{"A": float(rng.uniform(0.6, 1.4)), "B": float(rng.uniform(0.8, 1.2))} for _ in range(n_tasks)]


def paper_sources(seed: int = 0, n_tasks: int = 5, episodes_per_pair: int = 20) -> TrajectoryDataset:
    """
    :param seed: seed of the task sampler and of the data
    :param n_tasks: number of source tasks
    :param episodes_per_pair: episodes per (task, gain) pair
    :return: the source dataset (5 tasks x 8 gains x 20 episodes = 800 trajectories by default)
    """
    return collect_dataset(ENV_ID, sample_source_tasks(n_tasks, seed), SOURCE_GAINS, episodes_per_pair, seed=seed)


def optimal_gain() -> float:
    """:return: K* of the target task."""
    return float(gym.make(ENV_ID).unwrapped.optimal_gain())  # type: ignore[attr-defined]


class GainTracker(BaseCallback):
    """Records ``(target episodes collected so far, theta)`` before every batch (and at the end of training)."""

    def __init__(self) -> None:
        super().__init__()
        self.episodes: list[int] = []
        self.thetas: list[float] = []
        self._collected = 0

    def _on_rollout_start(self) -> None:
        self.episodes.append(self._collected)
        self.thetas.append(float(self.model.get_policy_params()[0]))  # type: ignore[attr-defined]

    def _on_rollout_end(self) -> None:
        self._collected += int(self.model.batch_size_episodes)  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.episodes.append(self._collected)
        self.thetas.append(float(self.model.get_policy_params()[0]))  # type: ignore[attr-defined]


@dataclass
class RunResult:
    """|theta - K*| after each iteration of one run."""

    estimator: str
    seed: int
    episodes: np.ndarray
    distances: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    def distance_at(self, n_episodes: int) -> float:
        """:return: the distance of the last iterate obtained with at most ``n_episodes`` target episodes."""
        index = int(np.searchsorted(self.episodes, n_episodes, side="right")) - 1
        return float(self.distances[max(index, 0)])

    def episodes_to_reach(self, tolerance: float) -> int | None:
        """:return: target episodes until ``|theta - K*| < tolerance`` first holds (None: not within the budget)."""
        hits = np.flatnonzero(self.distances < tolerance)
        return int(self.episodes[hits[0]]) if hits.size else None


def run(
    estimator: str,
    seed: int,
    target_episodes: int,
    sources: TrajectoryDataset | None = None,
    progress_bar: bool = False,
    verbose: int = 0,
    **kwargs: Any,
) -> RunResult:
    """
    One learning run on the target LQG task from ``theta_0 = -0.1``.

    :param estimator: estimator name
    :param seed: learner seed
    :param target_episodes: budget in target episodes (converted to env steps, T = 20)
    :param sources: source data (ignored by GPOMDP/REINFORCE); None = sample reuse only
    :param progress_bar: show SB3's progress bar
    :param verbose: SB3 verbosity
    :param kwargs: overrides of :data:`PAPER_HYPERPARAMETERS` and other MISGPOMDP arguments
    :return: the distance curve
    """
    params = {**PAPER_HYPERPARAMETERS, **kwargs}
    transfer = not is_on_policy_estimator(estimator)
    model = MISGPOMDP(
        "LinearPolicy",
        ENV_ID,
        sources=sources if transfer else None,
        estimator=estimator,
        policy_kwargs={"theta_init": [THETA_0]},
        seed=seed,
        verbose=verbose,
        **params,
    )
    tracker = GainTracker()
    model.learn(total_timesteps=target_episodes * 20, callback=tracker, progress_bar=progress_bar)
    k_star = optimal_gain()
    return RunResult(
        estimator=model.estimator,
        seed=seed,
        episodes=np.array(tracker.episodes),
        distances=np.abs(np.array(tracker.thetas) - k_star),
        info={"theta": float(model.get_policy_params()[0]), "ess": model.last_ess, "k_star": k_star},
    )
