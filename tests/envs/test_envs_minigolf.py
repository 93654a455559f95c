"""Minigolf: exact truncated-noise density, support, the (x, x') reward rule and re-scoring across tasks."""

import copy
import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import MINIGOLF, chi2_pvalue, integrate_intervals, one_step_outcomes
from scipy import stats

import envs
from envs.minigolf import BALL_RADIUS, GRAVITY, MAX_ACTION, MIN_ACTION

#: the paper's task ranges (Section 6.3): putter length, friction, hole size
PAPER_CORNERS = [
    {"putter_length": length, "friction": rho, "hole_size": hole}
    for length in (0.7, 1.0)
    for rho in (0.065, 0.196)
    for hole in (0.10, 0.15)
]


def _roll_scale(model: envs.MinigolfModel, action: float) -> float:
    """k = ā² l² / (2 d): the roll of a noiseless putt."""
    a_bar = min(max(action, MIN_ACTION), MAX_ACTION)
    return (a_bar * model.putter_length) ** 2 / (2.0 * 5.0 / 7.0 * model.friction * GRAVITY)


def _mass(model: envs.MinigolfModel, x: float, action: float, d_lo: float, d_hi: float, levels: int = 40) -> float:
    """
    Integral of exp(log_prob) over x' = x - Δ, Δ in (d_lo, d_hi], by Gauss-Legendre in x' space.

    Near Δ = 0 the density blows up like 1/sqrt(Δ) (integrable): a geometric mesh down to d_hi 2^-levels
    leaves out a mass of order 2^(-levels/2).
    """
    if d_lo == 0.0:
        edges = d_hi * 2.0 ** -np.arange(levels, -1, -1, dtype=np.float64)
        edges = np.unique(np.concatenate([np.linspace(lo, hi, 5) for lo, hi in itertools.pairwise(edges)]))
    else:
        edges = np.linspace(d_lo, d_hi, 17)

    def density(delta: np.ndarray) -> np.ndarray:
        n = delta.size
        return np.exp(model.log_prob(np.full((n, 1), x), np.full((n, 1), action), (x - delta)[:, None]))

    return float(integrate_intervals(density, edges, 32).sum())


@pytest.mark.parametrize(
    ("kwargs", "action"),
    [
        ({}, 2.0),
        ({}, 0.05),
        ({}, 9.0),
        ({"putter_length": 0.7, "friction": 0.196, "noise_std": 0.2}, 3.0),
        ({"noise_std": 1.5}, 1.0),
    ],
)
def test_density_integrates_to_one(kwargs, action) -> None:
    # From x = 0 the next position -Δ is exact in floating point, so the mesh can go down to Δ ~ 4k 2^-100.
    model = envs.MinigolfModel(**kwargs)
    k = _roll_scale(model, action)
    assert _mass(model, 0.0, action, 0.0, 4.0 * k, levels=100) == pytest.approx(1.0, abs=1e-9)


def test_density_is_the_change_of_variables_of_the_truncated_noise() -> None:
    model = envs.MinigolfModel(putter_length=0.9, friction=0.1, noise_std=0.3)
    x, action = 12.5, 1.7
    k = _roll_scale(model, action)
    eps = np.linspace(-0.99, 1.0, 50)
    x_next = x - k * (1.0 + eps) ** 2
    logp = model.log_prob(np.full((50, 1), x), np.full((50, 1), action), x_next[:, None])
    # p(x') = p_eps(eps) / |dx'/deps|, |dx'/deps| = 2 k (1 + eps); p_eps = truncated N(0, 0.3²) on [-1, 1]
    expected = stats.truncnorm(-1 / 0.3, 1 / 0.3, scale=0.3).logpdf(eps) - np.log(2.0 * k * (1.0 + eps))
    np.testing.assert_allclose(logp, expected, rtol=1e-9)


