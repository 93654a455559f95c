"""
The estimator dispatch of MISGPOMDP: which data, weights and pure estimator function each estimator name uses.

Transfer estimators (IS ... PDCV) use every stored trajectory with importance weights; GPOMDP and REINFORCE use
the last target batch alone with weights one. Both read the same :class:`TrajectoryBuffer`.
"""

from dataclasses import dataclass

import numpy as np

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.linear_gaussian import LinearGaussianFamily
from sb3_mistransfer.estimators import (
    PER_DECISION_ESTIMATORS,
    TRANSFER_ESTIMATORS,
    cv_gradient,
    defensive_batch_size,
    effective_sample_size,
    gpomdp_gradient,
    pdcv_gradient,
    per_decision_defensive_batch_size,
    per_decision_effective_sample_size,
    per_decision_gradient,
    reinforce_gradient,
    trajectory_gradient,
    weights_from_log,
)
from sb3_mistransfer.estimators.control_variates import CVFit
from sb3_mistransfer.estimators.gradients import BaselineMode


@dataclass(frozen=True)
class EstimatorSettings:
    """
    The estimator and its options.

    :param name: canonical estimator name
    :param cv_fit: control-variate coefficient fit
    :param cv_folds: cross-fitting folds
    :param baseline: GPOMDP/REINFORCE baseline mode
    """

    name: str
    cv_fit: CVFit = "crossfit"
    cv_folds: int = 5
    baseline: BaselineMode = "loo"

    @property
    def transfer(self) -> bool:
        return self.name in TRANSFER_ESTIMATORS

    @property
    def per_decision(self) -> bool:
        return self.name in PER_DECISION_ESTIMATORS


def estimation_rows(settings: EstimatorSettings, buffer: TrajectoryBuffer) -> slice:
    """:return: the rows an estimator uses: all of them, or the last target batch for GPOMDP/REINFORCE."""
    if len(buffer) == 0:
        raise ValueError("no trajectories stored yet: call learn() or give sources before estimating")
    if settings.transfer:
        return slice(0, len(buffer))
    return buffer.rows_of(buffer.last_target_component())


def importance_weights(
    settings: EstimatorSettings, buffer: TrajectoryBuffer, family: LinearGaussianFamily, theta: np.ndarray
) -> np.ndarray:
    """
    :return: per-decision weights ``(n, T)`` of the estimator's rows at ``theta`` (the last column is the
        trajectory weight); ones for the on-policy estimators
    """
    rows = estimation_rows(settings, buffer)
    if settings.name in ("IS", "PD-IS"):
        return weights_from_log(buffer.log_is_weights(family, theta))
    if settings.transfer:
        return weights_from_log(buffer.log_mis_weights(family, theta))
    return np.ones((rows.stop - rows.start, buffer.horizon))


def estimate_gradient(
    settings: EstimatorSettings,
    buffer: TrajectoryBuffer,
    weights: np.ndarray,
    family: LinearGaussianFamily,
    theta: np.ndarray,
) -> np.ndarray:
    """
    :param weights: the output of :func:`importance_weights` at ``theta``
    :return: the estimator's gradient of the expected return at ``theta``
    """
    rows = estimation_rows(settings, buffer)
    scores = buffer.cumulative_scores(family, theta, rows)
    discounted = buffer.discounted_rewards(rows)
    name = settings.name
    if name == "GPOMDP":
        # Cumulative scores stay frozen after an episode ends (zero reward there): the baseline term then keeps
        # mean zero, which a score masked to zero after the end would not (survival depends on earlier actions).
        return gpomdp_gradient(scores, discounted, settings.baseline)
    if name == "REINFORCE":
        return reinforce_gradient(scores[:, -1], discounted.sum(axis=1), settings.baseline)
    if name in ("IS", "MIS"):
        return trajectory_gradient(weights[:, -1], scores[:, -1], discounted.sum(axis=1))
    if name in ("PD-IS", "PD-MIS"):
        return per_decision_gradient(weights, scores, discounted)
    psi, alpha_groups = buffer.control_variates()
    alpha = buffer.component_sizes / len(buffer)
    if name == "CV":
        return cv_gradient(
            weights[:, -1],
            scores[:, -1],
            discounted.sum(axis=1),
            psi[:, -1],
            alpha_groups,
            buffer.component,
            alpha,
            settings.cv_fit,
            settings.cv_folds,
        )
    return pdcv_gradient(
        weights, scores, discounted, psi, alpha_groups, buffer.component, alpha, settings.cv_fit, settings.cv_folds
    )


def weights_ess(settings: EstimatorSettings, weights: np.ndarray) -> float:
    """:return: ESS of ``(n, T)`` weights: the minimum over t for per-decision estimators, else of the trajectories."""
    if not settings.transfer:
        return float(weights.shape[0])  # on-policy weights are identically 1: the ESS is n exactly
    if settings.per_decision:
        return per_decision_effective_sample_size(weights)
    return effective_sample_size(weights[:, -1])


def adaptive_batch_size(settings: EstimatorSettings, weights: np.ndarray, n_min: int, ess_min: float) -> int:
    """:return: the episodes to collect so that the ESS reaches ``ess_min`` (Prop. A.2) given the current weights."""
    if weights.shape[0] == 0:
        return defensive_batch_size(np.zeros(0), n_min, ess_min)
    if settings.per_decision:
        return per_decision_defensive_batch_size(weights, n_min, ess_min)
    return defensive_batch_size(weights[:, -1], n_min, ess_min)
