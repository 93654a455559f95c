"""
``FirstEpisodes``: the copies of several tasks in one batch replay, row for row, one ``make_vec_env`` per task until
their first episode ends; tasks that differ only in declared row parameters step in one call.
"""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import CARTPOLE, DISCRETE_CARTPOLE, LQG1D, LQR, MINIGOLF

import envs  # noqa: F401  (registers the ids)
from envs.vec_env import FirstEpisodes, _TaskGroup, make_vec_env

LQR_A = [[1.0, 0.1], [0.0, 0.9]]
#: name -> (id, tasks, expected groups): in each case the first tasks differ in every declared row parameter (and
#: in their time limits), the last one in a shared parameter too
CASES: dict[str, tuple[str, list[dict[str, Any]], list[list[int]]]] = {
    "lqg1d": (
        LQG1D,
        [{"A": 0.8, "B": 1.2}, {"A": 1.3, "B": 0.7, "Q": 1.5, "R": 0.3, "max_episode_steps": 7}, {"noise_std": 0.5}],
        [[0, 1], [2]],
    ),
    "lqr": (
        LQR,
        [
            {"A": LQR_A, "Q": [[1.0, 0.2], [0.2, 0.5]]},
            {"B": [[1.0, 0.0], [0.5, 1.0]], "R": [[0.4, 0.0], [0.0, 1.1]], "max_episode_steps": 5},
            {"A": LQR_A, "max_action": 2.0},  # other action bounds
        ],
        [[0, 1], [2]],
    ),
    "cartpole": (
        CARTPOLE,
        [{"masscart": 0.8, "length": 0.3}, {"masscart": 1.2, "length": 0.6, "max_episode_steps": 30}, {"noise_std": 0.1}],
        [[0, 1], [2]],
    ),
    "cartpole_pseudo": (
        CARTPOLE,
        [{"pseudo_likelihood_std": 0.3, "masscart": 0.9}, {"pseudo_likelihood_std": 0.3, "length": 0.7}],
        [[0, 1]],
    ),
    "discrete_cartpole": (
        DISCRETE_CARTPOLE,
        [{"masscart": 0.8, "length": 0.3}, {"masscart": 1.2, "length": 0.6, "max_episode_steps": 30}, {"noise_std": 0.1}],
        [[0, 1], [2]],
    ),
    "minigolf": (
        MINIGOLF,
        [
            {"putter_length": 0.8, "friction": 0.1, "hole_size": 0.12},
            {"friction": 0.19, "max_episode_steps": 3},
            {"noise_std": 0.2},
        ],
        [[0, 1], [2]],
    ),
}
COPIES = (3, 2, 4)


def _random_actions(env_id: str, n: int, rng: np.random.Generator) -> np.ndarray:
    space = gym.make(env_id).action_space
    if isinstance(space, gym.spaces.Discrete):  # indices, as SB3 passes them: nothing to clip
        return space.start + rng.integers(space.n, size=n)
    low, high = np.maximum(space.low, -10.0), np.minimum(space.high, 10.0)
    # also outside the bounds: the dynamics clip, as the single env's do
    return rng.uniform(low - 0.5 * (high - low), high + 0.5 * (high - low), size=(n, *space.shape))


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_copy_replays_its_tasks_vec_env_until_its_episode_ends(name: str) -> None:
    env_id, tasks, groups = CASES[name]
    copies = list(COPIES[: len(tasks)])
    seeds = np.random.SeedSequence(11).spawn(len(tasks))
    simulation = FirstEpisodes(env_id, tasks, copies, seeds)
    assert _TaskGroup.partition(simulation.tasks) == groups
    references = [
        make_vec_env(env_id, n, seed=seed, monitor=False, **task)
        for task, n, seed in zip(tasks, copies, np.random.SeedSequence(11).spawn(len(tasks)), strict=True)
    ]
    obs = simulation.reset()
    expected = np.concatenate(
        [np.asarray(venv.reset(), dtype=np.float64).reshape(n, -1) for venv, n in zip(references, copies, strict=True)]
    )
    np.testing.assert_array_equal(obs, expected)
    rng = np.random.default_rng(0)
    lengths = np.zeros(simulation.n, dtype=int)
    while simulation.running.any():
        running = simulation.running.copy()
        actions = _random_actions(env_id, simulation.n, rng)
        next_obs, rewards, terminated, truncated = simulation.step(actions)
        for venv, rows in zip(references, simulation.rows, strict=True):
            ref_obs, ref_rewards, dones, infos = venv.step(actions[rows])
            for i, row in enumerate(range(rows.start, rows.stop)):
                if not running[row]:
                    continue
                limited = bool(infos[i]["TimeLimit.truncated"])
                seen = infos[i]["terminal_observation"] if dones[i] else ref_obs[i]
                np.testing.assert_array_equal(next_obs[row], np.asarray(seen, dtype=np.float64).reshape(-1))
                assert rewards[row] == ref_rewards[i]
                assert (terminated[row], truncated[row]) == (bool(dones[i]) and not limited, limited)
                assert simulation.running[row] == (not dones[i])
        assert not (next_obs[~running].any() or rewards[~running].any() or terminated[~running].any())
        lengths += running
    limits = np.repeat([gym.make(env_id, **task).spec.max_episode_steps for task in tasks], copies)
    assert np.all(lengths <= limits) and lengths.min() < lengths.max()  # some rows were left out of later steps


