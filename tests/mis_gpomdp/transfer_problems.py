"""
Transfer problems on LQG, cart-pole and minigolf, for paired unbiasedness checks of the package's estimators.

Each replication draws source components (other tasks and behaviour parameters, simulated in batches) and a target
batch at the current parameters through the raw gymnasium env (:mod:`mis_gpomdp.raw_rollouts`). The learner's
``estimate_gradient`` is evaluated with every estimator on that dataset, and the independent on-policy reference on
the target batch alone: the estimates of a replication are paired with its reference, and the mean of the paired
differences is each estimator's bias.
"""

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from mis_gpomdp.raw_rollouts import (
    FEATURES,
    POLICY_KWARGS,
    SIGMA,
    Episodes,
    batched_rollouts,
    component,
    reference_gradient,
    rollouts,
    to_dataset,
)
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.behaviour_check import BehaviourPolicyMismatchWarning
from sb3_mistransfer.dataset import TrajectoryDataset, task_key


@dataclass(frozen=True)
class Scenario:
    """A target task, source tasks and behaviour parameters of one terminating env."""

    env_id: str
    horizon: int
    theta: list[float]
    source_tasks: list[dict[str, Any]]
    source_thetas: list[list[float]]
    target_task: dict[str, Any] = field(default_factory=dict)
    features: str = "identity"
    source_episodes: int = 5
    target_episodes: int = 10
    #: past target batches (at these parameters) stored between the sources and the current batch
    past_thetas: list[list[float]] = field(default_factory=list)


# LQG with bounds far away (the closed forms are exact, nothing is clipped); small initial states and more noise
# keep the per-step likelihood ratios moderate, so the weights have light tails and standard errors are meaningful.
LQG_INACTIVE = {"max_state": 1e6, "max_action": 1e6, "initial_state_bound": 2.0, "noise_std": 0.5}
LQG = Scenario(
    env_id="mistransfer/LQG1D-v0",
    horizon=5,
    theta=[-0.3],
    target_task=LQG_INACTIVE,
    source_tasks=[{"A": 0.95, "B": 1.05, **LQG_INACTIVE}, {"A": 1.05, "B": 0.92, **LQG_INACTIVE}],
    source_thetas=[[-0.2], [-0.4]],
    target_episodes=5,
)

# theta = [0, 0, 1, 0] lasts 33 steps on average (5-95%: 12-60) and ends early in 86% of episodes. The sources are
# near the target so that even own-component IS weights are light-tailed (s.d. of the log-weight 0.8): a
# finite-sample z-test of IS / PD-IS is meaningful only then.
CARTPOLE = Scenario(
    env_id="mistransfer/ContinuousCartPole-v0",
    horizon=60,
    theta=[0.0, 0.0, 1.0, 0.0],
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
    source_tasks=[{"masscart": 1.1, "length": 0.55}, {"masscart": 0.9, "length": 0.45}],
    source_thetas=[[0.2, 0.0, 1.3, 0.1], [-0.2, 0.1, 0.8, 0.0]],
)
# theta = [0.8, 1.2, 0, 0] takes 12 shots on average: 92% of the balls are holed, 8% are still out after 20 shots;
# the sources' larger holes and lower friction make some of their shots lost (-100) once re-scored with the
# target's hole. (At theta = [1, 1, 0, 0] 0.1% of the target's balls are lost: those -100 returns double the s.d.
# of every estimate, and a test of the same power takes four times as long.)
MINIGOLF = Scenario(
    env_id="mistransfer/Minigolf-v0",
    horizon=20,
    theta=[0.8, 1.2, 0.0, 0.0],
    source_tasks=[
        {"putter_length": 0.95, "friction": 0.14, "hole_size": 0.12},
        {"putter_length": 1.0, "friction": 0.12, "hole_size": 0.11},
    ],
    source_thetas=[[0.9, 1.1, 0.0, 0.0], [0.7, 1.4, 0.1, 0.0]],
    features="minigolf",
)

#: estimator settings a variant may change (besides ``policy_std``; the data settings are ``cv_groups``, ``source_std``)
ESTIMATOR_SETTINGS = ("estimator", "baseline", "cv_fit", "cv_folds")
DEFAULTS: dict[str, Any] = {"estimator": "PDCV", "baseline": "loo", "cv_fit": "crossfit", "cv_folds": 5}


@dataclass
class Replications:
    """
    :param estimates: label -> ``(n_reps, d)`` package estimates
    :param reference: ``(n_reps, d)`` the independent reference on each replication's target batch
    :param target_batches: each replication's current target batch
    :param gamma: the discount
    """

    estimates: dict[str, np.ndarray]
    reference: np.ndarray
    target_batches: list[Episodes]
    gamma: float

    @property
    def gradient(self) -> np.ndarray:
        """The true gradient, estimated by the mean of the reference."""
        return self.reference.mean(axis=0)


