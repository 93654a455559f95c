"""
Where an rl-zoo run keeps its trajectories (without importing ``rl_zoo3``, which patches gymnasium process-wide).
"""

import re
from pathlib import Path

#: the dataset file saved next to a final model of the transfer algorithm
DATASET_FILE = "trajectories.npz"

_CHECKPOINT = re.compile(r"(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip")


def saved_trajectories_path(trained_agent: Path) -> Path | None:
    """
    The trajectories saved with a model: ``trajectories.npz`` next to a final model, or the replay buffer that
    ``CheckpointCallback(save_replay_buffer=True)`` wrote with a checkpoint (``<prefix>_<N>_steps.zip`` ->
    ``<prefix>_replay_buffer_<N>_steps.pkl``, the dataset archive under SB3's name).

    :param trained_agent: the model's zip (rl_zoo3's ``-i``)
    :return: the dataset file, or ``None`` when there is none
    """
    beside = trained_agent.parent / DATASET_FILE
    checkpoint = _CHECKPOINT.fullmatch(trained_agent.name)
    if checkpoint is not None:
        buffer = trained_agent.parent / f"{checkpoint['prefix']}_replay_buffer_{checkpoint['steps']}_steps.pkl"
        if buffer.is_file():
            return buffer
    return beside if beside.is_file() else None


__all__ = ["DATASET_FILE", "saved_trajectories_path"]
