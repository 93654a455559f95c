"""
Weights, gradient estimators and control variates against hand computations, plus unbiasedness on a tiny LQG.

Hand versions are written as plain loops / direct ``numpy.linalg.lstsq`` so that they share no code with the
library. The statistical test compares the mean over many independent datasets with the exact finite-horizon
gradient of a 1-D LQG (no state or action bounds, so the closed form is exact) within 4 standard errors.
"""

import math

import numpy as np
import pytest
from scipy.special import logsumexp

from sb3_mistransfer import estimators as est

# -- small random problems ------------------------------------------------------------------------------------


def random_problem(seed: int, sizes: tuple[int, ...] = (4, 5, 3), horizon: int = 4, dim: int = 2) -> dict:
    """Log-densities of every trajectory under every component, weights, scores and rewards (no dynamics)."""
    rng = np.random.default_rng(seed)
    comp = np.repeat(np.arange(len(sizes)), sizes)
    n = comp.shape[0]
    log_q = np.cumsum(rng.normal(-1.0, 0.7, size=(n, horizon, len(sizes))), axis=1)
    log_target = np.cumsum(rng.normal(-1.0, 0.7, size=(n, horizon)), axis=1)
    size_array = np.array(sizes, dtype=np.float64)
    log_mixture = logsumexp(log_q + np.log(size_array), axis=-1)
    weights = np.exp(log_target - log_mixture + np.log(n))
    psi = np.exp(log_q + np.log(size_array) - np.log(size_array) - (log_mixture - np.log(n))[..., None]) - 1.0
    scores = rng.normal(size=(n, horizon, dim))
    rewards = rng.normal(-1.0, 1.0, size=(n, horizon))
    return {
        "comp": comp,
        "n": n,
        "sizes": size_array,
        "alpha": size_array / n,
        "log_q": log_q,
        "log_target": log_target,
        "log_mixture": log_mixture,
        "weights": weights,
        "psi": psi,
        "cumulative": np.cumsum(scores, axis=1),
        "discounted": rewards * 0.9 ** np.arange(horizon),
    }


def direct_cv(y: np.ndarray, x: np.ndarray, comp: np.ndarray, alpha: np.ndarray, fit: str, n_folds: int = 5) -> float:
    """mean(y - X beta) with min-norm lstsq on the full design; cross-fit: stratified folds, alpha-weighted."""
    if fit == "insample":
        beta = np.linalg.lstsq(x, y, rcond=None)[0]
        return float(np.mean(y - x @ beta))
    folds_used = min(n_folds, min(int(np.sum(comp == j)) for j in np.unique(comp)))
    fold = np.zeros(comp.shape[0], dtype=int)
    for j in np.unique(comp):
        rows = [i for i in range(comp.shape[0]) if comp[i] == j]
        for position, i in enumerate(rows):
            fold[i] = position % folds_used
    total = 0.0
    for k in range(folds_used):
        train, held = fold != k, fold == k
        beta = np.linalg.lstsq(x[train], y[train], rcond=None)[0]
        residual = y[held] - x[held] @ beta
        total += sum(alpha[j] * residual[comp[held] == j].mean() for j in range(alpha.shape[0]))
    return total / folds_used


def close(a: np.ndarray | float, b: np.ndarray | float, tol: float = 1e-9) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return bool(np.all(np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))))


# -- weights --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_balance_weights_are_a_partition_of_unity(seed: int) -> None:
    p = random_problem(seed)
    # Each component in turn as the "target": sum_j alpha_j q_j / q_alpha == 1 for every prefix.
    total = sum(
        p["alpha"][j] * est.weights_from_log(est.log_balance_weights(p["log_q"][..., j], p["log_mixture"], p["n"]))
        for j in range(p["sizes"].shape[0])
    )
    assert close(total, 1.0, 1e-12)


def test_balance_weights_are_one_when_every_component_is_the_target() -> None:
    rng = np.random.default_rng(3)
    log_target = np.cumsum(rng.normal(-5.0, 3.0, size=(9, 6)), axis=1)
    sizes = np.array([2.0, 3.0, 4.0])
    log_mixture = logsumexp(np.stack([log_target] * 3, axis=-1) + np.log(sizes), axis=-1)
    log_w = est.log_balance_weights(log_target, log_mixture, 9)
    assert np.max(np.abs(log_w)) < 1e-12
    assert close(est.weights_from_log(log_w), 1.0, 1e-12)