class TransferProblem:
    """The learner and envs of one scenario; :meth:`replicate` returns every variant's paired estimates."""

    def __init__(self, scenario: Scenario, **buffer_kwargs: Any) -> None:
        """
        :param buffer_kwargs: further ``TrajectoryBuffer`` arguments (``max_trajectories``, ``max_components``)
        """
        self.scenario = s = scenario
        self.target_env = gym.make(s.env_id, max_episode_steps=s.horizon, **s.target_task)
        self.source_envs = [gym.make(s.env_id, max_episode_steps=s.horizon, **task) for task in s.source_tasks]
        self.gamma = float(self.target_env.unwrapped.gamma)  # type: ignore[attr-defined]
        self.features = FEATURES[s.features]
        self.models: dict[float, MISGPOMDP] = {}
        #: buffer arguments (e.g. ``max_trajectories``)
        self.buffer_kwargs = buffer_kwargs
        self.task_models = {
            task_key(s.env_id, env.unwrapped.task): env.unwrapped.transition_model  # type: ignore[attr-defined]
            for env in (self.target_env, *self.source_envs)
        }

    def model(self, policy_std: float = SIGMA) -> MISGPOMDP:
        """The learner at the scenario's parameters, with policy std ``policy_std`` (the data's unless a variant)."""
        if policy_std not in self.models:
            s = self.scenario
            self.models[policy_std] = MISGPOMDP(
                "LinearPolicy",
                self.target_env,
                policy_kwargs={**POLICY_KWARGS[s.features], "log_std_init": math.log(policy_std), "theta_init": s.theta},
                seed=0,
            )
        return self.models[policy_std]

    def buffer(self, dataset: TrajectoryDataset, cv_groups: str = "task") -> TrajectoryBuffer:
        """The learner's buffer (exact task models) holding ``dataset``, control variates grouped by ``cv_groups``."""
        u: Any = self.target_env.unwrapped
        buffer = TrajectoryBuffer(
            self.scenario.horizon,
            int(np.prod(self.target_env.observation_space.shape)),  # type: ignore[arg-type]
            1,
            self.gamma,
            task_key(self.scenario.env_id, u.task),
            u.transition_model,
            model_resolver=lambda c: self.task_models[c.task_key],
            target_reward_fn=u.reward_fn,
            cv_groups=cv_groups,  # type: ignore[arg-type]
            **self.buffer_kwargs,
        )
        with warnings.catch_warnings():
            # wrong recorded stds are the point of some variants; the cap's eviction notice is expected
            warnings.simplefilter("ignore", BehaviourPolicyMismatchWarning)
            warnings.filterwarnings("ignore", "the cap")
            buffer.add_dataset(dataset)
        return buffer

    def draw(self, rng: np.random.Generator) -> tuple[list[tuple[Episodes, gym.Env, list[float], str]], Episodes]:
        """One replication's batches (sources, past target batches, the current batch) and the current batch."""
        s = self.scenario
        parts = []
        for env in self.source_envs:
            for theta in s.source_thetas:
                episodes = batched_rollouts(env, np.asarray(theta), s.source_episodes, s.horizon, rng, self.features)
                parts.append((episodes, env, theta, "source"))
        for theta in s.past_thetas:
            episodes = batched_rollouts(self.target_env, np.asarray(theta), s.target_episodes, s.horizon, rng, self.features)
            parts.append((episodes, self.target_env, theta, "target"))
        target = rollouts(self.target_env, np.asarray(s.theta), s.target_episodes, s.horizon, rng, self.features)
        parts.append((target, self.target_env, s.theta, "target"))
        return parts, target

    def replicate(self, variants: dict[str, dict[str, Any]], n_reps: int, seed: int) -> Replications:
        """
        :param variants: label -> settings: estimator settings (``estimator``, ``baseline``, ``cv_fit``, ``cv_folds``;
            ``policy_std``: the learner's policy std, ``SIGMA`` unless a variant scores the actions with another) and
            data settings (``cv_groups``; ``source_std``: the behaviour std the source components claim while their
            actions are drawn with ``SIGMA``). Another std than ``SIGMA`` is a known way to get wrong weights or
            scores.
        :return: the estimates, paired with the reference, over ``n_reps`` replications
        """
        rng = np.random.default_rng(seed)
        out: dict[str, list[np.ndarray]] = {label: [] for label in variants}
        reference, targets = [], []
        data_settings = {label: (v.get("cv_groups", "task"), v.get("source_std", SIGMA)) for label, v in variants.items()}
        s = self.scenario
        for _ in range(n_reps):
            parts, target = self.draw(rng)
            reference.append(reference_gradient(target, self.gamma))
            targets.append(target)
            for cv_groups, source_std in sorted(set(data_settings.values())):
                dataset = to_dataset(
                    [
                        (e, component(env, theta, origin, s.features, s.horizon, source_std if origin == "source" else SIGMA))
                        for e, env, theta, origin in parts
                    ]
                )
                buffer = self.buffer(dataset, cv_groups)
                for label, setting in data_settings.items():
                    if setting != (cv_groups, source_std):
                        continue
                    model = self.model(variants[label].get("policy_std", SIGMA))
                    model.trajectory_buffer = buffer
                    for key in ESTIMATOR_SETTINGS:
                        setattr(model, key, variants[label].get(key, DEFAULTS[key]))
                    out[label].append(model.estimate_gradient())
        return Replications({k: np.array(v) for k, v in out.items()}, np.array(reference), targets, self.gamma)
