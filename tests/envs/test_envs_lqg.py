"""LQG1D / LQR: exact density (incl. the atoms at the state bounds), closed forms, LQR-LQG equivalence."""

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import LQG1D, LQR, OTHER_TASKS, chi2_pvalue, gauss_legendre_rule, integrate_intervals, one_step_outcomes
from scipy.stats import norm

import envs

SIGMA_PI = float(np.sqrt(0.1))  # the paper's policy std, sigma_pi^2 = 0.1
#: bounds far beyond anything a run reaches, so that the closed forms (which ignore clipping) are exact
INACTIVE_BOUNDS = {"max_state": 1e6, "max_action": 1e6}


# --------------------------------------------------------------------------------------------------------------
# Density
# --------------------------------------------------------------------------------------------------------------


def _measure_1d(bound: float, intervals: int, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature for Lebesgue measure on (-bound, bound) plus unit atoms at the two bounds."""
    pts, wts = gauss_legendre_rule(np.linspace(-bound, bound, intervals + 1), nodes)
    return np.concatenate([pts, [-bound, bound]]), np.concatenate([wts, [1.0, 1.0]])


@pytest.mark.parametrize(
    ("kwargs", "state", "action"),
    [
        ({}, 9.0, 0.5),  # mean 9.5: ~5% of the mass in the atom at +10
        ({}, -9.9, -0.2),  # mean -10.1: most of the mass in the atom at -10
        ({}, 4.0, 30.0),  # unclipped action: the dynamics see +8, mean 12, nearly all mass at +10
        ({}, 0.0, -0.3),  # bounds irrelevant
        ({"A": 0.8, "B": 1.2, "noise_std": 0.5, "max_state": 5.0, "max_action": 3.0}, 4.5, 1.0),
    ],
)
def test_lqg_density_integrates_to_one(kwargs, state, action) -> None:
    model = envs.LQG1DModel(**kwargs)
    pts, wts = _measure_1d(model.max_state, 400, 32)
    n = pts.shape[0]
    logp = model.log_prob(np.full((n, 1), state), np.full((n, 1), action), pts[:, None])
    assert np.all(np.isfinite(logp))
    assert np.sum(np.exp(logp) * wts) == pytest.approx(1.0, abs=1e-10)
    # The atoms carry exactly the Gaussian tail masses beyond the bounds.
    mu = model.A * state + model.B * np.clip(action, -model.max_action, model.max_action)
    sd, m = model.noise_std, model.max_state
    np.testing.assert_allclose(np.exp(logp[-2:]), [norm.cdf(-m, mu, sd), norm.sf(m, mu, sd)], rtol=1e-10, atol=1e-300)


def test_lqr_density_integrates_to_one_with_edge_and_corner_atoms() -> None:
    kwargs = OTHER_TASKS["lqr"][1]
    model = make_lqr_model(kwargs)
    pts, wts = _measure_1d(model.max_state, 60, 16)
    grid = np.stack(np.meshgrid(pts, pts, indexing="ij"), axis=-1).reshape(-1, 2)
    weights = np.outer(wts, wts).ravel()
    n = grid.shape[0]
    # Mean half a standard deviation inside the (+6, +6) corner: interior, both edges and the corner carry mass.
    state, action = np.array([4.3, 6.0]), np.array([1.0])
    np.testing.assert_allclose(model.unclipped_mean(state[None], action[None]), [[5.9, 5.9]], rtol=1e-12)
    logp = model.log_prob(np.tile(state, (n, 1)), np.tile(action, (n, 1)), grid)
    corner = np.exp(logp[(grid[:, 0] == 6.0) & (grid[:, 1] == 6.0)])
    assert corner == pytest.approx([0.3085**2], rel=1e-3)
    assert np.sum(np.exp(logp) * weights) == pytest.approx(1.0, abs=1e-10)


def make_lqr_model(kwargs: dict) -> envs.LQRModel:
    return envs.LQRModel(kwargs["A"], kwargs["B"], kwargs["noise_std"], kwargs["max_state"], kwargs["max_action"])


def test_lqg_density_outside_the_bounds_and_atoms() -> None:
    model = envs.LQG1DModel()
    s, a = np.zeros((3, 1)), np.zeros((3, 1))
    logp = model.log_prob(s, a, np.array([[10.5], [-10.0 - 1e-6], [10.0]]))
    assert logp[0] == -np.inf and logp[1] == -np.inf
    # From s = 0 the atom at +10 is 33 standard deviations away: tiny but finite (log space, no underflow).
    assert -600 < logp[2] < -500


def test_lqg_step_histogram_matches_log_prob() -> None:
    env = gym.make(LQG1D).unwrapped
    model = env.transition_model
    state, action = np.array([9.0]), np.array([0.5])  # mean 9.5, sd 0.3
    draws = one_step_outcomes(env, state, action, 4000, seed=3)[:, 0]
    edges = np.array([-10.0, 9.05, 9.2, 9.35, 9.5, 9.65, 9.8, 10.0])
    density = lambda x: np.exp(model.log_prob(np.full((x.size, 1), 9.0), np.full((x.size, 1), 0.5), x[:, None]))  # noqa: E731
    interior = integrate_intervals(density, edges, nodes=64)
    atom_hi = np.exp(model.log_prob(state[None], action[None], np.array([[10.0]])))[0]
    atom_lo = np.exp(model.log_prob(state[None], action[None], np.array([[-10.0]])))[0]
    probs = np.concatenate([[interior[0] + atom_lo], interior[1:], [atom_hi]])
    assert probs.sum() == pytest.approx(1.0, abs=1e-10)
    at_bound = draws == 10.0
    counts = np.concatenate([np.histogram(draws[~at_bound], edges)[0], [at_bound.sum()]])
    assert counts.sum() == draws.size
    assert chi2_pvalue(counts, probs) > 1e-3


# --------------------------------------------------------------------------------------------------------------
# Closed forms
# --------------------------------------------------------------------------------------------------------------


def test_optimal_gain() -> None:
    env = gym.make(LQG1D).unwrapped
    k_star = env.optimal_gain()
    assert isinstance(k_star, float) and k_star == pytest.approx(-0.615251245663, abs=1e-12)
    # Certainty equivalence: K* is the stationary point of the long-horizon discounted return for any noise level.
    for policy_std in (0.0, SIGMA_PI):
        assert abs(env.return_gradient(k_star, policy_std, horizon=3000)) < 1e-9
        assert env.expected_return(k_star, policy_std, horizon=3000) > env.expected_return(k_star + 1e-3, policy_std, 3000)
        assert env.expected_return(k_star, policy_std, horizon=3000) > env.expected_return(k_star - 1e-3, policy_std, 3000)


def test_lqr_optimal_gain_is_stationary() -> None:
    env = gym.make(LQR, **OTHER_TASKS["lqr"][1]).unwrapped
    k_star = env.optimal_gain()
    assert k_star.shape == (1, 2)
    np.testing.assert_allclose(env.return_gradient(k_star.ravel(), SIGMA_PI, horizon=3000), 0.0, atol=1e-8)
    np.testing.assert_allclose(gym.make(LQR).unwrapped.optimal_gain(), -0.615251245663 * np.eye(2), atol=1e-12)


@pytest.mark.parametrize(("theta", "value"), [(-0.1, -164.76), (-0.3, -71.09), (-0.6, -54.83)])
def test_reference_returns(theta, value) -> None:
    env = gym.make(LQG1D).unwrapped
    assert env.horizon == 20 and env.gamma == 0.99
    assert round(env.expected_return(theta, SIGMA_PI), 2) == value
    assert env.expected_return(theta, SIGMA_PI) == env.expected_return(theta, SIGMA_PI, horizon=20, gamma=0.99)


def test_reference_gradient() -> None:
    env = gym.make(LQG1D).unwrapped
    grad = env.return_gradient(-0.1, SIGMA_PI)
    assert isinstance(grad, float) and round(grad, 1) == -1320.3


def test_one_step_return_by_hand() -> None:
    # J_1 = E[r_0] = -Q E[s0^2] - R (theta^2 E[s0^2] + sigma_pi^2), E[s0^2] = b^2 / 3 for s0 ~ U[-b, b].
    env = gym.make(LQG1D, initial_state_bound=6.0, Q=0.5, R=2.0).unwrapped
    theta, sp = -0.4, 0.7
    expected = -0.5 * 12.0 - 2.0 * (theta**2 * 12.0 + sp**2)
    assert env.expected_return(theta, sp, horizon=1) == pytest.approx(expected, rel=1e-14)
    assert env.return_gradient(theta, sp, horizon=1) == pytest.approx(-2.0 * 2.0 * theta * 12.0, rel=1e-14)
    assert env.expected_return(theta, sp, horizon=0) == 0.0


@pytest.mark.parametrize(("theta", "policy_std", "horizon", "gamma"), [(-0.1, SIGMA_PI, None, None), (-0.45, 0.2, 7, 0.9)])
@pytest.mark.parametrize("task", ["default", "other"])
def test_lqg_gradient_matches_finite_differences(task, theta, policy_std, horizon, gamma) -> None:
    kwargs = {} if task == "default" else {k: v for k, v in OTHER_TASKS["lqg1d"][1].items()}
    env = gym.make(LQG1D, **kwargs).unwrapped
    h = 1e-5
    fd = (
        env.expected_return(theta + h, policy_std, horizon, gamma) - env.expected_return(theta - h, policy_std, horizon, gamma)
    ) / (2 * h)
    assert env.return_gradient(theta, policy_std, horizon, gamma) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [
        OTHER_TASKS["lqr"][1],
        {  # 3 states, 2 actions: theta has 6 entries
            "A": [[0.9, 0.2, 0.0], [-0.1, 1.0, 0.1], [0.0, 0.3, 0.8]],
            "B": [[1.0, 0.0], [0.2, 0.5], [0.0, 1.0]],
            "Q": [[1.0, 0.0, 0.1], [0.0, 0.5, 0.0], [0.1, 0.0, 0.8]],
            "R": [[0.5, 0.1], [0.1, 0.3]],
        },
    ],
    ids=["2x1", "3x2"],
)
def test_lqr_gradient_matches_finite_differences(kwargs) -> None:
    env = gym.make(LQR, **kwargs).unwrapped
    m, n = env.action_space.shape[0], env.observation_space.shape[0]
    theta = -0.3 * np.eye(m, n).ravel() + np.random.default_rng(0).normal(0.0, 0.05, m * n)
    grad = env.return_gradient(theta, 0.3)
    assert grad.shape == (m * n,)
    h = 1e-5
    fd = np.array(
        [(env.expected_return(theta + h * e, 0.3) - env.expected_return(theta - h * e, 0.3)) / (2 * h) for e in np.eye(m * n)]
    )
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def _mc_returns(env: gym.Env, gain: np.ndarray, policy_std: float, gamma: float, episodes: int, seed: int) -> np.ndarray:
    """Discounted returns of a = K s + N(0, policy_std^2 I) on a gym.make env (TimeLimit ends the episodes)."""
    rng = np.random.default_rng(seed)
    returns = np.empty(episodes)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        ret, disc, done = 0.0, 1.0, False
        while not done:
            action = gain @ obs + policy_std * rng.standard_normal(gain.shape[0])
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += disc * reward
            disc *= gamma
            done = terminated or truncated
        returns[i] = ret
    return returns


@pytest.mark.parametrize("theta", [-0.1, -0.6])
def test_lqg_monte_carlo_return_matches_closed_form(theta) -> None:
    env = gym.make(LQG1D, **INACTIVE_BOUNDS)
    returns = _mc_returns(env, np.array([[theta]]), SIGMA_PI, 0.99, episodes=1500, seed=10)
    exact = env.unwrapped.expected_return(theta, SIGMA_PI)
    assert abs(returns.mean() - exact) < 3.0 * returns.std(ddof=1) / np.sqrt(returns.size)


def test_lqr_monte_carlo_return_matches_closed_form() -> None:
    env = gym.make(LQR, **{**OTHER_TASKS["lqr"][1], **INACTIVE_BOUNDS}, max_episode_steps=12)
    gain = np.array([[-0.4, -0.3]])
    returns = _mc_returns(env, gain, 0.3, 0.95, episodes=1000, seed=20)
    exact = env.unwrapped.expected_return(gain.ravel(), 0.3, horizon=12, gamma=0.95)
    assert abs(returns.mean() - exact) < 3.0 * returns.std(ddof=1) / np.sqrt(returns.size)


# --------------------------------------------------------------------------------------------------------------
# LQR with 1x1 matrices is LQG1D
# --------------------------------------------------------------------------------------------------------------


def test_lqr_1x1_equals_lqg1d() -> None:
    scalar = {"A": 0.8, "B": 1.2, "noise_std": 0.5, "max_state": 5.0, "max_action": 3.0, "initial_state_bound": 4.0}
    lqg = gym.make(LQG1D, Q=1.5, R=0.3, **scalar).unwrapped
    lqr = gym.make(LQR, **{**scalar, "A": [[0.8]], "B": [[1.2]]}, Q=[[1.5]], R=[[0.3]]).unwrapped
    assert lqr.observation_space == lqg.observation_space and lqr.action_space == lqg.action_space
    # Same seeded trajectories, bit for bit.
    rng = np.random.default_rng(0)
    actions = rng.uniform(-5.0, 5.0, size=(30, 1))
    for env in (lqg, lqr):
        env.reset(seed=4)
    for action in actions:
        out_lqg, out_lqr = lqg.step(action), lqr.step(action)
        np.testing.assert_array_equal(out_lqg[0], out_lqr[0])
        assert out_lqg[1:] == out_lqr[1:]
    # Same model, reward and closed forms.
    s = rng.uniform(-5.0, 5.0, size=(50, 1))
    a = rng.uniform(-5.0, 5.0, size=(50, 1))
    s2 = lqg.transition_model.sample(s, a, rng)
    s2[:5] = 5.0  # include atoms
    np.testing.assert_array_equal(lqg.transition_model.log_prob(s, a, s2), lqr.transition_model.log_prob(s, a, s2))
    np.testing.assert_array_equal(lqg.transition_model.mean(s, a), lqr.transition_model.mean(s, a))
    np.testing.assert_array_equal(lqg.reward_fn(s, a, s2), lqr.reward_fn(s, a, s2))
    assert lqg.optimal_gain() == pytest.approx(lqr.optimal_gain()[0, 0], rel=1e-12)
    for theta in (-0.1, -0.5):
        assert lqg.expected_return(theta, SIGMA_PI) == pytest.approx(lqr.expected_return([theta], SIGMA_PI), rel=1e-12)
        assert lqg.return_gradient(theta, SIGMA_PI) == pytest.approx(lqr.return_gradient([theta], SIGMA_PI)[0], rel=1e-12)


def test_closed_form_argument_validation() -> None:
    env = gym.make(LQR).unwrapped
    with pytest.raises(ValueError, match="theta"):
        env.expected_return([0.1, 0.2], SIGMA_PI)
    with pytest.raises(ValueError, match="theta"):
        env.return_gradient([np.nan] * 4, SIGMA_PI)
    with pytest.raises(ValueError, match="horizon"):
        env.expected_return(np.zeros(4), SIGMA_PI, horizon=-1)
    with pytest.raises(ValueError, match="gamma"):
        env.expected_return(np.zeros(4), SIGMA_PI, gamma=1.5)
    with pytest.raises(ValueError, match="policy_std"):
        env.expected_return(np.zeros(4), -1.0)
