"""
ContinuousCartPole and DiscreteCartPole: dynamics, exact velocity density, deterministic positions, the
pseudo-likelihood option, the discrete action convention (indices 0/1 -> force ∓10).
"""

import math

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import CARTPOLE, DISCRETE_CARTPOLE, chi2_pvalue, gauss_legendre_rule, one_step_outcomes
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from scipy import stats

import envs

VEL = [1, 3]
POS = [0, 2]
#: (model, one action in the model's convention) of both cart-poles, for the tests of the density
MODEL_ACTIONS = {
    "continuous": (envs.CartPoleModel(masscart=0.9, length=0.4, noise_std=0.05), [0.3]),
    "continuous_clipped": (envs.CartPoleModel(masscart=0.9, length=0.4, noise_std=0.05), [-3.0]),
    "discrete_right": (envs.DiscreteCartPoleModel(masscart=0.9, length=0.4, noise_std=0.05), [1.0]),
    "discrete_left": (envs.DiscreteCartPoleModel(masscart=0.9, length=0.4, noise_std=0.05), [0.0]),
}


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


@pytest.mark.parametrize(
    ("env_id", "action"), [(CARTPOLE, np.zeros(1, dtype=np.float32)), (DISCRETE_CARTPOLE, 1)], ids=["continuous", "discrete"]
)
def test_reward_and_termination(env_id, action) -> None:
    env = gym.make(env_id, noise_std=0.0).unwrapped
    env.reset(options={"initial_state": [2.39, 1.0, 0.0, 0.0]})
    obs, reward, terminated, truncated, _ = env.step(action)
    # x' = 2.39 + 0.02 * 1.0 > 2.4: the failing step still pays 1.
    assert obs[0] == pytest.approx(2.41) and reward == 1.0 and terminated and not truncated
    limit = 12.0 * 2.0 * math.pi / 360.0
    s2 = np.array([[2.4, 0.0, 0.0, 0.0], [-2.41, 0.0, 0.0, 0.0], [0.0, 5.0, limit, 5.0], [0.0, 0.0, -limit - 1e-6, 0.0]])
    np.testing.assert_array_equal(env.is_terminal(s2), [False, True, False, True])


@pytest.mark.parametrize("name", sorted(MODEL_ACTIONS))
def test_velocity_density_integrates_to_one_by_importance_sampling(name) -> None:
    # Estimate the integral of exp(log_prob) over the velocity plane with a wider Gaussian proposal q
    # (std 2 sd: p/q is bounded, so the estimator has finite variance); positions are set to the
    # deterministic ones, where the density is supported.
    model, action = MODEL_ACTIONS[name]
    rng = np.random.default_rng(1)
    n = 40_000
    for state in [[0.1, -0.5, 0.05, 0.8], [-1.0, 1.2, -0.15, -1.5]]:
        s, a = np.tile(state, (n, 1)), np.tile(action, (n, 1))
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


@pytest.mark.parametrize(
    ("env_id", "step_action"), [(CARTPOLE, np.array([0.3])), (DISCRETE_CARTPOLE, 1)], ids=["continuous", "discrete"]
)
def test_step_histogram_matches_log_prob(env_id, step_action) -> None:
    env = gym.make(env_id).unwrapped
    model = env.transition_model
    state, action = np.array([0.1, -0.5, 0.05, 0.8]), np.reshape(step_action, 1).astype(np.float64)
    draws = one_step_outcomes(env, state, step_action, 4000, seed=2)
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


@pytest.mark.parametrize(
    ("model", "action"), [(envs.CartPoleModel(), 0.3), (envs.DiscreteCartPoleModel(), 0.0)], ids=["continuous", "discrete"]
)
def test_positions_are_deterministic_in_log_prob(model, action) -> None:
    s, a = np.array([[0.1, -0.5, 0.05, 0.8]] * 4), np.full((4, 1), action)
    s2 = model.sample(s, a, np.random.default_rng(0))
    s2[1, 0] += 1e-4  # a cart position the dynamics cannot produce
    s2[2, 2] -= 1e-4  # a pole angle the dynamics cannot produce
    s2[3, 0] += 1e-9  # round-off is tolerated
    logp = model.log_prob(s, a, s2)
    assert np.isfinite(logp[0]) and logp[1] == -np.inf and logp[2] == -np.inf and np.isfinite(logp[3])
    # float32 storage of the observations keeps the density finite
    s32, s2_32 = s.astype(np.float32).astype(np.float64), s2.astype(np.float32).astype(np.float64)
    assert np.isfinite(model.log_prob(s32[:1], a[:1], s2_32[:1])[0])


