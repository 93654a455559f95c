"""
Transfer problems on the envs whose episodes terminate (cart-pole, minigolf), for paired unbiasedness checks.

Episodes are simulated in batches with each env's own exact transition sampler, reward function and termination
rule (the same pieces ``env.step`` uses), so a few hundred replications take seconds. Each replication draws
source components (other tasks and behaviour parameters) and a target batch at the current parameters; the
learner's ``estimate_gradient`` is evaluated with every estimator on that one dataset, so all estimates of a
replication are paired on the same target episodes.
"""

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.common.linear_gaussian import linear_gaussian_family
from sb3_mistransfer.dataset import Component, TrajectoryDataset

MINIGOLF_FEATURES = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}


@dataclass(frozen=True)
class Scenario:
    """A target task, source tasks and behaviour parameters of one terminating env."""

    env_id: str
    horizon: int
    theta: list[float]
    target_task: dict[str, Any]
    source_tasks: list[dict[str, Any]]
    source_thetas: list[list[float]]
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    source_episodes: int = 5
    target_episodes: int = 10


# theta = [0, 0, 1, 0] lasts 33 steps on average (5-95%: 12-60) and ends early in 86% of episodes. The sources are
# near the target so that even own-component IS weights are light-tailed (s.d. of the log-weight 0.8, sample mean
# of the weights 1.005 over 400 source episodes): a finite-sample z-test of IS / PD-IS is meaningful only then.
CARTPOLE = Scenario(
    env_id="mistransfer/ContinuousCartPole-v0",
    horizon=60,
    theta=[0.0, 0.0, 1.0, 0.0],
    target_task={},
    source_tasks=[{"masscart": 1.01, "length": 0.505}, {"masscart": 0.99, "length": 0.495}],
    source_thetas=[[0.05, 0.0, 1.1, 0.0], [-0.05, 0.05, 0.9, 0.0]],
)
# Sources 10% away in mass and length: own-component log-weights have s.d. 21 nats (IS and PD-IS degenerate, their
# sample means are dominated by events a test never sees), while the balance-heuristic weights stay bounded by
# n / n_target, so the MIS family is tested here too.
CARTPOLE_DISTANT = Scenario(
    env_id="mistransfer/ContinuousCartPole-v0",
    horizon=60,
    theta=[0.0, 0.0, 1.0, 0.0],
    target_task={},
    source_tasks=[{"masscart": 1.1, "length": 0.55}, {"masscart": 0.9, "length": 0.45}],
    source_thetas=[[0.2, 0.0, 1.3, 0.1], [-0.2, 0.1, 0.8, 0.0]],
)
# theta = [1, 1, 0, 0] takes 10 shots on average (5-95%: 2-18): holed, lost and unfinished episodes all occur.
MINIGOLF = Scenario(
    env_id="mistransfer/Minigolf-v0",
    horizon=20,
    theta=[1.0, 1.0, 0.0, 0.0],
    target_task={},
    source_tasks=[
        {"putter_length": 0.95, "friction": 0.14, "hole_size": 0.12},
        {"putter_length": 1.0, "friction": 0.12, "hole_size": 0.11},
    ],
    source_thetas=[[1.1, 0.9, 0.0, 0.0], [0.9, 1.2, 0.1, 0.0]],
    policy_kwargs=MINIGOLF_FEATURES,
)


