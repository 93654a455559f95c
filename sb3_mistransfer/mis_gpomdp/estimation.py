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
from sb3_mistransfer.estimators.control_variates import ControlVariateProjection, CVFit, control_variate_projection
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
from sb3_mistransfer.estimators.table import EstimatorSpec, estimator_spec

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
    def spec(self) -> EstimatorSpec:
        """The estimator's row of the table (weights, per decision, transfer, control variates)."""
        return estimator_spec(self.name)

    @property
    def transfer(self) -> bool:
        return self.spec.transfer

    @property
    def per_decision(self) -> bool:
        return self.spec.per_decision


class StoredData:
    """
    What the estimates on one buffer share whatever the policy: the estimator's rows, the discounted rewards, the
    mixture control variates and their projection per fold (the mixture does not depend on the current policy, so
    during a batch every inner step and every trust-bound candidate reuses them).

    :param settings: the estimator
    :param buffer: the stored trajectories (not changed while this object is used)
    """

    def __init__(self, settings: EstimatorSettings, buffer: TrajectoryBuffer) -> None:
        self.settings, self.buffer = settings, buffer
        self.rows = estimation_rows(settings, buffer)
        # After the longest stored episode every prefix quantity is frozen and every reward is zero, so the later
        # steps add exactly nothing to any estimate: the estimators see the first ``steps`` columns only (a run
        # with short episodes and a long time limit would otherwise pay for the padding).
        lengths = buffer.lengths[self.rows]
        self.steps = max(int(lengths.max()), 1) if lengths.size else buffer.horizon
        self._projections: dict[CVFit, ControlVariateProjection] = {}

    @cached_property
    def discounted(self) -> np.ndarray:
        """``(n, steps)`` discounted rewards (zero after the end)."""
        return self._all_discounted[:, : self.steps]

    @cached_property
    def _all_discounted(self) -> np.ndarray:
        return self.buffer.discounted_rewards(self.rows)

    @cached_property
    def returns(self) -> np.ndarray:
        return self._all_discounted.sum(axis=1)

    @cached_property
    def mask(self) -> np.ndarray:
        return self.buffer.mask[self.rows, : self.steps]

    @cached_property
    def control_variates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Mixture control variates ``(n, steps, K)``, group and component proportions, component of each row."""
        psi, alpha_groups = self.buffer.control_variates()
        return psi[:, : self.steps], alpha_groups, self.buffer.component, self.buffer.component_sizes / len(self.buffer)

    def projection(self, fit: CVFit) -> ControlVariateProjection:
        """
        The mixture control variates projected out per fold of ``fit`` (each step for per-decision estimators, the
        last one otherwise), computed once per buffer and fit.
        """
        if fit not in self._projections:
            psi, alpha_groups, component, alpha = self.control_variates
            columns = psi if self.settings.per_decision else psi[:, -1:]
            self._projections[fit] = control_variate_projection(
                columns, alpha_groups, component, alpha, fit, self.settings.cv_folds
            )
        return self._projections[fit]

    def at(
        self, family: PolicyDensity, theta: np.ndarray, weights: np.ndarray | None = None, ess: float | None = None
    ) -> "Estimation":
        """
        :param family: the current policy's density family
        :param theta: its parameters
        :param weights: the weights at ``theta`` when known already (else computed on first use)
        :param ess: their ESS when known already
        :return: the estimation at ``theta``
        """
        return Estimation(self, family, theta, weights, ess)


class Estimation:
    """
    One estimation at (buffer, theta): the weights, their ESS, the gradient and the return estimate, each computed
    once, on first use. The control-variate estimators' gradient and return estimate share the projection of the
    mixture control variates per fold (:meth:`StoredData.projection`).

    :param data: what is shared on the buffer
    :param family: the current policy's density family
    :param theta: its parameters
    :param weights: the output of :func:`importance_weights` at ``theta``, when known already
    :param ess: the ESS of those weights, when known already
    """

    def __init__(
        self,
        data: StoredData,
        family: PolicyDensity,
        theta: np.ndarray,
        weights: np.ndarray | None = None,
        ess: float | None = None,
    ) -> None:
        self.data, self.settings, self.buffer = data, data.settings, data.buffer
        self.family, self.theta, self.rows = family, theta, data.rows
        # cached_property values given in advance
        if weights is not None:
            self.__dict__["weights"] = weights
        if ess is not None:
            self.__dict__["ess"] = ess

    @cached_property
    def weights(self) -> np.ndarray:
        """``(n, T)`` per-decision weights of the estimator's rows (the last column is the trajectory weight)."""
        return importance_weights(self.settings, self.buffer, self.family, self.theta)

    @cached_property
    def ess(self) -> float:
        """The ESS of the weights (per-decision estimators: the minimum over t)."""
        return weights_ess(self.settings, self.weights)

    @cached_property
    def gradient(self) -> np.ndarray:
        """The estimator's gradient of the expected return (dense or surrogate form, see :meth:`EstimatorSettings.dense`)."""
        estimator = ESTIMATOR_TABLE[self.settings.name]
        if self.settings.dense(self.family):
            return estimator.gradient(self)
        return self.surrogate(estimator.coefficients(self))

    @cached_property
    def expected_return(self) -> ReturnEstimate:
        """The estimator's estimate of the expected (discounted) return and its standard error."""
        return ESTIMATOR_TABLE[self.settings.name].expected_return(self)

    @property
    def step_weights(self) -> np.ndarray:
        """``(n, steps)`` the weights of the steps that carry data (:attr:`StoredData.steps`)."""
        return self.weights[:, : self.data.steps]

    @cached_property
    def scores(self) -> np.ndarray:
        """``(n, steps, d)`` cumulative scores, frozen after each episode's end."""
        return self.buffer.cumulative_scores(self.family, self.theta, self.rows)[:, : self.data.steps]

    @property
    def discounted(self) -> np.ndarray:
        return self.data.discounted

    @property
    def returns(self) -> np.ndarray:
        return self.data.returns

    @property
    def mask(self) -> np.ndarray:
        return self.data.mask

    @property
    def control_variates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.data.control_variates

    @property
    def projection(self) -> ControlVariateProjection:
        return self.data.projection(self.settings.cv_fit)

    @property
    def on_policy_groups(self) -> tuple[np.ndarray, np.ndarray]:
        """One component holding every row (the on-policy estimators' data)."""
        return np.zeros(self.rows.stop - self.rows.start, dtype=np.int64), np.ones(1)

    def surrogate(self, coefficients: np.ndarray) -> np.ndarray:
        """:return: ``sum_{i,t} c_{i,t} grad log pi(a_{i,t} | s_{i,t})`` of ``(n, T)`` coefficients (valid steps)"""
        mask, steps = self.mask, self.data.steps
        obs, actions = self.buffer.observations[self.rows, :steps][mask], self.buffer.actions[self.rows, :steps][mask]
        return self.family.surrogate_gradient(self.theta, obs, actions, coefficients[mask])

    def cv_options(self) -> tuple[CVFit, int]:
        return self.settings.cv_fit, self.settings.cv_folds