@pytest.mark.parametrize("env_id", [CARTPOLE, DISCRETE_CARTPOLE], ids=["continuous", "discrete"])
def test_log_ratio_between_tasks_is_minus_the_kl(env_id) -> None:
    # On target data, log q_source - log q_target = -|Δf|² / (2 sd²) - Δf·noise / sd² per step (Δf: the
    # difference of the two deterministic velocity updates): the second term has conditional mean 0, so the
    # residual below averages to 0 within its standard error. (The average log-ratio is about -6 nats for the
    # continuous cart-pole, -2.6 for the discrete one.)
    env = gym.make(env_id)
    model_class = type(env.unwrapped.transition_model)
    target, source = model_class(), model_class(0.9, 0.4)
    rng = np.random.default_rng(0)
    rows = []
    obs, _ = env.reset(seed=0)
    for _ in range(1000):
        push = np.array([0.0, 0.5, 10.0, 2.0]) @ obs + 0.3 * rng.standard_normal()
        # the discrete policy pushes right when the continuous one would push right, stored as a float index
        action = np.array([float(push > 0.0)]) if env_id == DISCRETE_CARTPOLE else np.clip(push, -1, 1)[None]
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


# -- the discrete cart-pole ------------------------------------------------------------------------------------------


def _gymnasium_cartpole(masscart: float, length: float) -> CartPoleEnv:
    """gymnasium's CartPole (force 10, Euler) with the task's cart mass and pole half-length."""
    reference = CartPoleEnv()
    reference.masscart, reference.length = masscart, length
    reference.total_mass = reference.masspole + masscart
    reference.polemass_length = reference.masspole * length
    return reference


@pytest.mark.parametrize(("masscart", "length"), [(1.0, 0.5), (0.8, 0.3), (1.2, 0.7)])
def test_discrete_noiseless_step_is_the_gymnasium_cartpole_step(masscart, length) -> None:
    # F = 10 is gymnasium's force, so with its discrete actions the noiseless model is its step (compared on the
    # float64 state it keeps, not the float32 observation).
    reference = _gymnasium_cartpole(masscart, length)
    assert reference.force_mag == envs.DiscreteCartPoleModel.force_mag == 10.0
    model = envs.DiscreteCartPoleModel(masscart, length, noise_std=0.0)
    rng = np.random.default_rng(0)
    states = rng.uniform([-2.0, -2.0, -0.2, -2.0], [2.0, 2.0, 0.2, 2.0], size=(20, 4))
    for action in (0, 1):
        expected = []
        for state in states:
            reference.reset(seed=0)
            reference.state = state.copy()
            reference.step(action)
            expected.append(np.asarray(reference.state, dtype=np.float64))
        got = model.mean(states, np.full((20, 1), float(action)))
        np.testing.assert_allclose(got, np.array(expected), rtol=1e-12, atol=1e-15)


def test_discrete_actions_map_to_minus_and_plus_the_force() -> None:
    # Action 1 is the continuous model's force +10 (a = 10/30: 30 * (1/3) is exactly 10.0 in float64), action 0 is
    # -10: the discrete model delegates to the very same step, so the results are bit-identical.
    discrete, continuous = envs.DiscreteCartPoleModel(0.9, 0.4), envs.CartPoleModel(0.9, 0.4)
    force = discrete.force_mag
    assert force / continuous.force_mag * continuous.force_mag == force
    states = np.random.default_rng(1).uniform(-0.2, 0.2, size=(50, 4))
    for index, sign in ((1, 1.0), (0, -1.0)):
        indices, push = np.full((50, 1), float(index)), np.full((50, 1), sign * force / continuous.force_mag)
        np.testing.assert_array_equal(discrete.mean(states, indices), continuous.mean(states, push))
        s2 = discrete.sample(states, indices, np.random.default_rng(2))
        np.testing.assert_array_equal(s2, continuous.sample(states, push, np.random.default_rng(2)))
        np.testing.assert_array_equal(discrete.log_prob(states, indices, s2), continuous.log_prob(states, push, s2))
    # and the two actions differ: from rest, action 1 accelerates the cart to the right, action 0 to the left
    rest = np.zeros((2, 4))
    x_dot = discrete.mean(rest, np.array([[1.0], [0.0]]))[:, 1]
    assert x_dot[0] > 0.0 > x_dot[1] and x_dot[0] == -x_dot[1]