def simulate(
    env: gym.Env, family: Any, theta: np.ndarray, n: int, horizon: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """
    ``n`` episodes of ``env``'s task under the linear-Gaussian policy ``theta``, batched over episodes.

    :return: padded arrays and the episode lengths / terminal flags, as a :class:`TrajectoryDataset` takes them
    """
    u = env.unwrapped
    u.np_random = rng  # the env's own initial-state sampler draws from rng
    state = np.stack([u._initial_state() for _ in range(n)])
    obs_dim, action_dim = state.shape[1], family.action_dim
    out = {
        "observations": np.zeros((n, horizon, obs_dim)),
        "actions": np.zeros((n, horizon, action_dim)),
        "rewards": np.zeros((n, horizon)),
        "next_observations": np.zeros((n, horizon, obs_dim)),
    }
    lengths = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    for t in range(horizon):
        alive = np.flatnonzero(~terminated)
        if alive.size == 0:
            break
        s = state[alive]
        a = family.sample(theta, s, rng)
        s2 = u.transition_model.sample(s, a, rng)
        out["observations"][alive, t] = s
        out["actions"][alive, t] = a
        out["rewards"][alive, t] = u.reward_fn(s, a, s2)
        out["next_observations"][alive, t] = s2
        lengths[alive] = t + 1
        terminated[alive] = u.is_terminal(s2)
        state[alive] = s2
    return {**out, "lengths": lengths, "terminated": terminated, "truncated": ~terminated}


class TerminatingProblem:
    """The learner and envs of one scenario; :meth:`replicate` returns every estimator's paired estimates."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        s = scenario
        self.target_env = gym.make(s.env_id, max_episode_steps=s.horizon, **s.target_task)
        self.source_envs = [gym.make(s.env_id, max_episode_steps=s.horizon, **task) for task in s.source_tasks]
        obs_dim = int(self.target_env.observation_space.shape[0])  # type: ignore[index]
        self.family = linear_gaussian_family(s.policy_kwargs, obs_dim, 1)
        self.model = MISGPOMDP(
            "LinearPolicy",
            self.target_env,
            estimator="PDCV",
            policy_kwargs={**s.policy_kwargs, "theta_init": s.theta},
            seed=0,
        )

    def _component(self, env: gym.Env, theta: list[float], origin: str) -> Component:
        return Component(
            env_id=self.scenario.env_id,
            task=env.unwrapped.task,  # type: ignore[attr-defined]
            policy="LinearPolicy",
            policy_kwargs=self.family.density_kwargs(),
            policy_params=np.asarray(theta, dtype=np.float64),
            origin=origin,
            info={"max_episode_steps": self.scenario.horizon},
        )

    def dataset(self, rng: np.random.Generator, with_sources: bool = True) -> TrajectoryDataset:
        """Sources (every task x behaviour parameters) then one target batch at the current parameters."""
        s = self.scenario
        pairs = [(env, theta, "source") for env in self.source_envs for theta in s.source_thetas] if with_sources else []
        pairs.append((self.target_env, s.theta, "target"))
        parts, components = [], []
        for env, theta, origin in pairs:
            n = s.target_episodes if origin == "target" else s.source_episodes
            parts.append(simulate(env, self.family, np.asarray(theta, dtype=np.float64), n, s.horizon, rng))
            components.append(self._component(env, theta, origin))
        sizes = [p["lengths"].shape[0] for p in parts]
        keys = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated")
        arrays = {key: np.concatenate([p[key] for p in parts]) for key in keys}
        return TrajectoryDataset(**arrays, component=np.repeat(np.arange(len(parts)), sizes), components=components)

    def replicate(self, variants: dict[str, dict[str, Any]], n_reps: int, seed: int) -> dict[str, np.ndarray]:
        """
        :param variants: label -> MISGPOMDP attributes to set (``estimator`` and options such as ``baseline``)
        :return: ``(n_reps, d)`` estimates per label; GPOMDP and REINFORCE use the target batch of the same dataset
            the transfer estimators use, so every replication is paired
        """
        rng = np.random.default_rng(seed)
        defaults = {"estimator": "PDCV", "baseline": "loo", "cv_fit": "crossfit", "cv_groups": "task"}
        out: dict[str, list[np.ndarray]] = {label: [] for label in variants}
        for _ in range(n_reps):
            for key, value in defaults.items():
                setattr(self.model, key, value)
            self.model.load_dataset(self.dataset(rng))
            for label, attributes in variants.items():
                for key, value in {**defaults, **attributes}.items():
                    setattr(self.model, key, value)
                out[label].append(self.model.estimate_gradient())
        return {label: np.array(values) for label, values in out.items()}
