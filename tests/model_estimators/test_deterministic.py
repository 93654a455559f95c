"""
Deterministic dynamics: the Gaussian pseudo-likelihood (formula, detection, one scale per run, one warning), and
MISGPOMDP on deterministic envs (gymnasium's Pendulum-v1 and MountainCarContinuous-v0, the noiseless cart-pole and
LQG) with estimated and exact models.
"""

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.models import GaussianLikelihood, GPSettings
from sb3_mistransfer.models.base import ModelContext
from sb3_mistransfer.models.gp import fit_gp_model
from sb3_mistransfer.models.pseudo_likelihood import (
    NEAR_DETERMINISTIC_RATIO,
    DeterministicDynamicsWarning,
    DeterministicModelDensity,
    PseudoLikelihood,
    change_scale,
    density_of,
)

LQG, CARTPOLE = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0"
GP_LQG = {"rho": 3.0, "lengthscales": [5.0, 5.0]}


def _context(obs_dim: int, pseudo: PseudoLikelihood | None, action_dim: int = 1) -> ModelContext:
    return ModelContext(
        env_id="test",
        task={},
        observation_space=spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64),
        action_space=spaces.Box(-1.0, 1.0, (action_dim,), np.float64),
        horizon=10,
        gamma=1.0,
        rng=np.random.default_rng(0),
        pseudo_likelihood=pseudo,
    )


def _linear_transitions(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, (n, 2))
    actions = rng.uniform(-1.0, 1.0, (n, 1))
    next_obs = obs + 0.3 * np.concatenate([obs[:, 1:] + actions, -obs[:, :1]], axis=1)
    return obs, actions, next_obs + noise * rng.standard_normal(next_obs.shape)


# -- the pseudo-likelihood itself -------------------------------------------------------------------------------


def test_change_scale_is_the_standard_deviation_of_the_one_step_change() -> None:
    obs, _, next_obs = _linear_transitions(50, 0.0)
    expected = np.sqrt(np.mean((next_obs - obs - (next_obs - obs).mean(axis=0)) ** 2, axis=0))
    np.testing.assert_allclose(change_scale(obs, next_obs), expected, rtol=1e-12)
    # A coordinate that never changes gets a tiny positive scale (it cancels in every ratio), never 0.
    frozen = next_obs.copy()
    frozen[:, 0] = obs[:, 0]
    scale = change_scale(obs, frozen)
    assert 0.0 < scale[0] <= 1e-6 * max(1.0, float(np.abs(frozen[:, 0]).max()))


