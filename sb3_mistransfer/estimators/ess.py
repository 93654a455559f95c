"""Effective sample size and the adaptive (defensive) batch size of Appendix A."""

import math

import numpy as np


def _check_weights(weights: np.ndarray, name: str = "weights") -> np.ndarray:
    weights = np.asarray(weights, dtype=np.float64)
    if not np.all(np.isfinite(weights)):
        raise ValueError(f"{name} contain non-finite values (NaN or inf); cannot compute an effective sample size")
    if np.any(weights < 0):
        raise ValueError(f"{name} must be non-negative importance weights")
    return weights


def _scaled_moments(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """
    Column-wise scale ``s = max(1, max w)`` and the moments of ``u = w / s`` that the ESS formulas need.

    Working with ``u`` keeps ``(w - 1)^2`` and ``w^3`` finite for weights up to the float64 range.
    Returns ``s``, ``mean(u)``, ``mean(u^3)`` and ``v = mean((u - 1/s)^2) = Var / s^2``.
    """
    scale = np.maximum(1.0, weights.max(axis=0))
    scaled = weights / scale
    return scale, scaled.mean(axis=0), np.mean(scaled**3, axis=0), np.mean((scaled - 1.0 / scale) ** 2, axis=0)


def _ess_columns(weights: np.ndarray) -> np.ndarray:
    n = weights.shape[0]
    scale, _, _, v = _scaled_moments(weights)
    inv_s = 1.0 / scale
    inv_s2 = inv_s * inv_s  # may underflow to 0 (ESS ~ 0), but never overflows like 1 / scale**2 would
    return (n * inv_s2) / (inv_s2 + v)  # = n / (1 + Var)


def effective_sample_size(weights: np.ndarray) -> float:
    """
    ESS of Proposition A.1: ``n / (1 + (1/n) sum_i (w_i - 1)^2)``.

    The ``(w - 1)^2`` form (variance around the known mean 1, not the sample variance) is the paper's lower bound
    under the balance heuristic. An empty weight vector has ESS 0.

    :param weights: importance weights, shape ``(n,)``
    :return: the effective sample size
    """
    weights = _check_weights(weights)
    if weights.ndim != 1:
        raise ValueError(f"trajectory weights must have shape (n,), got {weights.shape}")
    if weights.shape[0] == 0:
        return 0.0
    return float(_ess_columns(weights[:, None])[0])


def column_effective_sample_sizes(weights: np.ndarray) -> np.ndarray:
    """
    :func:`effective_sample_size` of every column at once.

    :param weights: ``(n, ...)`` importance weights, trajectories along the first axis
    :return: ``(...)`` the ESS of each column
    """
    weights = _check_weights(weights)
    if weights.shape[0] == 0:
        return np.zeros(weights.shape[1:])
    return _ess_columns(weights.reshape(weights.shape[0], -1)).reshape(weights.shape[1:])


def per_decision_effective_sample_size(weights: np.ndarray) -> float:
    """
    ESS of per-decision weights: the minimum over time steps of :func:`effective_sample_size`.

    :param weights: per-decision weights, shape ``(n, T)``
    :return: ``min_t ESS(weights[:, t])`` (0 for an empty dataset)
    """
    weights = _check_weights(weights)
    if weights.ndim != 2:
        raise ValueError(f"per-decision weights must have shape (n, T), got {weights.shape}")
    if weights.shape[0] == 0:
        return 0.0
    return float(_ess_columns(weights).min())


def _check_batch_parameters(n_min: int, ess_min: float) -> int:
    if int(n_min) != n_min or n_min < 1:
        raise ValueError(f"n_min must be a positive integer, got {n_min}")
    if not math.isfinite(ess_min) or ess_min <= 0:
        raise ValueError(f"ess_min must be a positive number, got {ess_min}")
    return int(n_min)


def _batch_sizes(weights: np.ndarray, n_min: int, ess_min: float) -> np.ndarray:
    """Proposition A.2 for each column of ``weights`` (shape ``(n, T)``), vectorised over columns."""
    cap = math.ceil(ess_min)
    n = weights.shape[0]
    if n == 0:
        return np.full(weights.shape[1], max(n_min, cap), dtype=np.int64)
    scale, mean_u, mean_u3, v = _scaled_moments(weights)
    inv_s = 1.0 / scale
    # c = (mean(w^3) + 3 (1 - mean(w))) / (1 + Var)^2, divided through by s^4 to stay finite
    c = (mean_u3 * inv_s + 3.0 * (inv_s**4 - mean_u * inv_s**3)) / (inv_s**2 + v) ** 2
    shortfall = ess_min - (n * inv_s**2) / (inv_s**2 + v)
    # c > 0 for non-negative weights (mean(w^3) >= mean(w)^3 and x^3 - 3x + 3 >= 1 for x >= 0), but for huge
    # weights it can be tiny (or underflow to 0): divide only where the quotient stays below the cap, which
    # applies everywhere else anyway (no overflow or division-by-zero warnings).
    shortfall = np.maximum(shortfall, 0.0)
    denominator = np.minimum(1.0, c)
    bounded = (shortfall <= cap * denominator) & (denominator > 0)
    n0_prime = np.ceil(np.divide(shortfall, denominator, out=np.full_like(denominator, float(cap)), where=bounded))
    return np.where(shortfall <= 0, n_min, np.maximum(n_min, np.minimum(cap, n0_prime))).astype(np.int64)


def defensive_batch_size(weights: np.ndarray, n_min: int, ess_min: float) -> int:
    """
    Number of target episodes to collect so that the ESS reaches ``ess_min`` (Proposition A.2).

    ``n_0 = max{n_min, min{ess_min, n'_0}}`` with ``n'_0 = ceil((ess_min - ESS) / min{1, c})``,
    ``c = (mean(w^3) + 3 (1 - mean(w))) / (1 + Var)^2`` and ``Var = mean((w - 1)^2)``. The weights are those of
    the *current* policy over the data collected so far (before the new batch). ``c > 0`` for any non-negative
    weights, so the formula is always defined; when the current data already reach ``ess_min`` (``n'_0 <= 0``)
    the batch is ``n_min``, the guard of Algorithm 1 against degenerate cases. Without any data the bound gives
    ``max(n_min, ceil(ess_min))``.

    :param weights: importance weights of the stored trajectories under the current policy, shape ``(n,)``
    :param n_min: minimum batch size (>= 1)
    :param ess_min: minimum effective sample size (> 0)
    :return: the number of episodes to collect
    """
    n_min = _check_batch_parameters(n_min, ess_min)
    weights = _check_weights(weights)
    if weights.ndim != 1:
        raise ValueError(f"trajectory weights must have shape (n,), got {weights.shape}")
    return int(_batch_sizes(weights[:, None], n_min, ess_min)[0])


def per_decision_defensive_batch_size(weights: np.ndarray, n_min: int, ess_min: float) -> int:
    """
    :func:`defensive_batch_size` for per-decision weights: the largest batch any time step asks for, so that the
    ESS of every prefix reaches ``ess_min``.

    :param weights: per-decision weights, shape ``(n, T)``
    :param n_min: minimum batch size
    :param ess_min: minimum effective sample size
    :return: the number of episodes to collect
    """
    n_min = _check_batch_parameters(n_min, ess_min)
    weights = _check_weights(weights)
    if weights.ndim != 2 or weights.shape[1] == 0:
        raise ValueError(f"per-decision weights must have shape (n, T) with T >= 1, got {weights.shape}")
    return int(_batch_sizes(weights, n_min, ess_min).max())


def task_weight_statistics(weights: np.ndarray, task_of_rows: np.ndarray, n_tasks: int) -> tuple[np.ndarray, np.ndarray]:
    """
    How much each task's trajectories count in an estimate: the share of the weight mass ``sum_{i in j} w_i /
    sum_i w_i`` of each task ``j`` and the (Kish) effective sample size of its trajectories,
    ``(sum_{i in j} w_i)^2 / sum_{i in j} w_i^2`` (the number of equally weighted trajectories of that task worth as
    much; 0 for a task whose weights are all 0).

    :param weights: trajectory weights ``(n,)``
    :param task_of_rows: ``(n,)`` task index of each trajectory (``0 .. n_tasks - 1``)
    :param n_tasks: number of tasks
    :return: shares ``(n_tasks,)`` (NaN when every weight is 0) and effective sizes ``(n_tasks,)``
    """
    weights = _check_weights(weights)
    task_of_rows = np.asarray(task_of_rows, dtype=np.int64)
    if weights.ndim != 1 or task_of_rows.shape != weights.shape:
        raise ValueError(f"weights {weights.shape} and task_of_rows {task_of_rows.shape} must be two (n,) arrays")
    if task_of_rows.size and (task_of_rows.min() < 0 or task_of_rows.max() >= n_tasks):
        raise ValueError(f"task indices must lie in [0, {n_tasks}), got {task_of_rows.min()}..{task_of_rows.max()}")
    # Scaled by the largest weight so that the squares stay finite for weights up to the float64 range.
    scale = max(1.0, float(weights.max())) if weights.size else 1.0
    scaled = weights / scale
    mass = np.bincount(task_of_rows, weights=scaled, minlength=n_tasks)
    squares = np.bincount(task_of_rows, weights=scaled**2, minlength=n_tasks)
    total = float(mass.sum())
    shares = mass / total if total > 0 else np.full(n_tasks, np.nan)
    ess = np.divide(mass**2, squares, out=np.zeros(n_tasks), where=squares > 0)
    return shares, ess
