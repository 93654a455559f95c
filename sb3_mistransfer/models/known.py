"""Exact transition models of known (source) tasks, built from their env id and task parameters."""

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from sb3_mistransfer.common.transitions import TransitionModel


def make_task_model(env_id: str, task: Mapping[str, Any]) -> TransitionModel:
    """
    The exact transition model of ``gym.make(env_id, **task)``.

    :param env_id: gymnasium id
    :param task: task parameters
    :return: ``env.unwrapped.transition_model``
    """
    kwargs = {k: v for k, v in task.items() if k != "max_episode_steps"}
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as error:
        raise ValueError(f"cannot build source task {env_id} {dict(task)} to get its transition model: {error}") from error
    try:
        model = getattr(env.unwrapped, "transition_model", None)
    finally:
        env.close()
    if model is None or not hasattr(model, "log_prob"):
        raise ValueError(
            f"source task {env_id} {dict(task)} has no exact `transition_model`; with source_models='known' every "
            "source env must expose one"
        )
    return model
