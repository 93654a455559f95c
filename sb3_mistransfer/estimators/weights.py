"""Log-space importance weights: balance heuristic (MIS), own-component (IS) and mixture control variates."""

import numpy as np


def log_balance_weights(log_target: np.ndarray, log_weighted_mixture: np.ndarray, n_total: int) -> np.ndarray:
    """
    ``log w = log p_theta - log q_alpha`` with ``q_alpha = (1/n) sum_j n_j q_j`` (balance heuristic, eq. 6).

    :param log_target: log-density of each (prefix of a) trajectory under the target policy and model
    :param log_weighted_mixture: ``log sum_j n_j q_j`` of the same prefixes (same shape)
    :param n_total: total number of trajectories ``n``
    :return: log-weights, same shape
    """
    if np.any(np.isneginf(log_weighted_mixture)) or np.any(np.isnan(log_weighted_mixture)):
        raise ValueError("a trajectory has zero (or undefined) density under every component of the mixture")
    return log_target - log_weighted_mixture + np.log(n_total)


def weights_from_log(log_weights: np.ndarray) -> np.ndarray:
    """
    Exponentiate log-weights, refusing overflow and NaN instead of silently producing inf or 0.

    :param log_weights: log importance weights
    :return: weights
    """
    if np.any(np.isnan(log_weights)):
        raise ValueError("importance log-weights contain NaN (undefined density ratio)")
    if np.any(log_weights > 700.0):
        raise ValueError(
            f"importance weight overflow (log-weight {float(np.max(log_weights)):.1f}): the target puts far more "
            "density on a trajectory than every component that could have generated it. Likely causes: transition "
            "models of very different widths, e.g. (near-)deterministic dynamics fitted with a noise std near 0 (set "
            "MISGPOMDP's pseudo_likelihood_std, or a fixed noise_std in model_estimator_kwargs and "
            "source_model_kwargs); a model estimate far from the data; or a behaviour policy recorded with the wrong "
            "parameters or std"
        )
    return np.exp(log_weights)


def mixture_control_variates(
    log_weighted_groups: np.ndarray, group_sizes: np.ndarray, log_weighted_mixture: np.ndarray, n_total: int
) -> np.ndarray:
    """
    ``psi_g = q_g / q_alpha - 1`` for groups of components, ``q_g = (1/n_g) sum_{j in g} n_j q_j``.

    :param log_weighted_groups: ``log sum_{j in g} n_j q_j``, shape ``(..., K)``
    :param group_sizes: ``n_g`` per group ``(K,)``
    :param log_weighted_mixture: ``log sum_j n_j q_j``, shape ``(...)``
    :param n_total: ``n``
    :return: control variates ``(..., K)``; zero-mean under ``q_alpha``
    """
    log_ratio = log_weighted_groups - np.log(group_sizes) - (log_weighted_mixture - np.log(n_total))[..., None]
    # q_g / q_alpha <= n / n_g, so the exponent is bounded and cannot overflow.
    return np.expm1(log_ratio)
