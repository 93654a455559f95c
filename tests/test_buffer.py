"""
TrajectoryBuffer: the incremental log-density caches against a brute-force recomputation.

The brute force keeps its own copy of every component's data and recomputes every prefix log-density
``L_j(i, t)`` of every trajectory under every component from scratch (logsumexp over components), then the
balance-heuristic weights, own-component weights and mixture control variates. Models are hand-written
Gaussians ``s' ~ N(A s + B a, std^2)`` (1-D) so the test does not depend on the envs package, except for one
integration test with the LQG env's exact models.
"""

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.special import logsumexp

from sb3_mistransfer import estimators as est
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.distributions import PAPER_LOG_STD, density_family, linear_density
from sb3_mistransfer.common.episodes import EpisodeBatch
from sb3_mistransfer.dataset import Component, TrajectoryDataset, task_key

ENV_ID = "hand/Gaussian1D-v0"
HORIZON = 5
GAMMA = 0.95
TARGET_TASK = {"A": 1.0, "B": 1.0}


class GaussianModel:
    """``log N(s'; A s + B a, std^2)``; counts its calls; optionally zero density outside ``|s'| <= support``."""

    def __init__(self, A: float, B: float, std: float = 0.3, support: float | None = None) -> None:
        self.A, self.B, self.std, self.support = A, B, std, support
        self.calls = 0

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        mean = self.A * obs[:, 0] + self.B * actions[:, 0]
        value = -0.5 * ((next_obs[:, 0] - mean) / self.std) ** 2 - math.log(self.std) - 0.5 * math.log(2 * math.pi)
        if self.support is not None:
            value = np.where(np.abs(next_obs[:, 0]) <= self.support, value, -np.inf)
        return value


