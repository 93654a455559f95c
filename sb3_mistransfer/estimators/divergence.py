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
    log_std_p, log_std_q = np.asarray(log_std_p, dtype=np.float64), np.asarray(log_std_q, dtype=np.float64)
    common = log_std_p.flat[0]
    if np.all(log_std_p == common) and np.all(log_std_q == common):  # one std everywhere, the usual case
        difference = np.asarray(mean_p) - np.asarray(mean_q)
        return np.sum(difference**2, axis=-1) * float(np.exp(-2.0 * common))
    var_p, var_q = np.exp(2.0 * log_std_p), np.exp(2.0 * log_std_q)
    spread = 2.0 * var_q - var_p
    finite = spread > 0
    safe = np.where(finite, spread, 1.0)
    per_dim = (
        np.log(np.sqrt(var_q) / var_p)
        - 0.5 * np.log(np.where(finite, 2.0 / var_p - 1.0 / var_q, 1.0))
        + (np.asarray(mean_p) - np.asarray(mean_q)) ** 2 / safe
    )
    return np.sum(np.where(finite, per_dim, np.inf), axis=-1)


def mixture_log_renyi2(log_d2_per_trajectory: np.ndarray, component: np.ndarray, alpha: np.ndarray) -> np.ndarray | float:
    """
    Bound of ``log d_2(P || sum_k alpha_k Q_k)`` from per-trajectory divergences to each trajectory's own behaviour.

    Each component's divergence is estimated on its own trajectories, ``D_k = mean_{i in k} prod_t d_2(pi_P(.|s_t) ||
    pi_k(.|s_t))`` (POIS's estimate: the per-state closed form multiplied along the stored trajectory); joint
    convexity of ``x^2 / y`` then bounds the mixture's, ``d_2(P || sum_k alpha_k Q_k) <= (sum_k alpha_k / D_k)^-1``:
    the divergence is small as soon as one large component is close to P. A component whose divergence is infinite
    contributes ``alpha_k / inf = 0``.

    :param log_d2_per_trajectory: ``(n,)`` ``sum_t log d_2`` of each trajectory against its own behaviour, or
        ``(n, m)`` for ``m`` policies P at once
    :param component: ``(n,)`` component index of each trajectory
    :param alpha: ``(M,)`` component proportions
    :return: the log of the bound (``(m,)`` for ``(n, m)`` input)
    """
    log_d2 = np.asarray(log_d2_per_trajectory, dtype=np.float64)
    component = np.asarray(component, dtype=np.int64)
    alpha = np.asarray(alpha, dtype=np.float64)
    if log_d2.ndim not in (1, 2) or log_d2.shape[0] != component.shape[0] or component.ndim != 1 or not log_d2.size:
        raise ValueError(f"need (n,) or (n, m) divergences and (n,) components, got {log_d2.shape} and {component.shape}")
    columns = log_d2.reshape(log_d2.shape[0], -1)
    n_components = alpha.shape[0]
    counts = np.bincount(component, minlength=n_components)
    present = counts > 0
    # log-mean-exp per component and column, vectorised: shift by each component's largest finite value
    finite = np.where(np.isposinf(columns), -np.inf, columns)
    largest = np.full((n_components, columns.shape[1]), -np.inf)
    np.maximum.at(largest, component, finite)
    shift = np.where(np.isfinite(largest), largest, 0.0)
    sums = np.zeros_like(largest)
    np.add.at(sums, component, np.exp(finite - shift[component]))
    with np.errstate(divide="ignore"):
        log_components = shift + np.log(sums) - np.log(np.maximum(counts, 1))[:, None]
    # +inf if any trajectory of the component has an infinite divergence: it drops out of the bound
    infinite = np.zeros_like(largest, dtype=bool)
    np.logical_or.at(infinite, component, np.isposinf(columns))
    log_components = np.where(infinite, np.inf, log_components)[present]
    with np.errstate(divide="ignore"):
        terms = np.log(alpha[present])[:, None] - log_components
    result = -logsumexp(terms, axis=0)
    return float(result[0]) if log_d2.ndim == 1 else result


__all__ = ["gaussian_log_renyi2", "mixture_log_renyi2"]
