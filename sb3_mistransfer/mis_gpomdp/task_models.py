"""
The transition densities a learner's buffer uses: the target-model estimator and the models of the source tasks.

Source tasks get their exact model (``source_models="known"``: rebuilt from each component's env id and task) or one
model fitted in batch on their own data before learning (``"estimated"``, Remark 4.1 of the paper). The target gets
the chosen model estimator (Section 4): the env's exact model (``"ideal"``), or one estimated from data.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from sb3_mistransfer.common.tasks import describe_task
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.mis_gpomdp.target import TargetTask
from sb3_mistransfer.models import CancellingModelEstimator, ModelEstimator, make_model_estimator, make_task_model
from sb3_mistransfer.models.base import ModelContext, SourceTasksGetter
from sb3_mistransfer.models.ideal import ideal_unavailable_message
from sb3_mistransfer.models.pseudo_likelihood import PseudoLikelihood, PseudoLikelihoodStd, density_of, is_deterministic
from sb3_mistransfer.models.source_models import (
    fit_source_models,
    source_model_settings,
    task_episode_lengths,
    task_transitions_of,
)

#: ``(random stream name, source tasks getter, pseudo-likelihood) -> context`` of the learner's target
ContextFactory = Callable[[str, SourceTasksGetter | None, PseudoLikelihood], ModelContext]


@dataclass(frozen=True)
class ModelChoice:
    """
    The user's choice of densities.

    :param transfer: whether the estimator uses importance weights (on-policy estimators need no densities)
    :param model_estimator: the target-model estimator, a name or an instance
    :param model_estimator_kwargs: keyword arguments of a named estimator
    :param source_models: ``"known"`` or ``"estimated"``
    :param source_model_kwargs: GP settings of estimated source models
    :param pseudo_likelihood_std: how (near-)deterministic transitions are weighted (``"auto"``, a scale or ``None``)
    """

    transfer: bool
    model_estimator: str | ModelEstimator
    model_estimator_kwargs: dict[str, Any] | None
    source_models: str
    source_model_kwargs: dict[str, Any] | None
    pseudo_likelihood_std: PseudoLikelihoodStd = "auto"


@dataclass
class TaskModels:
    """
    The densities of one buffer.

    :param estimator: the target-model estimator (None for on-policy estimators)
    :param resolve: the model of a source task from one of its components (cached per task)
    :param estimated_sources: the fitted source models by task key (empty unless ``source_models="estimated"``)
    :param fitted_before_detection: estimated source models were fitted before the run's dynamics were found
        deterministic (they must be refitted once they are, so that every model uses the pseudo-likelihood)
    """

    estimator: ModelEstimator | None
    resolve: Callable[[Component], TransitionModel]
    estimated_sources: dict[str, TransitionModel]
    fitted_before_detection: bool = False


def source_model(
    choice: ModelChoice,
    target: TargetTask,
    estimated: dict[str, TransitionModel],
    component: Component,
    pseudo_likelihood: PseudoLikelihood | None = None,
) -> TransitionModel:
    """
    The density of a source task: exact (``source_models="known"``; the run's pseudo-likelihood around its mean if
    it is deterministic) or fitted from its data ("estimated").

    :param choice: the user's choice of densities
    :param target: the target task (for messages)
    :param estimated: the estimated source models by task key
    :param component: a component of the source task
    :param pseudo_likelihood: the run's treatment of deterministic transitions
    """
    if choice.source_models == "estimated":
        return estimated[component.task_key]
    try:
        model = make_task_model(component.env_id, component.task)
        return density_of(
            model, pseudo_likelihood, f"the exact model of source task {describe_task(component.env_id, component.task)}"
        )
    except ValueError as error:
        raise ValueError(
            f"{error}. The source task {describe_task(component.env_id, component.task)} differs from the target "
            f"task {describe_task(target.env_id, target.task)}, so its trajectories need its transition density: "
            "use source_models='estimated' to fit one model per source task from its own data (and "
            "model_estimator='gp', 'rkhs' or 'discrete' if the target has no density either), or leave out these "
            "sources"
        ) from error


def _target_model_estimator(
    choice: ModelChoice,
    target: TargetTask,
    datasets: Sequence[TrajectoryDataset],
    context: ModelContext,
) -> ModelEstimator | None:
    if not choice.transfer:
        return None
    estimator: ModelEstimator
    other_tasks = sorted({describe_task(c.env_id, c.task) for d in datasets for c in d.components if c.task_key != target.key})
    if choice.model_estimator == "ideal" and (target.model is None or is_deterministic(target.model)) and not other_tasks:
        # Sample reuse only: every component shares the target dynamics, so the model cancels exactly (a density
        # that does not exist or a deterministic one alike).
        estimator = CancellingModelEstimator()
    elif choice.model_estimator == "ideal" and target.model is None:
        raise ValueError(ideal_unavailable_message(target.env_id, target.task, other_tasks))
    else:
        estimator = make_model_estimator(choice.model_estimator, choice.model_estimator_kwargs)
    estimator.setup(context)
    return estimator


def build_task_models(
    choice: ModelChoice,
    target: TargetTask,
    datasets: Sequence[TrajectoryDataset],
    make_context: ContextFactory,
    pseudo: PseudoLikelihood,
) -> TaskModels:
    """
    Fit the estimated source models (if any) and set up the target-model estimator for ``datasets``.

    :param choice: the user's choice of densities
    :param target: the target task
    :param datasets: the data the learner starts with
    :param make_context: builds the target's model context for a random stream (``"model_estimator"`` or
        ``"source_models"``), a source-tasks getter and the run's pseudo-likelihood
    :param pseudo: the run's treatment of (near-)deterministic transitions (shared by every model)
    :return: the densities of the buffer
    """
    estimated: dict[str, TransitionModel] = {}
    if choice.source_models == "estimated" and choice.transfer:
        transitions = task_transitions_of(datasets, target.key)
        if transitions:
            settings = source_model_settings(choice.source_model_kwargs)
            lengths = task_episode_lengths(datasets, target.key)
            context = make_context("source_models", None, pseudo)
            estimated = dict(fit_source_models(transitions, settings, context, lengths))
    resolved: dict[str, TransitionModel] = {}

    def resolve(component: Component) -> TransitionModel:
        if component.task_key not in resolved:
            resolved[component.task_key] = source_model(choice, target, estimated, component, pseudo)
        return resolved[component.task_key]

    first_components: dict[str, Component] = {}  # the first component of every source task, in data order
    for dataset in datasets:
        for comp in dataset.components:
            if comp.task_key != target.key:
                first_components.setdefault(comp.task_key, comp)

    def source_tasks() -> dict[str, tuple[str, dict[str, Any], TransitionModel]]:
        return {key: (c.env_id, dict(c.task), resolve(c)) for key, c in first_components.items()}

    estimator = _target_model_estimator(choice, target, datasets, make_context("model_estimator", source_tasks, pseudo))
    return TaskModels(estimator, resolve, estimated, bool(estimated) and pseudo.enabled and not pseudo.active)
