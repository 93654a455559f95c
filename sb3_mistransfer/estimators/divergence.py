"""
Exponentiated 2-Rényi divergences ``d_2(P || Q) = E_Q[(dP/dQ)^2]`` between policies, and the bound of the
divergence from a policy to a mixture of behaviours, as pure functions in log space.

``d_2`` is the second moment of the importance weight, so ``sqrt(d_2 / n)`` bounds the relative standard error of
an importance-sampling estimate from ``n`` samples (Metelli et al., "Policy Optimization via Importance Sampling",
NeurIPS 2018): the penalty of a trust bound on how far a candidate policy may move from the data.
"""

import numpy as np
from scipy.special import logsumexp


def gaussian_log_renyi2(mean_p: np.ndarray, log_std_p: np.ndarray, mean_q: np.ndarray, log_std_q: np.ndarray) -> np.ndarray:
    """
    ``log d_2(N(mu_p, diag sigma_p^2) || N(mu_q, diag sigma_q^2))`` per state, summed over action dimensions:
    ``log(sigma_q / sigma_p^2) - log(2 / sigma_p^2 - 1 / sigma_q^2) / 2 + (mu_p - mu_q)^2 / (2 sigma_q^2 - sigma_p^2)``
    per dimension (``(mu_p - mu_q)^2 / sigma^2`` when the stds are equal); ``inf`` where ``2 sigma_q^2 <= sigma_p^2``
    (the second moment of the weight is infinite).

    :param mean_p: ``(..., a)`` means of P
    :param log_std_p: ``(a,)`` (or broadcastable) log stds of P
    :param mean_q: ``(..., a)`` means of Q
    :param log_std_q: ``(a,)`` (or broadcastable) log stds of Q
    :return: ``(...)``
    """
    var_p, var_q = np.exp(2.0 * np.asarray(log_std_p)), np.exp(2.0 * np.asarray(log_std_q))
    spread = 2.0 * var_q - var_p
    finite = spread > 0
    safe = np.where(finite, spread, 1.0)
    per_dim = (
        np.log(np.sqrt(var_q) / var_p)
        - 0.5 * np.log(np.where(finite, 2.0 / var_p - 1.0 / var_q, 1.0))
        + (np.asarray(mean_p) - np.asarray(mean_q)) ** 2 / safe
    )
    return np.sum(np.where(finite, per_dim, np.inf), axis=-1)


def mixture_log_renyi2(log_d2_per_trajectory: np.ndarray, component: np.ndarray, alpha: np.ndarray) -> float:
    """
    Bound of ``log d_2(P || sum_k alpha_k Q_k)`` from per-trajectory divergences to each trajectory's own behaviour.

    Each component's divergence is estimated on its own trajectories, ``D_k = mean_{i in k} prod_t d_2(pi_P(.|s_t) ||
    pi_k(.|s_t))`` (POIS's estimate: the per-state closed form multiplied along the stored trajectory); joint
    convexity of ``x^2 / y`` then bounds the mixture's, ``d_2(P || sum_k alpha_k Q_k) <= (sum_k alpha_k / D_k)^-1``:
    the divergence is small as soon as one large component is close to P.

    :param log_d2_per_trajectory: ``(n,)`` ``sum_t log d_2`` of each trajectory against its own behaviour
    :param component: ``(n,)`` component index of each trajectory
    :param alpha: ``(M,)`` component proportions
    :return: the log of the bound
    """
    log_d2 = np.asarray(log_d2_per_trajectory, dtype=np.float64)
    component = np.asarray(component, dtype=np.int64)
    alpha = np.asarray(alpha, dtype=np.float64)
    if log_d2.shape != component.shape or log_d2.ndim != 1 or log_d2.size == 0:
        raise ValueError(f"need (n,) divergences and components, got {log_d2.shape} and {component.shape}")
    n_components = alpha.shape[0]
    counts = np.bincount(component, minlength=n_components)
    present = counts > 0
    # log-mean-exp per component, vectorised: shift by each component's largest value
    largest = np.full(n_components, -np.inf)
    np.maximum.at(largest, component, log_d2)
    if np.any(np.isposinf(largest[present])):
        return float(np.inf) if np.all(np.isposinf(largest[present])) else _without_infinite(log_d2, component, alpha)
    sums = np.bincount(component, weights=np.exp(log_d2 - largest[component]), minlength=n_components)
    log_components = largest[present] + np.log(sums[present]) - np.log(counts[present])
    return float(-logsumexp(np.log(alpha[present]) - log_components))


def _without_infinite(log_d2: np.ndarray, component: np.ndarray, alpha: np.ndarray) -> float:
    """The bound when some components' divergence is infinite: they contribute ``alpha_k / inf = 0``."""
    infinite = np.zeros(alpha.shape[0], dtype=bool)
    infinite[component[np.isposinf(log_d2)]] = True
    keep = ~infinite[component]
    return mixture_log_renyi2(log_d2[keep], component[keep], np.where(infinite, 0.0, alpha)) if keep.any() else float(np.inf)


__all__ = ["gaussian_log_renyi2", "mixture_log_renyi2"]
