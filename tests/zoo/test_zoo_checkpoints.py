"""
rl-zoo checkpoints keep the trajectories: ``--save-freq`` checkpoints of the transfer algorithm save the replay
buffer (the dataset archive under SB3's name), and ``-i <checkpoint>.zip`` resumes with it. Before, a checkpoint
held the policy only and the resumed run started from the config's sources.
"""

import subprocess
import sys
from pathlib import Path

import pytest

from sb3_mistransfer import TrajectoryDataset
from sb3_mistransfer.zoo.saved_data import DATASET_FILE, saved_trajectories_path  # no rl_zoo3 in this process

REPO = Path(__file__).resolve().parents[2]


def test_the_trajectories_of_a_checkpoint_are_its_replay_buffer(tmp_path: Path) -> None:
    (tmp_path / "rl_model_200_steps.zip").write_bytes(b"")
    assert saved_trajectories_path(tmp_path / "rl_model_200_steps.zip") is None
    (tmp_path / DATASET_FILE).write_bytes(b"")
    assert saved_trajectories_path(tmp_path / "rl_model_200_steps.zip") == tmp_path / DATASET_FILE
    (tmp_path / "rl_model_replay_buffer_200_steps.pkl").write_bytes(b"")
    assert saved_trajectories_path(tmp_path / "rl_model_200_steps.zip") == tmp_path / "rl_model_replay_buffer_200_steps.pkl"
    assert saved_trajectories_path(tmp_path / "model.zip") == tmp_path / DATASET_FILE  # a final model: the dataset


def _train(folder: Path, *args: str) -> str:
    command = [sys.executable, "-m", "sb3_mistransfer.train", "--algo", "mis_gpomdp", "--env", "mistransfer/LQG1D-v0"]
    command += ["-f", "logs", "--eval-freq", "-1", "--num-threads", "1", "-conf", str(REPO / "zoo_configs" / "mis_gpomdp.yml")]
    command += ["-params", "sources.n_tasks:2", "sources.episodes_per_pair:2", *args]
    done = subprocess.run(command, cwd=folder, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_a_zoo_checkpoint_resumes_with_its_trajectories(tmp_path: Path) -> None:
    _train(tmp_path, "-n", "400", "--save-freq", "200", "--seed", "0")
    run = tmp_path / "logs" / "mis_gpomdp" / "mistransfer-LQG1D-v0_1"
    buffer = run / "rl_model_replay_buffer_200_steps.pkl"
    assert buffer.is_file(), sorted(p.name for p in run.iterdir())
    saved = TrajectoryDataset.load(buffer)
    resumed = _train(tmp_path, "-n", "200", "--seed", "1", "-i", str(run / "rl_model_200_steps.zip"))
    assert f"Resuming with the {saved.n_trajectories} trajectories saved next to" in resumed
