"""
A small LQG transfer problem with inactive bounds, its exact gradient, and fast vectorised replications.

Sources differ from the target in both policy and dynamics; the target batch is collected at the current theta.
Every replication builds a fresh buffer and evaluates the algorithm's own ``estimate_gradient`` on it.
"""

import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.linear_gaussian import PAPER_LOG_STD, linear_gaussian_family
from sb3_mistransfer.dataset import Component, TrajectoryDataset, task_key

ENV_ID = "mistransfer/LQG1D-v0"
HORIZON = 5
GAMMA = 0.99
THETA = -0.3
# Bounds far away: the closed forms are exact and no clipping happens. Small initial states and more noise keep
# the per-step likelihood ratios moderate, so the weights have light tails and standard errors are meaningful.
INACTIVE = {"max_state": 1e6, "max_action": 1e6, "initial_state_bound": 2.0, "noise_std": 0.5}
TARGET = {"A": 1.0, "B": 1.0, **INACTIVE}
SOURCE_TASKS = [{"A": 0.95, "B": 1.05, **INACTIVE}, {"A": 1.05, "B": 0.92, **INACTIVE}]
SOURCE_THETAS = [-0.2, -0.4]
SOURCE_EPISODES = 5
TARGET_EPISODES = 5


def make_env(task: dict) -> gym.Env:
    return gym.make(ENV_ID, max_episode_steps=HORIZON, **task)


class Problem:
    """Everything fixed across replications (envs, models, the learner)."""

    def __init__(self) -> None:
        self.target_env = make_env(TARGET)
        self.source_envs = [make_env(task) for task in SOURCE_TASKS]
        self.family = linear_gaussian_family({}, 1, 1)
        self.model = MISGPOMDP(
            "LinearPolicy", self.target_env, estimator="PDCV", policy_kwargs={"theta_init": [THETA]}, seed=0
        )
        unwrapped = self.target_env.unwrapped
        self.exact_gradient = float(
            unwrapped.return_gradient(THETA, float(np.exp(PAPER_LOG_STD)), horizon=HORIZON, gamma=GAMMA)
        )
        self.models = {task_key(ENV_ID, env.unwrapped.task): env.unwrapped.transition_model for env in self.source_envs}
        self.target_key = task_key(ENV_ID, unwrapped.task)

    def _episodes(self, env: gym.Env, theta: float, n: int, rng: np.random.Generator) -> dict:
        u = env.unwrapped
        bound = u.initial_state_bound
        obs = np.zeros((n, HORIZON, 1))
        act = np.zeros((n, HORIZON, 1))
        nxt = np.zeros((n, HORIZON, 1))
        rew = np.zeros((n, HORIZON))
        s = rng.uniform(-bound, bound, size=(n, 1))
        for t in range(HORIZON):
            a = self.family.sample(np.array([theta]), s, rng)
            s2 = u.transition_model.sample(s, a, rng)
            obs[:, t], act[:, t], nxt[:, t] = s, a, s2
            rew[:, t] = u.reward_fn(s, a, s2)
            s = s2
        return {"obs": obs, "act": act, "nxt": nxt, "rew": rew}

    def dataset(self, rng: np.random.Generator) -> TrajectoryDataset:
        parts, components = [], []
        for env in self.source_envs:
            for theta in SOURCE_THETAS:
                parts.append(self._episodes(env, theta, SOURCE_EPISODES, rng))
                components.append(self._component(env, theta, "source"))
        parts.append(self._episodes(self.target_env, THETA, TARGET_EPISODES, rng))
        components.append(self._component(self.target_env, THETA, "target"))
        sizes = [p["rew"].shape[0] for p in parts]
        n = sum(sizes)
        return TrajectoryDataset(
            np.concatenate([p["obs"] for p in parts]),
            np.concatenate([p["act"] for p in parts]),
            np.concatenate([p["rew"] for p in parts]),
            np.concatenate([p["nxt"] for p in parts]),
            np.full(n, HORIZON),
            np.zeros(n, dtype=bool),
            np.ones(n, dtype=bool),
            np.repeat(np.arange(len(parts)), sizes),
            components,
        )

    def _component(self, env: gym.Env, theta: float, origin: str) -> Component:
        return Component(
            env_id=ENV_ID,
            task=env.unwrapped.task,
            policy="LinearPolicy",
            policy_kwargs=self.family.density_kwargs(),
            policy_params=np.array([theta]),
            origin=origin,
            info={"max_episode_steps": HORIZON},
        )

    def buffer(self, dataset: TrajectoryDataset, cv_groups: str = "task") -> TrajectoryBuffer:
        u = self.target_env.unwrapped
        buffer = TrajectoryBuffer(
            HORIZON,
            1,
            1,
            GAMMA,
            self.target_key,
            u.transition_model,
            model_resolver=lambda c: self.models[c.task_key],
            target_reward_fn=u.reward_fn,
            cv_groups=cv_groups,  # type: ignore[arg-type]
        )
        buffer.add_dataset(dataset)
        return buffer

    def gradients(self, estimators: list[str], n_reps: int, seed: int, **config: object) -> dict[str, np.ndarray]:
        """The algorithm's estimate at THETA for each estimator over ``n_reps`` independent datasets."""
        rng = np.random.default_rng(seed)
        out: dict[str, list[float]] = {name: [] for name in estimators}
        for key, value in config.items():
            setattr(self.model, key, value)
        cv_groups = str(config.get("cv_groups", "task"))
        for _ in range(n_reps):
            dataset = self.dataset(rng)
            self.model.trajectory_buffer = self.buffer(dataset, cv_groups)
            for name in estimators:
                self.model.estimator = name
                out[name].append(float(self.model.estimate_gradient()[0]))
        return {name: np.array(values) for name, values in out.items()}

    def on_policy_gradients(self, estimator: str, n_reps: int, seed: int, batch: int = 10) -> np.ndarray:
        """GPOMDP / REINFORCE on a fresh on-policy batch of ``batch`` target episodes per replication."""
        rng = np.random.default_rng(seed)
        self.model.estimator = estimator
        values = []
        for _ in range(n_reps):
            part = self._episodes(self.target_env, THETA, batch, rng)
            data = TrajectoryDataset(
                part["obs"],
                part["act"],
                part["rew"],
                part["nxt"],
                np.full(batch, HORIZON),
                np.zeros(batch, dtype=bool),
                np.ones(batch, dtype=bool),
                np.zeros(batch, dtype=np.int64),
                [self._component(self.target_env, THETA, "target")],
            )
            self.model.trajectory_buffer = self.buffer(data)
            values.append(float(self.model.estimate_gradient()[0]))
        return np.array(values)
