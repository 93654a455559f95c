"""
MLP and categorical policies through the parts of the learner beyond the estimators: offline steps (every inner
gradient is the estimator at that policy, the trust bound's divergence is the documented closed form), the cap (the
caches after evictions equal a buffer rebuilt from the kept data) and model estimators with discrete actions (the
GP's one-hot action inputs carry the force; the discrete estimator finds the true cart).
"""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import log_softmax, logsumexp

import envs  # noqa: F401  (registers the mistransfer/* ids)
from mis_gpomdp.trace_checks import assert_trace_replays
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.models.discrete import DiscreteModelEstimator

CONTINUOUS, DISCRETE = "mistransfer/ContinuousCartPole-v0", "mistransfer/DiscreteCartPole-v0"
#: name -> (env id, policy, policy kwargs, number of parameters)
CASES: dict[str, tuple[str, str, dict[str, Any], int]] = {
    "gaussian-mlp": (CONTINUOUS, "MlpPolicy", {"net_arch": [8]}, 49),
    "categorical-linear": (DISCRETE, "LinearPolicy", {}, 8),
    "categorical-mlp": (DISCRETE, "MlpPolicy", {"net_arch": [8]}, 58),
}


def behaviours(n_params: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    center = 0.3 * rng.standard_normal(n_params)
    return [center + 0.05 * rng.standard_normal(n_params) for _ in range(2)]


def sources_for(name: str, episodes: int = 4) -> TrajectoryDataset:
    env_id, policy, kwargs, n_params = CASES[name]
    return collect_dataset(
        env_id, [{"masscart": 0.8}, {"masscart": 1.2}], behaviours(n_params, 0), episodes, seed=1, policy=policy,
        policy_kwargs=kwargs,
    )  # fmt: skip


def learner(name: str, **settings: Any) -> MISGPOMDP:
    env_id, policy, kwargs, n_params = CASES[name]
    theta = behaviours(n_params, 0)[0]
    defaults = {"estimator": "PDCV", "optimizer": "adam", "learning_rate": 3e-3, "n_min": 3, "ess_min": 6, "seed": 0}
    model = MISGPOMDP(policy, env_id, sources=sources_for(name), policy_kwargs=kwargs, **{**defaults, **settings})
    model.set_policy_params(theta)
    return model


@pytest.mark.parametrize("steps", [5, "auto"])
@pytest.mark.parametrize("name", list(CASES))
def test_every_inner_gradient_is_the_estimator_at_that_policy(name: str, steps: Any) -> None:
    model = learner(name, offline_steps=steps)
    model.learn(300)  # a few iterations: these policies' episodes are short
    assert_trace_replays(model, rtol=1e-10)


@pytest.mark.parametrize("name", list(CASES))
def test_the_trust_bounds_divergence_is_the_closed_form_per_state(name: str) -> None:
    """``log_renyi2`` per state: ``||mu_p - mu_q||^2 / sigma^2`` (common std) or ``log sum_a p_a^2 / q_a``."""
    model = learner(name)
    family = model.policy.density_family()
    obs = np.random.default_rng(3).normal(0.0, 0.2, (50, 4))
    theta_p, theta_q = behaviours(CASES[name][3], 5)
    outputs_p, outputs_q = family.output_map.outputs(theta_p, obs), family.output_map.outputs(theta_q, obs)
    got = family.log_renyi2(family.distributions_of(outputs_p), family.distributions_of(outputs_q))
    if CASES[name][0] == DISCRETE:
        log_p, log_q = log_softmax(outputs_p, axis=1), log_softmax(outputs_q, axis=1)
        expected = logsumexp(2.0 * log_p - log_q, axis=1)
    else:
        expected = np.sum((outputs_p - outputs_q) ** 2, axis=1) / np.exp(2.0 * family.log_std).sum()
    np.testing.assert_allclose(np.asarray(got).reshape(-1), expected, rtol=1e-10, atol=1e-12)


@pytest.mark.filterwarnings("ignore:the cap")  # the sources alone exceed it: that is the point
@pytest.mark.parametrize("name", list(CASES))
def test_the_capped_caches_equal_a_buffer_rebuilt_from_the_kept_data(name: str) -> None:
    model = learner(name, max_trajectories=14)
    model.learn(400)
    buffer = model.trajectory_buffer
    assert buffer is not None and len(buffer) <= 14 and buffer.n_evicted_trajectories > 0
    rebuilt = MISGPOMDP(
        CASES[name][1], CASES[name][0], sources=model.dataset(), policy_kwargs=CASES[name][2], estimator="PDCV", seed=0
    )
    rebuilt.set_policy_params(model.get_policy_params())
    assert rebuilt.trajectory_buffer is not None
    family, theta = model.policy.density_family(), model.get_policy_params()
    np.testing.assert_allclose(
        buffer.log_mis_weights(family, theta), rebuilt.trajectory_buffer.log_mis_weights(family, theta), atol=1e-9
    )
    np.testing.assert_allclose(model.estimate_gradient(), rebuilt.estimate_gradient(), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("name", ["categorical-linear", "categorical-mlp"])
def test_the_gp_model_of_discrete_actions_uses_the_action(name: str) -> None:
    model = learner(name, estimator="PD-MIS", model_estimator="gp")
    model.learn(4 * 3 * 200)
    gp = model.target_model_estimator
    assert gp is not None
    fresh = collect_dataset(
        DISCRETE, [{}], [model.get_policy_params()], 5, seed=9, policy=CASES[name][1], policy_kwargs=CASES[name][2]
    )
    mask = fresh.mask
    obs, act, nxt = fresh.observations[mask], fresh.actions[mask], fresh.next_observations[mask]
    exact = gym.make(DISCRETE).unwrapped.transition_model  # type: ignore[attr-defined]
    fitted, true = gp.log_prob(obs, act, nxt), exact.log_prob(obs, act, nxt)
    flipped = gp.log_prob(obs, 1.0 - act, nxt)
    # the fitted model explains a typical fresh transition nearly as well as the exact one (far from its data it can
    # be off by tens of nats), and the other action's force badly: the one-hot action input carries the force
    assert np.median(true - fitted) < 1.0, (np.median(true), np.median(fitted))
    assert np.median(fitted - flipped) > 20.0, (np.median(fitted), np.median(flipped))


def test_the_discrete_estimator_finds_the_true_cart_under_a_categorical_policy() -> None:
    candidates = [{"masscart": 1.0}, {"masscart": 0.7}, {"masscart": 1.5}]
    model = learner("categorical-linear", estimator="PD-MIS", model_estimator="discrete",
                    model_estimator_kwargs={"candidates": candidates, "n_sim": 5})  # fmt: skip
    model.learn(1)
    estimator = model.target_model_estimator
    assert isinstance(estimator, DiscreteModelEstimator)
    assert estimator.chosen == 0 and estimator.posterior[0] > 0.99, estimator.posterior
