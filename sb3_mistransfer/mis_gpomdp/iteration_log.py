"""What MISGPOMDP records in SB3's logger after each iteration (``train/*``): weights, ESS, returns, tasks, data."""

from typing import TYPE_CHECKING

import numpy as np

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.estimators import task_weight_statistics
from sb3_mistransfer.mis_gpomdp.estimation import estimate_return
from sb3_mistransfer.mis_gpomdp.offline import OfflineTrace

if TYPE_CHECKING:
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP

#: parameters up to this many are logged one by one (``train/theta_<k>``)
MAX_LOGGED_PARAMS = 10


def record_iteration(model: "MISGPOMDP", buffer: TrajectoryBuffer, trace: OfflineTrace, collected_at: np.ndarray) -> None:
    """
    Record the statistics of an iteration's first step (at the parameters the batch was collected with).

    :param model: the learner, after its steps
    :param buffer: its data
    :param trace: what its steps did (the first one's weights and gradient are logged)
    :param collected_at: the parameters the batch was collected with
    """
    assert trace.first_weights is not None
    logger = model.logger
    weights, gradient = trace.first_weights, trace.steps[0].gradient
    record_returns(model, buffer, weights, collected_at, trace)
    trajectory_weights = weights[:, -1]
    logger.record("train/ess", model.last_ess)
    logger.record("train/batch_episodes", model.batch_size_episodes)
    logger.record("train/weights_mean", float(trajectory_weights.mean()))
    logger.record("train/weights_max", float(trajectory_weights.max()))
    logger.record("train/weights_min", float(trajectory_weights.min()))
    logger.record("train/weights_var", float(trajectory_weights.var()))
    logger.record("train/grad_norm", float(np.linalg.norm(gradient)))
    logger.record("train/n_trajectories", len(buffer))
    logger.record("train/n_components", buffer.n_components)
    if model.is_transfer:
        record_task_statistics(model, trajectory_weights, buffer)
    if buffer.capped:
        logger.record("train/n_evicted", buffer.n_evicted_trajectories)
        logger.record("train/n_evicted_components", buffer.n_evicted_components)
    logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    theta = model.policy.get_params()
    if theta.shape[0] <= MAX_LOGGED_PARAMS:
        for k, value in enumerate(theta):
            logger.record(f"train/theta_{k}", float(value))
    if model.policy.learn_log_std:
        logger.record("train/std", float(np.exp(model.policy.get_log_std()).mean()))
    if model.target_model_estimator is not None:
        for name, value in model.target_model_estimator.diagnostics().items():
            logger.record(f"train/model_{name}", value)


def record_returns(
    model: "MISGPOMDP", buffer: TrajectoryBuffer, weights: np.ndarray, theta: np.ndarray, trace: OfflineTrace
) -> None:
    """Record the return estimate at the batch's parameters and what the offline steps did."""
    family = model.policy.density_family()  # the std is not changed by the steps unless it is learned
    estimate, error = estimate_return(model.estimator_settings, buffer, weights, family, theta)
    model.logger.record("train/return_estimate", estimate)
    model.logger.record("train/return_se", error)
    offline = model._offline
    if offline.max_steps > 1:
        model.logger.record("train/offline_steps", trace.n_accepted)
        model.logger.record("train/offline_stop", trace.stop, exclude="tensorboard")
    if offline.automatic:
        model.logger.record("train/bound", trace.steps[-1].bound)


def record_task_statistics(model: "MISGPOMDP", trajectory_weights: np.ndarray, buffer: TrajectoryBuffer) -> None:
    """
    Record each task's share of the weight mass and the effective number of its trajectories
    (``train/share_target``, ``train/ess_target``, ``train/share_source_<j>``, ``train/ess_source_<j>``; source
    task ``j`` is ``trajectory_buffer.tasks[j]``, in order of appearance): which sources the estimate uses.
    """
    shares, sizes = task_weight_statistics(trajectory_weights, buffer.task_of_rows(), len(buffer.tasks))
    for j, (share, size) in enumerate(zip(shares, sizes, strict=True)):
        name = "target" if j == 0 else f"source_{j}"
        model.logger.record(f"train/share_{name}", float(share))
        model.logger.record(f"train/ess_{name}", float(size))


__all__ = ["record_iteration"]