def test_support() -> None:
    model = envs.MinigolfModel()
    x, action = 10.0, 2.0
    k = _roll_scale(model, action)
    x_next = np.array([x + 0.1, x, x - 1e-9, x - 4.0 * k, x - 4.0 * k * (1.0 + 1e-6), -50.0])
    logp = model.log_prob(np.full((6, 1), x), np.full((6, 1), action), x_next[:, None])
    assert logp[0] == -np.inf and logp[4] == -np.inf and logp[5] == -np.inf
    # x' == x is a roll that rounded to 0 (x - x' is known to a few ulps of x): inside the support
    assert np.all(np.isfinite(logp[[1, 2, 3]]))
    # actions are clipped like the env does: above 5 is the strongest putt, below 1e-5 the weakest
    s = np.full((2, 1), x)
    s2 = np.array([[x - 2.0 * _roll_scale(model, MAX_ACTION)], [x - 2.0 * _roll_scale(model, MIN_ACTION)]])
    clipped = model.log_prob(s, np.array([[MAX_ACTION], [MIN_ACTION]]), s2)
    np.testing.assert_array_equal(model.log_prob(s, np.array([[7.0], [-3.0]]), s2), clipped)
    assert np.all(np.isfinite(clipped))


def test_own_samples_have_positive_density() -> None:
    # Tiny putts (actions clipped to 1e-5) roll ~1e-11 m: x - x' is then known to a few ulps of x only, and the
    # support test must not turn round-off into zero density (11 of these 2e5 draws had log_prob -inf before).
    model = envs.MinigolfModel()
    rng = np.random.default_rng(0)
    n = 200_000
    x = rng.uniform(0.0, 20.0, (n, 1))
    actions = np.where(rng.random((n, 1)) < 0.5, -1.0, rng.uniform(0.0, 5.0, (n, 1)))
    logp = model.log_prob(x, actions, model.sample(x, actions, rng))
    assert np.all(np.isfinite(logp))


def test_step_histogram_matches_log_prob() -> None:
    env = gym.make(MINIGOLF).unwrapped
    model = env.transition_model
    x, action = 10.0, 2.0
    k = _roll_scale(model, action)
    assert 4.0 * k < x  # every putt is short: a plain one-step distribution
    draws = one_step_outcomes(env, np.array([x]), np.array([action]), 4000, seed=5)[:, 0]
    eps_edges = np.array([-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0])
    delta_edges = k * (1.0 + eps_edges) ** 2
    probs = np.array([_mass(model, x, action, lo, hi) for lo, hi in itertools.pairwise(delta_edges)])
    # the bin masses of log_prob are those of the truncated noise law
    noise = stats.truncnorm(-1 / 0.3, 1 / 0.3, scale=0.3)
    np.testing.assert_allclose(probs, np.diff(noise.cdf(eps_edges)), rtol=1e-6)
    counts = np.histogram(x - draws, delta_edges)[0]
    assert counts.sum() == draws.size
    assert chi2_pvalue(counts, probs) > 1e-3
    assert stats.kstest(np.sqrt((x - draws) / k) - 1.0, noise.cdf).pvalue > 1e-3


def _velocity_rule(x: np.ndarray, u: np.ndarray, hole_size: float, friction: float) -> np.ndarray:
    """The reward in terms of the ball speed: u < v_min short (-1), u <= v_max holed (0), else lost (-100)."""
    d = 5.0 / 7.0 * friction * GRAVITY
    v_min = np.sqrt(2.0 * d * x)
    v_max = np.sqrt((2.0 * hole_size - BALL_RADIUS) ** 2 * GRAVITY / (2.0 * BALL_RADIUS) + v_min**2)
    return np.where(u < v_min, -1.0, np.where(u <= v_max, 0.0, -100.0))


