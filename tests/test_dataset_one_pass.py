"""
collect_dataset runs every (task, policy) pair of a call in one batched pass, and its datasets are exactly those of
one ``MisTransferVecEnv`` per task with the documented streams (the implementation before the single pass).
"""

from typing import Any

import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
from envs import vec_env
from envs.vec_env import MisTransferVecEnv
from sb3_mistransfer import TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.distributions import density_family

LQG, LQR = "mistransfer/LQG1D-v0", "mistransfer/LQR-v0"
CARTPOLE, MINIGOLF = "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
CARTPOLE_GAINS = [[0.01, 0.05, 0.3, 0.1], [0.02, 0.10, 0.6, 0.2], [0.03, 0.15, 0.9, 0.3]]
#: name -> (id, tasks, policy parameters, episodes per pair, policy kwargs, seed)
CASES: dict[str, tuple[str, list[dict[str, Any]], list[list[float]], int, dict[str, Any] | None, int]] = {
    "cartpole-small": (
        CARTPOLE,
        [{"masscart": 0.9, "length": 0.4}, {"masscart": 1.1, "length": 0.6}],
        CARTPOLE_GAINS,
        10,
        None,
        0,
    ),
    "cartpole-two-groups": (
        CARTPOLE,
        [{"length": 0.3, "max_episode_steps": 40}, {"noise_std": 0.1}, {"masscart": 1.2}],
        CARTPOLE_GAINS[1:],
        4,
        None,
        5,
    ),
    "lqg": (
        LQG,
        [{"A": 0.9}, {"A": 1.1, "B": 0.8, "max_episode_steps": 12}, {"Q": 0.5, "max_episode_steps": 30}],
        [[-0.2], [-0.5]],
        3,
        None,
        42,
    ),
    "lqr": (LQR, [{}, {"A": [[1.0, 0.1], [0.0, 0.9]], "R": [[0.5, 0.0], [0.0, 0.5]]}], [[-0.3, 0.0, 0.0, -0.3]], 5, None, 1),
    "minigolf": (
        MINIGOLF,
        [{"putter_length": 0.8, "hole_size": 0.12}, {"friction": 0.19, "max_episode_steps": 4}, {"noise_std": 0.2}],
        [[0.2, 4.0, -1.0, 0.5], [0.5, 2.0, 0.5, 0.0]],
        6,
        MINIGOLF_POLICY,
        3,
    ),
}
ARRAYS = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated", "component")


def one_vec_env_per_task(
    env_id: str, tasks: list[dict[str, Any]], params: list[list[float]], episodes: int, policy_kwargs: Any, seed: int
) -> dict[str, np.ndarray]:
    """The datasets of the documented streams, each task's episodes as the copies of its own batched VecEnv."""
    params_array = np.asarray(params, dtype=np.float64)
    n = len(params) * episodes
    thetas = np.repeat(params_array, episodes, axis=0)
    per_task = []
    for task, task_seed in zip(tasks, np.random.SeedSequence(seed).spawn(len(tasks)), strict=True):
        env_seed, policy_seed = task_seed.spawn(2)
        venv = MisTransferVecEnv(env_id, n, task, monitor=False)
        venv.seed(env_seed)
        rng = np.random.default_rng(policy_seed)
        obs_dim, action_dim = venv.observation_space.shape[0], venv.action_space.shape[0]
        family = density_family("LinearPolicy", policy_kwargs, obs_dim, action_dim)
        horizon = venv.max_episode_steps
        record = {
            "observations": np.zeros((n, horizon, obs_dim)),
            "actions": np.zeros((n, horizon, action_dim)),
            "rewards": np.zeros((n, horizon)),
            "next_observations": np.zeros((n, horizon, obs_dim)),
            "lengths": np.zeros(n, dtype=np.int64),
            "terminated": np.zeros(n, dtype=bool),
            "truncated": np.zeros(n, dtype=bool),
        }
        obs = np.asarray(venv.reset(), dtype=np.float64).reshape(n, -1)
        running = np.ones(n, dtype=bool)
        for t in range(horizon):
            actions = family.sample_per_row(thetas, np.arange(n), obs, rng)
            new_obs, rewards, dones, infos = venv.step(np.clip(actions, venv.action_space.low, venv.action_space.high))
            for i in np.flatnonzero(running):
                seen = infos[i]["terminal_observation"] if dones[i] else new_obs[i]
                record["observations"][i, t], record["actions"][i, t] = obs[i], actions[i]
                record["rewards"][i, t], record["next_observations"][i, t] = rewards[i], np.asarray(seen, dtype=np.float64)
                record["lengths"][i] += 1
                if dones[i]:
                    record["truncated"][i] = bool(infos[i]["TimeLimit.truncated"])
                    record["terminated"][i] = not record["truncated"][i]
                    running[i] = False
            if not running.any():
                break
            obs = np.asarray(new_obs, dtype=np.float64).reshape(n, -1)
        per_task.append(record)
    longest = max(int(record["lengths"].max()) for record in per_task)
    out = {}
    for name in ARRAYS[:-1]:
        parts = [record[name] if record[name].ndim == 1 else record[name][:, :longest] for record in per_task]
        width = max(p.shape[1] for p in parts) if parts[0].ndim > 1 else 0
        padded = [np.pad(p, [(0, 0), (0, width - p.shape[1])] + [(0, 0)] * (p.ndim - 2)) if p.ndim > 1 else p for p in parts]
        out[name] = np.concatenate(padded)
    out["component"] = np.repeat(np.arange(len(tasks) * len(params)), episodes)
    return out


@pytest.mark.parametrize("name", sorted(CASES))
def test_one_pass_gives_the_datasets_of_one_vec_env_per_task(name: str) -> None:
    env_id, tasks, params, episodes, policy_kwargs, seed = CASES[name]
    data = collect_dataset(env_id, tasks, params, episodes, seed=seed, policy_kwargs=policy_kwargs)
    expected = one_vec_env_per_task(env_id, tasks, params, episodes, policy_kwargs, seed)
    for array in ARRAYS:
        np.testing.assert_array_equal(getattr(data, array), expected[array], err_msg=array)
        assert getattr(data, array).dtype == expected[array].dtype, array


@pytest.mark.parametrize(("name", "calls_per_step"), [("cartpole-small", 1), ("cartpole-two-groups", 2), ("minigolf", 2)])
def test_every_pair_steps_in_one_pass(name: str, calls_per_step: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """One time loop for the whole call, one call of the env's vectorised step per group of tasks and time step."""
    env_id, tasks, params, episodes, policy_kwargs, seed = CASES[name]
    calls: list[int] = []
    step_rows = vec_env.step_rows

    def counted(task: Any, states: np.ndarray, actions: np.ndarray, streams: Any) -> Any:
        calls.append(states.shape[0])
        return step_rows(task, states, actions, streams)

    monkeypatch.setattr(vec_env, "step_rows", counted)
    data: TrajectoryDataset = collect_dataset(env_id, tasks, params, episodes, seed=seed, policy_kwargs=policy_kwargs)
    assert sum(calls) == int(data.lengths.sum())  # every step of every episode, each in exactly one call
    assert int(data.lengths.max()) <= len(calls) <= calls_per_step * int(data.lengths.max())
    if calls_per_step == 1:
        assert len(calls) == int(data.lengths.max())
