"""
Gaussian-process regression and the estimated likelihoods, against dense algebra and the envs' exact densities.
"""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from scipy.special import erf

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import collect_dataset
from sb3_mistransfer.models.base import ModelContext
from sb3_mistransfer.models.gaussian_process import (
    GaussianProcess,
    fit_noise_variance,
    negative_log_marginal_likelihood,
    squared_exponential,
)
from sb3_mistransfer.models.gp import GPSettings, fit_gp_model, fit_kernel
from sb3_mistransfer.models.likelihoods import GaussianLikelihood, MinigolfLikelihood

LQG, CARTPOLE, MINIGOLF = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"


def dense_kernel(x: np.ndarray, z: np.ndarray, rho: float, lengthscales: np.ndarray) -> np.ndarray:
    """The squared-exponential kernel entry by entry (paper eq. 27)."""
    out = np.empty((x.shape[0], z.shape[0]))
    precision = np.diag(1.0 / lengthscales**2)
    for i in range(x.shape[0]):
        for j in range(z.shape[0]):
            d = x[i] - z[j]
            out[i, j] = rho**2 * math.exp(-0.5 * d @ precision @ d)
    return out


def context_of(env_id: str, **task: float) -> ModelContext:
    env = gym.make(env_id, **task)
    u = env.unwrapped
    return ModelContext(
        env_id=env_id,
        task=u.task,
        observation_space=env.observation_space,
        action_space=env.action_space,
        horizon=env.spec.max_episode_steps,
        gamma=u.gamma,
        rng=np.random.default_rng(0),
        stochastic_coordinates=u.stochastic_coordinates,
        transition_noise=u.transition_noise,
        is_terminal=u.is_terminal,
    )


#: behaviour gains of the data used in the fits (reasonable policies: the states stay where the env's episodes go)
GAINS = {LQG: [[-0.2], [-0.5]], CARTPOLE: [[0.05, 0.25, 1.5, 0.5], [0.1, 0.5, 3.0, 1.0]], MINIGOLF: [[0.2, 3.0, -3.0, 1.4]]}
POLICY_KWARGS = {MINIGOLF: {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}}


def transitions(env_id: str, n: int, seed: int, **task: float) -> tuple[np.ndarray, ...]:
    """``n`` transitions drawn at random from episodes collected with :data:`GAINS`, and the task's exact model."""
    episodes = max(1, -(-n // (20 * len(GAINS[env_id]))))
    while True:
        data = collect_dataset(
            env_id, [task], GAINS[env_id], episodes_per_pair=episodes, seed=seed, policy_kwargs=POLICY_KWARGS.get(env_id)
        )
        mask = data.mask
        if mask.sum() >= n:
            break
        episodes *= 2
    pick = np.random.default_rng(seed).permutation(int(mask.sum()))[:n]
    obs, actions, next_obs = (a[mask][pick] for a in (data.observations, data.actions, data.next_observations))
    return obs, actions, next_obs, gym.make(env_id, **task).unwrapped.transition_model


def test_kernel_matches_entrywise_formula() -> None:
    rng = np.random.default_rng(0)
    x, z, scales = rng.normal(size=(7, 3)), rng.normal(size=(5, 3)), np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(squared_exponential(x, z, 1.7, scales), dense_kernel(x, z, 1.7, scales), rtol=1e-12)


def test_posterior_mean_equals_dense_algebra() -> None:
    rng = np.random.default_rng(1)
    x, y, query = rng.normal(size=(15, 2)), rng.normal(size=(15, 2)), rng.normal(size=(6, 2))
    scales, noise = np.array([0.8, 1.3]), [0.05, 0.2]
    gp = GaussianProcess(rho=1.5, lengthscales=scales, noise_var=noise).fit(x, y)
    gram = dense_kernel(x, x, 1.5, scales)
    cross = dense_kernel(query, x, 1.5, scales)
    for k in range(2):
        expected = cross @ np.linalg.solve(gram + noise[k] * np.eye(15), y[:, k])  # k(x)^T (K + s^2 I)^-1 y
        np.testing.assert_allclose(gp.predict(query)[:, k], expected, rtol=1e-9, atol=1e-12)


def test_leave_one_out_means_equal_refits() -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(12, 2)), rng.normal(size=(12, 1))
    gp = GaussianProcess(noise_var=[0.1]).fit(x, y)
    for i in range(12):
        keep = np.arange(12) != i
        refit = GaussianProcess(noise_var=[0.1]).fit(x[keep], y[keep])
        np.testing.assert_allclose(gp.loo_mean[i, 0], refit.predict(x[i : i + 1])[0, 0], rtol=1e-8, atol=1e-10)


def test_fitted_noise_maximises_the_marginal_likelihood() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(-2, 2, size=(40, 2))
    y = np.sin(x[:, 0]) + 0.3 * rng.standard_normal(40)
    gram = squared_exponential(x, x, 1.0, np.ones(2))
    eigenvalues, vectors = np.linalg.eigh(gram)
    fitted = fit_noise_variance(np.maximum(eigenvalues, 0), vectors.T @ y, y)

    def log_ml(noise_var: float) -> float:
        covariance = gram + noise_var * np.eye(40)
        return -0.5 * y @ np.linalg.solve(covariance, y) - 0.5 * np.linalg.slogdet(covariance)[1]

    grid = np.exp(np.linspace(np.log(1e-3), np.log(2.0), 400))
    best = grid[np.argmax([log_ml(v) for v in grid])]
    assert abs(np.log(fitted) - np.log(best)) < 2 * np.diff(np.log(grid))[0]  # within the grid's resolution
    assert log_ml(fitted) >= max(log_ml(v) for v in grid) - 1e-9


def test_marginal_likelihood_gradient_matches_finite_differences() -> None:
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(20, 2)), rng.normal(size=20)
    params = np.log([1.3, 0.7, 1.9, 0.4])  # log rho, log lengthscales, log noise std
    value, gradient = negative_log_marginal_likelihood(params, x, y, None)
    step = 1e-6
    for i in range(params.size):
        shifted = params.copy()
        shifted[i] += step
        numeric = (negative_log_marginal_likelihood(shifted, x, y, None)[0] - value) / step
        assert numeric == pytest.approx(gradient[i], rel=1e-4, abs=1e-5)