def test_discrete_log_prob_is_the_gaussian_of_the_velocities() -> None:
    # Written out by hand, around the mean of an independent implementation (gymnasium's step).
    masscart, length, sd = 0.8, 0.3, 0.07
    model = envs.DiscreteCartPoleModel(masscart, length, noise_std=sd)
    reference = _gymnasium_cartpole(masscart, length)
    rng = np.random.default_rng(3)
    n = 200
    s = rng.uniform([-2.0, -2.0, -0.2, -2.0], [2.0, 2.0, 0.2, 2.0], size=(n, 4))
    a = rng.integers(2, size=n)
    f = np.empty((n, 4))
    for k in range(n):
        reference.reset(seed=0)
        reference.state = s[k].copy()
        reference.step(int(a[k]))
        f[k] = reference.state
    s2 = f.copy()
    s2[:, VEL] += sd * rng.standard_normal((n, 2)) * rng.uniform(0.0, 3.0, size=(n, 1))
    z = (s2[:, VEL] - f[:, VEL]) / sd
    expected = np.sum(-0.5 * z**2 - math.log(sd) - 0.5 * math.log(2.0 * math.pi), axis=1)
    np.testing.assert_allclose(model.log_prob(s, a, s2), expected, rtol=1e-10)
    off = s2.copy()
    off[: n // 2, 0] += 1e-3  # cart positions the dynamics cannot reach
    off[n // 2 :, 2] -= 1e-3  # pole angles the dynamics cannot reach
    assert np.all(model.log_prob(s, a, off) == -np.inf)


def test_discrete_action_formats_agree() -> None:
    # (N,) and (N, 1), ints, floats and bools: the same indices, the same numbers.
    model = envs.DiscreteCartPoleModel()
    rng = np.random.default_rng(4)
    s = rng.uniform(-0.05, 0.05, size=(8, 4))
    indices = rng.integers(2, size=8)
    formats = [indices, indices[:, None], indices.astype(np.float32), indices[:, None].astype(np.float64)]
    formats += [indices.astype(bool), indices.tolist()]
    s2 = model.sample(s, formats[0], np.random.default_rng(5))
    for actions in formats:
        np.testing.assert_array_equal(model.sample(s, actions, np.random.default_rng(5)), s2)
        np.testing.assert_array_equal(model.log_prob(s, actions, s2), model.log_prob(s, formats[0], s2))
    env = gym.make(DISCRETE_CARTPOLE).unwrapped
    steps = []
    for action in (1, np.int64(1), np.array(1), np.array([1.0]), np.array([1], dtype=np.int32), np.float32(1.0)):
        env.reset(seed=6)
        steps.append(env.step(action)[0])
    assert all(np.array_equal(step, steps[0]) for step in steps)
    assert np.all(env.reward_fn(s, indices, s2) == 1.0)


@pytest.mark.parametrize("bad", [2, -1, 0.5, 1.0 + 1e-12, np.nan, np.inf])
def test_discrete_invalid_actions_are_refused(bad) -> None:
    model = envs.DiscreteCartPoleModel()
    s = np.zeros((3, 4))
    actions = np.array([[0.0], [bad], [1.0]])
    s2 = model.mean(s, np.zeros((3, 1)))
    for call in (
        lambda: model.mean(s, actions),
        lambda: model.sample(s, actions, np.random.default_rng(0)),
        lambda: model.log_prob(s, actions, s2),
        lambda: gym.make(DISCRETE_CARTPOLE).unwrapped.reward_fn(s, actions, s2),
    ):
        with pytest.raises(ValueError, match=r"action indices 0 \(force -10\) or 1 \(force \+10\); rows \[1\]"):
            call()
    env = gym.make(DISCRETE_CARTPOLE).unwrapped
    env.reset(seed=0)
    state = env.state
    # (nan and inf are refused by the env before the model sees them)
    with pytest.raises(ValueError, match="finite" if not np.isfinite(bad) else "action indices"):
        env.step(bad)
    np.testing.assert_array_equal(env.state, state)  # a refused action does not move the env


def test_discrete_action_shapes_are_checked() -> None:
    model = envs.DiscreteCartPoleModel()
    s = np.zeros((3, 4))
    for actions in (np.zeros((3, 2)), np.zeros((2, 1)), np.zeros(2), np.zeros((3, 1, 1)), np.array(0.0)):
        with pytest.raises(ValueError, match="actions must have shape"):
            model.mean(s, actions)
    env = gym.make(DISCRETE_CARTPOLE).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.array([0, 1]))


def test_discrete_env_shares_the_continuous_task_interface() -> None:
    task = {"masscart": 0.8, "length": 0.3, "noise_std": 0.1}
    discrete, continuous = gym.make(DISCRETE_CARTPOLE, **task).unwrapped, gym.make(CARTPOLE, **task).unwrapped
    assert discrete.action_space == gym.spaces.Discrete(2)
    assert discrete.observation_space == continuous.observation_space
    assert discrete.stochastic_coordinates == continuous.stochastic_coordinates == (1, 3)
    assert discrete.transition_model.stochastic_coordinates == (1, 3)
    assert discrete.transition_model.row_parameters == continuous.transition_model.row_parameters
    assert (discrete.gamma, discrete.horizon, discrete.transition_noise) == (0.99, 200, None)
    assert discrete.task == task and continuous.task == {**task, "pseudo_likelihood_std": None}
    assert not discrete.transition_model.deterministic
    assert isinstance(discrete.transition_model, envs.DiscreteCartPoleModel)
    # the same initial states from the same stream, the same termination
    np.testing.assert_array_equal(
        discrete.initial_states(5, np.random.default_rng(0)), continuous.initial_states(5, np.random.default_rng(0))
    )
    s2 = np.random.default_rng(1).uniform(-3.0, 3.0, size=(100, 4)) * [1.0, 1.0, 0.1, 1.0]
    np.testing.assert_array_equal(discrete.is_terminal(s2), continuous.is_terminal(s2))
    with pytest.raises(TypeError):  # the paper's pseudo-likelihood option is the continuous env's only
        gym.make(DISCRETE_CARTPOLE, pseudo_likelihood_std=0.3)
