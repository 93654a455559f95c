"""
Estimated models of tasks that share their dynamics: MountainCarContinuous-v0 sources differing only in
``goal_velocity`` (the termination), GP target and source models, deterministic dynamics (pseudo-likelihood).

The weights must then be the policies' ratios (the models cancel), so the ESS stays a sizeable fraction of the
stored trajectories; a poor estimated model is named in a warning and logged (``train/model_disagreement``).
"""

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import logsumexp

from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.log_space import policy_prefix
from sb3_mistransfer.estimators.ess import effective_sample_size
from sb3_mistransfer.models.pooling import POOL_TOLERANCE, excess_per_trajectory, indistinguishable_groups
from sb3_mistransfer.models.pseudo_likelihood import DeterministicDynamicsWarning

CAR = "MountainCarContinuous-v0"
#: behaviour gains near the learner's start (0, 0): the policies' ratios of the source trajectories are near 1
NEAR_GAINS = [[0.0, 0.0], [0.05, 0.5]]


def car_sources(episodes: int = 2, gains: Any = NEAR_GAINS, seed: int = 0) -> Any:
    tasks = [{"goal_velocity": 0.02}, {"goal_velocity": 0.05}]
    return collect_dataset(CAR, tasks=tasks, policy_params=gains, episodes_per_pair=episodes, seed=seed)


def car_learner(sources: Any, **kwargs: Any) -> MISGPOMDP:
    settings: dict[str, Any] = {
        "estimator": "PD-MIS",
        "model_estimator": "gp",
        "source_models": "estimated",
        "optimizer": "adam",
        "learning_rate": 1e-2,
        "n_min": 3,
        "ess_min": 10,
        "seed": 0,
    }
    return MISGPOMDP(gym.make(CAR), sources=sources, **{**settings, **kwargs})


def learn_iterations(model: MISGPOMDP, iterations: int) -> None:
    """Run ``iterations`` batches of at least ``n_min`` episodes (the first adaptive batch may be larger)."""
    for _ in range(iterations):
        model.learn(3 * 999, reset_num_timesteps=False)


def current_ess(model: MISGPOMDP) -> float:
    """The learner's per-decision ESS at its current parameters (minimum over t)."""
    buffer = model.trajectory_buffer
    assert buffer is not None
    log_weights = buffer.log_mis_weights(model.policy.density_family(), model.get_policy_params())
    return min(effective_sample_size(w) for w in np.exp(log_weights).T)


def policy_only_ess(model: MISGPOMDP) -> float:
    """The ESS of the balance-heuristic weights with the dynamics cancelled (per-decision: minimum over t)."""
    buffer = model.trajectory_buffer
    assert buffer is not None
    obs, act, mask = buffer.observations, buffer.actions, buffer.mask
    current = policy_prefix(model.policy.density_family(), model.get_policy_params(), obs, act, mask)
    terms = [np.log(c.size) + policy_prefix(c.family, c.params, obs, act, mask) for c in buffer.components]
    weights = np.exp(current - logsumexp(np.stack(terms, axis=-1), axis=-1) + np.log(len(buffer)))
    return min(effective_sample_size(weights[:, t]) for t in range(buffer.horizon))


def test_identical_dynamics_keep_the_weights_of_the_policies() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeterministicDynamicsWarning)
        model = car_learner(car_sources())
        n_sources = len(model.trajectory_buffer)  # type: ignore[arg-type]
        learn_iterations(model, 3)
    buffer = model.trajectory_buffer
    assert buffer is not None and model._n_updates == 3
    # One model for the two source tasks and the target: every density cancels from every weight.
    models = {id(task.model) for task in buffer.tasks[1:]}
    assert len(models) == 1
    assert model.target_model_estimator.shared_with == [task.key for task in buffer.tasks[1:]]  # type: ignore[union-attr]
    np.testing.assert_allclose(current_ess(model), policy_only_ess(model), rtol=1e-9)
    # Before the fix every source trajectory had a log-weight below -30 and the ESS was that of the target batches.
    assert model.last_ess >= 0.7 * len(buffer)  # 0.61 before
    source_weights = model.last_weights[:n_sources, -1]  # type: ignore[index]
    assert source_weights.mean() > 0.3
    assert model.target_model_estimator.diagnostics()["disagreement"] == 0.0  # type: ignore[union-attr]


def test_source_tasks_of_identical_dynamics_are_pooled_and_others_are_not() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeterministicDynamicsWarning)
        car = car_learner(car_sources(), source_model_kwargs={"pool_indistinguishable": False})
        pendulum_sources = collect_dataset(
            "Pendulum-v1", [{"g": 8.0}, {"g": 12.0}], [[0.0, -2.0, -0.5], [0.0, -5.0, -1.0]], episodes_per_pair=2, seed=0
        )
        pendulum = MISGPOMDP(
            gym.make("Pendulum-v1"),
            sources=pendulum_sources,
            model_estimator="gp",
            source_models="estimated",
            source_model_kwargs={"pool_indistinguishable": False},
            seed=0,
        )
    for learner, same in ((car, True), (pendulum, False)):
        separate = learner._estimated_source_models
        assert len({id(m) for m in separate.values()}) == 2  # not pooled when asked not to
        (a, b), lengths = separate.values(), learner.trajectory_buffer.lengths  # type: ignore[union-attr]
        excess = [excess_per_trajectory(a, b, lengths.mean()), excess_per_trajectory(b, a, lengths.mean())]
        lengths_by_task = dict.fromkeys(separate, float(lengths.mean()))
        groups = indistinguishable_groups(separate, lengths_by_task)
        if same:  # the same law: each model explains the other task's held-out transitions
            assert max(excess) < POOL_TOLERANCE and len(groups) == 1
        else:  # g = 8 and g = 12 differ by far more than a nat per trajectory
            assert min(excess) > 10 * POOL_TOLERANCE and len(groups) == 2


def test_a_poor_target_model_is_logged_and_named_in_one_warning() -> None:
    poor = {"max_gp_samples": 3, "pool_indistinguishable": False}  # 3 transitions of a 999-step episode
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = car_learner(car_sources(episodes=1), model_estimator_kwargs=poor)
        learn_iterations(model, 2)
    messages = [str(w.message) for w in caught if "disagree by" in str(w.message)]
    assert len(messages) == 1, messages
    assert "goal_velocity" in messages[0] and "max_gp_samples" in messages[0]
    diagnostics = model.target_model_estimator.diagnostics()  # type: ignore[union-attr]
    assert diagnostics["disagreement"] > 20.0 and diagnostics["shared_sources"] == 0.0


@pytest.mark.slow
def test_identical_dynamics_keep_the_ess_over_a_longer_run() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeterministicDynamicsWarning)
        model = car_learner(car_sources(episodes=3))
        learn_iterations(model, 10)
    assert np.isfinite(model.get_policy_params()).all()
    # The policies move away from the sources' over 999-step episodes: what is left of the ESS is theirs alone.
    np.testing.assert_allclose(current_ess(model), policy_only_ess(model), rtol=1e-9)
    assert model.last_ess >= 0.15 * len(model.trajectory_buffer)  # type: ignore[arg-type]
    assert model.target_model_estimator.diagnostics()["disagreement"] == 0.0  # type: ignore[union-attr]
