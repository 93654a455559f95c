"""The "ideal" model estimator: the target environment's own exact transition model."""

from collections.abc import Mapping
from typing import Any

import numpy as np

from sb3_mistransfer.common.tasks import describe_task
from sb3_mistransfer.models.base import ModelContext, ModelEstimator
from sb3_mistransfer.models.pseudo_likelihood import density_of


class IdealModelEstimator(ModelEstimator):
    """
    Uses the exact target model (the paper's "ideal" curves); it never changes, so no cache is recomputed. A
    deterministic exact model is weighted with the run's pseudo-likelihood around its mean.
    """

    fixed = True

    def setup(self, context: ModelContext) -> None:
        super().setup(context)
        if context.target_model is None:
            raise ValueError(ideal_unavailable_message(context.env_id, context.task))
        self.model = density_of(context.target_model, context.pseudo_likelihood, "the exact target model")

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


def ideal_unavailable_message(env_id: str, task: Mapping[str, Any], other_tasks: list[str] | None = None) -> str:
    """
    :param env_id: target env id
    :param task: target task
    :param other_tasks: descriptions of the source tasks that need the target density
    :return: the error of ``model_estimator='ideal'`` on a target without an exact density, naming the options
    """
    needed = f" to weight the trajectories of {', '.join(other_tasks)}" if other_tasks else ""
    return (
        f"model_estimator='ideal' needs the exact transition density of the target task {describe_task(env_id, task)}"
        f"{needed}, but the env exposes none (env.unwrapped.transition_model with log_prob(obs, actions, next_obs)). "
        "Estimate it from the target data instead: model_estimator='gp' (Gaussian-process plug-in), 'rkhs' "
        "(MSE-aware, paper Prop. 4.2) or 'discrete' with model_estimator_kwargs={'candidates': [...]}; add "
        "source_models='estimated' when the source tasks have no exact density either. Sources of the target task "
        "itself need no model (sample reuse)."
    )
