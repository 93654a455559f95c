"""
The data a MISGPOMDP learner starts from: its sources as datasets, the target's description, the models of every
task (exact or estimated, with the pseudo-likelihood of deterministic dynamics) and the buffer that holds it all.

:func:`build_learner_data` computes everything without touching the learner, so that a refused dataset
(``load_dataset``, ``set_env``) leaves the learner's data as they were; the learner commits the result.
"""

import os
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.mixture_cache import CVGroups
from sb3_mistransfer.common.seeding import RunSeeds
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.estimators.table import estimator_spec
from sb3_mistransfer.mis_gpomdp.config import check_observation_wrappers, check_sources, check_vec_normalize
from sb3_mistransfer.mis_gpomdp.target import TargetTask, describe_target
from sb3_mistransfer.mis_gpomdp.task_models import ModelChoice, build_task_models
from sb3_mistransfer.models import ModelEstimator
from sb3_mistransfer.models.base import ModelContext, SourceTasksGetter
from sb3_mistransfer.models.pseudo_likelihood import PseudoLikelihood


@dataclass
class LearnerData:
    """
    Everything a learner's data depend on, built for its current env.

    :param target: the target task (env id, task, horizon, models, reward function)
    :param gamma: the run's discount factor
    :param buffer: the buffer with the given datasets added (and the estimated target model fitted on them)
    :param estimator: the target-model estimator (``None`` for on-policy estimators)
    :param estimated_sources: the estimated model of each source task, by task key
    :param refit_sources_on_detection: the source models were fitted before deterministic dynamics were detected
    :param pseudo: the run's pseudo-likelihood of deterministic transitions
    """

    target: TargetTask
    gamma: float
    buffer: TrajectoryBuffer
    estimator: ModelEstimator | None
    estimated_sources: dict[str, TransitionModel]
    refit_sources_on_detection: bool
    pseudo: PseudoLikelihood


@dataclass(frozen=True)
class DataSettings:
    """
    What a learner's data depend on besides its env and datasets (read from the learner once per build).

    :param observation_space: the learner's observation space
    :param action_space: its action space
    :param action_dim: the policy's action dimension
    :param horizon: the ``horizon`` argument (None: the env's time limit)
    :param gamma: the ``gamma`` argument's value
    :param gamma_from_env: whether ``gamma`` was left to the env
    :param estimator: the canonical estimator name
    :param cv_fit: its control-variate fit
    :param cv_groups: the mixture control-variate groups
    :param max_trajectories: cap on the stored trajectories
    :param max_components: cap on the stored components
    :param models: the configured densities (target-model estimator and source models)
    :param pseudo_likelihood_scale: the scale found for deterministic dynamics in an earlier build (or a saved run)
    :param current_policy: ``() -> (density family, parameters)`` of the learner's current policy
    :param seeds: the run's seeds (each model estimator gets its own stream)
    """

    observation_space: spaces.Space
    action_space: spaces.Space
    action_dim: int
    horizon: int | None
    gamma: float
    gamma_from_env: bool
    estimator: str
    cv_fit: str
    cv_groups: CVGroups
    max_trajectories: int | None
    max_components: int | None
    models: ModelChoice
    pseudo_likelihood_scale: list[float] | None
    current_policy: Callable[[], tuple[PolicyDensity, np.ndarray]]
    seeds: RunSeeds

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]


def source_datasets(
    sources: Any, estimator: str, cv_fit: str, observation_space: spaces.Space, action_space: spaces.Space
) -> list[TrajectoryDataset]:
    """
    :param sources: the ``sources`` argument: a dataset, the path of one, or None
    :param estimator: the canonical estimator name
    :param cv_fit: its control-variate fit
    :param observation_space: the learner's observation space (the sources' must match)
    :param action_space: the learner's action space
    :return: the list of datasets the buffer starts with (empty for GPOMDP/REINFORCE)
    """
    if isinstance(sources, (str, os.PathLike)):
        sources = TrajectoryDataset.load(sources)
    elif sources is not None and not isinstance(sources, TrajectoryDataset):
        raise TypeError(f"sources must be a TrajectoryDataset or a path to one, got {type(sources).__name__}")
    if sources is None:
        return []
    if not estimator_spec(estimator).transfer:
        warn_user(f"estimator {estimator} uses only the last target batch: the sources are ignored")
        return []
    if len(sources) == 0:
        warn_user(
            "sources is an empty dataset: no source data is transferred, the run is plain sample reuse of the "
            "learner's own batches",
        )
        return []
    check_sources(estimator, cv_fit, observation_space, action_space, sources)
    return [sources]


