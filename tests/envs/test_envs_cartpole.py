"""ContinuousCartPole: dynamics, exact velocity density, deterministic positions, pseudo-likelihood option."""

import math

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import CARTPOLE, chi2_pvalue, gauss_legendre_rule, one_step_outcomes
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from scipy import stats

import envs

VEL = [1, 3]
POS = [0, 2]


@pytest.mark.parametrize(("masscart", "length"), [(1.0, 0.5), (0.8, 0.3), (1.2, 0.7)])
def test_deterministic_step_matches_gymnasium_cartpole(masscart, length) -> None:
    # gymnasium's CartPole with force 30 and the task's masses is the noiseless dynamics (actions ±1 -> force ±30).
    reference = CartPoleEnv()
    reference.force_mag, reference.masscart, reference.length = 30.0, masscart, length
    reference.total_mass = reference.masspole + masscart
    reference.polemass_length = reference.masspole * length
    model = envs.CartPoleModel(masscart, length, noise_std=0.0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        state = rng.uniform([-2.0, -2.0, -0.2, -2.0], [2.0, 2.0, 0.2, 2.0])
        for action in (0, 1):
            reference.reset(seed=0)
            reference.state = state.copy()
            expected = np.array(reference.step(action)[0], dtype=np.float64)
            got = model.mean(state[None], np.array([[2.0 * action - 1.0]]))[0]
            np.testing.assert_allclose(got, expected, rtol=1e-6)  # gymnasium returns float32 observations


def test_reward_and_termination() -> None:
    env = gym.make(CARTPOLE, noise_std=0.0).unwrapped
    env.reset(options={"initial_state": [2.39, 1.0, 0.0, 0.0]})
    obs, reward, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
    # x' = 2.39 + 0.02 * 1.0 > 2.4: the failing step still pays 1.
    assert obs[0] == pytest.approx(2.41) and reward == 1.0 and terminated and not truncated
    limit = 12.0 * 2.0 * math.pi / 360.0
    s2 = np.array([[2.4, 0.0, 0.0, 0.0], [-2.41, 0.0, 0.0, 0.0], [0.0, 5.0, limit, 5.0], [0.0, 0.0, -limit - 1e-6, 0.0]])
    np.testing.assert_array_equal(env.is_terminal(s2), [False, True, False, True])


def test_velocity_density_integrates_to_one_by_importance_sampling() -> None:
    # Estimate the integral of exp(log_prob) over the velocity plane with a wider Gaussian proposal q
    # (std 2 sd: p/q is bounded, so the estimator has finite variance); positions are set to the
    # deterministic ones, where the density is supported.
    model = envs.CartPoleModel(masscart=0.9, length=0.4, noise_std=0.05)
    rng = np.random.default_rng(1)
    n = 40_000
    for state, action in [([0.1, -0.5, 0.05, 0.8], 0.3), ([-1.0, 1.2, -0.15, -1.5], -3.0)]:
        s, a = np.tile(state, (n, 1)), np.full((n, 1), action)
        f = model.mean(s[:1], a[:1])[0]
        q_std = 2.0 * model.noise_std
        s2 = np.tile(f, (n, 1))
        s2[:, VEL] += q_std * rng.standard_normal((n, 2))
        log_q = stats.norm.logpdf(s2[:, VEL], f[VEL], q_std).sum(axis=1)
        w = np.exp(model.log_prob(s, a, s2) - log_q)
        assert abs(w.mean() - 1.0) < 3.0 * w.std(ddof=1) / np.sqrt(n)
        # The log-density itself is the Gaussian one on the velocities.
        np.testing.assert_allclose(
            model.log_prob(s[:100], a[:100], s2[:100]),
            stats.norm.logpdf(s2[:100, VEL], f[VEL], model.noise_std).sum(axis=1),
            rtol=1e-12,
        )


def test_step_histogram_matches_log_prob() -> None:
    env = gym.make(CARTPOLE).unwrapped
    model = env.transition_model
    state, action = np.array([0.1, -0.5, 0.05, 0.8]), np.array([0.3])
    draws = one_step_outcomes(env, state, action, 4000, seed=2)
    f = model.mean(state[None], action[None])[0]
    np.testing.assert_array_equal(draws[:, POS], np.tile(f[POS], (draws.shape[0], 1)))  # positions deterministic
    sd = model.noise_std
    # 4 x 4 cells in the velocity plane; cell masses by tensor Gauss-Legendre quadrature of exp(log_prob)
    # (the infinite edges are cut at 10 sd, where the neglected mass is ~1e-23).
    z_edges = np.array([-10.0, -1.0, 0.0, 1.0, 10.0])
    probs = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            u, wu = gauss_legendre_rule(f[1] + sd * z_edges[i : i + 2], 48)
            v, wv = gauss_legendre_rule(f[3] + sd * z_edges[j : j + 2], 48)
            grid = np.tile(f, (u.size * v.size, 1))
            grid[:, 1], grid[:, 3] = np.repeat(u, v.size), np.tile(v, u.size)
            k = grid.shape[0]
            dens = np.exp(model.log_prob(np.tile(state, (k, 1)), np.tile(action, (k, 1)), grid))
            probs[i, j] = np.sum(dens * np.outer(wu, wv).ravel())
    assert probs.sum() == pytest.approx(1.0, abs=1e-10)
    counts = np.histogram2d(draws[:, 1], draws[:, 3], bins=[f[1] + sd * z_edges, f[3] + sd * z_edges])[0]
    assert counts.sum() == draws.shape[0]
    assert chi2_pvalue(counts.ravel(), probs.ravel()) > 1e-3


def test_positions_are_deterministic_in_log_prob() -> None:
    model = envs.CartPoleModel()
    s, a = np.array([[0.1, -0.5, 0.05, 0.8]] * 4), np.array([[0.3]] * 4)
    s2 = model.sample(s, a, np.random.default_rng(0))
    s2[1, 0] += 1e-4  # a cart position the dynamics cannot produce
    s2[2, 2] -= 1e-4  # a pole angle the dynamics cannot produce
    s2[3, 0] += 1e-9  # round-off is tolerated
    logp = model.log_prob(s, a, s2)
    assert np.isfinite(logp[0]) and logp[1] == -np.inf and logp[2] == -np.inf and np.isfinite(logp[3])
    # float32 storage of the observations keeps the density finite
    s32, s2_32 = s.astype(np.float32).astype(np.float64), s2.astype(np.float32).astype(np.float64)
    assert np.isfinite(model.log_prob(s32[:1], a[:1], s2_32[:1])[0])


def test_log_ratio_between_tasks_is_minus_the_kl() -> None:
    # On target data, log q_source - log q_target = -|Δf|² / (2 sd²) - Δf·noise / sd² per step (Δf: the
    # difference of the two deterministic velocity updates): the second term has conditional mean 0, so the
    # residual below averages to 0 within its standard error. (The average log-ratio is about -5 nats.)
    target, source = envs.CartPoleModel(), envs.CartPoleModel(0.9, 0.4)
    env = gym.make(CARTPOLE)
    rng = np.random.default_rng(0)
    rows = []
    obs, _ = env.reset(seed=0)
    for _ in range(1000):
        action = np.clip(np.array([0.0, 0.5, 10.0, 2.0]) @ obs + 0.3 * rng.standard_normal(), -1, 1)[None]
        next_obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        rows.append((obs, action, next_obs))
        obs = env.reset()[0] if terminated or truncated else next_obs
    s, a, s2 = (np.array(c) for c in zip(*rows, strict=True))
    log_ratio = source.log_prob(s, a, s2) - target.log_prob(s, a, s2)
    kl = ((target.mean(s, a) - source.mean(s, a))[:, VEL] ** 2).sum(axis=1) / (2.0 * target.noise_std**2)
    residual = log_ratio + kl
    assert np.all(np.isfinite(log_ratio)) and 1.0 < kl.mean() < 20.0
    assert abs(residual.mean()) < 3.0 * residual.std(ddof=1) / np.sqrt(residual.size)


def test_pseudo_likelihood_option() -> None:
    env = gym.make(CARTPOLE, pseudo_likelihood_std=0.3).unwrapped
    model = env.transition_model
    assert model.noise_std == 0.0 and model.pseudo_likelihood_std == 0.3
    env.reset(seed=0)
    state = env.state
    action = np.array([0.4])
    next_obs = env.step(action)[0]
    np.testing.assert_array_equal(next_obs, model.mean(state[None], action[None])[0])  # deterministic step
    # The pseudo-likelihood is N(s'; f(s, a), 0.3^2 I) over all four components (the authors' 0.09 I).
    rng = np.random.default_rng(0)
    s2 = next_obs + rng.normal(0.0, 0.2, size=(10, 4))
    logp = model.log_prob(np.tile(state, (10, 1)), np.tile(action, (10, 1)), s2)
    np.testing.assert_allclose(logp, stats.multivariate_normal(next_obs, 0.09 * np.eye(4)).logpdf(s2), rtol=1e-12)
    assert model.log_prob(state[None], action[None], next_obs[None])[0] == pytest.approx(
        -4 * math.log(0.3 * math.sqrt(2 * math.pi))
    )
    with pytest.raises(ValueError, match="noise_std"):
        gym.make(CARTPOLE, pseudo_likelihood_std=0.3, noise_std=0.05)