def test_exact_deterministic_model_density_is_the_documented_gaussian() -> None:
    model = gym.make(LQG, A=0.9, B=1.1, noise_std=0.0).unwrapped.transition_model
    pseudo = PseudoLikelihood("auto", obs_dim=1)
    density = density_of(model, pseudo, "the exact target model")
    assert isinstance(density, DeterministicModelDensity)
    rng = np.random.default_rng(1)
    obs, actions = rng.uniform(-5, 5, (40, 1)), rng.normal(size=(40, 1))
    next_obs = model.sample(obs, actions, rng) + rng.normal(scale=0.2, size=(40, 1))
    with pytest.warns(DeterministicDynamicsWarning, match="pseudo_likelihood_std"):
        values = density.log_prob(obs, actions, next_obs)
    sigma = float(np.std(next_obs - obs))  # the scale is chosen on the first transitions evaluated
    assert pseudo.scale is not None and pseudo.scale[0] == pytest.approx(sigma, rel=1e-12)
    mean = np.clip(0.9 * obs[:, 0] + 1.1 * np.clip(actions[:, 0], -8, 8), -10, 10)
    by_hand = -0.5 * ((next_obs[:, 0] - mean) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    np.testing.assert_allclose(values, by_hand, rtol=1e-12, atol=1e-12)
    # Later evaluations keep that scale; no second warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeterministicDynamicsWarning)
        np.testing.assert_allclose(density.log_prob(obs[:5], actions[:5], next_obs[:5]), by_hand[:5], rtol=1e-12)


def test_cartpole_pseudo_likelihood_is_over_the_velocities() -> None:
    """The positions of the cart-pole are the same function of the state in every task: they cancel."""
    model = gym.make(CARTPOLE, noise_std=0.0).unwrapped.transition_model
    pseudo = PseudoLikelihood(0.5, obs_dim=4)
    density = density_of(model, pseudo, "cart-pole")
    rng = np.random.default_rng(0)
    obs, actions = rng.uniform(-0.1, 0.1, (30, 4)), rng.normal(size=(30, 1))
    next_obs = model.mean(obs, actions) + rng.normal(scale=0.1, size=(30, 4))
    with pytest.warns(DeterministicDynamicsWarning):
        values = density.log_prob(obs, actions, next_obs)
    residual = (next_obs - model.mean(obs, actions))[:, [1, 3]] / 0.5
    by_hand = np.sum(-0.5 * residual**2 - math.log(0.5) - 0.5 * math.log(2 * math.pi), axis=1)
    np.testing.assert_allclose(values, by_hand, rtol=1e-12)


def test_a_deterministic_exact_model_is_refused_when_the_pseudo_likelihood_is_off() -> None:
    model = gym.make(LQG, noise_std=0.0).unwrapped.transition_model
    with pytest.raises(ValueError, match=r"deterministic.*pseudo_likelihood_std"):
        density_of(model, PseudoLikelihood(None, obs_dim=1), "the exact target model")
    noisy = gym.make(LQG).unwrapped.transition_model
    assert density_of(noisy, PseudoLikelihood(None, obs_dim=1), "x") is noisy


@pytest.mark.parametrize("bad", ["manual", 0.0, -1.0, [0.1, float("nan")], [], True, [[0.1]]])
def test_bad_pseudo_likelihood_std_is_refused(bad: Any) -> None:
    with pytest.raises(ValueError, match="pseudo_likelihood_std"):
        MISGPOMDP(LQG, pseudo_likelihood_std=bad)


def test_scale_of_the_wrong_size_is_refused() -> None:
    with pytest.raises(ValueError, match="3 values but the observation has 1"):
        PseudoLikelihood([0.1, 0.2, 0.3], obs_dim=1)


# -- detection in estimated models ------------------------------------------------------------------------------


def _fit(noise: float, pseudo: PseudoLikelihood | None) -> Any:
    obs, actions, next_obs = _linear_transitions(120, noise)
    context = _context(2, pseudo)
    settings = GPSettings(lengthscales=1.0)
    return fit_gp_model(obs, actions, next_obs, settings.make_likelihood(context), settings, context), (obs, next_obs)


def test_estimated_model_of_deterministic_transitions_uses_the_run_scale() -> None:
    pseudo = PseudoLikelihood("auto", obs_dim=2)
    with pytest.warns(DeterministicDynamicsWarning, match=r"coordinates \[0, 1\]"):
        model, (obs, next_obs) = _fit(0.0, pseudo)
    np.testing.assert_allclose(model.noise_std, change_scale(obs, next_obs), rtol=1e-12)
    # The density is the Gaussian of the GP mean with that std.
    mean = obs + model.predict_targets(obs, np.zeros((len(obs), 1)))
    sigma = model.noise_std
    by_hand = np.sum(-0.5 * ((next_obs - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * math.log(2 * math.pi), axis=1)
    np.testing.assert_allclose(model.log_prob(obs, np.zeros((len(obs), 1)), next_obs), by_hand, rtol=1e-10)


def test_every_later_model_of_the_run_is_at_least_as_wide() -> None:
    """Once the run is deterministic, a model that happens to fit better must not be narrower than the others."""
    pseudo = PseudoLikelihood("auto", obs_dim=2)
    with pytest.warns(DeterministicDynamicsWarning):
        _fit(0.0, pseudo)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeterministicDynamicsWarning)  # one warning per run
        second, _ = _fit(1e-9, pseudo)
        noisy, _ = _fit(0.5, pseudo)
    np.testing.assert_array_equal(second.noise_std, pseudo.scale)
    assert np.all(noisy.noise_std >= pseudo.scale) and np.all(noisy.noise_std > 0.3)  # real noise is kept


def test_noisy_transitions_are_not_touched() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeterministicDynamicsWarning)
        pseudo = PseudoLikelihood("auto", obs_dim=2)
        model, (obs, next_obs) = _fit(0.05, pseudo)
    assert not pseudo.active
    spread = np.std(next_obs - obs, axis=0)
    assert np.all(model.noise_std > NEAR_DETERMINISTIC_RATIO * spread)
    np.testing.assert_allclose(model.noise_std, 0.05, rtol=0.3)  # the fitted noise, within its sampling error


def test_a_given_scale_is_used_and_none_keeps_the_fitted_noise() -> None:
    pseudo = PseudoLikelihood([0.2, 0.3], obs_dim=2)
    with pytest.warns(DeterministicDynamicsWarning, match="pseudo_likelihood_std"):
        model, _ = _fit(0.0, pseudo)
    np.testing.assert_array_equal(model.noise_std, [0.2, 0.3])
    off, (obs, next_obs) = _fit(0.0, PseudoLikelihood(None, obs_dim=2))
    assert np.all(off.noise_std < NEAR_DETERMINISTIC_RATIO * np.std(next_obs - obs, axis=0))
    fixed = GaussianLikelihood(noise_std=0.7)
    context = _context(2, PseudoLikelihood("auto", obs_dim=2))
    fixed.bind(context.observation_space, context.action_space, None, context.pseudo_likelihood)
    obs, actions, next_obs = _linear_transitions(60, 0.0)
    model = fit_gp_model(obs, actions, next_obs, fixed, GPSettings(noise_std=0.7), context)
    np.testing.assert_array_equal(model.noise_std, [0.7, 0.7])  # a fixed noise is the user's choice


# -- MISGPOMDP on deterministic envs ----------------------------------------------------------------------------


class IterationLimit(BaseCallback):
    """Stop ``learn`` after ``n`` gradient steps, recording the ESS and the parameters after each."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n
        self.ess: list[float] = []
        self.thetas: list[np.ndarray] = []

    def _on_rollout_start(self) -> None:
        model: Any = self.model
        if model._n_updates > len(self.ess):
            self.ess.append(float(model.last_ess))
            self.thetas.append(model.get_policy_params())

    def _on_step(self) -> bool:
        return self.model._n_updates < self.n  # type: ignore[attr-defined]

    def _on_training_end(self) -> None:
        self._on_rollout_start()


DETERMINISTIC_ENVS: dict[str, tuple[str, dict[str, Any], list[dict[str, Any]], list[list[float]]]] = {
    "pendulum": ("Pendulum-v1", {}, [{"g": 8.0}, {"g": 12.0}], [[0.0, -2.0, -0.5], [0.0, -5.0, -1.0]]),
    "mountain-car": (
        "MountainCarContinuous-v0",
        {},
        [{"goal_velocity": 0.02}, {"goal_velocity": 0.05}],
        [[0.0, 10.0], [0.5, 20.0]],
    ),
    "cartpole": (
        CARTPOLE,
        {"noise_std": 0.0},
        [{"masscart": 0.9, "length": 0.4, "noise_std": 0.0}, {"masscart": 1.1, "length": 0.6, "noise_std": 0.0}],
        [[0.0, 0.0, 1.0, 0.1], [0.5, 0.5, 2.0, 0.5]],
    ),
}


def _deterministic_run(name: str, model_estimator: str, estimator: str, iterations: int) -> tuple[MISGPOMDP, IterationLimit]:
    env_id, target_kwargs, tasks, gains = DETERMINISTIC_ENVS[name]
    sources = collect_dataset(env_id, tasks=tasks, policy_params=gains, episodes_per_pair=5, seed=0)
    limit = IterationLimit(iterations)
    with pytest.warns(DeterministicDynamicsWarning):  # at construction (source models) or during learning
        model = MISGPOMDP(
            gym.make(env_id, **target_kwargs),
            sources=sources,
            estimator=estimator,
            model_estimator=model_estimator,
            source_models="known" if model_estimator == "ideal" else "estimated",
            optimizer="adam",
            learning_rate=0.05,
            n_min=5,
            seed=0,
        )
        model.learn(10**8, callback=limit)
    return model, limit


def _check_finite_run(model: MISGPOMDP, limit: IterationLimit, iterations: int) -> None:
    assert model._n_updates == iterations
    assert np.all(np.isfinite(np.array(limit.thetas)))
    assert model.last_weights is not None and np.all(np.isfinite(model.last_weights))
    assert min(limit.ess) >= model.n_min, limit.ess
    assert model.pseudo_likelihood_scale is not None


@pytest.mark.parametrize(("name", "model_estimator"), [("pendulum", "gp"), ("cartpole", "ideal")])
def test_deterministic_envs_run_finite(name: str, model_estimator: str) -> None:
    model, limit = _deterministic_run(name, model_estimator, "PD-MIS", 6)
    _check_finite_run(model, limit, 6)


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["PD-MIS", "PDCV"])
@pytest.mark.parametrize("model_estimator", ["gp", "rkhs"])
@pytest.mark.parametrize("name", sorted(DETERMINISTIC_ENVS))
def test_deterministic_envs_run_40_iterations(name: str, model_estimator: str, estimator: str) -> None:
    model, limit = _deterministic_run(name, model_estimator, estimator, 40)
    _check_finite_run(model, limit, 40)


def test_without_the_pseudo_likelihood_the_overflow_names_the_parameter() -> None:
    env_id, _, tasks, gains = DETERMINISTIC_ENVS["pendulum"]
    sources = collect_dataset(env_id, tasks=tasks, policy_params=gains, episodes_per_pair=3, seed=0)
    model = MISGPOMDP(
        env_id, sources=sources, estimator="PD-MIS", model_estimator="gp", source_models="estimated",
        pseudo_likelihood_std=None, seed=0,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"overflow.*deterministic.*pseudo_likelihood_std"):
        model.learn(1000)


def test_sample_reuse_on_a_deterministic_exact_env_needs_no_density() -> None:
    """Without other tasks every component shares the deterministic target dynamics: the model cancels exactly."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeterministicDynamicsWarning)
        model = MISGPOMDP(gym.make(LQG, noise_std=0.0), estimator="PDCV", seed=0)
        model.learn(400)
    assert model.pseudo_likelihood_scale is None
    assert np.all(np.isfinite(model.estimate_gradient()))


def _lqg_deterministic_data() -> TrajectoryDataset:
    sources = collect_dataset(LQG, [{"A": 0.9, "B": 1.1, "noise_std": 0.0}], [[-0.2], [-0.4]], episodes_per_pair=10, seed=0)
    with pytest.warns(DeterministicDynamicsWarning):
        model = MISGPOMDP(
            gym.make(LQG, noise_std=0.0), sources=sources, estimator="PD-MIS", learning_rate=0.0,
            adaptive_batch=False, batch_episodes=10, policy_kwargs={"theta_init": [-0.3]}, seed=0,
        )  # fmt: skip
        model.learn(4 * 10 * 20)
    return model.dataset()


@pytest.mark.parametrize("model_estimator", ["gp", "rkhs"])
def test_estimated_deterministic_lqg_gives_the_exact_pseudo_likelihood_gradient(model_estimator: str) -> None:
    """
    On the deterministic LQG (linear dynamics a GP fits almost exactly) the estimated target model with the run's
    pseudo-likelihood gives the gradient of the exact deterministic model under the same pseudo-likelihood (the
    source models are the same exact ones in both runs, and the pseudo-likelihood scale is set by the first data).
    """
    data = _lqg_deterministic_data()
    gradients = {}
    for name in ("ideal", model_estimator):
        kwargs = {} if name == "ideal" else {"model_estimator_kwargs": GP_LQG}
        model = MISGPOMDP(
            gym.make(LQG, noise_std=0.0), sources=data, estimator="PD-MIS", model_estimator=name,
            policy_kwargs={"theta_init": [-0.3]}, seed=0, **kwargs,
        )  # fmt: skip
        gradients[name] = model.estimate_gradient()
        assert model.pseudo_likelihood_scale is not None
    # Measured: gp within 2e-4 and rkhs within 2e-3 of the exact model (before the pseudo-likelihood: -2475 and
    # -9.6 against each other on such data).
    np.testing.assert_allclose(gradients[model_estimator], gradients["ideal"], rtol=5e-3)


def test_the_scale_is_saved_and_restored(tmp_path: Any) -> None:
    model, _ = _deterministic_run("cartpole", "ideal", "PD-MIS", 3)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(
        tmp_path / "agent.zip", env=gym.make(CARTPOLE, noise_std=0.0), sources=TrajectoryDataset.load(tmp_path / "data.npz")
    )
    assert loaded.pseudo_likelihood_scale == model.pseudo_likelihood_scale
    np.testing.assert_allclose(loaded.estimate_gradient(), model.estimate_gradient(), rtol=1e-10)