def _random_putts(env: envs.MinigolfEnv, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """(x, a, x', reward, u) of n one-shot putts from random positions; u is the ball speed the env drew."""
    rng = np.random.default_rng(seed)
    model = env.transition_model
    rows = []
    env.reset(seed=seed)
    for i in range(n):
        x = rng.uniform(0.0, 20.0 if i % 2 else 2.0)  # half of the putts close to the hole, where balls get lost
        action = rng.uniform(-1.0, 6.0)
        env.reset(options={"initial_state": [x]})
        eps = model.sample_noise(1, copy.deepcopy(env.np_random))[0]  # the noise step() is about to draw
        x_next, reward, *_ = env.step(np.array([action]))
        u = min(max(action, MIN_ACTION), MAX_ACTION) * model.putter_length * (1.0 + eps)
        rows.append((x, action, x_next[0], reward, u))
    return tuple(np.array(c) for c in zip(*rows, strict=True))


@pytest.mark.parametrize("task", [{}, *PAPER_CORNERS[::3]])
def test_reward_follows_the_velocity_rule(task) -> None:
    env = gym.make(MINIGOLF, **task).unwrapped
    x, _, x_next, reward, u = _random_putts(env, 600, seed=1)
    np.testing.assert_allclose(x_next, x - u**2 / (2.0 * env.transition_model.deceleration), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(reward, _velocity_rule(x, u, env.hole_size, env.transition_model.friction))
    assert {-1.0, 0.0, -100.0} <= set(reward.tolist())  # all three outcomes occur


def test_rescoring_across_tasks() -> None:
    # Source data re-scored with the target's reward_fn follows the target's (D, rho): in the target the
    # observed roll x - x' needs speed sqrt(2 d_target (x - x')), which the velocity rule then classifies.
    source = gym.make(MINIGOLF, putter_length=0.8, friction=0.07, hole_size=0.15).unwrapped
    target = gym.make(MINIGOLF).unwrapped
    x, action, x_next, reward, _ = _random_putts(source, 1500, seed=2)
    s, a, s2 = x[:, None], action[:, None], x_next[:, None]
    np.testing.assert_array_equal(source.reward_fn(s, a, s2), reward)
    rescored = target.reward_fn(s, a, s2)
    u_target = np.sqrt(2.0 * target.transition_model.deceleration * (x - x_next))
    np.testing.assert_array_equal(rescored, _velocity_rule(x, u_target, 0.10, 0.131))
    assert np.sum(rescored != reward) > 10  # the two tasks disagree on some shots (e.g. holed vs lost)
    # Termination does not depend on the task: the ball has passed the hole iff x' <= 0.
    np.testing.assert_array_equal(target.is_terminal(s2), x_next <= 0.0)


def test_holed_threshold() -> None:
    env = gym.make(MINIGOLF).unwrapped
    d = 5.0 / 7.0 * 0.131 * 9.81
    assert env.holed_threshold == pytest.approx(-((0.2 - 0.02135) ** 2) * 9.81 / (4 * 0.02135 * d), rel=1e-14)
    s2 = np.array([[1e-9], [0.0], [env.holed_threshold], [env.holed_threshold - 1e-9]])
    np.testing.assert_array_equal(env.reward_fn(np.ones((4, 1)), np.ones((4, 1)), s2), [-1.0, 0.0, 0.0, -100.0])
    np.testing.assert_array_equal(env.is_terminal(s2), [False, True, True, True])


def test_terminal_shots_stay_in_the_shared_observation_space() -> None:
    spaces = [gym.make(MINIGOLF, **task).observation_space for task in PAPER_CORNERS]
    assert all(space == spaces[0] for space in spaces)  # sources and target share one space
    # the longest possible shot of the paper's ranges (l = 1, rho = 0.065, full strength from the hole)
    env = gym.make(MINIGOLF, putter_length=1.0, friction=0.065)
    longest = env.unwrapped.transition_model.min_next_position
    assert longest == pytest.approx(-((2 * 5.0) ** 2) / (2 * 5 / 7 * 0.065 * 9.81)) and longest < -100
    env.reset(seed=0)
    for _ in range(50):
        env.reset(options={"initial_state": [0.0]})
        obs, _, terminated, *_ = env.step(np.array([5.0], dtype=np.float32))
        assert obs in env.observation_space and obs[0] >= longest and terminated


def test_model_constants() -> None:
    model = envs.MinigolfModel(noise_std=0.3)
    # Var of N(0, 0.3²) truncated to [-1, 1], against scipy
    assert model.truncated_noise_variance() == pytest.approx(stats.truncnorm(-1 / 0.3, 1 / 0.3, scale=0.3).var(), rel=1e-12)
    assert model.deceleration == pytest.approx(5 / 7 * 0.131 * 9.81)
    draws = model.sample_noise(100_000, np.random.default_rng(0))
    assert draws.min() >= -1.0 and draws.max() <= 1.0
    assert stats.kstest(draws, stats.truncnorm(-1 / 0.3, 1 / 0.3, scale=0.3).cdf).pvalue > 1e-3
    wide = envs.MinigolfModel(noise_std=5.0).sample_noise(20_000, np.random.default_rng(1))
    assert stats.kstest(wide, stats.truncnorm(-0.2, 0.2, scale=5.0).cdf).pvalue > 1e-3
    assert math.isclose(envs.MinigolfEnv().gamma, 1.0)
