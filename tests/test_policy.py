"""LinearPolicy (SB3 policy) and its numpy density family: predict, save/load, ascent steps, densities, scores."""

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy.stats import norm

from sb3_mistransfer.common.distributions import (
    PAPER_LOG_STD,
    FeatureMap,
    GaussianDensity,
    density_family,
    linear_density,
)
from sb3_mistransfer.mis_gpomdp.policies import LinearPolicy

OBS_SPACE = spaces.Box(-10.0, 10.0, (2,), np.float64)
ACTION_SPACE = spaces.Box(-8.0, 8.0, (2,), np.float32)


def constant(value: float) -> Any:
    return lambda _progress: value


def make_policy(features: str = "identity", learn_log_std: bool = False, **kwargs: Any) -> LinearPolicy:
    return LinearPolicy(OBS_SPACE, ACTION_SPACE, constant(0.1), features=features, learn_log_std=learn_log_std, **kwargs)


def phi(policy: LinearPolicy, obs: np.ndarray) -> np.ndarray:
    """Features by hand: optional 1, then (s / scale)^p for p = 1..degree, power-major."""
    scaled = np.atleast_2d(obs) / policy.scale
    degree = 1 if policy.features == "identity" else policy.degree
    columns = [np.ones((scaled.shape[0], 1))] if policy.bias else []
    columns += [scaled**p for p in range(1, degree + 1)]
    return np.concatenate(columns, axis=1)


CONFIGS = {
    "identity": {"features": "identity"},
    "identity_bias": {"features": "identity", "bias": True},
    "polynomial": {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True},
}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_deterministic_prediction_is_the_linear_mean(name: str, dtype: type) -> None:
    action_space = spaces.Box(-8.0, 8.0, (2,), dtype)
    policy = LinearPolicy(OBS_SPACE, action_space, constant(0.1), **CONFIGS[name])
    rng = np.random.default_rng(0)
    n_features = policy.feature_map.n_features
    theta = rng.uniform(-0.5, 0.5, size=2 * n_features)
    policy.set_params(theta)
    obs = rng.uniform(-3.0, 3.0, size=(6, 2))
    actions, _ = policy.predict(obs, deterministic=True)
    assert actions.shape == (6, 2)
    # SB3's contract: actions of the action space's dtype, inside the space (float32 rounding of the float64 mean)
    assert actions.dtype == dtype
    assert all(action_space.contains(a) for a in actions)
    tolerance = 1e-12 if dtype == np.float64 else 1e-6
    expected = phi(policy, obs) @ theta.reshape(2, n_features).T
    np.testing.assert_allclose(actions, expected, rtol=tolerance, atol=tolerance)
    single, _ = policy.predict(obs[0], deterministic=True)
    assert single.shape == (2,) and single.dtype == dtype
    np.testing.assert_allclose(single, expected[0], rtol=tolerance, atol=tolerance)
    np.testing.assert_allclose(policy.density_family().mean(theta, obs), expected, rtol=1e-12, atol=1e-12)


def test_stochastic_prediction_has_the_policy_std() -> None:
    policy = make_policy(theta_init=[0.3, -0.2, 0.1, 0.4], log_std_init=[math.log(0.5), math.log(0.2)])
    th.manual_seed(0)
    obs = np.tile([[1.0, 2.0]], (20000, 1))
    actions, _ = policy.predict(obs, deterministic=False)
    mean = np.array([0.3 - 0.4, 0.1 + 0.8])
    std = np.array([0.5, 0.2])
    # 20000 samples: standard error of the mean std/141, of the std about std/200.
    np.testing.assert_allclose(actions.mean(axis=0), mean, atol=4 * std.max() / math.sqrt(20000))
    np.testing.assert_allclose(actions.std(axis=0), std, rtol=4 / math.sqrt(2 * 20000))


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("learn_log_std", [False, True])
def test_policy_save_load_round_trip(tmp_path: Path, name: str, learn_log_std: bool) -> None:
    policy = make_policy(learn_log_std=learn_log_std, log_std_init=-0.7, **CONFIGS[name])
    n_params = 2 * policy.feature_map.n_features
    theta = np.linspace(-0.4, 0.6, n_params)
    policy.set_params(theta)
    if learn_log_std:
        with th.no_grad():
            policy.log_std.copy_(th.tensor([-0.3, -1.1], dtype=th.float64))
    path = tmp_path / "policy.pt"
    policy.save(str(path))
    loaded = LinearPolicy.load(str(path))
    assert isinstance(loaded, LinearPolicy)
    np.testing.assert_array_equal(loaded.get_params(), theta)
    np.testing.assert_array_equal(loaded.get_log_std(), policy.get_log_std())
    assert loaded.learn_log_std is learn_log_std
    assert loaded.feature_map.config() == policy.feature_map.config()
    assert isinstance(loaded.log_std, th.nn.Parameter) is learn_log_std
    assert sum(p.numel() for p in loaded.parameters()) == n_params + (2 if learn_log_std else 0)
    obs = np.array([[1.5, -2.0], [0.3, 0.7]])
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0])
    a = np.array([[0.1, -0.2], [0.5, 0.0]])
    np.testing.assert_array_equal(
        loaded.density_family().log_prob(theta, obs, a), policy.density_family().log_prob(theta, obs, a)
    )