def _cv_gradient(data: Estimation) -> np.ndarray:
    psi, alpha_groups, component, alpha = data.control_variates
    w = data.step_weights[:, -1]
    return cv_gradient(
        w, data.scores[:, -1], data.returns, psi[:, -1], alpha_groups, component, alpha, *data.cv_options(), data.projection
    )


def _pdcv_gradient(data: Estimation) -> np.ndarray:
    psi, alpha_groups, component, alpha = data.control_variates
    return pdcv_gradient(
        data.step_weights,
        data.scores,
        data.discounted,
        psi,
        alpha_groups,
        component,
        alpha,
        *data.cv_options(),
        data.projection,
    )


def _cv_return(data: Estimation) -> ReturnEstimate:
    psi, alpha_groups, component, alpha = data.control_variates
    return cv_return(
        data.step_weights[:, -1], data.returns, psi[:, -1], alpha_groups, component, alpha, *data.cv_options(), data.projection
    )


def _pdcv_return(data: Estimation) -> ReturnEstimate:
    psi, alpha_groups, component, alpha = data.control_variates
    return pdcv_return(
        data.step_weights, data.discounted, psi, alpha_groups, component, alpha, *data.cv_options(), data.projection
    )


def _transfer_fit(data: Estimation) -> BaselineFit:
    return "insample" if data.settings.cv_fit == "insample" else "crossfit"


def _trajectory_coefficients(data: Estimation) -> np.ndarray:
    w = data.step_weights[:, -1]
    return trajectory_coefficients(w, data.returns, data.mask, np.zeros_like(w), np.full(w.shape, 1.0 / w.shape[0]))


