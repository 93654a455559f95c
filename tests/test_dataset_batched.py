"""
collect_dataset on the batched envs: the same dataset distribution as the per-episode loop (two-sample tests,
independent seeds), the documented seeding reproduced by hand, and the per-episode fallback for other envs.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import envs  # noqa: F401  (registers the ids)
from envs.vec_env import copy_seeds
from sb3_mistransfer import collect_dataset
from sb3_mistransfer import collection as collection_module
from sb3_mistransfer.common.distributions import PAPER_LOG_STD

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}
#: family-wise level of each test's two-sample tests (Bonferroni)
ALPHA = 1e-3

CASES: dict[str, tuple[str, list[dict[str, Any]], list[list[float]], dict[str, Any] | None]] = {
    "lqg": (LQG, [{"A": 0.9, "B": 1.1}], [[-0.2], [-0.6]], None),
    # theta = 0 falls after ~10-60 steps, the other gain holds the pole ~40 steps on average
    "cartpole": (CARTPOLE, [{"masscart": 0.9, "length": 0.4}], [[0.0, 0.0, 0.0, 0.0], [0.01, 0.05, 0.3, 0.1]], None),
    "minigolf": (MINIGOLF, [{"friction": 0.1}], [[0.5, 2.0, 0.5, 0.0], [0.2, 4.0, -1.0, 0.5]], MINIGOLF_POLICY),
}


def lengths_p_value(a: np.ndarray, b: np.ndarray) -> float:
    """Chi-square homogeneity test of two samples of episode lengths, bins merged to >= 10 observations."""
    values, counts = np.unique(np.concatenate([a, b]), return_counts=True)
    if values.size == 1:
        return 1.0
    edges, total = [values[0]], 0
    for value, count in zip(values, counts, strict=True):
        total += count
        if total >= 10:
            edges.append(value + 1)
            total = 0
    edges[-1] = values[-1] + 1
    table = np.array([np.histogram(a, edges)[0], np.histogram(b, edges)[0]])
    return float(stats.chi2_contingency(table).pvalue) if table.shape[1] > 1 else 1.0


@pytest.mark.parametrize("name", sorted(CASES))
def test_batched_collection_has_the_distribution_of_the_per_episode_loop(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """
    Per component, 150 episodes each way (other seeds): KS on the initial states, the first actions and the
    returns, chi-square on the lengths, Bonferroni-corrected to ALPHA; plus the flags and metadata.
    """
    env_id, tasks, params, policy_kwargs = CASES[name]
    batched = collect_dataset(env_id, tasks, params, 150, seed=0, policy_kwargs=policy_kwargs)
    monkeypatch.setattr(collection_module, "batching_problem", lambda env: "the per-episode loop is forced")
    sequential = collect_dataset(env_id, tasks, params, 150, seed=1, policy_kwargs=policy_kwargs)
    assert [c.to_json() for c in batched.components] == [c.to_json() for c in sequential.components]
    p_values = []
    for j in range(batched.n_components):
        a, b = batched.rows(j), sequential.rows(j)
        returns_a, returns_b = batched.rewards[a].sum(axis=1), sequential.rewards[b].sum(axis=1)
        p_values.append(float(stats.ks_2samp(batched.observations[a, 0, 0], sequential.observations[b, 0, 0]).pvalue))
        p_values.append(float(stats.ks_2samp(batched.actions[a, 0, 0], sequential.actions[b, 0, 0]).pvalue))
        if np.ptp(returns_a) > 0 or np.ptp(returns_b) > 0:
            p_values.append(float(stats.ks_2samp(returns_a, returns_b).pvalue))
        p_values.append(lengths_p_value(batched.lengths[a], sequential.lengths[b]))
    assert min(p_values) > ALPHA / len(p_values), p_values
    for data in (batched, sequential):
        assert np.all(data.terminated != data.truncated), "an episode ends either in a terminal state or at the limit"
        assert np.all(data.truncated == (data.lengths == gym.make(env_id).spec.max_episode_steps) & ~data.terminated)
        last_next = data.next_observations[np.arange(data.n_trajectories), data.lengths - 1]
        np.testing.assert_array_equal(gym.make(env_id, **tasks[0]).unwrapped.is_terminal(last_next), data.terminated)
        valid = data.mask
        valid[:, 0] = False  # consecutive steps chain: s_{t+1} of step t is s of step t+1
        np.testing.assert_array_equal(data.observations[valid], data.next_observations[np.roll(valid, -1, axis=1)])


def test_seeding_is_as_documented() -> None:
    """Task k: child k of SeedSequence(seed) -> (env stream, policy stream); copy i = p * E + e reset with copy_seeds."""
    tasks = [{"A": 0.9}, {"A": 1.1, "max_episode_steps": 12}]
    params, episodes, seed = [[-0.2], [-0.5]], 3, 42
    data = collect_dataset(LQG, tasks, params, episodes, seed=seed)
    n = len(params) * episodes
    for k, task in enumerate(tasks):
        env_stream, policy_stream = np.random.SeedSequence(seed).spawn(len(tasks))[k].spawn(2)
        seeds = copy_seeds(env_stream, n)
        noise = np.random.default_rng(policy_stream).standard_normal((n, 1))  # the first step's action noise
        for i in range(n):
            row, theta = k * n + i, params[i // episodes][0]
            env = gym.make(LQG, **task)
            obs, _ = env.reset(seed=seeds[i])
            np.testing.assert_array_equal(data.observations[row, 0], obs)
            assert data.actions[row, 0, 0] == theta * obs[0] + np.exp(PAPER_LOG_STD) * noise[i, 0]
            # the whole episode replays in the single env seeded the same way, given the recorded actions
            for t in range(data.lengths[row]):
                np.testing.assert_array_equal(data.observations[row, t], obs)
                obs, reward, _, truncated, _ = env.step(np.clip(data.actions[row, t], -8.0, 8.0))
                assert reward == data.rewards[row, t]
            assert truncated and data.lengths[row] == task.get("max_episode_steps", 20)


def test_sequential_fallback_seeding_and_other_envs(monkeypatch: pytest.MonkeyPatch) -> None:
    params, episodes, seed = [[-0.2], [-0.5]], 2, 7
    monkeypatch.setattr(collection_module, "batching_problem", lambda env: "forced")
    data = collect_dataset(LQG, [{}], params, episodes, seed=seed)
    env_stream, _ = np.random.SeedSequence(seed).spawn(1)[0].spawn(2)
    for p, child in enumerate(env_stream.spawn(len(params))):
        obs, _ = gym.make(LQG).reset(seed=int(child.generate_state(1)[0]))
        np.testing.assert_array_equal(data.observations[p * episodes, 0], obs)
    monkeypatch.undo()
    # An env without a batched version (a gymnasium classic-control task) is collected episode by episode.
    pendulum = collect_dataset("Pendulum-v1", [{"max_episode_steps": 5}], [[0.1, 0.0, -0.1]], 3, seed=0)
    assert pendulum.n_trajectories == 3 and np.all(pendulum.lengths == 5) and np.all(pendulum.truncated)


def test_an_episode_ending_at_the_limit_in_a_terminal_state_is_terminated() -> None:
    data = collect_dataset(
        MINIGOLF, [{"max_episode_steps": 1}], [[5.0, 0.0, 0.0, 0.0]], 40, seed=0, policy_kwargs=MINIGOLF_POLICY
    )
    assert np.all(data.lengths == 1)
    holed_or_lost = data.next_observations[:, 0, 0] <= 0.0
    assert holed_or_lost.any() and (~holed_or_lost).any()
    np.testing.assert_array_equal(data.terminated, holed_or_lost)
    np.testing.assert_array_equal(data.truncated, ~holed_or_lost)