@pytest.mark.parametrize("learn_log_std", [False, True])
def test_set_gradient_gives_an_ascent_step_with_sgd(learn_log_std: bool) -> None:
    policy = make_policy(learn_log_std=learn_log_std, theta_init=[0.1, 0.2, 0.3, 0.4])
    theta0, log_std0 = policy.get_params(), policy.get_log_std()
    n = policy.density_family().n_gradient
    assert n == 4 + (2 if learn_log_std else 0)
    gradient = np.arange(1.0, n + 1.0)
    policy.optimizer.zero_grad()
    policy.set_gradient(gradient)
    policy.optimizer.step()
    np.testing.assert_allclose(policy.get_params(), theta0 + 0.1 * gradient[:4], rtol=1e-14)
    expected_log_std = log_std0 + 0.1 * gradient[4:] if learn_log_std else log_std0
    np.testing.assert_allclose(policy.get_log_std(), expected_log_std, rtol=1e-14)


def test_fixed_std_is_not_optimised() -> None:
    policy = make_policy(learn_log_std=False)
    assert all(p is not policy.log_std for p in policy.parameters())
    np.testing.assert_allclose(policy.get_log_std(), [PAPER_LOG_STD] * 2)
    assert math.exp(2 * PAPER_LOG_STD) == pytest.approx(0.1)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("learn_log_std", [False, True])
def test_density_family_log_prob_and_score(name: str, learn_log_std: bool) -> None:
    policy = make_policy(learn_log_std=learn_log_std, log_std_init=[-0.5, -1.2], **CONFIGS[name])
    family = policy.density_family()
    rng = np.random.default_rng(1)
    n_features = family.output_map.feature_map.n_features
    theta = rng.uniform(-0.5, 0.5, size=2 * n_features)
    obs = rng.uniform(-3.0, 3.0, size=(5, 2))
    actions = rng.normal(size=(5, 2))
    mean = phi(policy, obs) @ theta.reshape(2, n_features).T
    std = np.exp([-0.5, -1.2])
    expected = norm.logpdf(actions, mean, std).sum(axis=1)
    np.testing.assert_allclose(family.log_prob(theta, obs, actions), expected, rtol=1e-12)

    score = family.score(theta, obs, actions)
    assert score.shape == (5, family.n_gradient)
    h = 1e-6
    for k in range(theta.shape[0]):
        step = np.zeros_like(theta)
        step[k] = h
        fd = (family.log_prob(theta + step, obs, actions) - family.log_prob(theta - step, obs, actions)) / (2 * h)
        np.testing.assert_allclose(score[:, k], fd, rtol=1e-6, atol=1e-6)
    if learn_log_std:
        for k in range(2):
            step = np.zeros(2)
            step[k] = h

            def at(log_std: np.ndarray) -> np.ndarray:
                return GaussianDensity(family.output_map, log_std).log_prob(theta, obs, actions)

            fd = (at(family.log_std + step) - at(family.log_std - step)) / (2 * h)
            np.testing.assert_allclose(score[:, theta.shape[0] + k], fd, rtol=1e-6, atol=1e-6)


def test_family_sampling_and_kwargs_round_trip() -> None:
    family = linear_density({"features": "polynomial", "degree": 2, "scale": 3.0, "log_std_init": -1.0}, 1, 1)
    assert family.n_params == 2
    rebuilt = density_family("LinearPolicy", family.kwargs(), 1, 1)
    obs, actions = np.array([[0.5], [-2.0]]), np.array([[0.1], [1.0]])
    theta = np.array([0.3, -0.2])
    np.testing.assert_array_equal(rebuilt.log_prob(theta, obs, actions), family.log_prob(theta, obs, actions))
    samples = family.sample(theta, np.full((40000, 1), 1.5), np.random.default_rng(2))
    mean = 0.3 * 0.5 - 0.2 * 0.25
    assert abs(samples.mean() - mean) < 4 * math.exp(-1.0) / math.sqrt(40000)


def test_feature_maps() -> None:
    minigolf = FeatureMap("polynomial", obs_dim=1, degree=3, scale=20.0, bias=True)
    np.testing.assert_allclose(minigolf(np.array([[10.0]])), [[1.0, 0.5, 0.25, 0.125]])
    two_d = FeatureMap("polynomial", obs_dim=2, degree=2)
    np.testing.assert_allclose(two_d(np.array([[2.0, 3.0]])), [[2.0, 3.0, 4.0, 9.0]])  # power-major
    assert FeatureMap("identity", obs_dim=3, degree=5).n_features == 3
    with pytest.raises(ValueError, match="unknown features"):
        FeatureMap("rbf", obs_dim=1)
    with pytest.raises(ValueError, match="degree"):
        FeatureMap("polynomial", obs_dim=1, degree=0)
    with pytest.raises(ValueError, match="scale"):
        FeatureMap("identity", obs_dim=1, scale=0.0)


def test_policy_validation() -> None:
    with pytest.raises(ValueError, match="theta_init"):
        make_policy(theta_init=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="log_std_init"):
        make_policy(log_std_init=float("nan"))
    with pytest.raises(ValueError, match="gSDE"):
        LinearPolicy(OBS_SPACE, ACTION_SPACE, constant(0.1), use_sde=True)
    with pytest.raises(ValueError, match="Box"):
        LinearPolicy(spaces.Discrete(3), ACTION_SPACE, constant(0.1))
    with pytest.raises(ValueError, match="Box or a Discrete"):
        LinearPolicy(OBS_SPACE, spaces.MultiBinary(3), constant(0.1))
    policy = make_policy()
    with pytest.raises(ValueError, match="4 finite policy parameters"):
        policy.set_params([1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        policy.set_params([1.0, 2.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="has 4 parameters"):
        policy.density_family().log_prob(np.zeros(3), np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="unknown LinearPolicy policy_kwargs"):
        linear_density({"hidden": 3}, 1, 1)
    with pytest.raises(ValueError, match="no known density"):
        density_family("NoSuchPolicy", None, 1, 1)