def test_hyperparameter_fit_finds_the_lengthscale() -> None:
    # y = sin(x / 2) with small noise: the fitted length-scale must be of order 2, far from a wrong start of 0.1.
    rng = np.random.default_rng(5)
    x = rng.uniform(-6, 6, size=(80, 1))
    y = np.sin(x[:, 0] / 2.0)[:, None] + 0.05 * rng.standard_normal((80, 1))
    gp = GaussianProcess(rho=1.0, lengthscales=0.1, fit_hyperparameters=True).fit(x, y)
    (fitted,) = gp.parameters
    assert 0.8 < fitted.lengthscales[0] < 5.0
    assert np.sqrt(fitted.noise_var) == pytest.approx(0.05, rel=0.3)  # s.e. of a std from 80 residuals: ~8 %


# -- estimated likelihoods have the exact models' form ----------------------------------------------------------------


def test_gaussian_likelihood_with_the_true_mean_is_the_exact_lqg_density() -> None:
    context = context_of(LQG, A=1.1)
    likelihood = GaussianLikelihood()
    likelihood.bind(context.observation_space, context.action_space, None)
    likelihood.noise_std = np.array([0.3])
    model = gym.make(LQG, A=1.1).unwrapped.transition_model
    obs = np.array([[0.5], [9.5], [-9.8], [3.0]])
    actions = np.array([[0.2], [3.0], [-2.0], [30.0]])  # the last one is clipped to 8 by the dynamics
    next_obs = np.array([[0.7], [10.0], [-10.0], [9.9]])  # two observations at the bounds: atoms
    mean = model.unclipped_mean(obs, actions) - obs  # the change of the state
    np.testing.assert_allclose(likelihood.log_prob(obs, actions, next_obs, mean), model.log_prob(obs, actions, next_obs))


def test_gaussian_likelihood_on_cartpole_models_the_velocities_only() -> None:
    context = context_of(CARTPOLE)
    likelihood = GaussianLikelihood()
    likelihood.bind(context.observation_space, context.action_space, context.stochastic_coordinates)
    assert likelihood.coordinates.tolist() == [1, 3] and likelihood.deterministic.tolist() == [0, 2]
    likelihood.noise_std = np.array([0.05, 0.05])
    obs, actions, next_obs, model = transitions(CARTPOLE, 50, seed=0)
    mean = model.deterministic_next(obs, actions)[:, [1, 3]] - obs[:, [1, 3]]
    np.testing.assert_allclose(likelihood.log_prob(obs, actions, next_obs, mean), model.log_prob(obs, actions, next_obs))


