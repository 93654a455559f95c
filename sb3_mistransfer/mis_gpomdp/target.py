"""What a learner needs to know about its target task, read once from the (first) environment."""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_mistransfer.common.tasks import first_env_attr, task_parameters, warn_unknown_task
from sb3_mistransfer.common.trajectory_storage import RewardFn
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.dataset import task_key

#: horizon of an env without any episode limit (it is wrapped in ``TimeLimit(env, DEFAULT_HORIZON)``, with a warning)
DEFAULT_HORIZON = 1000


def _time_limits(env: gym.Env) -> list[int]:
    """``max_episode_steps`` of every ``TimeLimit`` in the wrapper chain of ``env`` (outermost first)."""
    limits = []
    while isinstance(env, gym.Wrapper):
        if isinstance(env, TimeLimit) and env._max_episode_steps is not None:
            limits.append(int(env._max_episode_steps))
        env = env.env
    return limits


def episode_limit(env: gym.Env) -> int | None:
    """
    :param env: a gymnasium env (possibly wrapped)
    :return: the number of steps after which its episodes are truncated: the tightest ``TimeLimit`` of its wrapper
        chain or ``env.spec.max_episode_steps``; None when there is no limit
    """
    limits = _time_limits(env)
    spec = env.spec
    if spec is not None and spec.max_episode_steps is not None and spec.max_episode_steps > 0:
        limits.append(int(spec.max_episode_steps))
    return min(limits) if limits else None


def with_default_time_limit(env: gym.Env) -> gym.Env:
    """
    MISGPOMDP learns from whole finite episodes, so an env must end its episodes.

    :param env: a gymnasium env
    :return: ``env`` itself when it has an episode limit; else ``DefaultTimeLimit(env, env.horizon)`` when it declares
        a ``horizon`` attribute (the ``mistransfer/*`` envs built without ``gym.make``), else
        ``DefaultTimeLimit(env, DEFAULT_HORIZON)`` with a warning. A ``Monitor`` stays outermost, so that it sees the
        truncations.
    """
    if episode_limit(env) is not None:
        return env
    declared = _declared_horizon(env)
    if declared is not None:
        return _add_time_limit(env, declared)
    name = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
    warn_user(
        f"{name} has no episode limit (no TimeLimit wrapper, no spec.max_episode_steps): its episodes are truncated "
        f"after DEFAULT_HORIZON={DEFAULT_HORIZON} steps; wrap it in gymnasium.wrappers.TimeLimit(env, T) (or register "
        "it with max_episode_steps) to choose the horizon",
    )
    return _add_time_limit(env, DEFAULT_HORIZON)


class DefaultTimeLimit(TimeLimit):
    """
    The ``TimeLimit`` MISGPOMDP adds to an env without an episode limit. Unlike gymnasium's, whose ``reset`` always
    passes ``options=None`` on, it passes ``options`` only when they are set, as SB3's ``DummyVecEnv`` and ``Monitor``
    do, so an env whose ``reset(seed=None)`` takes no options works here as it does with SB3's algorithms.
    """

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self._elapsed_steps = 0  # type: ignore[assignment]  # gymnasium types it None until a reset
        if options is None:
            return self.env.reset(seed=seed)
        return self.env.reset(seed=seed, options=options)


def _add_time_limit(env: gym.Env, limit: int) -> gym.Env:
    if isinstance(env, Monitor):
        env.env = DefaultTimeLimit(env.env, limit)  # under the Monitor, which must see the truncated episodes end
        return env
    return DefaultTimeLimit(env, limit)


def with_default_time_limits(env: VecEnv) -> None:
    """
    :func:`with_default_time_limit` for every sub-env of an in-process ``DummyVecEnv`` (in place); the sub-envs of
    other VecEnvs must end their episodes themselves (see :func:`describe_target`).

    :param env: a VecEnv
    """
    base = env.unwrapped if isinstance(env, VecEnvWrapper) else env
    if isinstance(base, DummyVecEnv):
        base.envs = [with_default_time_limit(sub_env) for sub_env in base.envs]


def _declared_horizon(env: gym.Env) -> int | None:
    try:
        horizon = env.get_wrapper_attr("horizon")
    except AttributeError:
        return None
    return int(horizon) if isinstance(horizon, int) and not isinstance(horizon, bool) and horizon >= 1 else None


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


def _vec_episode_limit(env: VecEnv) -> int | None:
    """The episode limit of the first sub-env: read from its wrapper chain in-process, else through ``get_attr``."""
    base = env.unwrapped if isinstance(env, VecEnvWrapper) else env
    if isinstance(base, DummyVecEnv):
        return episode_limit(base.envs[0])
    spec = first_env_attr(env, "spec")
    limit = spec.max_episode_steps if spec is not None else None
    if limit is None or limit <= 0:
        limit = first_env_attr(env, "_max_episode_steps")  # the outermost TimeLimit of a sub-env in another process
    return int(limit) if limit is not None else None


def describe_target(env: VecEnv, horizon: int | None) -> TargetTask:
    """
    The horizon is the user's ``horizon`` (at most the env's limit), else the env's limit (the tightest
    ``TimeLimit`` of the first sub-env's wrapper chain, or its ``spec.max_episode_steps``), else its ``horizon``
    attribute, else :data:`DEFAULT_HORIZON` with a warning (episodes longer than that are cut there).

    :param env: the target VecEnv (its first sub-env is read)
    :param horizon: the user's horizon, or None to read the env's time limit
    :return: the target description
    """
    spec = first_env_attr(env, "spec")
    env_id = spec.id if spec is not None else type(first_env_attr(env, "unwrapped")).__name__
    limit = _vec_episode_limit(env)
    if horizon is None:
        horizon = limit if limit is not None else first_env_attr(env, "horizon")
    if horizon is None:
        warn_user(
            f"{env_id} has no episode limit: MISGPOMDP uses DEFAULT_HORIZON={DEFAULT_HORIZON} (episodes still running "
            "then are cut there and their remaining steps skipped); pass horizon=T or wrap the env in TimeLimit",
        )
        horizon = DEFAULT_HORIZON
    if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r} (env {env_id})")
    horizon = int(horizon)
    if limit is not None and horizon > limit:
        raise ValueError(f"horizon {horizon} exceeds the env's time limit {limit}")
    task_attribute = first_env_attr(env, "task")
    if spec is None and not task_attribute:
        warn_unknown_task(env_id)
    task = task_parameters(spec, task_attribute)
    coordinates = first_env_attr(env, "stochastic_coordinates")
    return TargetTask(
        env_id=env_id,
        task=task,
        key=task_key(env_id, task),
        horizon=horizon,
        model=first_env_attr(env, "transition_model"),
        reward_fn=first_env_attr(env, "reward_fn"),
        gamma=first_env_attr(env, "gamma"),
        stochastic_coordinates=None if coordinates is None else tuple(int(i) for i in coordinates),
        transition_noise=first_env_attr(env, "transition_noise"),
        is_terminal=first_env_attr(env, "is_terminal"),
    )
