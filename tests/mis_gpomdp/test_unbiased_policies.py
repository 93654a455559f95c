"""
Unbiasedness of the transfer estimators with policies other than the linear Gaussian: a Gaussian MLP on the LQG and
categorical policies (linear and MLP) on the discrete cart-pole, whose episodes terminate.

Design (as :mod:`test_unbiased_terminating`): every replication collects, with its own seed, a target-task batch
with the target policy and source batches with two other behaviour policies in two other tasks. The target batch is
drawn without the package (``env.reset`` / ``env.step`` of the registered env, actions from the network rebuilt
here), so a package sampler that drew from another distribution than its density would show; the sources come
from ``collect_dataset`` (the reference never sees them, so a wrong source sampler shows as a bias). The package's
estimate at the target policy uses all of them (multiple importance sampling); the reference is an independent
on-policy per-decision gradient of the target batch alone: the network rebuilt here from the documented flat layout
(each layer's weight row-major, then its bias), log-densities and scores by torch autograd, a leave-one-out
mean-reward baseline per step. The mean of the paired differences (the estimator's bias) must stay within
``Z_LIMIT`` standard errors on every coordinate, and the check's power (detectable relative bias) is asserted. A
known-biased variant -- sources whose recorded behaviour differs from the one that drew their actions (a std 60 %
off, logits 5 times sharper) -- is rejected by the same check (slow suite).

Both forms of the estimators are checked (``dense_scores``): the dense one (cumulative scores, per-coordinate
control variates) and the surrogate one (vector-Jacobian products; PDCV and CV reduced to a cross-fitted scalar
baseline), which must be unbiased too.

Detectable relative bias with the tests' seeds (``Z_LIMIT`` times the largest coordinate's standard error over the
norm of the gradient; measured, default suite with 60 replications / slow suite with 400):

================  ==================  =====================  ======================
estimator         LQG, MLP [4]        discrete cart-pole,    discrete cart-pole,
                                      linear                 MLP [4]
================  ==================  =====================  ======================
PD-MIS            0.289 / 0.093       0.284 / 0.077          0.134 / 0.054
PDCV              0.147 / 0.078       0.137 / 0.037          0.048 / 0.019
PDCV reduced      0.148 / 0.066       0.021 / 0.008          0.017 / 0.006
CV reduced        0.376 / 0.153       0.229 / 0.081          0.075 / 0.031
================  ==================  =====================  ======================

These numbers vary with the seeds by about a third (six other seeds of the default suite: PD-MIS 0.25-0.49 on the
LQG, 0.22-0.33 on the linear cart-pole), the same spread whether the target batch comes from these raw rollouts or
from ``collect_dataset``. The wrong-behaviour variant is rejected in the slow suite with max |z| 8.8 (LQG), 87.0
(linear cart-pole) and 73.6 (MLP cart-pole).
CV, a trajectory-level estimator, has the largest variance: its default-suite check catches only gross biases.
"""

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import envs  # noqa: F401  (registers the mistransfer/* ids)
from mis_gpomdp.monte_carlo import Verdict, check
from sb3_mistransfer import MISGPOMDP, Component, TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.behaviour_check import BehaviourPolicyMismatchWarning
from sb3_mistransfer.common.distributions import PAPER_LOG_STD, density_for_spaces

SIGMA = float(np.exp(PAPER_LOG_STD))
Forward = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PolicyProblem:
    """
    :param env_id: the env (target task: its defaults)
    :param source_tasks: ``gym.make`` kwargs of the two source tasks
    :param policy: ``"LinearPolicy"`` or ``"MlpPolicy"``
    :param policy_kwargs: its keyword arguments
    :param n_params: its parameter count
    :param theta_seed: seed of the target parameters (behaviours are perturbations of them)
    :param scale: scale of the target parameters' random part
    :param theta_base: their deterministic part (``None``: zero)
    :param target_episodes: episodes of the target batch
    :param source_episodes: episodes per (source task, behaviour) pair
    """

    env_id: str
    source_tasks: tuple[dict[str, float], ...]
    policy: str
    policy_kwargs: dict[str, Any]
    n_params: int
    theta_seed: int
    scale: float
    theta_base: tuple[float, ...] | None = None
    target_episodes: int = 10
    source_episodes: int = 5

    @property
    def discrete(self) -> bool:
        return "Discrete" in self.env_id

    def parameters(self) -> tuple[np.ndarray, list[np.ndarray]]:
        rng = np.random.default_rng(self.theta_seed)
        base = np.zeros(self.n_params) if self.theta_base is None else np.asarray(self.theta_base)
        theta = base + self.scale * rng.standard_normal(self.n_params)
        behaviours = [theta + 0.1 * self.scale * rng.standard_normal(self.n_params) for _ in range(2)]
        return theta, behaviours


