"""
The stored trajectories are MISGPOMDP's replay buffer: SB3's ``save_replay_buffer`` / ``load_replay_buffer`` write
and read them (the dataset archive, atomically, at exactly the path SB3 gives), so ``CheckpointCallback(
save_replay_buffer=True)`` keeps them with every checkpoint and a checkpoint resumes with its data. Before, the
callback saved nothing extra and a resumed checkpoint started from an empty buffer.
"""

import io
import os
import re
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.callbacks import CheckpointCallback

import envs  # noqa: F401  (registers mistransfer/*)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset

LQG = "mistransfer/LQG1D-v0"
SETTINGS = {"estimator": "PDCV", "n_min": 3, "ess_min": 6, "learning_rate": 1e-2}


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}], [[-0.2], [-0.4]], episodes_per_pair=5, seed=0)


def _same_data(left: TrajectoryDataset, right: TrajectoryDataset) -> None:
    assert left.n_trajectories == right.n_trajectories
    for name in ("observations", "actions", "rewards", "lengths", "terminated", "truncated", "component"):
        np.testing.assert_array_equal(getattr(left, name), getattr(right, name), err_msg=name)
    assert [c.to_json() for c in left.components] == [c.to_json() for c in right.components]


def test_checkpoint_callback_keeps_the_trajectories_and_a_checkpoint_resumes_with_them(
    sources: TrajectoryDataset, tmp_path: Path
) -> None:
    model = MISGPOMDP(LQG, sources=sources, seed=0, **SETTINGS)
    checkpoints = CheckpointCallback(save_freq=200, save_path=str(tmp_path), name_prefix="rl_model", save_replay_buffer=True)
    model.learn(total_timesteps=600, callback=checkpoints)
    saved = sorted(tmp_path.glob("rl_model_replay_buffer_*_steps.pkl"))
    assert saved, f"no replay buffer was saved: {sorted(p.name for p in tmp_path.iterdir())}"
    last = max(saved, key=lambda p: int(re.findall(r"(\d+)_steps", p.name)[0]))
    steps = re.findall(r"(\d+)_steps", last.name)[0]
    data = TrajectoryDataset.load(last)  # the dataset archive under SB3's name: no pickle
    assert data.n_trajectories > sources.n_trajectories  # the sources and the target batches up to the checkpoint

    with pytest.warns(UserWarning, match=r"load_replay_buffer\(file\)"):  # the zip alone holds no trajectories
        resumed = MISGPOMDP.load(tmp_path / f"rl_model_{steps}_steps.zip", env=LQG)
    assert resumed.dataset_size() == 0
    resumed.load_replay_buffer(last)
    assert resumed.dataset_size() == data.n_trajectories
    _same_data(resumed.dataset(), data)
    assert resumed.effective_sample_size() > 0
    resumed.learn(total_timesteps=200, reset_num_timesteps=False)
    assert resumed.dataset_size() > data.n_trajectories


def test_resuming_from_the_replay_buffer_continues_the_uninterrupted_run(sources: TrajectoryDataset, tmp_path: Path) -> None:
    """At a batch boundary, save + save_replay_buffer then load + load_replay_buffer is the uninterrupted run."""
    model = MISGPOMDP(LQG, sources=sources, seed=0, **SETTINGS)
    model.learn(total_timesteps=200)
    model.save(tmp_path / "agent.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    model.learn(total_timesteps=300, reset_num_timesteps=False)

    with pytest.warns(UserWarning, match="no sources were given"):
        resumed = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG)
    resumed.load_replay_buffer(tmp_path / "buffer.pkl")
    resumed.learn(total_timesteps=300, reset_num_timesteps=False)
    np.testing.assert_array_equal(resumed.get_policy_params(), model.get_policy_params())
    _same_data(resumed.dataset(), model.dataset())


def test_the_file_is_written_at_exactly_the_given_path_and_streams_work(sources: TrajectoryDataset, tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, sources=sources, seed=0, **SETTINGS)
    model.save_replay_buffer(tmp_path / "nested" / "replay_buffer.pkl")
    assert sorted(os.listdir(tmp_path / "nested")) == ["replay_buffer.pkl"]  # no .npz appended, no temporary left
    stream = io.BytesIO()
    model.save_replay_buffer(stream)
    stream.seek(0)
    other = MISGPOMDP(LQG, seed=1, **SETTINGS)
    other.load_replay_buffer(stream)
    _same_data(other.dataset(), sources)


def test_the_replay_buffer_is_none_while_nothing_is_stored_and_saving_it_says_so(tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, seed=0, **SETTINGS)
    assert model.replay_buffer is None  # CheckpointCallback then skips it
    with pytest.raises(ValueError, match="no trajectories stored yet"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    assert not (tmp_path / "buffer.pkl").exists()


def test_a_refused_or_damaged_file_leaves_the_data_unchanged(sources: TrajectoryDataset, tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, sources=sources, seed=0, **SETTINGS)
    pickle_file = tmp_path / "buffer.pkl"
    pickle_file.write_bytes(b"\x80\x04\x95 an SB3 pickle, not an archive")
    with pytest.raises(ValueError, match="not a readable TrajectoryDataset archive"):
        model.load_replay_buffer(pickle_file)
    other_task = collect_dataset(
        "mistransfer/ContinuousCartPole-v0", [{}], [[0.0, 0.0, 1.0, 0.0]], episodes_per_pair=2, seed=0
    )
    other_task.write(tmp_path / "cartpole.pkl")
    with pytest.raises(ValueError, match=r"observation space Box.*\(4,\).*the target's is Box.*\(1,\)"):
        model.load_replay_buffer(tmp_path / "cartpole.pkl")
    _same_data(model.dataset(), sources)
