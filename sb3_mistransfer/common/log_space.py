"""
Log-space arithmetic of the mixture caches and prefix log-densities of stored trajectories (pure functions).

Densities of whole trajectories are products of hundreds of factors: they are only ever held as logs, summed over
steps (prefixes) and combined with the log-sum-exp functions here, never multiplied in linear space.
"""

from collections.abc import Callable

import numpy as np

from sb3_mistransfer.common.distributions import PolicyDensity

LogProb = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

#: Largest condition number ``(kept + 2 removed) / kept`` an entry may reach through evictions before its row is
#: recomputed exactly: with terms accurate to ~1e-13 relative (prefix sums of log-densities), 1e3 keeps every
#: entry within ~1e-10 relative of a fresh computation.
CONDITION_LIMIT = 1e3


def prefix_log_density(log_prob: LogProb, obs: np.ndarray, act: np.ndarray, nxt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """
    Prefix sums over valid steps of a transition log-density (evaluated on valid steps only).

    :param log_prob: ``log_prob(obs, actions, next_obs) -> (N,)``
    :param obs: ``(n, T, obs_dim)``
    :param act: ``(n, T, action_dim)``
    :param nxt: ``(n, T, obs_dim)``
    :param mask: ``(n, T)`` valid steps
    :return: ``(n, T)``
    """
    per_step = np.zeros(mask.shape)
    if mask.any():
        values = np.asarray(log_prob(obs[mask], act[mask], nxt[mask]), dtype=np.float64)
        if values.shape != (int(mask.sum()),):
            raise ValueError(f"transition model log_prob returned shape {values.shape}, expected ({int(mask.sum())},)")
        if np.any(np.isnan(values)) or np.any(values == np.inf):
            raise ValueError("transition model log_prob returned NaN or +inf")
        per_step[mask] = values
    return np.cumsum(per_step, axis=1)


def policy_prefix(family: PolicyDensity, params: np.ndarray, obs: np.ndarray, act: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(n, T)`` prefix sums of the policy log-density at ``params`` over valid steps."""
    per_step = np.zeros(mask.shape)
    per_step[mask] = family.log_prob(params, obs[mask], act[mask])
    return np.cumsum(per_step, axis=1)


def log_add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    ``log(exp(a) + exp(b))`` elementwise, as ``np.logaddexp`` but about 4x faster.

    :param a: log-terms (finite or ``-inf``)
    :param b: log-terms, broadcastable with ``a``
    :return: the log of the sums
    """
    high = np.maximum(a, b)
    with np.errstate(invalid="ignore"):
        gap = np.minimum(a, b) - high  # NaN where both are -inf
    return np.where(np.isneginf(high), high, high + np.log1p(np.exp(gap)))


def log_sum_exp(values: np.ndarray) -> np.ndarray:
    """
    ``log sum exp`` over the last axis, shifted by the maximum (3x faster than ``np.logaddexp.reduce``).

    :param values: log-terms ``(..., m)``, finite or ``-inf``
    :return: ``(...)``; ``-inf`` where every term is ``-inf``
    """
    if values.shape[-1] == 1:
        return values[..., 0].copy()
    peak = values.max(axis=-1)
    shift = np.where(np.isfinite(peak), peak, 0.0)
    with np.errstate(divide="ignore"):
        return shift + np.log(np.sum(np.exp(values - shift[..., None]), axis=-1))


def log_subtract(log_total: np.ndarray, log_part: np.ndarray) -> np.ndarray:
    """
    ``log(exp(log_total) - exp(log_part))`` elementwise.

    :param log_total: log of a sum of positive terms
    :param log_part: log of the part to remove (``-inf``: nothing)
    :return: the log of the remainder; NaN where ``log_part >= log_total`` (the remainder is below the rounding
        of the inputs: the caller must recompute those entries)
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        gap = log_part - log_total
        remainder = log_total + np.log(-np.expm1(np.minimum(gap, 0.0)))
    return np.where(np.isneginf(log_part), log_total, np.where(gap < 0.0, remainder, np.nan))


def ill_conditioned(log_value: np.ndarray, log_removed: np.ndarray, limit: float | None = None) -> np.ndarray:
    """
    Entries whose condition number ``(value + 2 removed) / value`` exceeds ``limit`` (or whose value is NaN).

    :param log_value: log of the current sums
    :param log_removed: log of the mass removed from them since they were last computed exactly
    :param limit: largest acceptable condition number (default :data:`CONDITION_LIMIT`)
    :return: boolean mask of the entries to recompute
    """
    limit = CONDITION_LIMIT if limit is None else limit
    with np.errstate(invalid="ignore"):
        excess = log_removed - log_value  # NaN where nothing was removed from an empty sum (-inf - -inf): fine
        return np.isnan(log_value) | (excess > np.log(max(limit - 1.0, 1e-300) / 2.0))


__all__ = [
    "CONDITION_LIMIT",
    "ill_conditioned",
    "log_add",
    "log_subtract",
    "log_sum_exp",
    "policy_prefix",
    "prefix_log_density",
]