def test_balance_weights_match_direct_formula() -> None:
    p = random_problem(4)
    q = np.exp(p["log_q"])
    q_alpha = (q * p["alpha"]).sum(axis=-1)
    assert close(p["weights"], np.exp(p["log_target"]) / q_alpha, 1e-12)
    got = est.weights_from_log(est.log_balance_weights(p["log_target"], p["log_mixture"], p["n"]))
    assert close(got, p["weights"], 1e-12)


def test_balance_weights_are_unbiased_on_a_discrete_mixture() -> None:
    # Exact expectation on a finite support: E_{q_alpha}[w f] = E_p[f] and E_{q_alpha}[psi_g] = 0.
    rng = np.random.default_rng(5)
    support = 7
    q = rng.dirichlet(np.ones(support), size=3)  # (M, support)
    p = rng.dirichlet(np.ones(support))
    sizes = np.array([3.0, 5.0, 2.0])
    n = sizes.sum()
    q_alpha = (sizes[:, None] * q).sum(axis=0) / n
    log_mixture = logsumexp(np.log(q) + np.log(sizes)[:, None], axis=0)
    w = est.weights_from_log(est.log_balance_weights(np.log(p), log_mixture, int(n)))
    f = rng.normal(size=support)
    assert close(np.sum(q_alpha * w * f), np.sum(p * f), 1e-12)
    groups = np.stack([np.logaddexp(np.log(sizes[0] * q[0]), np.log(sizes[2] * q[2])), np.log(sizes[1] * q[1])], -1)
    psi = est.mixture_control_variates(groups, np.array([sizes[0] + sizes[2], sizes[1]]), log_mixture, int(n))
    assert close(q_alpha @ psi, 0.0, 1e-12)


def test_log_balance_weights_reject_zero_mixture_density() -> None:
    with pytest.raises(ValueError, match="zero"):
        est.log_balance_weights(np.zeros(3), np.array([0.0, -np.inf, 1.0]), 3)
    with pytest.raises(ValueError, match="zero"):
        est.log_balance_weights(np.zeros(3), np.array([0.0, np.nan, 1.0]), 3)


def test_weights_from_log() -> None:
    assert close(est.weights_from_log(np.array([0.0, -np.inf, math.log(3.0)])), [1.0, 0.0, 3.0], 1e-15)
    with pytest.raises(ValueError, match="NaN"):
        est.weights_from_log(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match="overflow"):
        est.weights_from_log(np.array([0.0, 800.0]))


@pytest.mark.parametrize("seed", [0, 7])
def test_mixture_control_variates(seed: int) -> None:
    p = random_problem(seed, sizes=(4, 5, 3, 6))
    sizes, n = p["sizes"], p["n"]
    log_weighted = p["log_q"] + np.log(sizes)
    # One group per component: psi_j = q_j / q_alpha - 1 and sum_j alpha_j psi_j = 0.
    psi = est.mixture_control_variates(log_weighted, sizes, p["log_mixture"], n)
    q_alpha = (np.exp(p["log_q"]) * p["alpha"]).sum(axis=-1)
    assert close(psi, np.exp(p["log_q"]) / q_alpha[..., None] - 1.0, 1e-11)
    assert close(psi @ p["alpha"], 0.0, 1e-12)
    # Groups {0, 2} and {1, 3}: q_g = (1/n_g) sum_{j in g} n_j q_j.
    groups = np.stack([logsumexp(log_weighted[..., [0, 2]], axis=-1), logsumexp(log_weighted[..., [1, 3]], axis=-1)], -1)
    group_sizes = np.array([sizes[0] + sizes[2], sizes[1] + sizes[3]])
    psi_g = est.mixture_control_variates(groups, group_sizes, p["log_mixture"], n)
    assert close(psi_g @ (group_sizes / n), 0.0, 1e-12)
    expected = (psi[..., [0, 2]] @ sizes[[0, 2]]) / group_sizes[0]
    assert close(psi_g[..., 0], expected, 1e-11)


# -- plain estimators -----------------------------------------------------------------------------------------


def test_trajectory_gradient_by_hand() -> None:
    p = random_problem(11)
    w, g, returns = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1)
    expected = np.zeros(g.shape[1])
    for i in range(p["n"]):
        expected += w[i] * g[i] * returns[i]
    assert close(est.trajectory_gradient(w, g, returns), expected / p["n"], 1e-12)


