"""ESS (Prop. A.1) and the defensive batch size (Prop. A.2) against hand computations, incl. degenerate weights."""

import math
import warnings

import numpy as np
import pytest

from sb3_mistransfer.estimators import (
    defensive_batch_size,
    effective_sample_size,
    per_decision_defensive_batch_size,
    per_decision_effective_sample_size,
    task_weight_statistics,
)


def hand_ess(w: list[float] | np.ndarray) -> float:
    w = [float(v) for v in w]
    n = len(w)
    return n / (1.0 + sum((v - 1.0) ** 2 for v in w) / n)


def hand_n0(w: list[float] | np.ndarray, n_min: int, ess_min: float) -> int:
    """Proposition A.2 written out literally (plain floats), with the n'_0 <= 0 guard giving n_min."""
    w = [float(v) for v in w]
    n = len(w)
    if n == 0:
        return max(n_min, math.ceil(ess_min))
    var = sum((v - 1.0) ** 2 for v in w) / n
    mean = sum(w) / n
    mean3 = sum(v**3 for v in w) / n
    c = (mean3 + 3.0 * (1.0 - mean)) / (1.0 + var) ** 2
    n0_prime = math.ceil((ess_min - n / (1.0 + var)) / min(1.0, c))
    return max(n_min, math.ceil(min(ess_min, n0_prime)))


RNG = np.random.default_rng(20190609)
WEIGHT_CASES = {
    "ones": np.ones(7),
    "lognormal": RNG.lognormal(-0.5, 1.0, size=30),
    "spread": np.array([0.0, 0.1, 0.5, 1.0, 2.0, 3.0, 7.5]),
    "small": RNG.uniform(0.0, 0.3, size=12),
    "large": RNG.uniform(2.0, 4.0, size=9),
    "single": np.array([2.5]),
}


@pytest.mark.parametrize("name", sorted(WEIGHT_CASES))
def test_ess_matches_hand_formula(name: str) -> None:
    w = WEIGHT_CASES[name]
    assert effective_sample_size(w) == pytest.approx(hand_ess(w), rel=1e-12)


def test_ess_uses_distance_to_one_not_sample_variance() -> None:
    # Constant weights 2: the sample variance is 0, but (w - 1)^2 = 1, so ESS = n / 2.
    assert effective_sample_size(np.full(10, 2.0)) == pytest.approx(5.0, rel=1e-14)
    assert effective_sample_size(np.ones(10)) == pytest.approx(10.0, rel=1e-14)


def test_ess_degenerate_weights() -> None:
    assert effective_sample_size(np.zeros(6)) == pytest.approx(3.0)  # (w - 1)^2 = 1 for all
    assert effective_sample_size(np.array([])) == 0.0
    one_huge = np.array([1e6, 0.0, 0.0, 0.0])
    assert effective_sample_size(one_huge) == pytest.approx(hand_ess(one_huge), rel=1e-12)
    assert effective_sample_size(one_huge) < 1e-5


