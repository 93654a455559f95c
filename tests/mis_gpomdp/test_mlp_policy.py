"""
``MlpPolicy`` and categorical policies: SB3's contracts (predict like PPO, save/load, set_env, callbacks) and every
estimator against a dense reference built here on small networks (per-sample torch autograd scores, explicit
log-density sums, the pure estimator functions), to 1e-10; the surrogate form against the dense one (exact
estimators) and against its own explicit formula (reduced ones).
"""

from itertools import pairwise
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.monitor import Monitor

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.distributions import PAPER_LOG_STD
from sb3_mistransfer.estimators import (
    cv_gradient,
    gpomdp_gradient,
    pdcv_gradient,
    per_decision_gradient,
    reinforce_gradient,
    trajectory_gradient,
)
from sb3_mistransfer.estimators.surrogates import per_decision_coefficients, scalar_baselines, trajectory_coefficients

CARTPOLE = "mistransfer/ContinuousCartPole-v0"
DISCRETE = "mistransfer/DiscreteCartPole-v0"
SMALL = {"net_arch": [5, 3]}
ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")


def n_mlp_params(obs_dim: int, n_outputs: int, net_arch: list[int]) -> int:
    widths = [obs_dim, *net_arch, n_outputs]
    return sum(a * b + b for a, b in pairwise(widths))