#: a stabilising MLP on the LQG: mean action -0.3 tanh(x) + 0.3 tanh(-x) ~ -0.6 x, plus a random part (an unstable
#: policy lets the state drift to the bounds, where the tasks' densities differ by many nats)
STABILISING_MLP = (1.0, -1.0, 0.5, -0.5, 0.0, 0.0, 0.0, 0.0, -0.3, 0.3, 0.0, 0.0, 0.0)
LQG_MLP = PolicyProblem(
    "mistransfer/LQG1D-v0",
    ({"A": 0.95, "B": 1.05}, {"A": 1.05, "B": 0.95}),
    "MlpPolicy",
    {"net_arch": [4]},
    13,
    0,
    0.2,
    theta_base=STABILISING_MLP,
)
CARTPOLE_LINEAR = PolicyProblem(
    "mistransfer/DiscreteCartPole-v0", ({"masscart": 0.8}, {"masscart": 1.3}), "LinearPolicy", {}, 8, 1, 0.5
)
CARTPOLE_MLP = PolicyProblem(
    "mistransfer/DiscreteCartPole-v0", ({"masscart": 0.8}, {"masscart": 1.3}), "MlpPolicy", {"net_arch": [4]}, 30, 2, 0.5
)
PROBLEMS = {"lqg-mlp": LQG_MLP, "cartpole-linear": CARTPOLE_LINEAR, "cartpole-mlp": CARTPOLE_MLP}
#: label -> (estimator, dense_scores)
ESTIMATORS = {
    "PD-MIS": ("PD-MIS", True),
    "PDCV": ("PDCV", True),
    "PDCV-reduced": ("PDCV", False),
    "CV-reduced": ("CV", False),
}
#: the stated power, (slow suite) -> problem -> estimator -> bound (the module docstring's table, rounded up)
DETECTABLE: dict[bool, dict[str, dict[str, float]]] = {
    False: {
        "lqg-mlp": {"PD-MIS": 0.29, "PDCV": 0.15, "PDCV-reduced": 0.15, "CV-reduced": 0.38},
        "cartpole-linear": {"PD-MIS": 0.29, "PDCV": 0.14, "PDCV-reduced": 0.03, "CV-reduced": 0.23},
        "cartpole-mlp": {"PD-MIS": 0.14, "PDCV": 0.05, "PDCV-reduced": 0.02, "CV-reduced": 0.08},
    },
    True: {
        "lqg-mlp": {"PD-MIS": 0.10, "PDCV": 0.08, "PDCV-reduced": 0.07, "CV-reduced": 0.16},
        "cartpole-linear": {"PD-MIS": 0.08, "PDCV": 0.04, "PDCV-reduced": 0.01, "CV-reduced": 0.09},
        "cartpole-mlp": {"PD-MIS": 0.06, "PDCV": 0.02, "PDCV-reduced": 0.01, "CV-reduced": 0.04},
    },
}


# -- the independent reference -------------------------------------------------------------------------------------


def reference_network(problem: PolicyProblem, obs_dim: int, n_outputs: int, theta: np.ndarray) -> th.nn.Module:
    """The policy's mean (or logits) network with ``theta`` laid out layer by layer: weight row-major, then bias."""
    widths = [obs_dim, *problem.policy_kwargs.get("net_arch", []), n_outputs]
    layers: list[th.nn.Module] = []
    start = 0
    for k, (fan_in, fan_out) in enumerate(pairwise(widths)):
        linear = th.nn.Linear(fan_in, fan_out, bias=problem.policy == "MlpPolicy").double()
        weight = theta[start : start + fan_in * fan_out].reshape(fan_out, fan_in)
        start += fan_in * fan_out
        linear.weight.data = th.as_tensor(weight.copy())
        if problem.policy == "MlpPolicy":
            linear.bias.data = th.as_tensor(theta[start : start + fan_out].copy())
            start += fan_out
        layers.append(linear)
        if k < len(widths) - 2:
            layers.append(th.nn.Tanh())
    assert start == theta.size, "the layout does not use every parameter"
    return th.nn.Sequential(*layers)


