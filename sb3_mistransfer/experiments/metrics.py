"""
Transfer metrics of learning curves on the target-episode axis (Taylor & Stone, "Transfer Learning for
Reinforcement Learning Domains: A Survey", JMLR 10, 2009), as pure functions of arrays.

A run's learning curve is a step function of its iterates: the value at ``e`` target episodes is that of the last
iterate obtained with at most ``e`` target episodes (:func:`step_curve`), read on a grid of target-episode counts
0 .. budget (every episode when the metric is exact, e.g. the LQR's |theta - K*|; every ``evaluation_every``
episodes when it is a return measured on fresh evaluation episodes). On that grid:

- **area**: the mean of the curve over the grid (the area under the learning curve divided by the budget);
- **jumpstart**: the value after a fixed small number of target episodes (the first batches);
- **time to threshold**: the first grid point from which the curve stays inside the band (below the threshold when
  lower is better, above it otherwise) up to the budget; a curve that is outside the band at the budget, or never
  enters it, has not reached it (``inf``); a non-finite value (a diverged run) is never inside;
- **final**: the value at the budget;
- **transfer ratio**: the best no-transfer learner's area over the transfer learner's, oriented so that > 1 means
  the transfer learner is better (:func:`transfer_ratio`).

A learner's step size is a hyper-parameter: it is chosen once per learner, by the area over its grid
(:func:`choose_by_area`), and every metric is reported at that step.
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats


def metric_grid(budget: int, every: int = 1) -> np.ndarray:
    """
    :param budget: target episodes
    :param every: spacing of the grid (the evaluation interval of fresh-episode curves)
    :return: ``0, every, 2 * every, ...`` up to the budget, the budget included
    """
    if budget < 0 or every < 1:
        raise ValueError(f"need budget >= 0 and every >= 1, got budget {budget}, every {every}")
    grid = np.arange(0, budget + 1, every, dtype=np.float64)
    return grid if grid[-1] == budget else np.append(grid, float(budget))


def step_curve(episodes: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """
    :param episodes: ``(K,)`` non-decreasing target episodes collected before each iterate
    :param values: ``(K,)`` the metric of each iterate (non-finite values are kept: a diverged iterate)
    :param grid: ``(G,)`` target-episode counts
    :return: ``(G,)`` the value of the last iterate with ``episodes <= e`` at each grid point ``e`` (NaN before the
        first iterate)
    """
    episodes, values = np.asarray(episodes, dtype=np.float64), np.asarray(values, dtype=np.float64)
    if episodes.shape != values.shape or episodes.ndim != 1:
        raise ValueError(f"episodes {episodes.shape} and values {values.shape} must be matching 1-D arrays")
    if np.any(np.diff(episodes) < 0):
        raise ValueError("episodes must be non-decreasing")
    index = np.searchsorted(episodes, grid, side="right") - 1
    if values.size == 0:
        return np.full(np.shape(grid), np.nan)
    return np.where(index >= 0, values[np.clip(index, 0, None)], np.nan)


def worst(higher_is_better: bool) -> float:
    """:return: the value a non-finite metric counts as (``-inf`` when higher is better, else ``inf``)."""
    return -math.inf if higher_is_better else math.inf


def area(curve: np.ndarray, higher_is_better: bool) -> float:
    """:return: the mean of the curve over its grid; the worst value (:func:`worst`) if any point is not finite."""
    curve = np.asarray(curve, dtype=np.float64)
    if curve.size == 0 or not np.all(np.isfinite(curve)):
        return worst(higher_is_better)
    return float(curve.mean())


def in_band(values: np.ndarray, threshold: float, higher_is_better: bool) -> np.ndarray:
    """:return: where the values are strictly inside the band (non-finite values never are)."""
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        inside = values > threshold if higher_is_better else values < threshold
    return inside & np.isfinite(values)


def time_to_threshold(grid: np.ndarray, curve: np.ndarray, threshold: float, higher_is_better: bool) -> float:
    """
    :param grid: ``(G,)`` target-episode counts
    :param curve: ``(G,)`` values on the grid
    :param threshold: the band's edge
    :param higher_is_better: band above the threshold (else below)
    :return: the first grid point from which the curve stays inside the band to the end; ``inf`` if it is outside
        at the last point (never entered, or left again)
    """
    inside = in_band(curve, threshold, higher_is_better)
    if inside.size == 0 or not inside[-1]:
        return math.inf
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(np.asarray(grid, dtype=np.float64)[first])


def value_after(grid: np.ndarray, curve: np.ndarray, episodes: float) -> float:
    """:return: the curve's value at the last grid point ``<= episodes`` (NaN if none)."""
    index = int(np.searchsorted(np.asarray(grid, dtype=np.float64), episodes, side="right")) - 1
    return float(curve[index]) if index >= 0 else math.nan


def transfer_ratio(baseline_area: float, transfer_area: float, higher_is_better: bool) -> float:
    """
    The no-transfer baseline's area over the transfer learner's, oriented so that > 1 means transfer helps: for a
    lower-is-better metric (a distance) ``baseline / transfer``; for a higher-is-better one, ``transfer / baseline``
    when both areas are positive and ``baseline / transfer`` when both are negative (returns of costs).

    :return: the ratio; NaN when the areas have different signs, one is zero or one is not finite
    """
    if not (math.isfinite(baseline_area) and math.isfinite(transfer_area)) or baseline_area * transfer_area <= 0:
        return math.nan
    if higher_is_better and baseline_area > 0:
        return transfer_area / baseline_area
    return baseline_area / transfer_area


