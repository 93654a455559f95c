"""
What MISGPOMDP records in SB3's logger after an iteration (``train/*``): a formatting of the trace of its steps
(weights, ESS, gradient and return estimate at the parameters the batch was collected with, what the offline steps
did, the parameters they ended at) and of the buffer's size.
"""

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.logger import Logger

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.estimators import task_weight_statistics
from sb3_mistransfer.mis_gpomdp.offline import OfflineSettings, OfflineTrace

#: parameters up to this many are logged one by one (``train/theta_<k>``)
MAX_LOGGED_PARAMS = 10


@dataclass(frozen=True)
class IterationFacts:
    """
    What the log of an iteration needs besides its trace and buffer.

    :param batch_episodes: episodes collected in the batch
    :param n_updates: iterations done so far
    :param transfer: whether the estimator reuses every stored trajectory (then each task's weight share is logged)
    :param offline: the offline-step settings
    :param model_diagnostics: the fitted target-model estimator's diagnostics (None without one)
    """

    batch_episodes: int
    n_updates: int
    transfer: bool
    offline: OfflineSettings
    model_diagnostics: dict[str, Any] | None = field(default=None)


def record_iteration(logger: Logger, trace: OfflineTrace, buffer: TrajectoryBuffer, facts: IterationFacts) -> None:
    """
    Record the statistics of an iteration's first step (at the parameters the batch was collected with) and the
    parameters its steps ended at.

    :param logger: SB3's logger
    :param trace: what its steps did (with the return estimate of each step)
    :param buffer: the data the steps used
    :param facts: the rest of the iteration
    """
    assert trace.first_weights is not None and trace.final_theta is not None
    first = trace.steps[0]
    if first.expected_return is not None:
        logger.record("train/return_estimate", first.expected_return[0])
        logger.record("train/return_se", first.expected_return[1])
    if facts.offline.max_steps > 1:
        logger.record("train/offline_steps", trace.n_accepted)
        logger.record("train/offline_stop", trace.stop, exclude="tensorboard")
    if facts.offline.automatic:
        logger.record("train/bound", trace.steps[-1].bound)
    trajectory_weights = trace.first_weights[:, -1]
    logger.record("train/ess", first.ess)
    logger.record("train/batch_episodes", facts.batch_episodes)
    logger.record("train/weights_mean", float(trajectory_weights.mean()))
    logger.record("train/weights_max", float(trajectory_weights.max()))
    logger.record("train/weights_min", float(trajectory_weights.min()))
    logger.record("train/weights_var", float(trajectory_weights.var()))
    logger.record("train/grad_norm", float(np.linalg.norm(first.gradient)))
    logger.record("train/n_trajectories", len(buffer))
    logger.record("train/n_components", buffer.n_components)
    if facts.transfer:
        record_task_statistics(logger, trajectory_weights, buffer)
    if buffer.capped:
        logger.record("train/n_evicted", buffer.n_evicted_trajectories)
        logger.record("train/n_evicted_components", buffer.n_evicted_components)
    logger.record("train/n_updates", facts.n_updates, exclude="tensorboard")
    theta = trace.final_theta
    if theta.shape[0] <= MAX_LOGGED_PARAMS:
        for k, value in enumerate(theta):
            logger.record(f"train/theta_{k}", float(value))
    if trace.final_log_std is not None:
        logger.record("train/std", float(np.exp(trace.final_log_std).mean()))
    for name, value in (facts.model_diagnostics or {}).items():
        logger.record(f"train/model_{name}", value)


def record_task_statistics(logger: Logger, trajectory_weights: np.ndarray, buffer: TrajectoryBuffer) -> None:
    """
    Record each task's share of the weight mass and the effective number of its trajectories
    (``train/share_target``, ``train/ess_target``, ``train/share_source_<j>``, ``train/ess_source_<j>``; source
    task ``j`` is ``trajectory_buffer.tasks[j]``, in order of appearance): which sources the estimate uses.
    """
    shares, sizes = task_weight_statistics(trajectory_weights, buffer.task_of_rows(), len(buffer.tasks))
    for j, (share, size) in enumerate(zip(shares, sizes, strict=True)):
        name = "target" if j == 0 else f"source_{j}"
        logger.record(f"train/share_{name}", float(share))
        logger.record(f"train/ess_{name}", float(size))


__all__ = ["IterationFacts", "record_iteration"]
