"""
``MISGPOMDP(env)`` with no hyper-parameters learns on every shipped env (slow): the policy reached after a budget of
target episodes is judged against the initial one on fresh episodes, simulated by a few lines of this file that
share nothing with the package (the policy's features and Gaussian sampling are written out here), or by the exact
expected return on the LQG.
"""

from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP

POLICY_STD = np.sqrt(0.1)  # LinearPolicy's default, the paper's sigma^2 = 0.1
Features = Callable[[np.ndarray], np.ndarray]


def _identity(obs: np.ndarray) -> np.ndarray:
    return obs


def _minigolf(obs: np.ndarray) -> np.ndarray:
    x = obs[0] / 20.0  # the env's declared features [1, s/20, (s/20)^2, (s/20)^3]
    return np.array([1.0, x, x**2, x**3])


def mean_returns(env_id: str, theta: np.ndarray, features: Features, episodes: int, seed: int) -> np.ndarray:
    """Undiscounted returns of the linear-Gaussian policy ``N(Theta phi(s), sigma^2 I)`` on fresh episodes."""
    env = gym.make(env_id)
    action_dim = int(np.prod(env.action_space.shape))
    gain = np.asarray(theta).reshape(action_dim, -1)
    rng = np.random.default_rng(seed)
    returns = np.zeros(episodes)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done = False
        while not done:
            action = gain @ features(np.asarray(obs, dtype=np.float64)) + POLICY_STD * rng.standard_normal(action_dim)
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, env.action_space.low, env.action_space.high))
            returns[k] += float(reward)
            done = terminated or truncated
    return returns


# env id, target episodes of the run, features of the default policy, evaluation episodes
CASES = {
    "lqg": ("mistransfer/LQG1D-v0", 500, _identity, 0),
    "lqr": ("mistransfer/LQR-v0", 500, _identity, 200),
    "cartpole": ("mistransfer/ContinuousCartPole-v0", 300, _identity, 100),
    "minigolf": ("mistransfer/Minigolf-v0", 600, _minigolf, 200),
}
SEEDS = (0, 1, 2)


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_the_defaults_improve_on_the_initial_policy(case: str) -> None:
    """
    Every seed's final policy beats the initial one by more than 4 standard errors of the paired difference of their
    evaluations (common random numbers: the same episode seeds). Measured with these seeds (Adam 0.03, PDCV sample
    reuse): LQG J -609.8 -> -59.9, LQR -1206 -> -137, cart-pole 22.8 -> 199, minigolf -19.4 -> -6.0.
    """
    env_id, budget, features, evaluations = CASES[case]
    for seed in SEEDS:
        model = MISGPOMDP(env_id, seed=seed)
        start = model.get_policy_params()
        model.learn(budget * model.trajectory_buffer.horizon)
        final = model.get_policy_params()
        assert np.all(np.isfinite(final))
        if case == "lqg":
            lqg = gym.make(env_id).unwrapped
            before, after = (lqg.expected_return(theta, POLICY_STD) for theta in (start, final))
            assert after > before + 0.5 * abs(before), (seed, before, after)  # exact values: no noise to allow for
            continue
        before = mean_returns(env_id, start, features, evaluations, seed=10_000 * (seed + 1))
        after = mean_returns(env_id, final, features, evaluations, seed=10_000 * (seed + 1))
        difference = after - before
        standard_error = difference.std(ddof=1) / np.sqrt(evaluations)
        assert difference.mean() > 4 * standard_error, (seed, before.mean(), after.mean(), standard_error)
