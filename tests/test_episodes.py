"""EpisodeBatch, the one record of a batch of episodes: shapes, padding, cutting, concatenation, checks, round trips."""

import numpy as np
import pytest

from sb3_mistransfer import Component, TrajectoryDataset
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.episodes import EPISODE_ARRAYS, EpisodeBatch
from sb3_mistransfer.models.simulation import Rollouts


def batch(lengths: list[int], horizon: int = 5, seed: int = 0) -> EpisodeBatch:
    rng = np.random.default_rng(seed)
    n = len(lengths)
    episodes = EpisodeBatch(
        rng.normal(size=(n, horizon, 2)),
        rng.normal(size=(n, horizon, 1)),
        rng.normal(size=(n, horizon)),
        rng.normal(size=(n, horizon, 2)),
        np.array(lengths, dtype=np.int64),
        np.array([length < horizon for length in lengths]),
        np.array([length == horizon for length in lengths]),
    )
    episodes.check_shapes()
    return episodes


def test_the_mask_marks_each_episodes_first_steps() -> None:
    episodes = batch([5, 2, 3])
    assert episodes.n == len(episodes) == 3 and (episodes.horizon, episodes.obs_dim, episodes.action_dim) == (5, 2, 1)
    assert episodes.mask.tolist() == [[True] * 5, [True, True, False, False, False], [True] * 3 + [False] * 2]


def test_cutting_truncates_the_longer_episodes_and_padding_adds_zeros() -> None:
    episodes = batch([5, 2, 3])
    cut = episodes.with_horizon(3)
    assert cut.lengths.tolist() == [3, 2, 3]
    # episode 0 reached the old horizon (truncated); episode 2 terminated at step 3 and fits: it stays terminated
    assert cut.truncated.tolist() == [True, False, False] and cut.terminated.tolist() == [False, True, True]
    np.testing.assert_array_equal(cut.observations, episodes.observations[:, :3])
    longer = batch([4, 2], horizon=4).with_horizon(6)
    assert longer.horizon == 6 and np.all(longer.rewards[:, 4:] == 0) and np.all(longer.next_observations[:, 4:] == 0)
    assert longer.lengths.tolist() == [4, 2]
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        episodes.with_horizon(0)


def test_a_cut_terminated_episode_becomes_truncated() -> None:
    episodes = batch([4], horizon=5)
    assert episodes.terminated[0] and not episodes.truncated[0]
    cut = episodes.with_horizon(2)
    assert not cut.terminated[0] and cut.truncated[0] and cut.lengths[0] == 2


def test_concatenate_pads_to_the_longest_and_keeps_the_order() -> None:
    a, b = batch([3, 1], horizon=3, seed=1), batch([5], horizon=5, seed=2)
    joined = EpisodeBatch.concatenate([a, b])
    assert joined.horizon == 5 and joined.lengths.tolist() == [3, 1, 5]
    np.testing.assert_array_equal(joined.actions[:2, :3], a.actions)
    np.testing.assert_array_equal(joined.actions[2], b.actions[0])
    with pytest.raises(ValueError, match="no episode batches"):
        EpisodeBatch.concatenate([])


def test_zero_padding_and_the_first_non_finite_value() -> None:
    episodes = batch([5, 2])
    episodes.observations[1, 4] = np.nan  # a padded step: ignored
    assert episodes.first_nonfinite() is None
    episodes.zero_padding()
    assert np.all(episodes.observations[1, 2:] == 0) and np.all(episodes.rewards[1, 2:] == 0)
    episodes.rewards[1, 1] = np.inf
    assert episodes.first_nonfinite() == ("rewards", 1)
    episodes.actions[0, 3] = np.nan
    assert episodes.first_nonfinite() == ("actions", 0)


def test_from_arrays_copies_flattens_and_names_a_wrong_shape() -> None:
    observations = np.zeros((2, 3, 2, 2))  # image-like observations are flattened
    episodes = EpisodeBatch.from_arrays(
        observations, np.zeros((2, 3)), np.zeros((2, 3)), observations, [3, 1], [False, True], [True, False]
    )
    assert episodes.observations.shape == (2, 3, 4) and episodes.actions.shape == (2, 3, 1)
    assert episodes.lengths.dtype == np.int64 and episodes.terminated.dtype == bool
    episodes.observations[0, 0, 0] = 1.0
    assert observations[0, 0, 0, 0] == 0.0
    with pytest.raises(ValueError, match="rewards has shape"):
        EpisodeBatch.from_arrays(observations, np.zeros((2, 3)), np.zeros((2, 4)), observations, [3, 1], [0, 1], [1, 0])
    with pytest.raises(ValueError, match=r"observations have 4 values per step \(shape \(2, 3, 2, 2\)\), expected 3"):
        EpisodeBatch.from_arrays(observations, np.zeros((2, 3)), np.zeros((2, 3)), observations, [3, 1], [0, 1], [1, 0], 3)
    with pytest.raises(ValueError, match="actions must be an"):
        EpisodeBatch.from_arrays(observations, np.zeros(3), np.zeros((2, 3)), observations, [3, 1], [0, 1], [1, 0])


def test_select_keeps_a_subclass_fields() -> None:
    episodes = batch([5, 2, 3])
    rollouts = Rollouts(**episodes.arrays(), behaviour=np.array([0, 1, 1]))
    picked = rollouts.select(np.array([2, 0]))
    assert isinstance(picked, Rollouts) and picked.behaviour.tolist() == [1, 0]
    assert picked.lengths.tolist() == [3, 5] and set(picked.arrays()) == set(EPISODE_ARRAYS)
    obs, _, _ = picked.valid()
    assert obs.shape == (8, 2)
    joined = EpisodeBatch.concatenate([rollouts, picked])  # a plain batch: the behaviour index is not an episode array
    assert type(joined) is EpisodeBatch and joined.lengths.tolist() == [5, 2, 3, 3, 5]


def test_a_dataset_and_the_buffer_hand_the_same_record_back() -> None:
    meta = Component(
        env_id="MyEnv-v0", task={"mass": 1.0}, policy="LinearPolicy", policy_kwargs={"log_std_init": 0.0},
        policy_params=np.zeros(2), origin="source",
    )  # fmt: skip
    episodes = batch([5, 2, 3])
    episodes.zero_padding()
    dataset = TrajectoryDataset.from_batch(episodes, np.zeros(3, dtype=np.int64), [meta])
    for name, array in episodes.arrays().items():
        np.testing.assert_array_equal(getattr(dataset.episodes, name), array, err_msg=name)
    buffer = TrajectoryBuffer(horizon=4, obs_dim=2, action_dim=1, gamma=0.9, target_key=meta.task_key, target_model=None)
    buffer.add_dataset(dataset)
    stored = buffer.episodes  # cut to the buffer's horizon: episode 0 is truncated at 4 steps
    assert stored.lengths.tolist() == [4, 2, 3] and stored.truncated.tolist() == [True, False, False]
    np.testing.assert_array_equal(stored.rewards, episodes.rewards[:, :4])
    three_per_step = np.concatenate([episodes.observations, episodes.observations[..., :1]], axis=2)
    with pytest.raises(ValueError, match=r"component MyEnv-v0 .*: observations have 3 values per step .*expected 2"):
        buffer.add_component(meta, EpisodeBatch(**{**episodes.arrays(), "observations": three_per_step}))
    with pytest.raises(TypeError, match="episodes must be an EpisodeBatch"):
        buffer.add_component(meta, episodes.arrays())  # type: ignore[arg-type]