@pytest.mark.parametrize("name", sorted(CASES))
def test_stepping_a_group_leaves_the_tasks_own_parameters_alone(name: str) -> None:
    env_id, tasks, _ = CASES[name]
    simulation = FirstEpisodes(env_id, tasks, list(COPIES[: len(tasks)]), [0] * len(tasks))
    before = [task.task for task in simulation.tasks]
    simulation.reset()
    simulation.step(_random_actions(env_id, simulation.n, np.random.default_rng(1)))
    assert [task.task for task in simulation.tasks] == before
    for task, kwargs in zip(simulation.tasks, tasks, strict=True):
        fresh = gym.make(env_id, **kwargs).unwrapped
        pairs = ((task.transition_model, fresh.transition_model), (task, fresh))
        for (source, reference), declared in zip(
            pairs, (task.transition_model.row_parameters, task.row_parameters), strict=True
        ):
            for attribute in declared.values():
                value, expected = np.asarray(getattr(source, attribute)), np.asarray(getattr(reference, attribute))
                assert value.shape == expected.shape and np.array_equal(value, expected), attribute


@pytest.mark.parametrize("env_id", [LQG1D, LQR, CARTPOLE, DISCRETE_CARTPOLE, MINIGOLF])
def test_declared_row_parameters_are_task_parameters(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    for source, declared in ((env.transition_model, env.transition_model.row_parameters), (env, env.row_parameters)):
        for key, attribute in declared.items():
            assert key in env.task
            np.testing.assert_array_equal(np.squeeze(getattr(source, attribute)), np.squeeze(env.task[key]))
    assert env.transition_model.row_parameters, f"{env_id} declares no row parameter: its tasks would never share a call"


def test_discrete_actions_are_not_clipped() -> None:
    # Action indices have no bounds to clip to: the bounds are infinite and the model refuses anything but 0 or 1.
    simulation = FirstEpisodes(DISCRETE_CARTPOLE, [{}, {"masscart": 0.8}], [2, 1], [0, 1])
    assert simulation.action_low.shape == (3, 1) and np.all(simulation.action_low == -np.inf)
    assert np.all(simulation.action_high == np.inf)
    assert np.array_equal(FirstEpisodes(CARTPOLE, [{}], [2], [0]).action_high, np.ones((2, 1)))
    simulation.reset()
    with pytest.raises(ValueError, match="action indices 0"):
        simulation.step(np.array([0, 1, 2]))


def test_errors() -> None:
    with pytest.raises(ValueError, match="one entry per task"):
        FirstEpisodes(LQG1D, [{}, {}], [2], [0, 1])
    with pytest.raises(ValueError, match="copies must be positive"):
        FirstEpisodes(LQG1D, [{}], [0], [0])
    with pytest.raises(ValueError, match="no batched version"):
        FirstEpisodes("Pendulum-v1", [{}], [2], [0])
    with pytest.raises(ValueError, match=r"tasks\[1\] of mistransfer/LQR-v0 has the spaces .* same shapes and dtype"):
        FirstEpisodes(
            LQR,
            [{}, {"A": np.eye(3).tolist(), "B": np.eye(3).tolist(), "Q": np.eye(3).tolist(), "R": np.eye(3).tolist()}],
            [1, 1],
            [0, 1],
        )
    simulation = FirstEpisodes(LQG1D, [{}], [2], [0])
    with pytest.raises(RuntimeError, match="reset"):
        simulation.step(np.zeros((2, 1)))
    simulation.reset()
    with pytest.raises(RuntimeError, match="once"):
        simulation.reset()
    with pytest.raises(ValueError, match="finite"):
        simulation.step(np.array([[0.0], [np.nan]]))
