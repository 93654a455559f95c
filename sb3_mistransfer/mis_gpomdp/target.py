"""What a learner needs to know about its target task, read once from the (first) environment."""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_mistransfer.common.tasks import task_parameters, warn_unknown_task
from sb3_mistransfer.common.trajectory_storage import RewardFn
from sb3_mistransfer.dataset import task_key
from sb3_mistransfer.models.base import TransitionModel


@dataclass(frozen=True)
class TargetTask:
    """
    The target task of a learner.

    :param env_id: gymnasium id (or the env class name when it has no spec)
    :param task: task parameters (:func:`sb3_mistransfer.common.tasks.task_parameters`: entry-point defaults,
        ``gym.make`` kwargs, then the env's ``task`` attribute)
    :param key: task identity (:func:`sb3_mistransfer.dataset.task_key`)
    :param horizon: episode horizon T
    :param model: the env's exact transition model, when it exposes one
    :param reward_fn: the env's vectorised reward function, when it exposes one
    :param gamma: the env's documented discount, when it has one
    :param stochastic_coordinates: observation indices that carry the transition noise, when the env declares them
        (the others are a deterministic function, identical in every task, that cancels in density ratios)
    :param transition_noise: the env's declared noise family for estimated models (e.g. ``"minigolf"``)
    :param is_terminal: the env's vectorised ``is_terminal(next_obs)``, when it has one (used to simulate episodes)
    """

    env_id: str
    task: dict[str, Any]
    key: str
    horizon: int
    model: TransitionModel | None
    reward_fn: RewardFn | None
    gamma: float | None
    stochastic_coordinates: tuple[int, ...] | None = None
    transition_noise: str | None = None
    is_terminal: Callable[[np.ndarray], np.ndarray] | None = None


def _env_attr(env: VecEnv, name: str, default: Any = None) -> Any:
    try:
        return env.get_attr(name, indices=[0])[0]
    except AttributeError:
        return default


def describe_target(env: VecEnv, horizon: int | None) -> TargetTask:
    """
    :param env: the target VecEnv (its first sub-env is read)
    :param horizon: the user's horizon, or None to read the env's time limit
    :return: the target description
    """
    spec = _env_attr(env, "spec")
    env_id = spec.id if spec is not None else type(_env_attr(env, "unwrapped")).__name__
    limit = spec.max_episode_steps if spec is not None else None
    if horizon is None:
        horizon = limit if limit is not None else _env_attr(env, "horizon")
    if horizon is None or int(horizon) != horizon or horizon < 1:
        raise ValueError(f"cannot tell the horizon of {env_id}: pass horizon=T or register it with max_episode_steps")
    horizon = int(horizon)
    if limit is not None and horizon > limit:
        raise ValueError(f"horizon {horizon} exceeds the env's time limit {limit}")
    task_attribute = _env_attr(env, "task")
    if spec is None and not task_attribute:
        warn_unknown_task(env_id)
    task = task_parameters(spec, task_attribute)
    coordinates = _env_attr(env, "stochastic_coordinates")
    return TargetTask(
        env_id=env_id,
        task=task,
        key=task_key(env_id, task),
        horizon=horizon,
        model=_env_attr(env, "transition_model"),
        reward_fn=_env_attr(env, "reward_fn"),
        gamma=_env_attr(env, "gamma"),
        stochastic_coordinates=None if coordinates is None else tuple(int(i) for i in coordinates),
        transition_noise=_env_attr(env, "transition_noise"),
        is_terminal=_env_attr(env, "is_terminal"),
    )