@dataclass(frozen=True)
class RunMetrics:
    """
    The transfer metrics of one run.

    :param area: mean of the curve over the grid
    :param jumpstart: value after ``jumpstart_episodes`` target episodes
    :param final: value at the budget
    :param times: time to each threshold (``inf``: not reached)
    """

    area: float
    jumpstart: float
    final: float
    times: dict[float, float] = field(default_factory=dict)


def run_metrics(
    grid: np.ndarray,
    curve: np.ndarray,
    thresholds: Sequence[float],
    jumpstart_episodes: float,
    higher_is_better: bool,
) -> RunMetrics:
    """
    :param grid: ``(G,)`` target-episode counts, 0 .. budget
    :param curve: ``(G,)`` the run's values on it (:func:`step_curve`)
    :param thresholds: bands of the time-to-threshold metric
    :param jumpstart_episodes: where the jumpstart is read
    :param higher_is_better: direction of the metric
    :return: the run's metrics (non-finite values count as the worst)
    """
    bad = worst(higher_is_better)

    def finite_or_worst(value: float) -> float:
        return value if math.isfinite(value) else bad

    return RunMetrics(
        area=area(curve, higher_is_better),
        jumpstart=finite_or_worst(value_after(grid, curve, jumpstart_episodes)),
        final=finite_or_worst(float(curve[-1])),
        times={float(t): time_to_threshold(grid, curve, t, higher_is_better) for t in thresholds},
    )


def mean_or_worst(values: Sequence[float], higher_is_better: bool) -> float:
    """:return: the mean; the worst value if any is not finite (a step that diverged on a seed is never preferred)."""
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0 or not np.all(np.isfinite(array)):
        return worst(higher_is_better)
    return float(array.mean())


def best_key(scores: Mapping[str, float], higher_is_better: bool) -> str:
    """:return: the key of the best score (the first in order on ties; NaN counts as the worst)."""
    if not scores:
        raise ValueError("no scores to choose from")
    sign = -1.0 if higher_is_better else 1.0

    def loss(key: str) -> float:
        value = scores[key]
        return math.inf if math.isnan(value) else sign * value

    return min(scores, key=loss)


def choose_by_area(areas: Mapping[str, Sequence[float]], higher_is_better: bool) -> str:
    """
    :param areas: per-seed areas of each step of one learner's grid (step key -> areas)
    :param higher_is_better: direction of the metric
    :return: the step with the best mean area (a step with a non-finite area on any seed comes last)
    """
    return best_key({key: mean_or_worst(values, higher_is_better) for key, values in areas.items()}, higher_is_better)


@dataclass(frozen=True)
class PairedDifference:
    """
    Mean and Student-t half-width of per-seed differences ``sign * (a - b)`` (positive: ``a`` is better).

    :param mean: mean difference
    :param half_width: Student-t half-width (NaN with fewer than 2 pairs)
    :param n: number of pairs
    """

    mean: float
    half_width: float
    n: int

    @property
    def verdict(self) -> str:
        """``"better"``, ``"worse"`` or ``"no significant difference"`` (of ``a`` against ``b``)."""
        if self.n < 2 or not math.isfinite(self.half_width):
            return "too few seeds"
        if self.mean - self.half_width > 0:
            return "better"
        if self.mean + self.half_width < 0:
            return "worse"
        return "no significant difference"


def paired_difference(
    a: Mapping[int, float], b: Mapping[int, float], higher_is_better: bool, confidence: float = 0.95
) -> PairedDifference:
    """
    Student-t confidence interval of the mean per-seed improvement of ``a`` over ``b`` (same seeds: same source data
    and learner seeds), on the seeds where both are finite.

    :param a: seed -> value of learner ``a``
    :param b: seed -> value of learner ``b``
    :param higher_is_better: direction of the metric (the difference is oriented so that positive = ``a`` better)
    :param confidence: level of the two-sided interval
    :return: the paired difference
    """
    sign = 1.0 if higher_is_better else -1.0
    diffs = np.array(
        [sign * (a[s] - b[s]) for s in sorted(set(a) & set(b)) if math.isfinite(a[s]) and math.isfinite(b[s])],
        dtype=np.float64,
    )
    if diffs.size == 0:
        return PairedDifference(math.nan, math.nan, 0)
    if diffs.size == 1:
        return PairedDifference(float(diffs[0]), math.nan, 1)
    half = float(stats.t.ppf(0.5 + confidence / 2, diffs.size - 1) * diffs.std(ddof=1) / math.sqrt(diffs.size))
    return PairedDifference(float(diffs.mean()), half, int(diffs.size))


def censored(times: Sequence[float], budget: float) -> list[float]:
    """:return: times to threshold with "not reached" counted as the budget (for paired differences)."""
    return [min(float(t), float(budget)) for t in times]


__all__ = [
    "PairedDifference",
    "RunMetrics",
    "area",
    "best_key",
    "censored",
    "choose_by_area",
    "in_band",
    "mean_or_worst",
    "metric_grid",
    "paired_difference",
    "run_metrics",
    "step_curve",
    "time_to_threshold",
    "transfer_ratio",
    "value_after",
    "worst",
]