def test_per_decision_gradient_by_hand() -> None:
    p = random_problem(12)
    w, cumulative, discounted = p["weights"], p["cumulative"], p["discounted"]
    expected = np.zeros(cumulative.shape[2])
    for i in range(p["n"]):
        for t in range(cumulative.shape[1]):
            expected += w[i, t] * cumulative[i, t] * discounted[i, t]
    assert close(est.per_decision_gradient(w, cumulative, discounted), expected / p["n"], 1e-12)


def test_per_decision_gradient_with_unit_weights_is_gpomdp_without_baseline() -> None:
    p = random_problem(13)
    ones = np.ones(p["discounted"].shape)
    got = est.gpomdp_gradient(p["cumulative"], p["discounted"], baseline="none")
    assert close(got, est.per_decision_gradient(ones, p["cumulative"], p["discounted"]), 1e-12)
    returns = p["discounted"].sum(axis=1)
    got = est.reinforce_gradient(p["cumulative"][:, -1], returns, baseline="none")
    assert close(got, est.trajectory_gradient(ones[:, 0], p["cumulative"][:, -1], returns), 1e-12)


def test_optimal_baseline_by_hand() -> None:
    rng = np.random.default_rng(14)
    squared = rng.uniform(0.1, 2.0, size=(6, 3))
    values = rng.normal(size=(6, 1))
    insample = est.optimal_baseline(squared, values, "insample")
    loo = est.optimal_baseline(squared, values, "loo")
    assert insample.shape == loo.shape == squared.shape
    for d in range(3):
        full = sum(squared[k, d] * values[k, 0] for k in range(6)) / sum(squared[k, d] for k in range(6))
        for i in range(6):
            others = [k for k in range(6) if k != i]
            expected = sum(squared[k, d] * values[k, 0] for k in others) / sum(squared[k, d] for k in others)
            assert loo[i, d] == pytest.approx(expected, rel=1e-12)
            assert insample[i, d] == pytest.approx(full, rel=1e-12)
    assert np.all(est.optimal_baseline(squared, values, "none") == 0.0)
    with pytest.raises(ValueError, match="baseline mode"):
        est.optimal_baseline(squared, values, "bogus")  # type: ignore[arg-type]


def test_optimal_baseline_without_information_is_zero() -> None:
    # Only trajectory 0 has a non-zero score: its leave-one-out baseline has no data (0), the others use it.
    squared = np.array([[2.0], [0.0], [0.0]])
    values = np.array([[5.0], [1.0], [-1.0]])
    loo = est.optimal_baseline(squared, values, "loo")
    assert loo[:, 0].tolist() == [0.0, 5.0, 5.0]
    assert np.all(est.optimal_baseline(np.zeros((3, 1)), values, "insample") == 0.0)


@pytest.mark.parametrize("baseline", ["loo", "insample"])
def test_gpomdp_gradient_by_hand(baseline: str) -> None:
    p = random_problem(15)
    cumulative, discounted = p["cumulative"], p["discounted"]
    n, horizon, dim = cumulative.shape
    expected = np.zeros(dim)
    for i in range(n):
        for t in range(horizon):
            for d in range(dim):
                rows = [k for k in range(n) if k != i] if baseline == "loo" else list(range(n))
                num = sum(cumulative[k, t, d] ** 2 * discounted[k, t] for k in rows)
                den = sum(cumulative[k, t, d] ** 2 for k in rows)
                expected[d] += cumulative[i, t, d] * (discounted[i, t] - num / den)
    got = est.gpomdp_gradient(cumulative, discounted, baseline=baseline)  # type: ignore[arg-type]
    assert close(got, expected / n, 1e-11)


@pytest.mark.parametrize("baseline", ["loo", "insample"])
def test_reinforce_gradient_by_hand(baseline: str) -> None:
    p = random_problem(16)
    g, returns = p["cumulative"][:, -1], p["discounted"].sum(axis=1)
    n, dim = g.shape
    expected = np.zeros(dim)
    for i in range(n):
        for d in range(dim):
            rows = [k for k in range(n) if k != i] if baseline == "loo" else list(range(n))
            b = sum(g[k, d] ** 2 * returns[k] for k in rows) / sum(g[k, d] ** 2 for k in rows)
            expected[d] += g[i, d] * (returns[i] - b)
    assert close(est.reinforce_gradient(g, returns, baseline=baseline), expected / n, 1e-11)  # type: ignore[arg-type]