def numpy_network(
    problem: PolicyProblem, obs_dim: int, n_outputs: int, theta: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """The network of :func:`reference_network` as a numpy function of one state (to draw the target's actions)."""
    network = reference_network(problem, obs_dim, n_outputs, theta)
    layers = [
        (m.weight.data.numpy(), None if m.bias is None else m.bias.data.numpy())
        for m in network
        if isinstance(m, th.nn.Linear)
    ]

    def forward(state: np.ndarray) -> np.ndarray:
        value = np.asarray(state, dtype=np.float64)
        for k, (weight, bias) in enumerate(layers):
            value = weight @ value + (0.0 if bias is None else bias)
            if k < len(layers) - 1:
                value = np.tanh(value)
        return value

    return forward


def raw_target_batch(problem: PolicyProblem, theta: np.ndarray, seed: int) -> TrajectoryDataset:
    """
    The target batch drawn without the package: ``env.reset`` / ``env.step`` of the registered env, actions from the
    layout's network (a Gaussian with std ``SIGMA`` around its output, or a softmax over its logits).
    """
    env = gym.make(problem.env_id)
    assert env.spec is not None and env.spec.max_episode_steps is not None
    horizon, obs_dim = int(env.spec.max_episode_steps), int(np.prod(env.observation_space.shape))  # type: ignore[arg-type]
    forward = numpy_network(problem, obs_dim, 2 if problem.discrete else 1, theta)
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(problem.target_episodes):
        state, _ = env.reset(seed=int(rng.integers(2**62)))
        steps: dict[str, list[Any]] = {"observations": [], "actions": [], "rewards": [], "next_observations": []}
        terminated = truncated = False
        while not (terminated or truncated):
            output = forward(state)
            if problem.discrete:
                probabilities = np.exp(output - output.max())
                action: Any = int(rng.choice(2, p=probabilities / probabilities.sum()))
                recorded = [float(action)]
            else:
                action = output + SIGMA * rng.standard_normal(1)
                recorded = list(action)
            next_state, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(steps, (state, recorded, reward, next_state), strict=True):
                steps[key].append(value)
            state = next_state
        episodes.append({**steps, "terminated": terminated, "truncated": truncated and not terminated})
    meta = Component(
        env_id=problem.env_id,
        task=dict(env.unwrapped.task),  # type: ignore[attr-defined]
        policy=problem.policy,
        # the package's record of the policy's spaces (labels only: nothing here draws or scores with it)
        policy_kwargs=density_for_spaces(
            problem.policy, problem.policy_kwargs, env.observation_space, env.action_space
        ).kwargs(),
        policy_params=theta,
        origin="target",
        info={"max_episode_steps": horizon},
    )
    env.close()
    return TrajectoryDataset.from_episodes(episodes, [0] * len(episodes), [meta]).with_horizon(horizon)


def reference_gradient(problem: PolicyProblem, data: TrajectoryDataset, theta: np.ndarray, gamma: float) -> np.ndarray:
    """On-policy per-decision gradient of ``data`` (one component at ``theta``), leave-one-out baseline per step."""
    n, horizon = data.rewards.shape
    n_outputs = 2 if problem.discrete else 1
    network = reference_network(problem, data.obs_dim, n_outputs, theta)
    discounted = data.rewards * gamma ** np.arange(horizon)
    baseline = (discounted.sum(axis=0, keepdims=True) - discounted) / (n - 1)
    # the per-decision gradient sum_l score_l sum_{t >= l} (gamma^t r_t - b_t), the baseline acting after the end too
    to_go = np.flip(np.cumsum(np.flip(discounted - baseline, axis=1), axis=1), axis=1)
    mask = data.mask
    obs = th.as_tensor(data.observations[mask])
    outputs = network(obs)
    actions = th.as_tensor(data.actions[mask])
    if problem.discrete:
        log_probs = th.log_softmax(outputs, dim=-1).gather(1, actions.long()).squeeze(1)
    else:
        log_probs = (-0.5 * ((actions - outputs) / SIGMA) ** 2).sum(dim=1)  # constants do not change the score
    surrogate = (log_probs * th.as_tensor(to_go[mask])).sum() / n
    gradients = th.autograd.grad(surrogate, list(network.parameters()))
    return th.cat([g.reshape(-1) for g in gradients]).numpy()


# -- replications ------------------------------------------------------------------------------------------------


@dataclass
class PolicyReplications:
    estimates: dict[str, np.ndarray]
    reference: np.ndarray

    def verdict(self, label: str) -> Verdict:
        return check(self.estimates[label], self.reference.mean(axis=0), self.reference)


def replicate(problem: PolicyProblem, n_reps: int, seed: int, with_wrong: bool = False) -> PolicyReplications:
    """
    :param with_wrong: also the known-biased variant ``"PD-MIS-wrong"`` (sources recorded under another behaviour)
    """
    theta, behaviours = problem.parameters()
    kwargs = {"policy": problem.policy, "policy_kwargs": problem.policy_kwargs}
    labels = [*ESTIMATORS, *(["PD-MIS-wrong"] if with_wrong else [])]
    estimates: dict[str, list[np.ndarray]] = {label: [] for label in labels}
    references = []
    for rep_seed in np.random.SeedSequence(seed).generate_state(n_reps):
        seeds = np.random.SeedSequence(int(rep_seed)).generate_state(3)
        target = raw_target_batch(problem, theta, int(seeds[0]))
        sources = collect_dataset(
            problem.env_id, list(problem.source_tasks), behaviours, problem.source_episodes, seed=int(seeds[1]), **kwargs
        )
        batches = [(target.merge(sources), list(ESTIMATORS))]
        if with_wrong:
            batches.append((target.merge(_wrongly_recorded(problem, behaviours, int(seeds[1]))), ["PD-MIS-wrong"]))
        model: MISGPOMDP | None = None
        for data, names in batches:
            with warnings.catch_warnings():  # the wrong behaviour is noticed (and meant)
                warnings.simplefilter("ignore", BehaviourPolicyMismatchWarning)
                model = MISGPOMDP(problem.policy, problem.env_id, sources=data, policy_kwargs=problem.policy_kwargs, seed=0)
            model.set_policy_params(theta)
            for label in names:
                name, dense = ESTIMATORS.get(label, ("PD-MIS", True))  # the wrong variant is PD-MIS
                model.estimator, model.dense_scores = name, dense
                estimates[label].append(model.estimate_gradient())
        assert model is not None
        references.append(reference_gradient(problem, target, theta, model.gamma))
    return PolicyReplications({k: np.array(v) for k, v in estimates.items()}, np.array(references))


def _wrongly_recorded(problem: PolicyProblem, behaviours: list[np.ndarray], seed: int) -> TrajectoryDataset:
    """
    The sources, and a component in the target task, recorded under another behaviour than the one that drew their
    actions: drawn with a std 60 % off (Gaussian policies) or with logits 5 times the recorded ones (categorical
    policies: the states of cart-pole are small, so the recorded policies are close to uniform and a mild change of
    them would hardly change a weight). The target-task component matters: the other tasks' data carry small
    weights on cart-pole, and their bias alone would be too small to see.
    """
    tasks = [{}, *problem.source_tasks]
    if problem.discrete:
        drawn = collect_dataset(
            problem.env_id, tasks, [5.0 * b for b in behaviours], problem.source_episodes, seed=seed,
            policy=problem.policy, policy_kwargs=problem.policy_kwargs,
        )  # fmt: skip
    else:
        wrong_std = {**problem.policy_kwargs, "log_std_init": float(np.log(1.6 * SIGMA))}
        drawn = collect_dataset(
            problem.env_id, tasks, behaviours, problem.source_episodes, seed=seed, policy=problem.policy,
            policy_kwargs=wrong_std,
        )  # fmt: skip
    recorded = collect_dataset(
        problem.env_id, tasks, behaviours, 1, seed=seed, policy=problem.policy, policy_kwargs=problem.policy_kwargs
    )
    return TrajectoryDataset(**_arrays(drawn), components=recorded.components)


def _arrays(data: TrajectoryDataset) -> dict[str, np.ndarray]:
    keys = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated", "component")
    return {key: getattr(data, key) for key in keys}


#: replications per problem: default suite / slow suite
REPLICATIONS = {False: 60, True: 400}
_CACHE: dict[tuple[str, bool], PolicyReplications] = {}


def replications(name: str, slow: bool) -> PolicyReplications:
    if (name, slow) not in _CACHE:
        seed = 10 + list(PROBLEMS).index(name) + (100 if slow else 0)
        _CACHE[name, slow] = replicate(PROBLEMS[name], REPLICATIONS[slow], seed, with_wrong=slow)
    return _CACHE[name, slow]


def _check_unbiased(name: str, label: str, slow: bool) -> None:
    result = replications(name, slow).verdict(label)
    assert result.unbiased, result.describe(f"{name} {label}")
    assert result.detectable <= DETECTABLE[slow][name][label], result.describe(f"{name} {label}: too little power")


@pytest.mark.parametrize("label", list(ESTIMATORS))
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_estimator_agrees_with_the_independent_reference(name: str, label: str) -> None:
    _check_unbiased(name, label, slow=False)


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_the_reference_gradient_is_clearly_non_zero(name: str) -> None:
    reference = replications(name, slow=False).reference
    z_signal = reference.mean(axis=0) / (reference.std(axis=0, ddof=1) / np.sqrt(reference.shape[0]))
    assert np.max(np.abs(z_signal)) > 4.0, f"the reference gradient is too weak to test against (z {z_signal})"


@pytest.mark.slow
@pytest.mark.parametrize("label", list(ESTIMATORS))
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_estimator_agrees_with_the_independent_reference_slow(name: str, label: str) -> None:
    _check_unbiased(name, label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_the_check_rejects_sources_with_a_wrong_behaviour(name: str) -> None:
    data = replications(name, slow=True)
    assert not data.verdict("PD-MIS-wrong").unbiased, data.verdict("PD-MIS-wrong").describe(name)
    assert data.verdict("PD-MIS").unbiased
