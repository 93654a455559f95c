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
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.mis_gpomdp.config import check_observation_wrappers, check_sources, check_vec_normalize
from sb3_mistransfer.mis_gpomdp.target import TargetTask, describe_target
from sb3_mistransfer.mis_gpomdp.task_models import ModelChoice, build_task_models
from sb3_mistransfer.models import ModelEstimator
from sb3_mistransfer.models.base import ModelContext, SourceTasksGetter
from sb3_mistransfer.models.pseudo_likelihood import PseudoLikelihood

if TYPE_CHECKING:
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP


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


def source_datasets(model: "MISGPOMDP") -> list[TrajectoryDataset]:
    """The ``sources`` argument as the list of datasets the buffer starts with (empty for GPOMDP/REINFORCE)."""
    sources = model.sources
    if isinstance(sources, (str, os.PathLike)):
        sources = TrajectoryDataset.load(sources)
    elif sources is not None and not isinstance(sources, TrajectoryDataset):
        raise TypeError(f"sources must be a TrajectoryDataset or a path to one, got {type(sources).__name__}")
    if sources is None:
        return []
    if not model.is_transfer:
        warn_user(f"estimator {model.estimator} uses only the last target batch: the sources are ignored")
        return []
    if len(sources) == 0:
        warn_user(
            "sources is an empty dataset: no source data is transferred, the run is plain sample reuse of the "
            "learner's own batches",
        )
        return []
    check_sources(model, sources)
    return [sources]


def model_choice(model: "MISGPOMDP") -> ModelChoice:
    """The learner's configured densities: target-model estimator and source models."""
    return ModelChoice(
        model.is_transfer,
        model.model_estimator,
        model.model_estimator_kwargs,
        model.source_models,
        model.source_model_kwargs,
        model.pseudo_likelihood_std,
    )


def model_context(
    model: "MISGPOMDP",
    target: TargetTask,
    gamma: float,
    stream: str,
    source_tasks: SourceTasksGetter | None = None,
    pseudo_likelihood: PseudoLikelihood | None = None,
) -> ModelContext:
    """What the model estimators may know about the target, with their own random stream ``stream`` of the run."""

    def current_policy() -> tuple[Any, np.ndarray]:
        return model.policy.density_family(), model.policy.get_params()

    return ModelContext(
        env_id=target.env_id,
        task=target.task,
        observation_space=model.observation_space,  # type: ignore[arg-type]
        action_space=model.action_space,  # type: ignore[arg-type]
        horizon=target.horizon,
        gamma=gamma,
        rng=model._seeds.generator(stream),
        target_model=target.model,
        stochastic_coordinates=target.stochastic_coordinates,
        transition_noise=target.transition_noise,
        is_terminal=target.is_terminal,
        policy=current_policy,
        source_tasks=source_tasks,
        pseudo_likelihood=pseudo_likelihood,
    )


def run_pseudo_likelihood(model: "MISGPOMDP", target: TargetTask) -> PseudoLikelihood:
    """
    The run's treatment of deterministic transitions, for a new buffer: once they were detected, every rebuild
    (and a loaded model) keeps the scale, recorded in ``model.pseudo_likelihood_scale``.
    """
    obs_dim = int(np.prod(model.observation_space.shape))  # type: ignore[arg-type]
    pseudo = PseudoLikelihood(model.pseudo_likelihood_std, obs_dim, target.env_id)
    if pseudo.enabled and model.pseudo_likelihood_scale is not None:
        pseudo.restore(np.asarray(model.pseudo_likelihood_scale, dtype=np.float64))
    return pseudo


def new_buffer(
    model: "MISGPOMDP",
    target: TargetTask,
    estimator: ModelEstimator | None,
    gamma: float,
    resolver: Callable[[Component], TransitionModel],
) -> TrajectoryBuffer:
    """An empty buffer for ``target`` with the learner's settings; without a model estimator it keeps no mixture cache."""
    return TrajectoryBuffer(
        horizon=target.horizon,
        obs_dim=int(np.prod(model.observation_space.shape)),  # type: ignore[arg-type]
        action_dim=model.policy.action_dim,
        gamma=gamma,
        target_key=target.key,
        target_model=estimator,
        model_resolver=resolver,
        target_reward_fn=target.reward_fn,
        cv_groups=model.cv_groups,  # type: ignore[arg-type]
        max_trajectories=model.max_trajectories,
        max_components=model.max_components,
    )


def build_learner_data(model: "MISGPOMDP", datasets: list[TrajectoryDataset]) -> LearnerData:
    """
    The target, models and buffer for the learner's current env, with ``datasets`` added; the learner is not changed.

    :param model: the learner (its env, settings, policy and random streams are read)
    :param datasets: the trajectories to start from
    :return: what the learner commits
    """
    assert model.env is not None
    check_vec_normalize(model.env)
    check_observation_wrappers(model.env, model.is_transfer)
    target = describe_target(model.env, model.horizon)
    gamma = float(target.gamma) if model._gamma_from_env and target.gamma is not None else float(model.gamma)
    pseudo = run_pseudo_likelihood(model, target)
    models = build_task_models(model_choice(model), target, datasets, partial(model_context, model, target, gamma), pseudo)
    estimator = models.estimator
    buffer = new_buffer(model, target, estimator, gamma, models.resolve)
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


__all__ = ["LearnerData", "build_learner_data", "model_choice", "model_context", "new_buffer", "source_datasets"]
