"""The "ideal" model estimator: the target environment's own exact transition model."""

from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_mistransfer.models.base import ModelEstimator, TransitionModel


class IdealModelEstimator(ModelEstimator):
    """Uses the exact target model (the paper's "ideal" curves); it never changes, so no cache is recomputed."""

    fixed = True

    def setup(
        self,
        target_model: TransitionModel | None,
        env_id: str,
        task: dict[str, Any],
        observation_space: spaces.Box,
        action_space: spaces.Box,
    ) -> None:
        super().setup(target_model, env_id, task, observation_space, action_space)
        if target_model is None:
            raise ValueError(
                f"model_estimator='ideal' needs the target env ({env_id}) to expose an exact `transition_model` "
                "(env.unwrapped.transition_model with log_prob(obs, actions, next_obs))"
            )
        self.model = target_model

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.model.log_prob(obs, actions, next_obs), dtype=np.float64)


class CancellingModelEstimator(ModelEstimator):
    """
    Log-density 0 for every transition: exact whenever *all* components share the target dynamics (sample
    reuse without sources), because the target model then cancels from every weight and control variate.
    """

    fixed = True

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return np.zeros(np.asarray(obs).shape[0])