@pytest.fixture(scope="module", params=[CARTPOLE, DISCRETE])
def env_id(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def sources_for(env_id: str, seed: int = 0) -> TrajectoryDataset:
    n_outputs = 2 if env_id == DISCRETE else 1
    rng = np.random.default_rng(seed)
    params = 0.5 * rng.standard_normal((2, n_mlp_params(4, n_outputs, SMALL["net_arch"])))
    return collect_dataset(env_id, [{"masscart": 0.8}, {}], params, 4, seed=seed, policy="MlpPolicy", policy_kwargs=SMALL)


def trained(env_id: str, estimator: str = "PDCV", policy_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> MISGPOMDP:
    model = MISGPOMDP(
        "MlpPolicy", env_id, sources=sources_for(env_id), estimator=estimator, policy_kwargs=policy_kwargs or SMALL,
        seed=0, n_min=4, batch_episodes=4, **kwargs,
    )  # fmt: skip
    model.learn(300)
    return model


# -- SB3's contracts -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("deterministic", [True, False])
def test_predict_shapes_and_dtypes_are_ppos(env_id: str, deterministic: bool) -> None:
    env = gym.make(env_id)
    ours = MISGPOMDP("MlpPolicy", env, seed=0)
    ppo = PPO("MlpPolicy", env, seed=0, device="cpu")
    for obs in (env.observation_space.sample(), np.stack([env.observation_space.sample() for _ in range(5)])):
        action, state = ours.predict(obs, deterministic=deterministic)
        expected, _ = ppo.predict(obs, deterministic=deterministic)
        assert state is None
        assert action.shape == expected.shape and action.dtype == expected.dtype, (action, expected)
        assert all(env.action_space.contains(a) for a in np.reshape(action, (-1, *env.action_space.shape)))


def test_the_default_network_is_sb3s(env_id: str) -> None:
    model = MISGPOMDP("MlpPolicy", env_id, seed=0)
    n_outputs = 2 if env_id == DISCRETE else 1
    assert model.get_policy_params().shape == (n_mlp_params(4, n_outputs, [64, 64]),)
    assert model.policy.net_arch == [64, 64] and model.policy.activation == "tanh"
    assert model.policy.density_family().kwargs()["net_arch"] == [64, 64]


def test_save_load_round_trip_keeps_the_run(tmp_path: Path, env_id: str) -> None:
    model = trained(env_id, optimizer="adam", learning_rate=0.01)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=gym.make(env_id), sources=str(tmp_path / "data.npz"))
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
    assert loaded.policy.net_arch == model.policy.net_arch
    np.testing.assert_allclose(loaded.estimate_gradient(), model.estimate_gradient(), rtol=1e-10, atol=1e-12)
    obs = np.stack([gym.make(env_id).observation_space.sample() for _ in range(7)])
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded._n_updates > model._n_updates
    assert np.all(np.isfinite(loaded.get_policy_params()))


def test_set_env_same_task_keeps_the_data_other_task_rebuilds(env_id: str) -> None:
    model = trained(env_id)
    buffer = model.trajectory_buffer
    gradient = model.estimate_gradient()
    model.set_env(gym.make(env_id))
    assert model.trajectory_buffer is buffer
    np.testing.assert_allclose(model.estimate_gradient(), gradient, rtol=1e-12)
    model.set_env(gym.make(env_id, masscart=1.2))
    assert model.trajectory_buffer is not buffer and model.trajectory_buffer.n_target_components == 0
    assert np.all(np.isfinite(model.estimate_gradient()))


def test_callbacks_and_checkpoints(tmp_path: Path, env_id: str) -> None:
    model = MISGPOMDP("MlpPolicy", env_id, estimator="PD-MIS", policy_kwargs=SMALL, seed=0, n_min=3)
    evaluation = EvalCallback(Monitor(gym.make(env_id)), n_eval_episodes=2, eval_freq=100, log_path=str(tmp_path), verbose=0)
    checkpoints = CheckpointCallback(save_freq=100, save_path=str(tmp_path), name_prefix="mlp")
    model.learn(400, callback=[evaluation, checkpoints])
    steps = evaluation.evaluations_timesteps
    assert steps[:4] == [100, 200, 300, 400] and np.all(np.diff(steps) == 100)
    assert np.all(np.isfinite(np.load(tmp_path / "evaluations.npz")["results"]))
    saved = sorted(tmp_path.glob("mlp_*_steps.zip"))
    assert saved
    reloaded = MISGPOMDP.load(saved[-1])
    assert reloaded.get_policy_params().shape == model.get_policy_params().shape


def test_a_learned_std_is_part_of_the_gradient() -> None:
    model = trained(CARTPOLE, "PD-MIS", policy_kwargs={**SMALL, "learn_log_std": True})
    family = model.policy.density_family()
    assert family.n_gradient == family.n_params + 1
    gradient = model.estimate_gradient()
    assert gradient.shape == (family.n_gradient,) and gradient[-1] != 0.0
    model.dense_scores = False  # the surrogate form carries the log-std score too (PD-MIS: exactly)
    np.testing.assert_allclose(model.estimate_gradient(), gradient, rtol=1e-10, atol=1e-12)


# -- every estimator against a dense reference -----------------------------------------------------------------------


def reference_network(theta: np.ndarray, n_outputs: int) -> th.nn.Sequential:
    """The small MLP with ``theta`` laid out as documented (each layer's weight row-major, then its bias)."""
    widths = [4, *SMALL["net_arch"], n_outputs]
    layers: list[th.nn.Module] = []
    start = 0
    for k, (fan_in, fan_out) in enumerate(pairwise(widths)):
        linear = th.nn.Linear(fan_in, fan_out).double()
        linear.weight.data = th.as_tensor(theta[start : start + fan_in * fan_out].reshape(fan_out, fan_in).copy())
        start += fan_in * fan_out
        linear.bias.data = th.as_tensor(theta[start : start + fan_out].copy())
        start += fan_out
        layers += [linear, th.nn.Tanh()] if k < len(widths) - 2 else [linear]
    return th.nn.Sequential(*layers)


def reference_log_probs(theta: np.ndarray, obs: np.ndarray, actions: np.ndarray, discrete: bool) -> th.Tensor:
    """``(N,)`` log-densities of the samples under the small MLP (a torch graph, for the scores)."""
    network = reference_network(theta, 2 if discrete else 1)
    out = network(th.as_tensor(obs))
    if discrete:
        return th.log_softmax(out, dim=1).gather(1, th.as_tensor(actions).long()).squeeze(1)
    sigma = float(np.exp(PAPER_LOG_STD))
    return -0.5 * ((th.as_tensor(actions[:, 0]) - out[:, 0]) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)


def reference_scores(theta: np.ndarray, obs: np.ndarray, actions: np.ndarray, discrete: bool) -> np.ndarray:
    """``(N, d)`` per-sample scores: one autograd call per sample."""
    network = reference_network(theta, 2 if discrete else 1)
    parameters = list(network.parameters())
    scores = []
    for s, a in zip(obs, actions, strict=True):
        out = network(th.as_tensor(s)[None])[0]
        if discrete:
            value = th.log_softmax(out, dim=0)[int(a[0])]
        else:
            value = -0.5 * ((float(a[0]) - out[0]) / float(np.exp(PAPER_LOG_STD))) ** 2
        scores.append(th.cat([g.reshape(-1) for g in th.autograd.grad(value, parameters)]).numpy())
    return np.array(scores)


def dense_reference(model: MISGPOMDP, estimator: str) -> np.ndarray:
    """The estimator's gradient from quantities computed here: scores by autograd, weights from explicit sums."""
    buffer = model.trajectory_buffer
    discrete = isinstance(model.action_space, gym.spaces.Discrete)
    theta = model.get_policy_params()
    obs, actions, mask = buffer.observations, buffer.actions, buffer.mask
    n, horizon = mask.shape
    log_pi, scores = np.zeros((n, horizon)), np.zeros((n, horizon, theta.size))
    with th.no_grad():
        log_pi[mask] = reference_log_probs(theta, obs[mask], actions[mask], discrete).numpy()
    scores[mask] = reference_scores(theta, obs[mask], actions[mask], discrete)
    cumulative = np.cumsum(scores, axis=1)
    discounted = buffer.discounted_rewards(slice(0, n))
    if estimator in ("GPOMDP", "REINFORCE"):
        rows = buffer.rows_of(buffer.last_target_component())
        if estimator == "GPOMDP":
            return gpomdp_gradient(cumulative[rows], discounted[rows], "loo")
        return reinforce_gradient(cumulative[rows, -1], discounted[rows].sum(axis=1), "loo")
    # prefix log-densities of the target (current policy + target model) and of every component (its behaviour +
    # its task's model), summed explicitly over the valid steps
    target_model = np.cumsum(np.where(mask, model_log_probs(buffer, buffer.tasks[0].model), 0.0), axis=1)
    log_target = np.cumsum(log_pi, axis=1) + target_model
    log_components = []
    for component in buffer.components:
        behaviour_log_pi = np.zeros((n, horizon))
        with th.no_grad():
            behaviour_log_pi[mask] = reference_log_probs(component.meta.policy_params, obs[mask], actions[mask], discrete)
        task_model = buffer.tasks[component.task_index].model
        log_model = np.cumsum(np.where(mask, model_log_probs(buffer, task_model), 0.0), axis=1)
        log_components.append(np.cumsum(behaviour_log_pi, axis=1) + log_model)
    log_q = np.stack(log_components, axis=-1)  # (n, T, J)
    sizes = buffer.component_sizes
    own = np.take_along_axis(log_q, buffer.component[:, None, None].repeat(horizon, axis=1), axis=2)[..., 0]
    log_mixture = np.log(np.sum(sizes / n * np.exp(log_q - log_q.max(axis=-1, keepdims=True)), axis=-1))
    log_mixture += log_q.max(axis=-1)
    weights = np.exp(log_target - (own if estimator in ("IS", "PD-IS") else log_mixture))
    returns = discounted.sum(axis=1)
    if estimator in ("IS", "MIS"):
        return trajectory_gradient(weights[:, -1], cumulative[:, -1], returns)
    if estimator in ("PD-IS", "PD-MIS"):
        return per_decision_gradient(weights, cumulative, discounted)
    psi, alpha_groups = buffer.control_variates()
    alpha = sizes / n
    if estimator == "CV":
        return cv_gradient(weights[:, -1], cumulative[:, -1], returns, psi[:, -1], alpha_groups, buffer.component, alpha)
    return pdcv_gradient(weights, cumulative, discounted, psi, alpha_groups, buffer.component, alpha)


def model_log_probs(buffer: Any, model: Any) -> np.ndarray:
    out = np.zeros(buffer.mask.shape)
    mask = buffer.mask
    out[mask] = model.log_prob(buffer.observations[mask], buffer.actions[mask], buffer.next_observations[mask])
    return out


@pytest.fixture(scope="module")
def learned(env_id: str) -> dict[str, MISGPOMDP]:
    return {estimator: trained(env_id, estimator) for estimator in ESTIMATORS}


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_dense_form_equals_the_reference(learned: dict[str, MISGPOMDP], estimator: str) -> None:
    model = learned[estimator]
    assert model.estimator_settings.dense(model.policy.density_family())  # small network: the dense form
    np.testing.assert_allclose(model.estimate_gradient(), dense_reference(model, estimator), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("estimator", ["IS", "PD-IS", "MIS", "PD-MIS"])
def test_surrogate_form_of_the_exact_estimators_is_the_dense_one(learned: dict[str, MISGPOMDP], estimator: str) -> None:
    model = learned[estimator]
    dense = model.estimate_gradient()
    model.dense_scores = False
    try:
        np.testing.assert_allclose(model.estimate_gradient(), dense, rtol=1e-10, atol=1e-12)
    finally:
        model.dense_scores = None


@pytest.mark.parametrize("estimator", ["CV", "PDCV", "GPOMDP", "REINFORCE"])
def test_reduced_forms_are_their_formula(learned: dict[str, MISGPOMDP], estimator: str) -> None:
    """The surrogate's vector-Jacobian product equals ``sum_{i,t} c_{i,t} s_{i,t}`` with explicit scores."""
    model = learned[estimator]
    buffer = model.trajectory_buffer
    discrete = isinstance(model.action_space, gym.spaces.Discrete)
    theta = model.get_policy_params()
    n = len(buffer)
    rows = slice(0, n) if estimator in ("CV", "PDCV") else buffer.rows_of(buffer.last_target_component())
    mask = buffer.mask[rows]
    scores = np.zeros((*mask.shape, theta.size))
    scores[mask] = reference_scores(theta, buffer.observations[rows][mask], buffer.actions[rows][mask], discrete)
    discounted = buffer.discounted_rewards(rows)
    if estimator in ("CV", "PDCV"):
        weights = np.exp(buffer.log_mis_weights(model.policy.density_family(), theta))
        component, alpha, fit = buffer.component, buffer.component_sizes / n, "crossfit"
    else:
        weights = np.ones(mask.shape)
        component, alpha, fit = np.zeros(mask.shape[0], dtype=np.int64), np.ones(1), "loo"
    if estimator in ("CV", "REINFORCE"):
        returns = discounted.sum(axis=1)
        baselines, factors = scalar_baselines(returns[:, None], weights[:, -1:], component, alpha, fit)
        coefficients = trajectory_coefficients(weights[:, -1], returns, mask, baselines[:, 0], factors)
    else:
        baselines, factors = scalar_baselines(discounted, weights, component, alpha, fit)
        coefficients = per_decision_coefficients(weights, discounted, mask, baselines, factors)
    expected = np.einsum("it,itd->d", coefficients, scores)
    model.dense_scores = False
    try:
        np.testing.assert_allclose(model.estimate_gradient(), expected, rtol=1e-10, atol=1e-12)
    finally:
        model.dense_scores = None


def test_a_large_network_uses_the_surrogate_form() -> None:
    model = MISGPOMDP("MlpPolicy", CARTPOLE, seed=0)  # 64 x 64: 4 545 coordinates
    assert not model.estimator_settings.dense(model.policy.density_family())
    model.learn(200)
    assert model.estimate_gradient().shape == (4545,)
