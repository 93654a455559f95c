"""
Importance-weighted policy-gradient estimators (Sections 2-3 of the paper) as pure functions on arrays.

Conventions (all float64): ``n`` trajectories padded to horizon ``T``; ``d`` policy parameters.

- ``score_sums`` ``(n, d)``: g(tau) = sum_t grad log pi(a_t | s_t).
- ``cumulative_scores`` ``(n, T, d)``: G_t = sum_{l <= t} grad log pi(a_l | s_l), frozen after the last step.
- ``discounted_rewards`` ``(n, T)``: gamma^t r_t, zero on padded steps.
- ``returns`` ``(n,)``: R(tau) = sum_t gamma^t r_t.

Every estimator divides by ``n``, the number of trajectories it uses.
"""

from typing import Literal

import numpy as np

BaselineMode = Literal["loo", "insample", "none"]


def _as_float(array: np.ndarray, name: str, ndim: int) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {array.shape}")
    return array


def trajectory_gradient(weights: np.ndarray, score_sums: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """
    IS / MIS estimator (eqs. 4 and 6): ``(1/n) sum_i w_i g(tau_i) R(tau_i)``.

    With own-component weights this is the IS estimator, with balance-heuristic weights the MIS estimator.

    :param weights: trajectory weights ``(n,)``
    :param score_sums: ``(n, d)``
    :param returns: ``(n,)``
    :return: gradient estimate ``(d,)``
    """
    weights = _as_float(weights, "weights", 1)
    score_sums = _as_float(score_sums, "score_sums", 2)
    returns = _as_float(returns, "returns", 1)
    n = weights.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    return (weights * returns) @ score_sums / n


def per_decision_gradient(weights: np.ndarray, cumulative_scores: np.ndarray, discounted_rewards: np.ndarray) -> np.ndarray:
    """
    PD-IS / PD-MIS estimator (eq. 7): ``(1/n) sum_i sum_t w_{i,t} G_{i,t} gamma^t r_{i,t}``.

    :param weights: per-decision weights ``(n, T)`` (prefix weights)
    :param cumulative_scores: ``(n, T, d)``
    :param discounted_rewards: ``(n, T)``
    :return: gradient estimate ``(d,)``
    """
    weights = _as_float(weights, "weights", 2)
    cumulative_scores = _as_float(cumulative_scores, "cumulative_scores", 3)
    discounted_rewards = _as_float(discounted_rewards, "discounted_rewards", 2)
    n = weights.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    return np.einsum("it,itd->d", weights * discounted_rewards, cumulative_scores) / n


def _ratio_or_zero(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    # A baseline with no information (all squared scores zero) is set to 0, the no-baseline estimator.
    safe = np.where(denominator > 0, denominator, 1.0)
    return np.where(denominator > 0, numerator / safe, 0.0)


def optimal_baseline(squared_scores: np.ndarray, values: np.ndarray, mode: BaselineMode = "loo") -> np.ndarray:
    """
    Variance-minimising baseline ``b = sum g^2 v / sum g^2`` per coordinate, fitted per trajectory.

    ``"loo"`` fits trajectory i's baseline on the other trajectories (leave-one-out), which keeps the estimator
    unbiased; ``"insample"`` uses all trajectories including i (biased for small batches); ``"none"`` gives 0.

    :param squared_scores: ``(n, ...)`` squared score terms
    :param values: ``(n, ...)`` the returns or rewards the baseline is subtracted from (broadcastable)
    :param mode: ``"loo"``, ``"insample"`` or ``"none"``
    :return: per-trajectory baselines with the shape of ``squared_scores``
    """
    if mode == "none":
        return np.zeros_like(squared_scores)
    weighted = squared_scores * values
    numerator = weighted.sum(axis=0, keepdims=True)
    denominator = squared_scores.sum(axis=0, keepdims=True)
    if mode == "insample":
        return np.broadcast_to(_ratio_or_zero(numerator, denominator), squared_scores.shape).copy()
    if mode == "loo":
        # Subtracting the own term can leave a tiny negative denominator through rounding; treat <= 0 as "none".
        return _ratio_or_zero(numerator - weighted, denominator - squared_scores)
    raise ValueError(f"unknown baseline mode {mode!r}; expected 'loo', 'insample' or 'none'")


def gpomdp_gradient(
    cumulative_scores: np.ndarray, discounted_rewards: np.ndarray, baseline: BaselineMode = "loo"
) -> np.ndarray:
    """
    GPOMDP with the per-(t, d) optimal baseline (no importance weights; on-policy batch only).

    ``(1/n) sum_i sum_t G_{i,t,d} (gamma^t r_{i,t} - b_{t,d})``, ``b_{t,d} = sum_i G^2 gamma^t r / sum_i G^2``.
    Episodes that end before the horizon carry zero reward after their end and their cumulative score **frozen**
    at its last value (not zeroed): survival to step t depends on the earlier actions, so a score masked to zero
    after the end no longer has mean zero and the baseline term ``G_t b_t`` would bias the estimate. The frozen
    score is a stopped martingale with mean zero, so the leave-one-out baseline keeps the estimator unbiased; the
    baseline is fitted over every trajectory, ended ones included.

    :param cumulative_scores: ``(n, T, d)``, frozen after each episode's last step
    :param discounted_rewards: ``(n, T)``, zero after each episode's last step
    :param baseline: see :func:`optimal_baseline`
    :return: gradient estimate ``(d,)``
    """
    cumulative_scores = _as_float(cumulative_scores, "cumulative_scores", 3)
    discounted_rewards = _as_float(discounted_rewards, "discounted_rewards", 2)
    n = cumulative_scores.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    squared = cumulative_scores**2
    b = optimal_baseline(squared, discounted_rewards[:, :, None], baseline)
    return np.einsum("itd,itd->d", cumulative_scores, discounted_rewards[:, :, None] - b) / n


def reinforce_gradient(score_sums: np.ndarray, returns: np.ndarray, baseline: BaselineMode = "loo") -> np.ndarray:
    """
    REINFORCE with the per-coordinate optimal baseline: ``(1/n) sum_i g_{i,d} (R_i - b_d)``.

    :param score_sums: ``(n, d)``
    :param returns: ``(n,)``
    :param baseline: see :func:`optimal_baseline`
    :return: gradient estimate ``(d,)``
    """
    score_sums = _as_float(score_sums, "score_sums", 2)
    returns = _as_float(returns, "returns", 1)
    n = score_sums.shape[0]
    if n == 0:
        raise ValueError("cannot estimate a gradient from zero trajectories")
    b = optimal_baseline(score_sums**2, returns[:, None], baseline)
    return np.einsum("id,id->d", score_sums, returns[:, None] - b) / n
