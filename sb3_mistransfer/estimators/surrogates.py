"""
Gradient estimators as surrogates: per-step coefficients ``c_{i,t}`` with gradient ``sum_{i,t} c_{i,t} grad log
pi(a_{i,t} | s_{i,t})``, for policies with too many parameters to hold the cumulative scores ``(n, T, d)``: one
vector-Jacobian product through the policy gives the gradient.

The per-decision estimator ``(1/n) sum_i sum_t w_{i,t} G_{i,t} gamma^t r_{i,t}`` with ``G_{i,t} = sum_{l <= t}
s_{i,l}`` is ``sum_{i,l} s_{i,l} (1/n) sum_{t >= l} w_{i,t} gamma^t r_{i,t}``: a reverse cumulative sum of the
weighted rewards. The trajectory estimator's coefficient is ``w_i R_i / n`` at every step. Both are exact.

The baselines and control variates of GPOMDP, REINFORCE, CV and PDCV regress per parameter coordinate, which needs
the ``(n, T, d)`` scores. Here they are **reduced** to one scalar baseline per time step (per trajectory for
REINFORCE and CV) shared by all coordinates, ``b_t = sum_i w_{i,t}^2 v_{i,t} / sum_i w_{i,t}^2`` (the per-coordinate
optimal baseline ``sum w^2 G_d^2 v / sum w^2 G_d^2`` when ``G_d^2`` does not vary with the value ``v``); the mixture
control variates of CV and PDCV are dropped. ``b`` is fitted so that the estimators stay unbiased:

- ``"loo"`` (on-policy data): ``b^{(-i)}`` from every trajectory but ``i``, which is independent of trajectory
  ``i``, so ``E[G_i b^{(-i)}] = E[G_i] E[b^{(-i)}] = 0``;
- ``"crossfit"`` (transfer data): ``b`` of fold ``f`` from the other folds, folds stratified by component, and the
  held-out terms averaged per component with weights ``alpha_j`` (as
  :func:`sb3_mistransfer.estimators.control_variates.fit_residuals`): the baseline term of fold ``f`` then has mean
  ``b^{(-f)} sum_j alpha_j E_{q_j}[w G] = b^{(-f)} E_{q_alpha}[w G] = 0``. A leave-one-out baseline would not be
  unbiased under MIS: ``E_{q_j}[w G]`` is zero only summed over the components;
- ``"insample"`` and ``"none"``: fitted on all the data (biased, as the dense ``"insample"``) and no baseline.

Conventions as :mod:`sb3_mistransfer.estimators.gradients`: prefix weights and scores are frozen after an episode's
end, rewards are zero there (so the baseline term keeps acting on the frozen score), and coefficients are zero on
padded steps, which have no action.
"""

from typing import Literal

import numpy as np

from sb3_mistransfer.estimators.control_variates import component_folds, effective_folds

BaselineFit = Literal["crossfit", "loo", "insample", "none"]


def _reverse_cumsum(values: np.ndarray) -> np.ndarray:
    return np.flip(np.cumsum(np.flip(values, axis=1), axis=1), axis=1)


def _weighted_mean(values: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """``sum_i m_i v_i / sum_i m_i`` along axis 0 (0 where there is no mass), keeping the axis."""
    total = np.sum(mass * values, axis=0, keepdims=True)
    weight = np.sum(mass, axis=0, keepdims=True)
    return np.divide(total, weight, out=np.zeros_like(total), where=weight > 0)


def scalar_baselines(
    values: np.ndarray,
    weights: np.ndarray,
    component: np.ndarray,
    alpha: np.ndarray,
    fit: BaselineFit,
    n_folds: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """
    The reduced baseline of every trajectory and the factor of its terms in the estimate.

    :param values: ``(n, k)`` the baselined values (``gamma^t r_t`` per step, or returns with ``k = 1``)
    :param weights: ``(n, k)`` their importance weights (ones on-policy)
    :param component: ``(n,)`` component index of each trajectory (0..M-1)
    :param alpha: ``(M,)`` component proportions ``n_j / n``
    :param fit: how the baseline is fitted (module docstring)
    :param n_folds: requested folds of ``"crossfit"``
    :return: baselines ``(n, k)`` and per-trajectory factors ``(n,)`` (``1/n``, or ``alpha_j / (F n_{j,f})``
        cross-fitted)
    """
    n = values.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    mass = weights**2
    factors = np.full(n, 1.0 / n)
    if fit == "none":
        return np.zeros_like(values), factors
    if fit == "insample":
        return np.broadcast_to(_weighted_mean(values, mass), values.shape).copy(), factors
    if fit == "loo":
        total = np.sum(mass * values, axis=0, keepdims=True) - mass * values
        others = np.sum(mass, axis=0, keepdims=True) - mass
        return np.divide(total, others, out=np.zeros_like(total), where=others > 0), factors
    if fit != "crossfit":
        raise ValueError(f"unknown baseline fit {fit!r}; expected 'crossfit', 'loo', 'insample' or 'none'")
    folds_used = effective_folds(component, n_folds)
    folds = component_folds(component, folds_used)
    baselines = np.empty_like(values)
    for fold in range(folds_used):
        held_out = folds == fold
        baselines[held_out] = _weighted_mean(values[~held_out], mass[~held_out])
        counts = np.bincount(component[held_out], minlength=alpha.shape[0])
        factors[held_out] = alpha[component[held_out]] / (folds_used * counts[component[held_out]])
    return baselines, factors


def trajectory_coefficients(
    weights: np.ndarray, returns: np.ndarray, mask: np.ndarray, baselines: np.ndarray, factors: np.ndarray
) -> np.ndarray:
    """
    IS / MIS (zero baselines, factors ``1/n``: exact) and CV / REINFORCE reduced to a scalar baseline.

    :param weights: ``(n,)`` trajectory weights (ones on-policy)
    :param returns: ``(n,)`` discounted returns
    :param mask: ``(n, T)`` valid steps
    :param baselines: ``(n,)`` baseline of each trajectory's return (:func:`scalar_baselines`)
    :param factors: ``(n,)`` factor of each trajectory's term
    :return: ``(n, T)`` coefficients
    """
    return np.where(mask, (factors * weights * (returns - baselines))[:, None], 0.0)


def per_decision_coefficients(
    weights: np.ndarray, discounted_rewards: np.ndarray, mask: np.ndarray, baselines: np.ndarray, factors: np.ndarray
) -> np.ndarray:
    """
    PD-IS / PD-MIS (zero baselines, factors ``1/n``: exact) and PDCV / GPOMDP reduced to a scalar baseline per step.

    :param weights: ``(n, T)`` prefix weights (ones on-policy), frozen after each episode's end
    :param discounted_rewards: ``(n, T)`` ``gamma^t r_t``, zero after the end
    :param mask: ``(n, T)`` valid steps
    :param baselines: ``(n, T)`` baseline of each ``gamma^t r_t`` (:func:`scalar_baselines`)
    :param factors: ``(n,)`` factor of each trajectory's terms
    :return: ``(n, T)`` coefficients
    """
    centred = weights * (discounted_rewards - baselines)
    return np.where(mask, factors[:, None] * _reverse_cumsum(centred), 0.0)


__all__ = ["BaselineFit", "per_decision_coefficients", "scalar_baselines", "trajectory_coefficients"]
