"""
An independent reference for the estimators: raw gymnasium rollouts and the on-policy likelihood-ratio gradient.

Nothing here comes from ``sb3_mistransfer`` but the ``TrajectoryDataset`` container the package's estimators read:
no buffer, no feature map, no density family, no estimator. Target episodes are run with ``env.reset`` /
``env.step`` of the registered env, the linear-Gaussian policy is written out by hand
(``a = theta . phi(s) + sigma z``) and so is its score ``(a - theta . phi(s)) phi(s) / sigma^2``. The reference

    g_ref = (1/n) sum_i sum_t (gamma^t r_{i,t} - b_t^{(-i)}) sum_{l <= t} score_{i,l}

is unbiased for any baseline ``b_t^{(-i)}`` that does not depend on episode ``i``: here the mean discounted reward of
the *other* episodes at step ``t``. After an episode's end its rewards are zero and its running score stays frozen;
whether an episode is still running at ``t`` depends only on what happened before ``a_t``, so every frozen running
score keeps mean zero and the baseline term stays unbiased.

The same target episodes, packed into a ``TrajectoryDataset``, are what the package's estimators see, so each
replication's estimate and reference are paired: their difference has mean exactly the estimator's bias.
Source episodes (which the reference never sees) are simulated in batches from each env's own pieces
(``initial_states``, ``transition_model.sample``, ``reward_fn``, ``is_terminal``) with the same hand-written policy.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import Component, TrajectoryDataset

#: the paper's policy std (sigma^2 = 0.1), written out rather than imported
SIGMA = math.sqrt(0.1)

Features = Callable[[np.ndarray], np.ndarray]


def identity_features(s: np.ndarray) -> np.ndarray:
    """phi(s) = s (LQG, cart-pole: no bias), for states ``(..., obs_dim)``."""
    return np.asarray(s, dtype=np.float64)


def minigolf_features(s: np.ndarray) -> np.ndarray:
    """phi(x) = [1, x/20, (x/20)^2, (x/20)^3] (the paper's code, Appendix D.3), for states ``(..., 1)``."""
    u = np.asarray(s, dtype=np.float64) / 20.0
    return np.concatenate([np.ones_like(u), u, u * u, u * u * u], axis=-1)


FEATURES: dict[str, Features] = {"identity": identity_features, "minigolf": minigolf_features}
#: ``policy_kwargs`` of the package's ``LinearPolicy`` with the same features (to label the data for it)
POLICY_KWARGS: dict[str, dict[str, Any]] = {
    "identity": {"features": "identity", "degree": 1, "scale": 1.0, "bias": False},
    "minigolf": {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True},
}


@dataclass
class Episodes:
    """Padded episodes of one (task, behaviour) pair with their running scores."""

    observations: np.ndarray  # (n, T, obs_dim)
    actions: np.ndarray  # (n, T, 1), unclipped
    rewards: np.ndarray  # (n, T), zero after the end
    next_observations: np.ndarray  # (n, T, obs_dim)
    lengths: np.ndarray  # (n,)
    terminated: np.ndarray  # (n,)
    running_scores: np.ndarray  # (n, T, n_features): sum_{l <= t} score_l, frozen after the end

    def __len__(self) -> int:
        return int(self.lengths.shape[0])


def _empty(n: int, horizon: int, obs_dim: int, n_features: int) -> Episodes:
    return Episodes(
        observations=np.zeros((n, horizon, obs_dim)),
        actions=np.zeros((n, horizon, 1)),
        rewards=np.zeros((n, horizon)),
        next_observations=np.zeros((n, horizon, obs_dim)),
        lengths=np.zeros(n, dtype=np.int64),
        terminated=np.zeros(n, dtype=bool),
        running_scores=np.zeros((n, horizon, n_features)),
    )


def rollouts(
    env: gym.Env, theta: np.ndarray, n: int, horizon: int, rng: np.random.Generator, features: Features, sigma: float = SIGMA
) -> Episodes:
    """
    ``n`` episodes of ``env`` through ``reset`` / ``step`` (until ``terminated`` or ``horizon`` steps).

    :param env: a ``gym.make`` env
    :param theta: flat policy parameters
    :param rng: draws the reset seeds and the action noise
    :param features: ``phi``
    :param sigma: the std the actions are drawn with
    """
    theta = np.asarray(theta, dtype=np.float64)
    obs_dim = int(np.prod(env.observation_space.shape))  # type: ignore[arg-type]
    out = _empty(n, horizon, obs_dim, theta.shape[0])
    for i in range(n):
        s, _ = env.reset(seed=int(rng.integers(2**62)))
        score = np.zeros(theta.shape[0])
        for t in range(horizon):
            phi = features(s)
            mean = float(theta @ phi)
            a = mean + sigma * rng.standard_normal()
            s_next, r, terminated, _, _ = env.step(np.array([a]))
            score += (a - mean) / sigma**2 * phi
            out.observations[i, t], out.actions[i, t, 0], out.rewards[i, t] = s, a, r
            out.next_observations[i, t], out.running_scores[i, t] = s_next, score
            s = s_next
            if terminated:
                out.terminated[i] = True
                break
        out.lengths[i] = t + 1
        out.running_scores[i, t + 1 :] = score
    return out


def batched_rollouts(
    env: gym.Env, theta: np.ndarray, n: int, horizon: int, rng: np.random.Generator, features: Features, sigma: float = SIGMA
) -> Episodes:
    """
    ``n`` episodes simulated as arrays from the env's own vectorised pieces (faster than ``step``; for sources).

    :param env: a ``gym.make`` env
    """
    u: Any = env.unwrapped
    theta = np.asarray(theta, dtype=np.float64)
    state = u.initial_states(n, rng)
    out = _empty(n, horizon, state.shape[1], theta.shape[0])
    alive = np.ones(n, dtype=bool)
    score = np.zeros((n, theta.shape[0]))
    for t in range(horizon):
        rows = np.flatnonzero(alive)
        if rows.size == 0:
            out.running_scores[:, t:] = score[:, None]
            break
        s = state[rows]
        phi = features(s)
        mean = phi @ theta
        a = mean + sigma * rng.standard_normal(rows.size)
        s2 = u.transition_model.sample(s, a[:, None], rng)
        score[rows] += ((a - mean) / sigma**2)[:, None] * phi
        out.observations[rows, t], out.actions[rows, t, 0] = s, a
        out.rewards[rows, t] = u.reward_fn(s, a[:, None], s2)
        out.next_observations[rows, t] = s2
        out.lengths[rows] = t + 1
        out.running_scores[:, t] = score
        ended = u.is_terminal(s2)
        out.terminated[rows] = ended
        alive[rows[ended]] = False
        state[rows] = s2
    return out


def reference_gradient(episodes: Episodes, gamma: float) -> np.ndarray:
    """
    The unbiased on-policy gradient of the module docstring on one batch (leave-one-out mean reward as baseline).

    :return: ``(n_features,)``
    """
    n, horizon = episodes.rewards.shape
    discounted = episodes.rewards * gamma ** np.arange(horizon)
    baseline = (discounted.sum(axis=0, keepdims=True) - discounted) / (n - 1)
    return np.einsum("it,itd->d", discounted - baseline, episodes.running_scores) / n


def discounted_returns(episodes: Episodes, gamma: float) -> np.ndarray:
    """:return: ``(n,)`` discounted returns."""
    return (episodes.rewards * gamma ** np.arange(episodes.rewards.shape[1])).sum(axis=1)


def component(env: gym.Env, theta: Any, origin: str, features: str, horizon: int, recorded_std: float = SIGMA) -> Component:
    """
    The metadata of a batch, as a learner or ``collect_dataset`` would record it.

    :param recorded_std: the behaviour std the component *claims* (another value than the one the actions were drawn
        with makes its importance weights wrong)
    """
    assert env.spec is not None
    return Component(
        env_id=env.spec.id,
        task=dict(env.unwrapped.task),  # type: ignore[attr-defined]
        policy="LinearPolicy",
        policy_kwargs={**POLICY_KWARGS[features], "log_std_init": math.log(recorded_std)},
        policy_params=np.asarray(theta, dtype=np.float64),
        origin=origin,
        info={"max_episode_steps": horizon},
    )


def to_dataset(parts: list[tuple[Episodes, Component]]) -> TrajectoryDataset:
    """Pack batches (in order) into one dataset, one component each."""
    episodes = [p for p, _ in parts]
    terminated = np.concatenate([p.terminated for p in episodes])
    return TrajectoryDataset(
        np.concatenate([p.observations for p in episodes]),
        np.concatenate([p.actions for p in episodes]),
        np.concatenate([p.rewards for p in episodes]),
        np.concatenate([p.next_observations for p in episodes]),
        np.concatenate([p.lengths for p in episodes]),
        terminated,
        ~terminated,
        np.repeat(np.arange(len(episodes)), [len(p) for p in episodes]),
        [c for _, c in parts],
    )