def test_estimators_refuse_empty_data() -> None:
    with pytest.raises(ValueError, match="zero trajectories"):
        est.trajectory_gradient(np.zeros(0), np.zeros((0, 1)), np.zeros(0))
    with pytest.raises(ValueError, match="zero trajectories"):
        est.per_decision_gradient(np.zeros((0, 3)), np.zeros((0, 3, 1)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="zero trajectories"):
        est.gpomdp_gradient(np.zeros((0, 3, 1)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="zero trajectories"):
        est.reinforce_gradient(np.zeros((0, 1)), np.zeros(0))
    with pytest.raises(ValueError, match="dimensions"):
        est.trajectory_gradient(np.zeros((2, 2)), np.zeros((2, 1)), np.zeros(2))


# -- control variates -----------------------------------------------------------------------------------------


def test_component_folds_and_effective_folds() -> None:
    component = np.array([0, 1, 0, 1, 0, 2, 2, 0])
    assert est.component_folds(component, 2).tolist() == [0, 0, 1, 1, 0, 0, 1, 1]
    assert est.component_folds(component, 3).tolist() == [0, 0, 1, 1, 2, 0, 1, 0]
    assert est.effective_folds(component, 5) == 2  # the smallest components hold 2 trajectories
    assert est.effective_folds(np.repeat([0, 1], [4, 6]), 3) == 3
    with pytest.raises(ValueError, match="at least 2 trajectories in every component"):
        est.effective_folds(np.array([0, 0, 1, 2, 2]), 5)
    with pytest.raises(ValueError, match="at least 2"):
        est.effective_folds(np.array([0, 0, 1, 1]), 1)


@pytest.mark.parametrize("fit", ["insample", "crossfit"])
@pytest.mark.parametrize("seed", [20, 21])
def test_cv_gradient_matches_direct_least_squares(fit: str, seed: int) -> None:
    p = random_problem(seed)
    w, g, returns = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1)
    psi = p["psi"][:, -1]
    got = est.cv_gradient(w, g, returns, psi, p["alpha"], p["comp"], p["alpha"], fit=fit, n_folds=5)  # type: ignore[arg-type]
    expected = [
        direct_cv(w * g[:, d] * returns, np.column_stack([psi, w * g[:, d]]), p["comp"], p["alpha"], fit)
        for d in range(g.shape[1])
    ]
    assert close(got, expected, 1e-8)


@pytest.mark.parametrize("fit", ["insample", "crossfit"])
def test_pdcv_gradient_matches_direct_least_squares(fit: str) -> None:
    p = random_problem(22)
    w, cumulative, discounted, psi = p["weights"], p["cumulative"], p["discounted"], p["psi"]
    got = est.pdcv_gradient(w, cumulative, discounted, psi, p["alpha"], p["comp"], p["alpha"], fit=fit, n_folds=2)  # type: ignore[arg-type]
    expected = np.zeros(cumulative.shape[2])
    for t in range(cumulative.shape[1]):
        for d in range(cumulative.shape[2]):
            x = np.column_stack([psi[:, t], w[:, t] * cumulative[:, t, d]])
            y = w[:, t] * cumulative[:, t, d] * discounted[:, t]
            expected[d] += direct_cv(y, x, p["comp"], p["alpha"], fit, n_folds=2)
    assert close(got, expected, 1e-8)


@pytest.mark.parametrize("fit", ["insample", "crossfit"])
def test_pdcv_with_one_step_is_cv(fit: str) -> None:
    p = random_problem(23)
    w, g, r, psi = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1), p["psi"][:, -1]
    cv = est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit=fit)  # type: ignore[arg-type]
    pdcv = est.pdcv_gradient(
        w[:, None],
        g[:, None],
        r[:, None],
        psi[:, None],
        p["alpha"],
        p["comp"],
        p["alpha"],
        fit=fit,  # type: ignore[arg-type]
    )
    assert close(pdcv, cv, 1e-10)