def target_reward(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    return -(obs[:, 0] ** 2) - 0.5 * actions[:, 0] ** 2 + 0.1 * next_obs[:, 0]


@dataclass
class Added:
    meta: Component
    arrays: dict[str, np.ndarray]


@dataclass
class World:
    """Models by task key and a copy of everything added, in order."""

    target_model: GaussianModel = field(default_factory=lambda: GaussianModel(**TARGET_TASK))
    models: dict[str, GaussianModel] = field(default_factory=dict)
    added: list[Added] = field(default_factory=list)

    def resolver(self, meta: Component) -> GaussianModel:
        key = meta.task_key
        if key not in self.models:
            self.models[key] = GaussianModel(meta.task["A"], meta.task["B"], support=meta.task.get("support"))
        return self.models[key]

    def model_of(self, meta: Component) -> GaussianModel:
        return self.target_model if meta.task_key == task_key(ENV_ID, TARGET_TASK) else self.resolver(meta)


def make_buffer(
    world: World, cv_groups: str = "task", reward_fn: Callable | None = target_reward, **kwargs: Any
) -> TrajectoryBuffer:
    return TrajectoryBuffer(
        horizon=HORIZON,
        obs_dim=1,
        action_dim=1,
        gamma=GAMMA,
        target_key=task_key(ENV_ID, TARGET_TASK),
        target_model=world.target_model,
        model_resolver=world.resolver,
        target_reward_fn=reward_fn,
        cv_groups=cv_groups,  # type: ignore[arg-type]
        initial_capacity=kwargs.pop("initial_capacity", 2),
        **kwargs,
    )


def make_meta(theta: float | list[float], task: dict[str, Any], origin: str = "source", **policy_kwargs: Any) -> Component:
    return Component(
        env_id=ENV_ID,
        task=task,
        policy="LinearPolicy",
        policy_kwargs=policy_kwargs,
        policy_params=np.atleast_1d(np.asarray(theta, dtype=np.float64)),
        origin=origin,
    )


def simulate(meta: Component, n: int, rng: np.random.Generator, horizon: int = HORIZON) -> dict[str, np.ndarray]:
    """Episodes of the component's own policy and task; random lengths (early termination) and noise."""
    family = density_family(meta.policy, meta.policy_kwargs, 1, 1)
    model = GaussianModel(meta.task["A"], meta.task["B"])
    obs = np.zeros((n, horizon, 1))
    act, nxt = np.zeros_like(obs), np.zeros_like(obs)
    x = rng.uniform(-2.0, 2.0, size=(n, 1))
    for t in range(horizon):
        obs[:, t] = x
        act[:, t] = family.sample(meta.policy_params, x, rng)
        x = model.A * x + model.B * act[:, t] + model.std * rng.standard_normal(x.shape)
        nxt[:, t] = x
    lengths = rng.integers(2, horizon + 1, size=n)
    lengths[0] = horizon
    return {
        "observations": obs,
        "actions": act,
        "rewards": rng.normal(size=(n, horizon)),
        "next_observations": nxt,
        "lengths": lengths,
        "terminated": lengths < horizon,
        "truncated": lengths == horizon,
    }


def add(buffer: TrajectoryBuffer, world: World, meta: Component, arrays: dict[str, np.ndarray]) -> int:
    index = buffer.add_component(meta, EpisodeBatch(**arrays))
    world.added.append(Added(meta, arrays))
    return index


# -- brute force ----------------------------------------------------------------------------------------------


def current_family(learn_log_std: bool = False) -> Any:
    return linear_density({}, 1, 1, learn_log_std=learn_log_std)


def brute_force(world: World, theta: np.ndarray, cv_groups: str, family: Any = None) -> dict[str, np.ndarray]:
    family = family or current_family()
    data = {key: np.concatenate([a.arrays[key] for a in world.added]) for key in world.added[0].arrays}
    comp = np.concatenate([np.full(a.arrays["lengths"].shape[0], j) for j, a in enumerate(world.added)])
    n = comp.shape[0]
    sizes = np.array([a.arrays["lengths"].shape[0] for a in world.added], dtype=np.float64)
    mask = np.arange(HORIZON)[None, :] < data["lengths"][:, None]
    s, a, s2 = data["observations"], data["actions"], data["next_observations"]

    def prefix(step: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        values = np.zeros((n, HORIZON))
        for i in range(n):
            for t in range(int(data["lengths"][i])):
                values[i, t] = step(s[i, t][None], a[i, t][None], s2[i, t][None])[0]
        return np.cumsum(values, axis=1)

    log_q = []
    for added in world.added:
        fam = density_family(added.meta.policy, added.meta.policy_kwargs, 1, 1)
        model = world.model_of(added.meta)
        log_q.append(
            prefix(
                lambda x, u, y, fam=fam, meta=added.meta, model=model: (
                    fam.log_prob(meta.policy_params, x, u) + model.log_prob(x, u, y)
                )
            )
        )
    log_q_array = np.stack(log_q, axis=-1)
    log_target = prefix(lambda x, u, y: family.log_prob(theta, x, u) + world.target_model.log_prob(x, u, y))
    log_mixture = logsumexp(log_q_array + np.log(sizes), axis=-1)
    own = log_q_array[np.arange(n), :, comp]
    scores = np.zeros((n, HORIZON, family.n_gradient))
    scores[mask] = family.score(theta, s[mask], a[mask])

    target_key_ = task_key(ENV_ID, TARGET_TASK)
    is_target = [added.meta.task_key == target_key_ for added in world.added]
    groups: list[list[int]] = []
    if cv_groups == "component":
        groups = [[j] for j in range(len(world.added))]
    elif cv_groups == "task":
        keys: list[str] = []
        for added, target in zip(world.added, is_target, strict=True):
            if not target and added.meta.task_key not in keys:
                keys.append(added.meta.task_key)
        groups = [[j for j, x in enumerate(world.added) if x.meta.task_key == key] for key in keys]
        targets = [j for j, target in enumerate(is_target) if target]
        if len(targets) == 1:
            groups.append(targets)
        elif targets:
            groups += [targets[:-1], targets[-1:]]
    psi = np.zeros((n, HORIZON, len(groups)))
    group_sizes = np.array([sizes[g].sum() for g in groups])
    for k, g in enumerate(groups):
        log_group = logsumexp(log_q_array[..., g] + np.log(sizes[g]), axis=-1) - np.log(group_sizes[k])
        psi[..., k] = np.exp(log_group - (log_mixture - np.log(n))) - 1.0

    rewards = np.where(mask, data["rewards"], 0.0)
    for j, target in enumerate(is_target):
        if not target:
            rows = comp == j
            rescored = np.zeros((int(rows.sum()), HORIZON))
            m = mask[rows]
            rescored[m] = target_reward(s[rows][m], a[rows][m], s2[rows][m])
            rewards[rows] = rescored
    return {
        "comp": comp,
        "mask": mask,
        "log_mixture": log_mixture,
        "log_mis": log_target - log_mixture + np.log(n),
        "log_is": log_target - own,
        "log_target": log_target,
        "psi": psi,
        "alpha_groups": group_sizes / n,
        "scores": np.cumsum(scores, axis=1),
        "rewards": rewards,
        "raw_rewards": np.where(mask, data["rewards"], 0.0),
        "data": data,
    }


def assert_columns_match(psi: np.ndarray, alpha: np.ndarray, expected_psi: np.ndarray, expected_alpha: np.ndarray) -> None:
    """Same set of control-variate columns (with their group proportions), in any order."""
    assert psi.shape == expected_psi.shape, (psi.shape, expected_psi.shape)
    unmatched = list(range(psi.shape[2]))
    for k in range(expected_psi.shape[2]):
        found = [
            m
            for m in unmatched
            if np.isclose(alpha[m], expected_alpha[k], rtol=1e-12)
            and np.allclose(psi[..., m], expected_psi[..., k], rtol=1e-9, atol=1e-9)
        ]
        assert found, f"no buffer control variate matches expected group {k}"
        unmatched.remove(found[0])


def check_against_brute_force(buffer: TrajectoryBuffer, world: World, theta: np.ndarray, family: Any = None) -> dict:
    family = family or current_family()
    expected = brute_force(world, theta, buffer.cv_groups, family)
    np.testing.assert_array_equal(buffer.component, expected["comp"])
    np.testing.assert_array_equal(buffer.mask, expected["mask"])
    np.testing.assert_allclose(buffer.log_mixture(), expected["log_mixture"], rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(buffer.log_target(family, theta), expected["log_target"], rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(buffer.log_mis_weights(family, theta), expected["log_mis"], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(buffer.log_is_weights(family, theta), expected["log_is"], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(buffer.cumulative_scores(family, theta), expected["scores"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(buffer.rewards, expected["rewards"], rtol=1e-14, atol=0)
    np.testing.assert_allclose(buffer.discounted_rewards(), expected["rewards"] * GAMMA ** np.arange(HORIZON), rtol=1e-14)
    psi, alpha = buffer.control_variates()
    assert_columns_match(psi, alpha, expected["psi"], expected["alpha_groups"])
    np.testing.assert_allclose(psi @ alpha if alpha.size else 0.0, 0.0, atol=1e-9)  # sum_g alpha_g psi_g = 0
    return expected


def sequence(rng: np.random.Generator) -> list[tuple[Component, dict[str, np.ndarray]]]:
    """Sources of three tasks (one with another std, one with polynomial features) interleaved with target batches."""
    source_a, source_b, source_c = {"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.85}, {"A": 0.95, "B": 0.9}
    plan = [
        (make_meta(-0.2, source_a), 3),
        (make_meta(-0.5, source_b), 4),
        (make_meta(-0.3, TARGET_TASK, origin="target"), 2),
        (make_meta(-0.6, source_a, log_std_init=-0.8), 3),
        (make_meta(-0.35, TARGET_TASK, origin="target"), 3),
        (make_meta(-0.4, TARGET_TASK, origin="target"), 2),
        (make_meta(-0.45, source_c, features="polynomial", degree=1, scale=2.0), 2),
        (make_meta(-0.42, TARGET_TASK, origin="target"), 3),
    ]
    return [(meta, simulate(meta, n, rng)) for meta, n in plan]


THETA = np.array([-0.38])


# -- tests ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cv_groups", ["task", "component", "none"])
def test_incremental_caches_equal_brute_force(cv_groups: str) -> None:
    world = World()
    buffer = make_buffer(world, cv_groups)
    for k, (meta, arrays) in enumerate(sequence(np.random.default_rng(0))):
        assert add(buffer, world, meta, arrays) == k
        assert buffer.n_components == k + 1 and len(buffer) == sum(len(a.arrays["lengths"]) for a in world.added)
        check_against_brute_force(buffer, world, THETA)
    np.testing.assert_array_equal(buffer.component_sizes, [3, 4, 2, 3, 3, 2, 2, 3])
    assert buffer.n_target_components == 4
    psi, alpha = buffer.control_variates()
    expected_groups = {"task": 5, "component": 8, "none": 0}[cv_groups]  # 3 source tasks + past + current batch
    assert psi.shape[2] == alpha.shape[0] == expected_groups


def test_policy_cache_follows_theta_and_family() -> None:
    world = World()
    buffer = make_buffer(world, "component")
    items = sequence(np.random.default_rng(1))
    for meta, arrays in items[:3]:
        add(buffer, world, meta, arrays)
    for theta in (THETA, np.array([-0.1]), THETA):
        check_against_brute_force(buffer, world, theta)
    learned = current_family(learn_log_std=True)
    assert buffer.cumulative_scores(learned, THETA).shape == (len(buffer), HORIZON, 2)
    check_against_brute_force(buffer, world, THETA, learned)
    other_std = linear_density({"log_std_init": -0.5}, 1, 1)
    check_against_brute_force(buffer, world, THETA, other_std)
    for meta, arrays in items[3:5]:  # new rows after the cache was filled
        add(buffer, world, meta, arrays)
        check_against_brute_force(buffer, world, THETA, other_std)
    check_against_brute_force(buffer, world, THETA)


def test_weights_are_one_on_policy() -> None:
    world = World()
    buffer = make_buffer(world, "component")
    rng = np.random.default_rng(2)
    for n in (3, 2, 4):
        meta = make_meta(THETA, TARGET_TASK, origin="target", log_std_init=PAPER_LOG_STD)
        add(buffer, world, meta, simulate(meta, n, rng))
    family = current_family()
    assert np.max(np.abs(buffer.log_mis_weights(family, THETA))) < 1e-10
    assert np.max(np.abs(buffer.log_is_weights(family, THETA))) < 1e-10
    psi, _ = buffer.control_variates()
    assert np.max(np.abs(psi)) < 1e-10
    weights = est.weights_from_log(buffer.log_mis_weights(family, THETA))
    assert est.per_decision_effective_sample_size(weights) == pytest.approx(len(buffer))


def test_per_decision_weights_at_the_last_step_are_trajectory_weights() -> None:
    world = World()
    buffer = make_buffer(world, "task")
    for meta, arrays in sequence(np.random.default_rng(3))[:5]:
        add(buffer, world, meta, arrays)
    family = current_family()
    log_w = buffer.log_mis_weights(family, THETA)
    lengths = buffer.lengths
    assert np.any(lengths < HORIZON)
    # Whole-trajectory weight from full sums (no prefixes): p_theta(tau) / q_alpha(tau).
    full = np.zeros(len(buffer))
    for i in range(len(buffer)):
        L = int(lengths[i])
        s, a, s2 = buffer.observations[i, :L], buffer.actions[i, :L], buffer.next_observations[i, :L]
        log_p = np.sum(family.log_prob(THETA, s, a) + world.target_model.log_prob(s, a, s2))
        log_q = [
            math.log(x.arrays["lengths"].shape[0])
            + np.sum(density_family(x.meta.policy, x.meta.policy_kwargs, 1, 1).log_prob(x.meta.policy_params, s, a))
            + np.sum(world.model_of(x.meta).log_prob(s, a, s2))
            for x in world.added
        ]
        full[i] = log_p - logsumexp(log_q) + math.log(len(buffer))
    np.testing.assert_allclose(log_w[:, -1], full, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(log_w[np.arange(len(buffer)), lengths - 1], log_w[:, -1])  # frozen after the end


def snapshot(buffer: TrajectoryBuffer) -> dict[str, Any]:
    family = current_family()
    psi, alpha = buffer.control_variates()
    return {
        "n": len(buffer),
        "n_components": buffer.n_components,
        "n_tasks": len(buffer.tasks),
        "group_sizes": list(buffer.group_sizes),
        "metadata": json.dumps(buffer.component_metadata()),
        "arrays": {
            k: getattr(buffer, k).copy()
            for k in ("observations", "actions", "next_observations", "rewards", "mask", "lengths", "component")
        },
        "log_mixture": buffer.log_mixture().copy(),
        "log_mis": buffer.log_mis_weights(family, THETA).copy(),
        "log_is": buffer.log_is_weights(family, THETA).copy(),
        "psi": psi.copy(),
        "alpha": alpha.copy(),
    }


def assert_unchanged(before: dict[str, Any], after: dict[str, Any]) -> None:
    for key, value in before.items():
        if isinstance(value, dict):
            for name, array in value.items():
                np.testing.assert_array_equal(after[key][name], array, err_msg=name)
        elif isinstance(value, np.ndarray):
            np.testing.assert_array_equal(after[key], value, err_msg=key)
        else:
            assert after[key] == value, key


@pytest.mark.parametrize("cv_groups", ["task", "component"])
def test_refused_component_leaves_the_buffer_unchanged(cv_groups: str) -> None:
    world = World()
    buffer = make_buffer(world, cv_groups)
    items = sequence(np.random.default_rng(4))
    for meta, arrays in items[:3]:
        add(buffer, world, meta, arrays)
    before = snapshot(buffer)
    rng = np.random.default_rng(5)
    good_meta = make_meta(-0.3, TARGET_TASK, origin="target")
    good = simulate(good_meta, 3, rng)

    with pytest.raises(ValueError, match="behaviour parameters have 2 entries"):
        buffer.add_component(make_meta([-0.3, 0.1], TARGET_TASK, origin="target"), EpisodeBatch(**good))
    nan_obs = {**good, "observations": good["observations"].copy()}
    nan_obs["observations"][1, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"observations .* non-finite"):
        buffer.add_component(good_meta, EpisodeBatch(**nan_obs))
    nan_reward = {**good, "rewards": good["rewards"].copy()}
    nan_reward["rewards"][0, 0] = np.inf
    with pytest.raises(ValueError, match=r"rewards .* non-finite"):
        buffer.add_component(good_meta, EpisodeBatch(**nan_reward))
    # A new task whose own model gives the data zero density: the task must not be registered either.
    bounded_task = {"A": 0.7, "B": 1.0, "support": 1.0}
    bounded_meta = make_meta(-0.3, bounded_task)
    far = {**good, "next_observations": good["next_observations"] + 50.0}
    with pytest.raises(ValueError, match="zero density"):
        buffer.add_component(bounded_meta, EpisodeBatch(**far))
    # A resolver that cannot build the model of a new task.
    buffer.model_resolver = lambda meta: (_ for _ in ()).throw(ValueError("no model for this task"))
    with pytest.raises(ValueError, match="no model"):
        buffer.add_component(make_meta(-0.3, {"A": 2.0, "B": 2.0}), EpisodeBatch(**good))
    buffer.model_resolver = world.resolver
    with pytest.raises(ValueError, match="at least one trajectory"):
        buffer.add_component(good_meta, EpisodeBatch(**{k: v[:0] for k, v in good.items()}))
    bad_reward = make_buffer(world, cv_groups, reward_fn=lambda s, a, s2: np.zeros(1))
    with pytest.raises(ValueError, match="reward_fn"):
        bad_reward.add_component(items[0][0], EpisodeBatch(**items[0][1]))
    assert len(bad_reward) == 0 and bad_reward.n_components == 0

    assert_unchanged(before, snapshot(buffer))
    # ... and the buffer still works: the next valid components are cached exactly.
    for meta, arrays in [(good_meta, good), *items[3:6]]:
        add(buffer, world, meta, arrays)
        check_against_brute_force(buffer, world, THETA)


def test_set_target_model_recomputes_only_the_target_column() -> None:
    world = World()
    buffer = make_buffer(world, "task")
    for meta, arrays in sequence(np.random.default_rng(6))[:6]:
        add(buffer, world, meta, arrays)
    source_calls = {key: model.calls for key, model in world.models.items()}
    estimated = GaussianModel(1.05, 0.95, std=0.35)
    buffer.set_target_model(estimated)
    assert estimated.calls == 1  # one vectorised evaluation of the target column
    assert {key: model.calls for key, model in world.models.items()} == source_calls  # sources untouched
    world.target_model = estimated
    check_against_brute_force(buffer, world, THETA)
    # New rows after the change use the new target model too.
    meta = make_meta(-0.37, TARGET_TASK, origin="target")
    add(buffer, world, meta, simulate(meta, 3, np.random.default_rng(7)))
    check_against_brute_force(buffer, world, THETA)


def test_source_rewards_are_rescored_and_target_rewards_kept() -> None:
    world = World()
    buffer = make_buffer(world, "task")
    items = sequence(np.random.default_rng(8))[:3]
    for meta, arrays in items:
        add(buffer, world, meta, arrays)
    sizes = [len(a["lengths"]) for _, a in items]
    target_rows = slice(sizes[0] + sizes[1], sum(sizes))
    mask = buffer.mask
    np.testing.assert_array_equal(buffer.rewards[target_rows], np.where(mask[target_rows], items[2][1]["rewards"], 0.0))
    source = slice(0, sizes[0])
    s, a, s2 = buffer.observations[source], buffer.actions[source], buffer.next_observations[source]
    m = mask[source]
    np.testing.assert_allclose(buffer.rewards[source][m], target_reward(s[m], a[m], s2[m]), rtol=1e-14)
    assert np.all(buffer.rewards[~mask] == 0.0)
    # Without a target reward function the recorded rewards are used for every component.
    plain = make_buffer(World(), "task", reward_fn=None)
    for meta, arrays in items:
        plain.add_component(meta, EpisodeBatch(**arrays))
    np.testing.assert_array_equal(plain.rewards, np.where(mask, np.concatenate([a["rewards"] for _, a in items]), 0.0))


def test_to_dataset_round_trip(tmp_path: Path) -> None:
    world = World()
    buffer = make_buffer(world, "task")
    for meta, arrays in sequence(np.random.default_rng(9))[:6]:
        add(buffer, world, meta, arrays)
    ds = buffer.to_dataset()
    expected = brute_force(world, THETA, "task")
    assert ds.n_components == buffer.n_components and ds.horizon == HORIZON
    np.testing.assert_array_equal(ds.rewards, expected["raw_rewards"])  # recorded, not re-scored
    np.testing.assert_array_equal(ds.lengths, expected["data"]["lengths"])
    np.testing.assert_array_equal(ds.observations[ds.mask], expected["data"]["observations"][expected["mask"]])
    assert [c.to_json() for c in ds.components] == [x.meta.to_json() for x in world.added]
    path = ds.save(tmp_path / "buffer.npz")
    rebuilt = make_buffer(World(), "task")
    rebuilt.add_dataset(TrajectoryDataset.load(path))
    family = current_family()
    np.testing.assert_array_equal(rebuilt.rewards, buffer.rewards)
    np.testing.assert_allclose(rebuilt.log_mixture(), buffer.log_mixture(), rtol=1e-13)
    np.testing.assert_allclose(rebuilt.log_mis_weights(family, THETA), buffer.log_mis_weights(family, THETA), rtol=1e-13)
    psi_a, alpha_a = rebuilt.control_variates()
    psi_b, alpha_b = buffer.control_variates()
    assert_columns_match(psi_a, alpha_a, psi_b, alpha_b)
    with pytest.raises(ValueError, match="no trajectories"):
        make_buffer(World()).to_dataset()


def test_add_dataset_validation_and_horizon_handling() -> None:
    rng = np.random.default_rng(10)
    meta = make_meta(-0.3, {"A": 0.9, "B": 1.1})
    long = simulate(meta, 3, rng, horizon=HORIZON + 3)
    long["lengths"] = np.array([HORIZON + 3, HORIZON + 1, 2])
    long_ds = TrajectoryDataset(**long, component=np.zeros(3, dtype=int), components=[meta])
    buffer = make_buffer(World(), "task")
    buffer.add_dataset(long_ds)  # longer episodes are cut to the target horizon and marked truncated
    np.testing.assert_array_equal(buffer.lengths, [HORIZON, HORIZON, 2])
    np.testing.assert_array_equal(buffer.to_dataset().truncated, [True, True, long["truncated"][2]])
    np.testing.assert_array_equal(buffer.observations, long["observations"][:, :HORIZON] * buffer.mask[..., None])

    short = simulate(meta, 2, rng, horizon=HORIZON - 2)
    short["lengths"] = np.array([HORIZON - 2, HORIZON - 2])
    short["terminated"] = np.array([False, False])
    short_ds = TrajectoryDataset(**short, component=np.zeros(2, dtype=int), components=[meta])
    with pytest.raises(ValueError, match="shorter than the target horizon"):
        make_buffer(World()).add_dataset(short_ds)
    recorded = Component(**{**meta.__dict__, "info": {"max_episode_steps": HORIZON - 1}})
    with pytest.raises(ValueError, match="collected with horizon"):
        make_buffer(World()).add_dataset(TrajectoryDataset(**long, component=np.zeros(3, dtype=int), components=[recorded]))
    two_d = TrajectoryDataset(
        np.zeros((1, HORIZON, 2)), np.zeros((1, HORIZON, 1)), np.zeros((1, HORIZON)), np.zeros((1, HORIZON, 2)),
        [HORIZON], [False], [True], [0], [make_meta([0.1, 0.2], {"A": 1.0, "B": 1.0})],
    )  # fmt: skip
    with pytest.raises(ValueError, match="differ from the target"):
        make_buffer(World()).add_dataset(two_d)
    with pytest.raises(ValueError, match="cv_groups"):
        make_buffer(World(), "everything")


def test_buffer_reproduces_the_reference_vectors() -> None:
    """The vector file's dataset through the buffer (per-component CVs) gives the file's estimator values."""
    raw = json.loads((Path(__file__).parent / "estimators" / "data" / "lqg_estimators.json").read_text())
    s, a, r, s2 = (np.asarray(raw[k])[..., None] for k in ("s", "a", "r", "s_next"))
    r = r[..., 0]
    comp = np.asarray(raw["comp"])
    horizon = s.shape[1]
    models = {}
    target_key_ = task_key(ENV_ID, raw["target"])

    def resolver(meta: Component) -> GaussianModel:
        return models.setdefault(meta.task_key, GaussianModel(meta.task["A"], meta.task["B"], std=raw["env_std"]))

    buffer = TrajectoryBuffer(
        horizon, 1, 1, raw["gamma"], target_key_, GaussianModel(1.0, 1.0, std=raw["env_std"]), resolver,
        cv_groups="component",
    )  # fmt: skip
    log_std = math.log(raw["policy_std"])
    for j, c in enumerate(raw["components"]):
        rows = comp == j
        meta = make_meta(c["theta"], {"A": c["A"], "B": c["B"]}, log_std_init=log_std)
        n_j = int(rows.sum())
        episodes = EpisodeBatch.from_arrays(
            s[rows], a[rows], r[rows], s2[rows], np.full(n_j, horizon), np.zeros(n_j, bool), np.ones(n_j, bool)
        )
        buffer.add_component(meta, episodes)
    family = linear_density({"log_std_init": log_std}, 1, 1)
    theta = np.array([raw["theta"]])
    w = est.weights_from_log(buffer.log_mis_weights(family, theta))
    w_is = est.weights_from_log(buffer.log_is_weights(family, theta))
    G = buffer.cumulative_scores(family, theta)
    disc = buffer.discounted_rewards()
    R = disc.sum(axis=1)
    psi, alpha_groups = buffer.control_variates()
    alpha = buffer.component_sizes / len(buffer)
    values = {
        "IS": est.trajectory_gradient(w_is[:, -1], G[:, -1], R),
        "PD-IS": est.per_decision_gradient(w_is, G, disc),
        "MIS": est.trajectory_gradient(w[:, -1], G[:, -1], R),
        "PD-MIS": est.per_decision_gradient(w, G, disc),
        "CV": est.cv_gradient(w[:, -1], G[:, -1], R, psi[:, -1], alpha_groups, buffer.component, alpha, fit="insample"),
        "PDCV": est.pdcv_gradient(w, G, disc, psi, alpha_groups, buffer.component, alpha, fit="insample"),
        "CV_crossfit2": est.cv_gradient(w[:, -1], G[:, -1], R, psi[:, -1], alpha_groups, buffer.component, alpha, n_folds=2),
        "PDCV_crossfit2": est.pdcv_gradient(w, G, disc, psi, alpha_groups, buffer.component, alpha, n_folds=2),
        "ESS_MIS": est.effective_sample_size(w[:, -1]),
        "ESS_PD": est.per_decision_effective_sample_size(w),
    }
    for name, value in values.items():
        expected = raw["expected"][name]
        assert float(np.asarray(value).reshape(-1)[0]) == pytest.approx(expected, rel=1e-8, abs=1e-8), name


def test_with_the_lqg_env_models() -> None:
    """Integration with the envs package: exact LQG models (incl. bound atoms) and the env's reward function."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the mistransfer/* ids; installed with the package, never skipped)
    from sb3_mistransfer.dataset import collect_dataset
    from sb3_mistransfer.models import make_task_model

    lqg = "mistransfer/LQG1D-v0"
    sources = collect_dataset(
        lqg, tasks=[{"A": 0.9, "B": 1.1, "max_episode_steps": 6}, {"A": 1.1, "B": 0.9, "max_episode_steps": 6}],
        policy_params=[[-0.2], [-0.5]], episodes_per_pair=3, seed=0,
    )  # fmt: skip
    target_env = gym.make(lqg, max_episode_steps=6)
    unwrapped = target_env.unwrapped
    target_key_ = task_key(lqg, unwrapped.task)
    resolver = lambda meta: make_task_model(meta.env_id, meta.task)  # noqa: E731
    buffer = TrajectoryBuffer(6, 1, 1, 0.99, target_key_, unwrapped.transition_model, resolver, unwrapped.reward_fn)
    buffer.add_dataset(sources)
    batch = collect_dataset(lqg, tasks=[{"max_episode_steps": 6}], policy_params=[[-0.3]], episodes_per_pair=3, seed=1)
    buffer.add_dataset(batch)
    assert buffer.n_target_components == 1 and len(buffer.tasks) == 3
    merged = sources.merge(batch)
    family = current_family()
    theta = np.array([-0.3])
    # brute force with the env models
    log_q = []
    for c in merged.components:
        model = make_task_model(lqg, c.task)
        fam = density_family(c.policy, c.policy_kwargs, 1, 1)
        step = fam.log_prob(c.policy_params, merged.observations.reshape(-1, 1), merged.actions.reshape(-1, 1))
        step = step + model.log_prob(
            merged.observations.reshape(-1, 1), merged.actions.reshape(-1, 1), merged.next_observations.reshape(-1, 1)
        )
        log_q.append(np.cumsum(step.reshape(merged.n_trajectories, 6), axis=1))
    log_q_array = np.stack(log_q, axis=-1)
    sizes = merged.component_sizes
    log_mixture = logsumexp(log_q_array + np.log(sizes), axis=-1)
    np.testing.assert_allclose(buffer.log_mixture(), log_mixture, rtol=1e-12)
    log_target = log_q_array[..., -1]  # the target batch was collected at theta in the target task
    np.testing.assert_allclose(
        buffer.log_mis_weights(family, theta), log_target - log_mixture + np.log(len(buffer)), rtol=1e-10, atol=1e-10
    )
    rescored = unwrapped.reward_fn(
        merged.observations.reshape(-1, 1), merged.actions.reshape(-1, 1), merged.next_observations.reshape(-1, 1)
    ).reshape(merged.n_trajectories, 6)
    np.testing.assert_allclose(buffer.rewards, rescored, rtol=1e-14)
    np.testing.assert_array_equal(buffer.rewards[-3:], batch.rewards)
