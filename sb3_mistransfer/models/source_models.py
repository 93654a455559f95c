"""
``source_models="estimated"`` (paper Remark 4.1 and Appendix B): one GP model per source task, fitted in batch
from that task's own transitions before learning and plugged in as the source densities.

The source data never grow, so each model is fitted once (when its task first appears in the learner's data);
the training set is a uniform random subset of the task's transitions (every policy of the task is represented,
unlike the target's most recent window). Source tasks whose models the data cannot tell apart (held-out
log-likelihood, :mod:`sb3_mistransfer.models.pooling`) get one model fitted on their pooled transitions, so that
their densities cancel exactly from the weights between them.
"""

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.models.base import ModelContext
from sb3_mistransfer.models.gp import GPSettings, GPTransitionModel, fit_gp_model, fit_kernel, random_subset
from sb3_mistransfer.models.likelihoods import Likelihood
from sb3_mistransfer.models.pooling import indistinguishable_groups

#: default training-set size of a source model (fitted once, so larger than the target's default)
DEFAULT_SOURCE_SAMPLES = 1000


def source_model_settings(kwargs: Mapping[str, Any] | None) -> GPSettings:
    """
    Validate ``source_model_kwargs`` (the :class:`GPSettings` fields; ``max_gp_samples`` defaults to 1000).

    :param kwargs: the user's keyword arguments
    :return: the settings
    """
    values = dict(kwargs or {})
    values.setdefault("max_gp_samples", DEFAULT_SOURCE_SAMPLES)
    try:
        return GPSettings(**values)
    except TypeError as error:
        allowed = sorted(GPSettings.__dataclass_fields__)
        raise ValueError(f"source_model_kwargs: {error}; allowed keys: {allowed}") from error


def task_transitions_of(
    datasets: Sequence[TrajectoryDataset], exclude_key: str
) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """
    Every valid transition of every task other than ``exclude_key`` in the datasets, grouped by task key.

    :param datasets: the learner's datasets
    :param exclude_key: the target task's key
    :return: ``{task key: (obs, actions, next_obs)}`` in data order
    """
    pieces: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for dataset in datasets:
        for j, comp in enumerate(dataset.components):
            if comp.task_key != exclude_key:
                pieces.setdefault(comp.task_key, []).append(dataset.episodes_of(j).valid())
    return {
        key: tuple(np.concatenate([p[i] for p in parts]) for i in range(3))  # type: ignore[misc]
        for key, parts in pieces.items()
    }


def task_episode_lengths(datasets: Sequence[TrajectoryDataset], exclude_key: str) -> dict[str, float]:
    """
    :param datasets: the learner's datasets
    :param exclude_key: the target task's key
    :return: ``{task key: mean number of transitions per episode}`` of every other task
    """
    steps: dict[str, list[int]] = {}
    for dataset in datasets:
        for j, comp in enumerate(dataset.components):
            if comp.task_key != exclude_key:
                episodes = dataset.episodes_of(j)
                total = steps.setdefault(comp.task_key, [0, 0])
                total[0] += int(episodes.lengths.sum())
                total[1] += len(episodes)
    return {key: total / max(count, 1) for key, (total, count) in steps.items()}


def _fit_one(
    transitions: tuple[np.ndarray, np.ndarray, np.ndarray],
    likelihood: Likelihood,
    settings: GPSettings,
    context: ModelContext,
    what: str,
) -> GPTransitionModel:
    obs, actions, next_obs = transitions
    pick = random_subset(obs.shape[0], int(settings.max_gp_samples), context.rng)
    data = (obs[pick], actions[pick], next_obs[pick])
    kernel = fit_kernel(*data, likelihood, settings, context) if settings.fit_hyperparameters else None
    return fit_gp_model(*data, likelihood, settings, context, kernel, what=what)


def fit_source_models(
    transitions: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    settings: GPSettings,
    context: ModelContext,
    episode_lengths: Mapping[str, float] | None = None,
) -> dict[str, GPTransitionModel]:
    """
    Fit one GP model per source task, then one model per group of tasks the data cannot tell apart
    (``settings.pool_indistinguishable`` and ``episode_lengths`` given), on the group's pooled transitions.

    :param transitions: ``{task key: (obs, actions, next_obs)}``
    :param settings: GP settings of the source models
    :param context: the target context (spaces, declared structure, random stream)
    :param episode_lengths: ``{task key: mean episode length}`` (the unit of the held-out comparison)
    :return: ``{task key: model}`` (tasks of one group share the same model object)
    """
    likelihood = settings.make_likelihood(context)
    models = {
        key: _fit_one(data, likelihood, settings, context, f"the estimated model of source task {key}")
        for key, data in transitions.items()
    }
    if not settings.pool_indistinguishable or episode_lengths is None or len(models) < 2:
        return models
    for group in indistinguishable_groups(models, episode_lengths):
        if len(group) < 2:
            continue
        pooled = tuple(np.concatenate([transitions[key][i] for key in group]) for i in range(3))
        shared = _fit_one(pooled, likelihood, settings, context, f"the estimated model of source tasks {group}")  # type: ignore[arg-type]
        models.update(dict.fromkeys(group, shared))
    return models


__all__ = [
    "DEFAULT_SOURCE_SAMPLES",
    "fit_source_models",
    "source_model_settings",
    "task_episode_lengths",
    "task_transitions_of",
]