@pytest.mark.parametrize("fit", ["insample", "crossfit"])
def test_cv_handles_collinear_columns(fit: str) -> None:
    p = random_problem(24)
    w, g, r, psi = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1), p["psi"][:, -1]
    reference = est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit=fit)  # type: ignore[arg-type]
    # The full psi set is collinear (sum_j alpha_j psi_j = 0); a duplicated and a rescaled column add nothing.
    extended = np.column_stack([psi, psi[:, 1], 3.0 * psi[:, 2]])
    alpha_ext = np.concatenate([p["alpha"], [0.0, 0.0]])
    got = est.cv_gradient(w, g, r, extended, alpha_ext, p["comp"], p["alpha"], fit=fit)  # type: ignore[arg-type]
    assert close(got, reference, 1e-8)
    # Dropping any one of the collinear columns by hand (no solver-side rank handling needed) gives the same value.
    targets = (w[:, None] * g * r[:, None]).T
    for keep in ([0, 1], [1, 2], [0, 2]):
        design = np.stack([np.column_stack([psi[:, keep], w * g[:, d]]) for d in range(g.shape[1])])
        one_dropped = est.fit_residual_means(targets, design, p["comp"], p["alpha"], fit)  # type: ignore[arg-type]
        assert close(reference, one_dropped, 1e-8)


@pytest.mark.parametrize("fit", ["insample", "crossfit"])
def test_cv_with_zero_control_variates_is_mis_with_a_regression_baseline(fit: str) -> None:
    p = random_problem(25)
    w, g, r = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1)
    comp, alpha = p["comp"], p["alpha"]
    zeros = est.cv_gradient(w, g, r, np.zeros((p["n"], 3)), alpha, comp, alpha, fit=fit, n_folds=2)  # type: ignore[arg-type]
    empty = est.cv_gradient(w, g, r, np.zeros((p["n"], 0)), np.zeros(0), comp, alpha, fit=fit, n_folds=2)  # type: ignore[arg-type]
    expected = np.zeros(g.shape[1])
    for d in range(g.shape[1]):
        x = w * g[:, d]
        y = x * r
        if fit == "insample":
            b = np.sum(x * y) / np.sum(x * x)  # = sum (w g)^2 R / sum (w g)^2
            expected[d] = np.mean(x * (r - b))
        else:
            fold = est.component_folds(comp, 2)
            for k in range(2):
                train, held = fold != k, fold == k
                b = np.sum(x[train] * y[train]) / np.sum(x[train] ** 2)
                residual = y - b * x
                expected[d] += sum(alpha[j] * residual[held & (comp == j)].mean() for j in range(3)) / 2
    assert close(zeros, expected, 1e-10)
    assert close(empty, expected, 1e-10)


def test_crossfit_uses_within_component_order_not_row_order() -> None:
    p = random_problem(26)
    w, g, r, psi = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1), p["psi"][:, -1]
    reference = est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit="crossfit", n_folds=2)
    # Interleave the components while keeping the order inside each one: folds, hence the estimate, are the same.
    order = np.lexsort((p["comp"], np.concatenate([np.arange(4), np.arange(5), np.arange(3)])))
    assert not np.all(order == np.arange(p["n"]))
    got = est.cv_gradient(
        w[order], g[order], r[order], psi[order], p["alpha"], p["comp"][order], p["alpha"], fit="crossfit", n_folds=2
    )
    assert close(got, reference, 1e-10)


def test_cv_errors() -> None:
    p = random_problem(27, sizes=(4, 1, 3))
    w, g, r, psi = p["weights"][:, -1], p["cumulative"][:, -1], p["discounted"].sum(axis=1), p["psi"][:, -1]
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit="crossfit")
    est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit="insample")  # in-sample is fine
    with pytest.raises(ValueError, match="cv_fit"):
        est.cv_gradient(w, g, r, psi, p["alpha"], p["comp"], p["alpha"], fit="bogus")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="group proportions"):
        est.cv_gradient(w, g, r, psi, p["alpha"][:2], p["comp"], p["alpha"])


# -- unbiasedness on a tiny 1-D LQG ---------------------------------------------------------------------------