@pytest.mark.parametrize("huge", [1e200, 1e300, 1.7e308])
def test_ess_huge_weights_do_not_overflow(huge: float) -> None:
    w = np.array([huge, 1.0, 0.5, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ess = effective_sample_size(w)
        pd_ess = per_decision_effective_sample_size(np.stack([np.ones(4), w], axis=1))
    assert math.isfinite(ess) and 0.0 <= ess < 1e-100
    assert pd_ess == ess


def test_per_decision_ess_is_min_over_time() -> None:
    w = np.stack([WEIGHT_CASES["lognormal"], np.ones(30), RNG.uniform(0, 2, size=30)], axis=1)
    expected = min(hand_ess(w[:, t]) for t in range(3))
    assert per_decision_effective_sample_size(w) == pytest.approx(expected, rel=1e-12)
    assert per_decision_effective_sample_size(np.zeros((0, 3))) == 0.0


@pytest.mark.parametrize("name", sorted(WEIGHT_CASES))
@pytest.mark.parametrize("n_min, ess_min", [(5, 20), (1, 3.5), (3, 100)])
def test_batch_size_matches_hand_formula(name: str, n_min: int, ess_min: float) -> None:
    w = WEIGHT_CASES[name]
    n0 = defensive_batch_size(w, n_min, ess_min)
    assert isinstance(n0, int)
    assert n0 == hand_n0(w, n_min, ess_min)
    assert n_min <= n0 <= max(n_min, math.ceil(ess_min))


def test_batch_size_hand_values() -> None:
    # All weights 1: ESS = n, c = 1, so n'_0 = ess_min - n exactly.
    assert defensive_batch_size(np.ones(5), n_min=5, ess_min=20) == 15
    assert defensive_batch_size(np.ones(18), n_min=5, ess_min=20) == 5  # 2 missing, n_min wins
    # ESS already above ess_min: n'_0 <= 0, the guard returns n_min.
    assert defensive_batch_size(np.ones(50), n_min=5, ess_min=20) == 5
    assert defensive_batch_size(np.ones(20), n_min=3, ess_min=20) == 3
    # All-zero weights: Var = 1, mean = 0, mean(w^3) = 0 -> c = 3/4; ESS = n/2 = 4, n'_0 = ceil(16 / 0.75) = 22 -> 20.
    assert defensive_batch_size(np.zeros(8), n_min=5, ess_min=20) == 20
    # ... and with a loose target ESS 5: n'_0 = ceil(1 / 0.75) = 2 -> n_min 1 loses to 2.
    assert defensive_batch_size(np.zeros(8), n_min=1, ess_min=5) == 2
    # One huge weight: c -> 0 so n'_0 explodes and is capped at ess_min.
    assert defensive_batch_size(np.array([1e6, 0.0, 0.0]), n_min=5, ess_min=20) == 20
    # No data at all: max(n_min, ceil(ess_min)).
    assert defensive_batch_size(np.array([]), n_min=5, ess_min=20) == 20
    assert defensive_batch_size(np.array([]), n_min=30, ess_min=20) == 30
    assert defensive_batch_size(np.array([]), n_min=1, ess_min=7.2) == 8


@pytest.mark.parametrize("huge", [1e200, 1e300, 1.7e308])
def test_batch_size_huge_weights_do_not_overflow(huge: float) -> None:
    w = np.array([huge, 1.0, 1.0, 0.0, 2.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither overflow nor division-by-zero warnings
        assert defensive_batch_size(w, n_min=5, ess_min=20) == 20
        assert per_decision_defensive_batch_size(np.stack([np.ones(5), w], axis=1), n_min=5, ess_min=20) == 20
        assert defensive_batch_size(np.full(4, huge), n_min=2, ess_min=10) == 10


def test_per_decision_batch_size_is_max_over_time() -> None:
    w = np.stack([np.ones(10), WEIGHT_CASES["lognormal"][:10], np.zeros(10), np.ones(10)], axis=1)
    for n_min, ess_min in [(1, 6), (2, 20), (5, 8.5)]:
        expected = max(hand_n0(w[:, t], n_min, ess_min) for t in range(w.shape[1]))
        assert per_decision_defensive_batch_size(w, n_min, ess_min) == expected
    assert per_decision_defensive_batch_size(np.ones((30, 4)), n_min=5, ess_min=20) == 5
    assert per_decision_defensive_batch_size(np.zeros((0, 4)), n_min=5, ess_min=20) == 20


@pytest.mark.parametrize(
    "weights, match",
    [
        (np.array([1.0, np.nan]), "non-finite"),
        (np.array([1.0, np.inf]), "non-finite"),
        (np.array([1.0, -0.5]), "non-negative"),
        (np.ones((3, 2)), "shape"),
    ],
)
def test_bad_weights_raise(weights: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        effective_sample_size(weights)
    with pytest.raises(ValueError, match=match):
        defensive_batch_size(weights, n_min=5, ess_min=20)


@pytest.mark.parametrize(
    "weights, match",
    [
        (np.array([[1.0, np.nan]]), "non-finite"),
        (np.array([[1.0, -1.0]]), "non-negative"),
        (np.ones(3), "shape"),
    ],
)
def test_bad_per_decision_weights_raise(weights: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        per_decision_effective_sample_size(weights)
    with pytest.raises(ValueError, match=match):
        per_decision_defensive_batch_size(weights, n_min=5, ess_min=20)


def test_per_decision_batch_size_needs_a_time_axis() -> None:
    with pytest.raises(ValueError, match="T >= 1"):
        per_decision_defensive_batch_size(np.ones((3, 0)), n_min=5, ess_min=20)


@pytest.mark.parametrize(
    "n_min, ess_min, match",
    [
        (0, 20, "n_min"),
        (-3, 20, "n_min"),
        (2.5, 20, "n_min"),
        (5, 0, "ess_min"),
        (5, -1, "ess_min"),
        (5, float("nan"), "ess_min"),
        (5, float("inf"), "ess_min"),
    ],
)
def test_bad_batch_parameters_raise(n_min: float, ess_min: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        defensive_batch_size(np.ones(3), n_min, ess_min)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=match):
        per_decision_defensive_batch_size(np.ones((3, 2)), n_min, ess_min)  # type: ignore[arg-type]


def test_task_weight_statistics_by_hand() -> None:
    weights = np.array([2.0, 0.0, 1.0, 3.0, 0.5, 0.0])
    tasks = np.array([0, 1, 0, 2, 2, 1])
    shares, sizes = task_weight_statistics(weights, tasks, 4)
    np.testing.assert_allclose(shares, [3.0 / 6.5, 0.0, 3.5 / 6.5, 0.0], rtol=1e-15)
    # (sum w)^2 / sum w^2 per task: (2 + 1)^2 / 5, nothing, 3.5^2 / 9.25, an absent task
    np.testing.assert_allclose(sizes, [9.0 / 5.0, 0.0, 12.25 / 9.25, 0.0], rtol=1e-15)
    # Equal weights: the effective size is the count; huge weights stay finite.
    _, equal = task_weight_statistics(np.full(5, 1e300), np.zeros(5, dtype=int), 1)
    assert equal[0] == pytest.approx(5.0, rel=1e-12)
    shares, _ = task_weight_statistics(np.zeros(3), np.array([0, 1, 1]), 2)
    assert np.all(np.isnan(shares))
    with pytest.raises(ValueError, match="task indices"):
        task_weight_statistics(weights, tasks, 2)