def test_minigolf_likelihood_is_the_exact_density_without_truncation() -> None:
    context = context_of(MINIGOLF)
    likelihood = MinigolfLikelihood()
    likelihood.bind(context.observation_space, context.action_space, context.stochastic_coordinates)
    likelihood.noise_std = np.array([0.3])
    obs, actions, next_obs, model = transitions(MINIGOLF, 200, seed=1)
    gain = model.putter_length / np.sqrt(2.0 * model.deceleration)  # sqrt(x - x') / a = gain (1 + eps)
    mean = np.full((200, 1), gain)
    log_z = math.log(erf(1.0 / (0.3 * math.sqrt(2.0))))  # the exact density's truncation constant
    np.testing.assert_allclose(
        likelihood.log_prob(obs, actions, next_obs, mean) - log_z, model.log_prob(obs, actions, next_obs)
    )


# -- fits on data of the envs -----------------------------------------------------------------------------------------


def test_gp_predictions_approach_the_true_lqg_dynamics() -> None:
    context = context_of(LQG)
    settings = GPSettings(fit_hyperparameters=True)
    likelihood = settings.make_likelihood(context)
    test_obs, test_actions, _, model = transitions(LQG, 400, seed=99)
    truth = model.unclipped_mean(test_obs, test_actions) - test_obs
    pool = transitions(LQG, 400, seed=1)  # nested training sets: the first 25, 100, 400 of one random sample
    errors = []
    for size in (25, 100, 400):
        obs, actions, next_obs = (a[:size] for a in pool[:3])
        kernel = fit_kernel(obs, actions, next_obs, likelihood, settings, context)
        gp_model = fit_gp_model(obs, actions, next_obs, likelihood, settings, context, kernel)
        errors.append(float(np.sqrt(np.mean((gp_model.predict_targets(test_obs, test_actions) - truth) ** 2))))
    # The GP mean's error shrinks with the data, to a small fraction of the noise std 0.3.
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.05


@pytest.mark.parametrize(
    ("env_id", "true_std", "kwargs"),
    [
        (LQG, 0.3, {"lengthscales": [3.0, 3.0]}),
        (CARTPOLE, 0.05, {}),
        (MINIGOLF, 0.3, {"lengthscales": [5.0, 2.0]}),
    ],
)
def test_fitted_noise_approaches_the_true_noise(env_id: str, true_std: float, kwargs: dict) -> None:
    context = context_of(env_id)
    settings = GPSettings(**kwargs)
    likelihood = settings.make_likelihood(context)
    obs, actions, next_obs, _ = transitions(env_id, 800, seed=800)
    fitted = fit_gp_model(obs, actions, next_obs, likelihood, settings, context)
    # With 800 transitions a noise std is estimated to ~ std / sqrt(2 * 800) = 2.5 % (3 s.e. = 7.5 %); with 30 the
    # cart-pole GP still absorbs half the noise into its mean (0.026 instead of 0.05).
    np.testing.assert_allclose(fitted.noise_std, true_std, rtol=0.075)


def test_gp_sample_follows_the_declared_structure() -> None:
    # Cart-pole: positions are regressed noise-free for simulation; velocities get the fitted noise.
    context = context_of(CARTPOLE)
    settings = GPSettings()
    likelihood = settings.make_likelihood(context)
    obs, actions, next_obs, model = transitions(CARTPOLE, 300, seed=7)
    fitted = fit_gp_model(obs, actions, next_obs, likelihood, settings, context)
    rng = np.random.default_rng(0)
    draws = np.stack([fitted.sample(obs[:5], actions[:5], rng) for _ in range(400)])
    truth = model.deterministic_next(obs[:5], actions[:5])
    np.testing.assert_allclose(draws[:, :, [0, 2]].std(axis=0), 0.0, atol=1e-12)  # deterministic coordinates
    np.testing.assert_allclose(draws[:, :, [0, 2]].mean(axis=0), truth[:, [0, 2]], atol=2e-3)
    # the velocities' spread is the fitted noise: the std of 400 Gaussian draws has a relative s.e. of 1/sqrt(800)
    np.testing.assert_allclose(
        draws[:, :, [1, 3]].std(axis=0, ddof=1), np.broadcast_to(fitted.noise_std, (5, 2)), rtol=4.0 / np.sqrt(800)
    )


def test_bad_structures_are_refused() -> None:
    with pytest.raises(ValueError, match="stochastic_coordinates"):
        GaussianLikelihood().bind(spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (1,)), (0, 5))
    with pytest.raises(ValueError, match="positive strength"):
        MinigolfLikelihood().bind(spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)), None)
    with pytest.raises(ValueError, match="noise_std has 3 values"):
        GaussianLikelihood(noise_std=[0.1, 0.2, 0.3]).bind(spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)), None)
