"""
Importance-weighted estimates of the expected return J(theta) and their standard errors, as pure functions.

The same weights as the gradient estimators (conventions of :mod:`sb3_mistransfer.estimators.gradients`): each
estimate is ``(1/n) sum_i y_i`` of per-trajectory terms ``y_i``, and its standard error is the sample standard
deviation of the ``y_i`` over ``sqrt(n)``:

- trajectory weights (IS, MIS): ``y_i = w_i R_i``;
- per-decision weights (PD-IS, PD-MIS): ``y_i = sum_t w_{i,t} gamma^t r_{i,t}``;
- with control variates (CV, PDCV): the same ``y`` minus the regression on the mixture control variates
  ``psi_g`` and on ``w - 1`` (the importance weights have mean exactly 1 under the mixture), per time step for
  PDCV; ``y_i`` are then the trajectories' (held-out, when cross-fitted) residuals plus the estimate's offset.
- on-policy (GPOMDP, REINFORCE): ``y_i = R_i``.
"""

import numpy as np

from sb3_mistransfer.estimators.control_variates import (
    ControlVariateProjection,
    CVFit,
    drop_dependent_column,
    fit_residuals,
)

#: ``(estimate, standard error)``
ReturnEstimate = tuple[float, float]


def _mean_and_error(terms: np.ndarray) -> ReturnEstimate:
    n = terms.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a return from zero trajectories")
    error = float(np.std(terms, ddof=1) / np.sqrt(n)) if n > 1 else float("inf")
    return float(np.mean(terms)), error


def trajectory_return(weights: np.ndarray, returns: np.ndarray) -> ReturnEstimate:
    """
    IS / MIS estimate ``(1/n) sum_i w_i R_i``.

    :param weights: trajectory weights ``(n,)``
    :param returns: discounted returns ``(n,)``
    :return: estimate and standard error
    """
    return _mean_and_error(np.asarray(weights, dtype=np.float64) * np.asarray(returns, dtype=np.float64))


def per_decision_return(weights: np.ndarray, discounted_rewards: np.ndarray) -> ReturnEstimate:
    """
    PD-IS / PD-MIS estimate ``(1/n) sum_i sum_t w_{i,t} gamma^t r_{i,t}``.

    :param weights: per-decision weights ``(n, T)``
    :param discounted_rewards: ``(n, T)``
    :return: estimate and standard error
    """
    return _mean_and_error(np.sum(np.asarray(weights) * np.asarray(discounted_rewards), axis=1))


def cv_return(
    weights: np.ndarray,
    returns: np.ndarray,
    cv_columns: np.ndarray,
    alpha_groups: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
    projection: ControlVariateProjection | None = None,
) -> ReturnEstimate:
    """
    MIS estimate with regression control variates: ``y = w R``, ``X = [psi_1 .. psi_K, w - 1]``.

    :param weights: balance-heuristic weights ``(n,)``
    :param returns: ``(n,)``
    :param cv_columns: mixture control variates ``(n, K)``
    :param alpha_groups: group proportions ``(K,)``
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` or ``"insample"``
    :param n_folds: folds for cross-fitting
    :param projection: the control-variate projection of ``cv_columns[:, None]`` with these settings, when computed
        already (:func:`~sb3_mistransfer.estimators.control_variates.control_variate_projection`)
    :return: estimate and standard error
    """
    return pdcv_return(
        np.asarray(weights)[:, None], np.asarray(returns)[:, None], np.asarray(cv_columns)[:, None, :],
        alpha_groups, component, alpha, fit, n_folds, projection,
    )  # fmt: skip


def pdcv_return(
    weights: np.ndarray,
    discounted_rewards: np.ndarray,
    cv_columns: np.ndarray,
    alpha_groups: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: CVFit = "crossfit",
    n_folds: int = 5,
    projection: ControlVariateProjection | None = None,
) -> ReturnEstimate:
    """
    Per-decision MIS estimate with control variates: one regression per time step, ``y_i = w_{i,t} gamma^t
    r_{i,t}`` on ``X = [psi_{1,t} .. psi_{K,t}, w_{i,t} - 1]``, summed over t.

    :param weights: per-decision weights ``(n, T)``
    :param discounted_rewards: ``(n, T)``
    :param cv_columns: prefix control variates ``(n, T, K)``
    :param alpha_groups: group proportions ``(K,)``
    :param component: component index per trajectory ``(n,)``
    :param alpha: component proportions ``(M,)``
    :param fit: ``"crossfit"`` or ``"insample"``
    :param n_folds: folds for cross-fitting
    :param projection: the control-variate projection of ``cv_columns`` with these settings, when computed already
        (shared with the gradient: :func:`~sb3_mistransfer.estimators.control_variates.control_variate_projection`)
    :return: estimate and standard error (of the per-trajectory sums of residuals)
    """
    weights = np.asarray(weights, dtype=np.float64)
    targets = (weights * np.asarray(discounted_rewards, dtype=np.float64)).T  # (T, n)
    if projection is not None:
        per_step, held_out = projection.residuals(targets[:, None], (weights.T - 1.0)[:, None])
        return float(per_step.sum()), _mean_and_error(held_out[:, 0].sum(axis=0))[1]
    psi = drop_dependent_column(np.asarray(cv_columns, dtype=np.float64), alpha_groups).transpose(1, 0, 2)  # (T, n, K')
    design = np.concatenate([psi, (weights.T - 1.0)[:, :, None]], axis=2)
    estimates, residuals = fit_residuals(targets, design, component, alpha, fit, n_folds)
    terms = residuals.sum(axis=0)
    # The cross-fitted estimate weights the held-out residuals by component; its error is that of the residual sums.
    return float(estimates.sum()), _mean_and_error(terms)[1]


def on_policy_return(returns: np.ndarray) -> ReturnEstimate:
    """
    Monte-Carlo estimate ``(1/n) sum_i R_i`` of the batch collected with the current policy.

    :param returns: discounted returns ``(n,)``
    :return: estimate and standard error
    """
    return _mean_and_error(np.asarray(returns, dtype=np.float64))


__all__ = [
    "ReturnEstimate",
    "cv_return",
    "on_policy_return",
    "pdcv_return",
    "per_decision_return",
    "trajectory_return",
]
