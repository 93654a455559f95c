"""Generic statistical checks of every transition model: ``mean`` vs sample means, ``sample`` vs the paper's dynamics.

Thresholds: means are compared within 4 standard errors (about 60 component comparisons here, so the
family-wise false-alarm probability of a correct model is below 0.4%); distribution tests use p > 1e-3.
All seeds are fixed, so a run is deterministic.
"""

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import (
    ALL_TASKS,
    CARTPOLE,
    DISCRETE_CARTPOLE,
    LQG1D,
    LQR,
    MINIGOLF,
    assert_follows,
    make_unwrapped,
    probes,
    spec_noise,
    spec_probes,
)

N_MEAN = 20_000
N_STEP = 1_500


@pytest.mark.parametrize("name", sorted(ALL_TASKS))
def test_mean_matches_sample_mean(name) -> None:
    env_id, kwargs = ALL_TASKS[name]
    env = make_unwrapped(env_id, **kwargs)
    model = env.transition_model
    rng = np.random.default_rng(123)
    for state, action in probes(name, env):
        obs, act = np.tile(state, (N_MEAN, 1)), np.tile(action, (N_MEAN, 1))
        draws = model.sample(obs, act, rng)
        mean = model.mean(obs[:1], act[:1])[0]
        sample_mean, std_err = draws.mean(axis=0), draws.std(axis=0, ddof=1) / np.sqrt(N_MEAN)
        random = np.ptp(draws, axis=0) > 0
        # Deterministic components (cart-pole positions, pseudo-likelihood option) must equal the mean exactly.
        np.testing.assert_allclose(sample_mean[~random], mean[~random], rtol=1e-12, atol=1e-12)
        z = (sample_mean[random] - mean[random]) / std_err[random]
        assert np.all(np.abs(z) < 4.0), (state, action, z)


@pytest.mark.parametrize("name", sorted(ALL_TASKS))
def test_sample_follows_the_paper_dynamics(name) -> None:
    # transition_model.sample (what batched envs, collect_dataset and model estimators draw from) against the
    # paper's dynamics written out in envs_testing: the noise read back from its draws has the paper's law.
    env_id, kwargs = ALL_TASKS[name]
    env = make_unwrapped(env_id, **kwargs)
    model = env.transition_model
    for i, (state, action) in enumerate(spec_probes(name, env)):
        states, actions = np.tile(state, (N_STEP, 1)), np.tile(action, (N_STEP, 1))
        draws = model.sample(states, actions, np.random.default_rng(200 + i))
        noise, residual, law = spec_noise(env_id, env.task, states, actions, draws)
        np.testing.assert_allclose(residual, 0.0, atol=1e-12)
        assert_follows(noise, law, (name, state.tolist(), action.tolist()))


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [(LQG1D, {}), (LQR, {}), (CARTPOLE, {}), (DISCRETE_CARTPOLE, {}), (MINIGOLF, {})],
    ids=["lqg1d", "lqr", "cartpole", "discrete_cartpole", "minigolf"],
)
def test_noiseless_task_has_no_density(env_id, kwargs) -> None:
    env = gym.make(env_id, noise_std=0.0, **kwargs)
    obs, _ = env.reset(seed=0)
    action = env.action_space.sample()
    next_obs = env.step(action)[0]
    model = env.unwrapped.transition_model
    assert model.deterministic and not gym.make(env_id, **kwargs).unwrapped.transition_model.deterministic
    s, a, s2 = obs[None], np.asarray(action, dtype=np.float64).reshape(1, -1), next_obs[None]
    # Deterministic steps equal the mean, and log_prob refuses with a message rather than returning NaN or inf.
    np.testing.assert_array_equal(next_obs, model.mean(s, a)[0])
    with pytest.raises(ValueError, match="noise_std=0"):
        model.log_prob(s, a, s2)
