"""Return estimates and 2-Rényi divergences against hand computations and numerical integration."""

import math

import numpy as np
import pytest
from scipy import integrate

from sb3_mistransfer.estimators.divergence import gaussian_log_renyi2, mixture_log_renyi2
from sb3_mistransfer.estimators.returns import (
    cv_return,
    on_policy_return,
    pdcv_return,
    per_decision_return,
    trajectory_return,
)


def test_plain_return_estimates_by_hand() -> None:
    weights = np.array([[1.0, 0.5], [2.0, 1.5], [0.2, 0.4]])
    discounted = np.array([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    terms = np.array([1.0 - 1.0, 1.0 + 0.0, 0.6 + 0.4])
    estimate, error = per_decision_return(weights, discounted)
    assert estimate == pytest.approx(terms.mean(), rel=1e-15)
    assert error == pytest.approx(np.std(terms, ddof=1) / math.sqrt(3), rel=1e-15)
    returns = discounted.sum(axis=1)
    estimate, error = trajectory_return(weights[:, -1], returns)
    products = weights[:, -1] * returns
    assert estimate == pytest.approx(products.mean()) and error == pytest.approx(np.std(products, ddof=1) / math.sqrt(3))
    assert on_policy_return(returns) == pytest.approx((returns.mean(), np.std(returns, ddof=1) / math.sqrt(3)))
    with pytest.raises(ValueError, match="zero trajectories"):
        trajectory_return(np.zeros(0), np.zeros(0))


def test_control_variate_return_in_sample_is_the_least_squares_residual_mean() -> None:
    """In-sample, the estimate is mean(y - X beta) with beta from ordinary least squares on [psi, w - 1]."""
    rng = np.random.default_rng(0)
    n = 40
    weights = rng.gamma(2.0, 0.5, n)
    returns = rng.normal(size=n) + 3.0 * weights
    psi = rng.normal(size=(n, 3))
    alpha_groups = np.array([0.5, 0.3, 0.2])  # the largest group's column is dropped (collinear in real data)
    component = np.arange(n) % 4
    alpha = np.full(4, 0.25)
    estimate, error = cv_return(weights, returns, psi, alpha_groups, component, alpha, fit="insample")
    design = np.column_stack([psi[:, 1:], weights - 1.0])
    y = weights * returns
    beta, *_ = np.linalg.lstsq(design, y, rcond=None)
    residuals = y - design @ beta
    assert estimate == pytest.approx(residuals.mean(), abs=1e-12)
    assert error == pytest.approx(np.std(residuals, ddof=1) / math.sqrt(n), rel=1e-10)
    # PDCV with one time step is CV
    per_decision = pdcv_return(weights[:, None], returns[:, None], psi[:, None, :], alpha_groups, component, alpha, "insample")
    assert per_decision == pytest.approx((estimate, error), rel=1e-12)


def test_cross_fitted_control_variate_return_holds_each_fold_out() -> None:
    """Each trajectory's residual uses coefficients fitted on the other folds (stratified by component)."""
    rng = np.random.default_rng(1)
    n = 30
    component = np.repeat(np.arange(3), 10)
    weights = rng.gamma(2.0, 0.5, n)
    y_returns = rng.normal(size=n)
    psi = rng.normal(size=(n, 2))
    alpha = np.full(3, 1 / 3)
    estimate, _ = cv_return(weights, y_returns, psi, np.array([0.2, 0.8]), component, alpha, fit="crossfit", n_folds=2)
    folds = np.concatenate([np.arange(10) % 2] * 3)
    design = np.column_stack([psi[:, :1], weights - 1.0])
    y = weights * y_returns
    total = 0.0
    for fold in (0, 1):
        train = folds != fold
        beta, *_ = np.linalg.lstsq(design[train], y[train], rcond=None)
        held = ~train
        residuals = y[held] - design[held] @ beta
        total += sum(alpha[j] * residuals[component[held] == j].mean() for j in range(3))
    assert estimate == pytest.approx(total / 2, rel=1e-10)


@pytest.mark.parametrize(
    ("mean_p", "std_p", "mean_q", "std_q"), [(0.3, 0.5, -0.2, 0.5), (1.0, 0.4, 0.0, 0.7), (0.0, 1.0, 0.5, 0.8)]
)
def test_gaussian_renyi2_is_the_integral_of_p_squared_over_q(mean_p: float, std_p: float, mean_q: float, std_q: float) -> None:
    def log_density(x: float, mean: float, std: float) -> float:
        return -0.5 * ((x - mean) / std) ** 2 - math.log(std * math.sqrt(2 * math.pi))

    def integrand(x: float) -> float:  # p^2 / q, formed in log space
        return math.exp(2.0 * log_density(x, mean_p, std_p) - log_density(x, mean_q, std_q))

    numeric, _ = integrate.quad(integrand, -15, 15, epsabs=1e-14, epsrel=1e-12)
    closed = gaussian_log_renyi2(np.array([mean_p]), np.log(std_p), np.array([mean_q]), np.log(std_q))
    assert float(closed) == pytest.approx(math.log(numeric), rel=1e-8, abs=1e-10)


def test_gaussian_renyi2_sums_dimensions_and_is_infinite_when_q_is_too_narrow() -> None:
    mean_p, mean_q = np.array([[0.1, -0.3]]), np.array([[0.0, 0.2]])
    both = gaussian_log_renyi2(mean_p, np.log([0.3, 0.3]), mean_q, np.log([0.3, 0.3]))
    np.testing.assert_allclose(both, [(0.1**2 + 0.5**2) / 0.09], rtol=1e-12)  # (mu_p - mu_q)^2 / sigma^2
    assert np.isposinf(gaussian_log_renyi2(np.zeros(1), np.log(1.0), np.zeros(1), np.log(0.7)))  # 2 * 0.49 <= 1


def test_mixture_bound_by_hand() -> None:
    log_d2 = np.array([0.0, 2.0, 1.0, 3.0, 0.5])
    component = np.array([0, 0, 1, 1, 2])
    alpha = np.array([0.4, 0.4, 0.2])
    d = [np.mean(np.exp([0.0, 2.0])), np.mean(np.exp([1.0, 3.0])), math.exp(0.5)]
    expected = 1.0 / sum(a / dk for a, dk in zip(alpha, d, strict=True))
    assert mixture_log_renyi2(log_d2, component, alpha) == pytest.approx(math.log(expected), rel=1e-12)
    # A component at distance 0 on every trajectory bounds the mixture's divergence by 1 / its share.
    assert mixture_log_renyi2(np.zeros(5), component, alpha) == pytest.approx(0.0, abs=1e-12)
    # A component whose divergence is infinite contributes nothing.
    with_inf = log_d2.copy()
    with_inf[4] = np.inf
    expected = 1.0 / sum(a / dk for a, dk in zip(alpha[:2], d[:2], strict=True))
    assert mixture_log_renyi2(with_inf, component, alpha) == pytest.approx(math.log(expected), rel=1e-12)


def test_mixture_bound_of_several_policies_is_the_bound_of_each() -> None:
    rng = np.random.default_rng(3)
    log_d2 = rng.normal(size=(12, 4)) * 3.0
    log_d2[2, 1] = np.inf
    component = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 3, 3, 3])
    alpha = np.bincount(component) / 12
    columns = mixture_log_renyi2(log_d2, component, alpha)
    np.testing.assert_allclose(columns, [mixture_log_renyi2(log_d2[:, k], component, alpha) for k in range(4)], rtol=1e-12)