SIGMA_PI = math.sqrt(0.1)
NOISE = 0.3
HORIZON = 5
GAMMA = 0.9
S0_BOUND = 2.0  # s_0 ~ U[-2, 2]
THETA = -0.4
TARGET = (1.0, 1.0)
SOURCES = ((-0.3, 1.05, 0.95), (-0.55, 0.95, 1.05))  # (theta_j, A_j, B_j)
SIZES = (6, 6, 4)  # two source components, then the target batch at the current theta
REPETITIONS = 6500
#: every estimator of the learner, checked against the closed form; detectable relative bias (4 s.e. / |g|, seed
#: 2019): MIS 0.16, PD-MIS 0.13, CV 0.10, PDCV 0.08, GPOMDP 0.18, REINFORCE 0.23 (asserted: at most 0.25)
UNBIASED = ("MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")
#: variants with a known bias, each rejected by the same check
BIASED = ("CV-insample", "PDCV-insample", "GPOMDP-insample", "REINFORCE-insample", "MIS-wrong-std", "PD-MIS-wrong-std")


def lqg_gradient(theta: float, A: float, B: float, horizon: int, gamma: float, m0: float, policy_var: float) -> float:
    """dJ/dtheta of sum_t gamma^t E[-0.9 s_t^2 - 0.9 a_t^2] by the second-moment recursion (no bounds)."""
    m, dm, gradient = m0, 0.0, 0.0
    for t in range(horizon):
        gradient += gamma**t * (-0.9 * dm - 0.9 * (2.0 * theta * m + theta**2 * dm))
        k = A + B * theta
        m, dm = k * k * m + B * B * policy_var + NOISE**2, 2.0 * k * B * m + k * k * dm
    return gradient


def test_closed_form_gradient_matches_the_spec_reference() -> None:
    # Paper's LQR (Section 6.1, Table 1): T = 20, gamma = 0.99, sigma_pi^2 = 0.1, s_0 ~ U[-10, 10]: dJ/dtheta(-0.1) = -1320.3.
    assert lqg_gradient(-0.1, 1.0, 1.0, 20, 0.99, 100.0 / 3.0, 0.1) == pytest.approx(-1320.3, abs=0.05)


def test_closed_form_gradient_matches_the_lqg_env() -> None:
    # Imported here, not skipped: the test extra installs both, so a broken install must fail.
    import gymnasium as gym

    import envs  # noqa: F401  (registers mistransfer/LQG1D-v0)

    env = gym.make("mistransfer/LQG1D-v0", initial_state_bound=S0_BOUND).unwrapped
    expected = lqg_gradient(THETA, *TARGET, HORIZON, GAMMA, S0_BOUND**2 / 3.0, SIGMA_PI**2)
    assert env.return_gradient(THETA, SIGMA_PI, horizon=HORIZON, gamma=GAMMA) == pytest.approx(expected, rel=1e-10)


def _log_density(
    s: np.ndarray, a: np.ndarray, s_next: np.ndarray, theta: float, A: float, B: float, sigma: float = SIGMA_PI
) -> np.ndarray:
    policy = -0.5 * ((a - theta * s) / sigma) ** 2 - math.log(sigma)
    model = -0.5 * ((s_next - A * s - B * a) / NOISE) ** 2 - math.log(NOISE)
    return np.cumsum(policy + model - math.log(2.0 * math.pi), axis=-1)