def model_context(
    settings: DataSettings,
    target: TargetTask,
    gamma: float,
    stream: str,
    source_tasks: SourceTasksGetter | None = None,
    pseudo_likelihood: PseudoLikelihood | None = None,
) -> ModelContext:
    """What the model estimators may know about the target, with their own random stream ``stream`` of the run."""
    return ModelContext(
        env_id=target.env_id,
        task=target.task,
        observation_space=settings.observation_space,  # type: ignore[arg-type]
        action_space=settings.action_space,  # type: ignore[arg-type]
        horizon=target.horizon,
        gamma=gamma,
        rng=settings.seeds.generator(stream),
        target_model=target.model,
        stochastic_coordinates=target.stochastic_coordinates,
        transition_noise=target.transition_noise,
        is_terminal=target.is_terminal,
        policy=settings.current_policy,
        source_tasks=source_tasks,
        pseudo_likelihood=pseudo_likelihood,
    )


def run_pseudo_likelihood(settings: DataSettings, target: TargetTask) -> PseudoLikelihood:
    """
    The run's treatment of deterministic transitions, for a new buffer: once they were detected, every rebuild
    (and a loaded model) keeps the scale (``settings.pseudo_likelihood_scale``).
    """
    pseudo = PseudoLikelihood(settings.models.pseudo_likelihood_std, settings.obs_dim, target.env_id)
    if pseudo.enabled and settings.pseudo_likelihood_scale is not None:
        pseudo.restore(np.asarray(settings.pseudo_likelihood_scale, dtype=np.float64))
    return pseudo


def new_buffer(
    settings: DataSettings,
    target: TargetTask,
    estimator: ModelEstimator | None,
    gamma: float,
    resolver: Callable[[Component], TransitionModel],
) -> TrajectoryBuffer:
    """An empty buffer for ``target`` with the learner's settings; without a model estimator it keeps no mixture cache."""
    return TrajectoryBuffer(
        horizon=target.horizon,
        obs_dim=settings.obs_dim,
        action_dim=settings.action_dim,
        gamma=gamma,
        target_key=target.key,
        target_model=estimator,
        model_resolver=resolver,
        target_reward_fn=target.reward_fn,
        cv_groups=settings.cv_groups,
        max_trajectories=settings.max_trajectories,
        max_components=settings.max_components,
    )


def build_learner_data(env: VecEnv, settings: DataSettings, datasets: list[TrajectoryDataset]) -> LearnerData:
    """
    The target, models and buffer for a learner's env, with ``datasets`` added; nothing of the learner changes.

    :param env: the learner's (wrapped) env
    :param settings: the learner's settings
    :param datasets: the trajectories to start from
    :return: what the learner commits
    """
    check_vec_normalize(env)
    check_observation_wrappers(env, estimator_spec(settings.estimator).transfer)
    target = describe_target(env, settings.horizon)
    gamma = float(target.gamma) if settings.gamma_from_env and target.gamma is not None else float(settings.gamma)
    pseudo = run_pseudo_likelihood(settings, target)
    models = build_task_models(settings.models, target, datasets, partial(model_context, settings, target, gamma), pseudo)
    estimator = models.estimator
    buffer = new_buffer(settings, target, estimator, gamma, models.resolve)
    for dataset in datasets:
        other_envs = sorted({c.env_id for c in dataset.components} - {target.env_id})
        if other_envs:
            # Legitimate (e.g. LQR-v0 data for LQG1D-v0) when spaces and rewards agree, but worth a word.
            warn_user(
                f"sources come from {other_envs}, not the target {target.env_id}: their densities use their own "
                "models and their rewards are re-scored with the target's reward_fn",
            )
        buffer.add_dataset(dataset)
    if estimator is not None and not estimator.fixed and estimator.update(buffer):
        buffer.set_target_model(estimator)
    return LearnerData(target, gamma, buffer, estimator, models.estimated_sources, models.fitted_before_detection, pseudo)


__all__ = ["DataSettings", "LearnerData", "build_learner_data", "model_context", "new_buffer", "source_datasets"]