def _per_decision_coefficients(data: Estimation) -> np.ndarray:
    n = data.step_weights.shape[0]
    return per_decision_coefficients(
        data.step_weights, data.discounted, data.mask, np.zeros_like(data.step_weights), np.full(n, 1.0 / n)
    )


def _reduced_trajectory(data: Estimation, component: np.ndarray, alpha: np.ndarray, fit: BaselineFit) -> np.ndarray:
    w = data.step_weights[:, -1]
    baselines, factors = scalar_baselines(data.returns[:, None], w[:, None], component, alpha, fit, data.settings.cv_folds)
    return trajectory_coefficients(w, data.returns, data.mask, baselines[:, 0], factors)


def _reduced_per_decision(data: Estimation, component: np.ndarray, alpha: np.ndarray, fit: BaselineFit) -> np.ndarray:
    baselines, factors = scalar_baselines(data.discounted, data.step_weights, component, alpha, fit, data.settings.cv_folds)
    return per_decision_coefficients(data.step_weights, data.discounted, data.mask, baselines, factors)


def _transfer_groups(data: Estimation) -> tuple[np.ndarray, np.ndarray]:
    return data.buffer.component, data.buffer.component_sizes / len(data.buffer)


@dataclass(frozen=True)
class Estimator:
    """
    One row of the estimator table: the estimator's properties and its estimates.

    :param spec: its properties (weights, per decision, transfer, control variates, smallest batch)
    :param gradient: the dense gradient estimate from the data at a policy
    :param coefficients: the ``(n, T)`` per-step coefficients of the surrogate form
    :param expected_return: the estimate of J at that policy and its standard error
    """

    spec: EstimatorSpec
    gradient: Callable[[Estimation], np.ndarray]
    coefficients: Callable[[Estimation], np.ndarray]
    expected_return: Callable[[Estimation], ReturnEstimate]


def _trajectory_row(name: str) -> Estimator:  # IS, MIS: they differ only in their weights (importance_weights)
    return Estimator(
        estimator_spec(name),
        lambda d: trajectory_gradient(d.step_weights[:, -1], d.scores[:, -1], d.returns),
        _trajectory_coefficients,
        lambda d: trajectory_return(d.step_weights[:, -1], d.returns),
    )


def _per_decision_row(name: str) -> Estimator:  # PD-IS, PD-MIS
    return Estimator(
        estimator_spec(name),
        lambda d: per_decision_gradient(d.step_weights, d.scores, d.discounted),
        _per_decision_coefficients,
        lambda d: per_decision_return(d.step_weights, d.discounted),
    )


# Cumulative scores stay frozen after an episode ends (zero reward there): GPOMDP's baseline term then keeps mean
# zero, which a score masked to zero after the end would not (survival depends on earlier actions).
ESTIMATOR_TABLE: dict[str, Estimator] = {
    "IS": _trajectory_row("IS"),
    "PD-IS": _per_decision_row("PD-IS"),
    "MIS": _trajectory_row("MIS"),
    "PD-MIS": _per_decision_row("PD-MIS"),
    "CV": Estimator(
        estimator_spec("CV"),
        _cv_gradient,
        lambda d: _reduced_trajectory(d, *_transfer_groups(d), _transfer_fit(d)),
        _cv_return,
    ),
    "PDCV": Estimator(
        estimator_spec("PDCV"),
        _pdcv_gradient,
        lambda d: _reduced_per_decision(d, *_transfer_groups(d), _transfer_fit(d)),
        _pdcv_return,
    ),
    "GPOMDP": Estimator(
        estimator_spec("GPOMDP"),
        lambda d: gpomdp_gradient(d.scores, d.discounted, d.settings.baseline),
        lambda d: _reduced_per_decision(d, *d.on_policy_groups, d.settings.baseline),
        lambda d: on_policy_return(d.returns),
    ),
    "REINFORCE": Estimator(
        estimator_spec("REINFORCE"),
        lambda d: reinforce_gradient(d.scores[:, -1], d.returns, d.settings.baseline),
        lambda d: _reduced_trajectory(d, *d.on_policy_groups, d.settings.baseline),
        lambda d: on_policy_return(d.returns),
    ),
}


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
    if settings.spec.own_component:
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
    return buffer.log_weights_many(policy_log_probs, own_component=settings.spec.own_component)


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
    return StoredData(settings, buffer).at(family, theta, weights).gradient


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
    return StoredData(settings, buffer).at(family, theta, weights).expected_return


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