@pytest.fixture(scope="module")
def lqg_estimates() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(2019)
    components = (*SOURCES, (THETA, *TARGET))
    parts = []
    for size, (theta, A, B) in zip(SIZES, components, strict=True):
        s = np.empty((REPETITIONS, size, HORIZON))
        a, s_next = np.empty_like(s), np.empty_like(s)
        x = rng.uniform(-S0_BOUND, S0_BOUND, size=(REPETITIONS, size))
        for t in range(HORIZON):
            s[..., t] = x
            a[..., t] = theta * x + SIGMA_PI * rng.standard_normal(x.shape)
            x = A * x + B * a[..., t] + NOISE * rng.standard_normal(x.shape)
            s_next[..., t] = x
        parts.append((s, a, s_next))
    s, a, s_next = (np.concatenate([part[k] for part in parts], axis=1) for k in range(3))
    comp = np.repeat(np.arange(len(components)), SIZES)
    n = comp.shape[0]
    sizes = np.array(SIZES, dtype=np.float64)
    alpha = sizes / n
    log_q = np.stack([_log_density(s, a, s_next, *c) for c in components], axis=-1)  # (R, n, T, M)
    log_mixture = logsumexp(log_q + np.log(sizes), axis=-1)
    log_target = _log_density(s, a, s_next, THETA, *TARGET)
    weights = est.weights_from_log(est.log_balance_weights(log_target, log_mixture, n))
    # a known error: the sources' behaviour densities with 2.5 times the std their actions were drawn with
    wrong_q = np.stack([_log_density(s, a, s_next, *c, sigma=2.5 * SIGMA_PI) for c in SOURCES] + [log_q[..., -1]], axis=-1)
    wrong_weights = est.weights_from_log(est.log_balance_weights(log_target, logsumexp(wrong_q + np.log(sizes), axis=-1), n))
    psi = est.mixture_control_variates(log_q + np.log(sizes), sizes, log_mixture, n)
    discounted = (-0.9 * s**2 - 0.9 * a**2) * GAMMA ** np.arange(HORIZON)
    returns = discounted.sum(axis=-1)
    cumulative = np.cumsum((a - THETA * s) * s / SIGMA_PI**2, axis=-1)[..., None]
    last = comp == len(components) - 1
    names = (*UNBIASED, *BIASED)
    results: dict[str, list[float]] = {name: [] for name in names}
    for k in range(REPETITIONS):
        w, G, disc, ps, R = weights[k], cumulative[k], discounted[k], psi[k], returns[k]
        wrong = wrong_weights[k]
        values = {
            "MIS": est.trajectory_gradient(w[:, -1], G[:, -1], R),
            "PD-MIS": est.per_decision_gradient(w, G, disc),
            "CV": est.cv_gradient(w[:, -1], G[:, -1], R, ps[:, -1], alpha, comp, alpha, fit="crossfit", n_folds=2),
            "PDCV": est.pdcv_gradient(w, G, disc, ps, alpha, comp, alpha, fit="crossfit", n_folds=2),
            "GPOMDP": est.gpomdp_gradient(G[last], disc[last], baseline="loo"),
            "REINFORCE": est.reinforce_gradient(G[last, -1], R[last], baseline="loo"),
            "CV-insample": est.cv_gradient(w[:, -1], G[:, -1], R, ps[:, -1], alpha, comp, alpha, fit="insample"),
            "PDCV-insample": est.pdcv_gradient(w, G, disc, ps, alpha, comp, alpha, fit="insample"),
            "GPOMDP-insample": est.gpomdp_gradient(G[last], disc[last], baseline="insample"),
            "REINFORCE-insample": est.reinforce_gradient(G[last, -1], R[last], baseline="insample"),
            "MIS-wrong-std": est.trajectory_gradient(wrong[:, -1], G[:, -1], R),
            "PD-MIS-wrong-std": est.per_decision_gradient(wrong, G, disc),
        }
        for name, value in values.items():
            results[name].append(float(value[0]))
    return {name: np.array(values) for name, values in results.items()}


def _check(values: np.ndarray) -> tuple[float, float]:
    """:return: z-score of the mean against the exact gradient, and the detectable relative bias (4 s.e. / |g|)."""
    exact = lqg_gradient(THETA, *TARGET, HORIZON, GAMMA, S0_BOUND**2 / 3.0, SIGMA_PI**2)
    se = values.std(ddof=1) / math.sqrt(values.shape[0])
    return float((values.mean() - exact) / se), float(4.0 * se / abs(exact))


@pytest.mark.parametrize("name", UNBIASED)
def test_estimators_are_unbiased_on_lqg(lqg_estimates: dict[str, np.ndarray], name: str) -> None:
    z, detectable = _check(lqg_estimates[name])
    assert abs(z) < 4.0, f"{name}: mean deviates from the exact gradient by {z:.1f} standard errors"
    assert detectable <= 0.25, f"{name}: the check only detects a bias of {detectable:.0%} of the gradient"


@pytest.mark.parametrize("name", BIASED)
def test_the_unbiasedness_test_has_power(lqg_estimates: dict[str, np.ndarray], name: str) -> None:
    # In-sample fits shrink the estimate towards zero, wrong behaviour densities bias the weights: the same check
    # must see it.
    z, _ = _check(lqg_estimates[name])
    assert abs(z) >= 4.0, f"{name} (biased) passed the unbiasedness check: z = {z:.1f}"


def test_control_variates_reduce_variance_on_lqg(lqg_estimates: dict[str, np.ndarray]) -> None:
    # Not a contract of the estimators, but a large, stable effect on this problem (s.d. ratio about 0.6).
    assert lqg_estimates["CV"].std() < lqg_estimates["MIS"].std()
    assert lqg_estimates["PDCV"].std() < lqg_estimates["PD-MIS"].std()
