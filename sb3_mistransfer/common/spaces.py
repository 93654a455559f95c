"""
Which spaces MISGPOMDP supports, and whether source data were collected in spaces the target shares.

A dataset stores flattened arrays only, so ``Box(1,)`` actions and ``Discrete(2)`` indices both look like "action
width 1" there. The spaces themselves are read from each source task's env (its id and task parameters, as the
dataset records them) and compared with the target's before any model is fitted.
"""

import functools
import json
from collections.abc import Iterable
from typing import Any

import gymnasium as gym
from gymnasium import spaces

#: action spaces the policies have densities for
SUPPORTED_ACTION_SPACES = (spaces.Box, spaces.Discrete)


def unsupported_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> str | None:
    """
    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :return: what is not supported, as a sentence naming the space and what is, or ``None``
    """
    if not isinstance(action_space, SUPPORTED_ACTION_SPACES):
        return (
            f"MISGPOMDP supports Box actions (Gaussian policies) and Discrete actions (categorical policies), not "
            f"{action_space}: MultiDiscrete, MultiBinary, Tuple and Dict actions have no policy density here"
        )
    if not isinstance(observation_space, spaces.Box):
        return (
            f"MISGPOMDP supports Box observations of any shape (flattened), not {observation_space}; flatten a Dict or "
            "Tuple observation into a Box (gymnasium.wrappers.FlattenObservation)"
        )
    return None


@functools.lru_cache(maxsize=64)
def _spaces_of(env_id: str, task_json: str) -> tuple[spaces.Space, spaces.Space] | None:
    try:
        env = gym.make(env_id, **json.loads(task_json))
    except Exception:  # not registered here (e.g. an env named by its class), or kwargs of another version
        return None
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def task_spaces(env_id: str, task: dict[str, Any]) -> tuple[spaces.Space, spaces.Space] | None:
    """
    :param env_id: a gymnasium id
    :param task: its ``gym.make`` keyword arguments
    :return: ``(observation_space, action_space)`` of that env, or ``None`` when it cannot be made here
    """
    try:
        task_json = json.dumps(task, sort_keys=True)
    except TypeError:
        return None
    return _spaces_of(env_id, task_json)


def space_mismatch(source: spaces.Space, target: spaces.Space) -> str | None:
    """
    What makes data collected in ``source`` unusable in ``target``: the type, the shape (a Discrete's number of
    actions); a Box's bounds do not matter (actions are stored unclipped, each task's density uses its own).

    :return: the difference in words, or ``None`` when they agree
    """
    if type(source) is not type(target):
        return f"a {type(source).__name__} space where the target has a {type(target).__name__} one"
    if isinstance(source, spaces.Discrete) and isinstance(target, spaces.Discrete):
        if int(source.n) != int(target.n):
            return f"{int(source.n)} actions where the target has {int(target.n)}"
        return None
    if source.shape != target.shape:
        return f"shape {source.shape} where the target has {target.shape}"
    return None


def check_source_spaces(
    tasks: Iterable[tuple[str, dict[str, Any]]], observation_space: spaces.Space, action_space: spaces.Space
) -> None:
    """
    Refuse source tasks whose spaces differ from the target's, naming both (tasks whose env cannot be made here
    are left to the dataset's width check).

    :param tasks: ``(env_id, task)`` of each source component
    :param observation_space: the target's observation space
    :param action_space: the target's action space
    """
    seen: set[str] = set()
    for env_id, task in tasks:
        key = f"{env_id} {json.dumps(task, sort_keys=True, default=str)}"
        if key in seen:
            continue
        seen.add(key)
        found = task_spaces(env_id, task)
        if found is None:
            continue
        for kind, source, target in (("observation", found[0], observation_space), ("action", found[1], action_space)):
            problem = space_mismatch(source, target)
            if problem is not None:
                raise ValueError(
                    f"sources from {env_id} {dict(task)} have the {kind} space {source}, the target's is {target} "
                    f"({problem}): source data must come from envs with the target's observation and action spaces"
                )


__all__ = ["SUPPORTED_ACTION_SPACES", "check_source_spaces", "space_mismatch", "task_spaces", "unsupported_spaces"]
