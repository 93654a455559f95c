"""
The estimator table of MISGPOMDP: for every estimator name, which data and weights it uses and its gradient and
return estimates (pure functions of :mod:`sb3_mistransfer.estimators`).

Transfer estimators (IS ... PDCV) use every stored trajectory with importance weights; GPOMDP and REINFORCE use
the last target batch alone with weights one. Both read the same :class:`TrajectoryBuffer`.

Each estimator has two forms. The **dense** one holds the cumulative scores ``(n, T, d)`` and fits its baselines and
control variates per coordinate; it is used while the policy has at most :data:`DENSE_SCORE_MAX_COORDINATES`
gradient coordinates (every linear policy of the shipped envs). Beyond that (an MLP) the **surrogate** form computes
per-step coefficients and one vector-Jacobian product through the policy
(:mod:`sb3_mistransfer.estimators.surrogates`): exactly the same estimate for IS, MIS, PD-IS and PD-MIS; CV, PDCV,
GPOMDP and REINFORCE reduced to one unbiased scalar baseline per step, without the mixture control variates.
"""

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.estimators import (
    PER_DECISION_ESTIMATORS,
    TRANSFER_ESTIMATORS,
    column_effective_sample_sizes,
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
from sb3_mistransfer.estimators.returns import (
    ReturnEstimate,
    cv_return,
    on_policy_return,
    pdcv_return,
    per_decision_return,
    trajectory_return,
)
from sb3_mistransfer.estimators.surrogates import (
    BaselineFit,
    per_decision_coefficients,
    scalar_baselines,
    trajectory_coefficients,
)

#: The dense form holds ``(n, T, d)`` cumulative scores: affordable for ``d`` up to this (400 MB at 400 000 steps).
DENSE_SCORE_MAX_COORDINATES = 128


@dataclass(frozen=True)
class EstimatorSettings:
    """
    The estimator and its options.

    :param name: canonical estimator name
    :param cv_fit: control-variate coefficient fit
    :param cv_folds: cross-fitting folds
    :param baseline: GPOMDP/REINFORCE baseline mode
    :param dense_scores: force the dense (True) or the surrogate (False) form; None: dense up to
        :data:`DENSE_SCORE_MAX_COORDINATES` gradient coordinates
    """

    name: str
    cv_fit: CVFit = "crossfit"
    cv_folds: int = 5
    baseline: BaselineMode = "loo"
    dense_scores: bool | None = None

    def dense(self, family: PolicyDensity) -> bool:
        """:return: whether the estimator holds the cumulative scores of ``family`` (else the surrogate form)"""
        if self.dense_scores is not None:
            return bool(self.dense_scores)
        return family.n_gradient <= DENSE_SCORE_MAX_COORDINATES

    @property
    def transfer(self) -> bool:
        return self.name in TRANSFER_ESTIMATORS

    @property
    def per_decision(self) -> bool:
        return self.name in PER_DECISION_ESTIMATORS


class EstimationData:
    """
    What an estimator reads at one policy, each array computed on first use.

    :param settings: the estimator
    :param buffer: the stored trajectories
    :param weights: the output of :func:`importance_weights` at ``theta``
    :param family: the current policy's density family
    :param theta: its parameters
    """

    def __init__(
        self,
        settings: EstimatorSettings,
        buffer: TrajectoryBuffer,
        weights: np.ndarray,
        family: PolicyDensity,
        theta: np.ndarray,
    ) -> None:
        self.settings, self.buffer, self.weights = settings, buffer, weights
        self.family, self.theta = family, theta
        self.rows = estimation_rows(settings, buffer)

    @cached_property
    def scores(self) -> np.ndarray:
        """``(n, T, d)`` cumulative scores, frozen after each episode's end."""
        return self.buffer.cumulative_scores(self.family, self.theta, self.rows)

    @cached_property
    def discounted(self) -> np.ndarray:
        """``(n, T)`` discounted rewards (zero after the end)."""
        return self.buffer.discounted_rewards(self.rows)

    @property
    def returns(self) -> np.ndarray:
        return self.discounted.sum(axis=1)

    @property
    def mask(self) -> np.ndarray:
        return self.buffer.mask[self.rows]

    @property
    def on_policy_groups(self) -> tuple[np.ndarray, np.ndarray]:
        """One component holding every row (the on-policy estimators' data)."""
        return np.zeros(self.rows.stop - self.rows.start, dtype=np.int64), np.ones(1)

    def surrogate(self, coefficients: np.ndarray) -> np.ndarray:
        """:return: ``sum_{i,t} c_{i,t} grad log pi(a_{i,t} | s_{i,t})`` of ``(n, T)`` coefficients (valid steps)"""
        mask = self.mask
        obs, actions = self.buffer.observations[self.rows][mask], self.buffer.actions[self.rows][mask]
        return self.family.surrogate_gradient(self.theta, obs, actions, coefficients[mask])

    @cached_property
    def control_variates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mixture control variates ``(n, T, K)``, group and component proportions, component of each row."""
        psi, alpha_groups = self.buffer.control_variates()
        return psi, alpha_groups, self.buffer.component, self.buffer.component_sizes / len(self.buffer)

    def cv_options(self) -> tuple[CVFit, int]:
        return self.settings.cv_fit, self.settings.cv_folds


def _cv_gradient(data: EstimationData) -> np.ndarray:
    psi, alpha_groups, component, alpha = data.control_variates
    w = data.weights[:, -1]
    return cv_gradient(w, data.scores[:, -1], data.returns, psi[:, -1], alpha_groups, component, alpha, *data.cv_options())


def _pdcv_gradient(data: EstimationData) -> np.ndarray:
    psi, alpha_groups, component, alpha = data.control_variates
    return pdcv_gradient(data.weights, data.scores, data.discounted, psi, alpha_groups, component, alpha, *data.cv_options())


def _cv_return(data: EstimationData) -> ReturnEstimate:
    psi, alpha_groups, component, alpha = data.control_variates
    return cv_return(data.weights[:, -1], data.returns, psi[:, -1], alpha_groups, component, alpha, *data.cv_options())


def _pdcv_return(data: EstimationData) -> ReturnEstimate:
    psi, alpha_groups, component, alpha = data.control_variates
    return pdcv_return(data.weights, data.discounted, psi, alpha_groups, component, alpha, *data.cv_options())


def _transfer_fit(data: EstimationData) -> BaselineFit:
    return "insample" if data.settings.cv_fit == "insample" else "crossfit"


def _trajectory_coefficients(data: EstimationData) -> np.ndarray:
    w = data.weights[:, -1]
    return trajectory_coefficients(w, data.returns, data.mask, np.zeros_like(w), np.full(w.shape, 1.0 / w.shape[0]))


def _per_decision_coefficients(data: EstimationData) -> np.ndarray:
    n = data.weights.shape[0]
    return per_decision_coefficients(
        data.weights, data.discounted, data.mask, np.zeros_like(data.weights), np.full(n, 1.0 / n)
    )


def _reduced_trajectory(data: EstimationData, component: np.ndarray, alpha: np.ndarray, fit: BaselineFit) -> np.ndarray:
    w = data.weights[:, -1]
    baselines, factors = scalar_baselines(data.returns[:, None], w[:, None], component, alpha, fit, data.settings.cv_folds)
    return trajectory_coefficients(w, data.returns, data.mask, baselines[:, 0], factors)


def _reduced_per_decision(data: EstimationData, component: np.ndarray, alpha: np.ndarray, fit: BaselineFit) -> np.ndarray:
    baselines, factors = scalar_baselines(data.discounted, data.weights, component, alpha, fit, data.settings.cv_folds)
    return per_decision_coefficients(data.weights, data.discounted, data.mask, baselines, factors)


def _transfer_groups(data: EstimationData) -> tuple[np.ndarray, np.ndarray]:
    return data.buffer.component, data.buffer.component_sizes / len(data.buffer)


@dataclass(frozen=True)
class Estimator:
    """
    One row of the estimator table.

    :param gradient: the dense gradient estimate from the data at a policy
    :param coefficients: the ``(n, T)`` per-step coefficients of the surrogate form
    :param expected_return: the estimate of J at that policy and its standard error
    """

    gradient: Callable[[EstimationData], np.ndarray]
    coefficients: Callable[[EstimationData], np.ndarray]
    expected_return: Callable[[EstimationData], ReturnEstimate]


# Cumulative scores stay frozen after an episode ends (zero reward there): GPOMDP's baseline term then keeps mean
# zero, which a score masked to zero after the end would not (survival depends on earlier actions).
ESTIMATOR_TABLE: dict[str, Estimator] = {
    "IS": Estimator(
        lambda d: trajectory_gradient(d.weights[:, -1], d.scores[:, -1], d.returns),
        _trajectory_coefficients,
        lambda d: trajectory_return(d.weights[:, -1], d.returns),
    ),
    "PD-IS": Estimator(
        lambda d: per_decision_gradient(d.weights, d.scores, d.discounted),
        _per_decision_coefficients,
        lambda d: per_decision_return(d.weights, d.discounted),
    ),
    "CV": Estimator(_cv_gradient, lambda d: _reduced_trajectory(d, *_transfer_groups(d), _transfer_fit(d)), _cv_return),
    "PDCV": Estimator(
        _pdcv_gradient, lambda d: _reduced_per_decision(d, *_transfer_groups(d), _transfer_fit(d)), _pdcv_return
    ),
    "GPOMDP": Estimator(
        lambda d: gpomdp_gradient(d.scores, d.discounted, d.settings.baseline),
        lambda d: _reduced_per_decision(d, *d.on_policy_groups, d.settings.baseline),
        lambda d: on_policy_return(d.returns),
    ),
    "REINFORCE": Estimator(
        lambda d: reinforce_gradient(d.scores[:, -1], d.returns, d.settings.baseline),
        lambda d: _reduced_trajectory(d, *d.on_policy_groups, d.settings.baseline),
        lambda d: on_policy_return(d.returns),
    ),
}
# MIS and PD-MIS are IS and PD-IS with balance-heuristic weights (see importance_weights).
ESTIMATOR_TABLE["MIS"] = ESTIMATOR_TABLE["IS"]
ESTIMATOR_TABLE["PD-MIS"] = ESTIMATOR_TABLE["PD-IS"]


def estimation_rows(settings: EstimatorSettings, buffer: TrajectoryBuffer) -> slice:
    """:return: the rows an estimator uses: all of them, or the last target batch for GPOMDP/REINFORCE."""
    if len(buffer) == 0:
        raise ValueError("no trajectories stored yet: call learn() or give sources before estimating")
    if settings.transfer:
        return slice(0, len(buffer))
    return buffer.rows_of(buffer.last_target_component())


def importance_weights(
    settings: EstimatorSettings, buffer: TrajectoryBuffer, family: PolicyDensity, theta: np.ndarray
) -> np.ndarray:
    """
    :return: per-decision weights ``(n, T)`` of the estimator's rows at ``theta`` (the last column is the
        trajectory weight): own-component weights for IS and PD-IS, balance-heuristic ones for the other transfer
        estimators, ones for the on-policy estimators
    """
    rows = estimation_rows(settings, buffer)
    if settings.name in ("IS", "PD-IS"):
        return weights_from_log(buffer.log_is_weights(family, theta))
    if settings.transfer:
        return weights_from_log(buffer.log_mis_weights(family, theta))
    return np.ones((rows.stop - rows.start, buffer.horizon))


def log_importance_weights_many(
    settings: EstimatorSettings, buffer: TrajectoryBuffer, policy_log_probs: np.ndarray
) -> np.ndarray:
    """
    The log of :func:`importance_weights` of a transfer estimator under several candidate policies at once.

    :param policy_log_probs: ``(n, T, m)`` log-density of every stored action under each candidate
    :return: ``(n, T, m)`` log-weights
    """
    if not settings.transfer:
        raise ValueError(f"estimator {settings.name} uses no importance weights")
    return buffer.log_weights_many(policy_log_probs, own_component=settings.name in ("IS", "PD-IS"))


def weights_ess_many(settings: EstimatorSettings, weights: np.ndarray) -> np.ndarray:
    """:return: ``(m,)`` :func:`weights_ess` of ``(n, T, m)`` weights of several parameter vectors"""
    if settings.per_decision:
        return column_effective_sample_sizes(weights).min(axis=0)
    return column_effective_sample_sizes(weights[:, -1])


def estimate_gradient(
    settings: EstimatorSettings,
    buffer: TrajectoryBuffer,
    weights: np.ndarray,
    family: PolicyDensity,
    theta: np.ndarray,
) -> np.ndarray:
    """
    :param weights: the output of :func:`importance_weights` at ``theta``
    :return: the estimator's gradient of the expected return at ``theta`` (dense or surrogate form, see
        :meth:`EstimatorSettings.dense`)
    """
    estimator, data = ESTIMATOR_TABLE[settings.name], EstimationData(settings, buffer, weights, family, theta)
    if settings.dense(family):
        return estimator.gradient(data)
    return data.surrogate(estimator.coefficients(data))


def estimate_return(
    settings: EstimatorSettings,
    buffer: TrajectoryBuffer,
    weights: np.ndarray,
    family: PolicyDensity,
    theta: np.ndarray,
) -> ReturnEstimate:
    """
    :param weights: the output of :func:`importance_weights` at ``theta``
    :return: the estimator's estimate of the expected (discounted) return at ``theta`` and its standard error
    """
    return ESTIMATOR_TABLE[settings.name].expected_return(EstimationData(settings, buffer, weights, family, theta))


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
