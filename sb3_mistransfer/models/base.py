"""Interfaces of transition models and target-model estimators."""

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer


@runtime_checkable
class TransitionModel(Protocol):
    """A task's transition density, batched over the first axis (float64); actions are unclipped."""

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray: ...


class ModelEstimator(ABC):
    """
    Supplies the target task's transition log-density used in the importance weights.

    ``update`` runs after every new target batch; when it returns True the buffer recomputes the target-task
    model columns of its cache (and only those). ``fixed = True`` declares the model never changes.
    """

    fixed: bool = False

    def setup(
        self,
        target_model: TransitionModel | None,
        env_id: str,
        task: dict[str, Any],
        observation_space: spaces.Box,
        action_space: spaces.Box,
    ) -> None:
        """
        Called once when the learner knows its target.

        :param target_model: the target env's exact model, when it has one (estimators must not use it to fit)
        :param env_id: target env id
        :param task: target task parameters
        :param observation_space: observation space
        :param action_space: action space
        """
        self.observation_space = observation_space
        self.action_space = action_space

    def update(self, buffer: "TrajectoryBuffer") -> bool:
        """
        Refit on the buffer's data.

        :param buffer: all trajectories (sources and target batches)
        :return: whether the model changed
        """
        return False

    @abstractmethod
    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Log-density of ``next_obs`` under the current estimate of the target model, ``(N,)``."""
