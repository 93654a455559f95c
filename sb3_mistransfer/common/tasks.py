"""
Task identity: which gymnasium env and ``gym.make`` keyword arguments produced a trajectory.

Two trajectories share their dynamics (and may be weighted with one transition model, or none at all when every
component shares it) exactly when their env id and task parameters are equal. The parameters of an env are

1. the defaults of its entry point's keyword arguments (so ``gym.make("Pendulum-v1")`` and
   ``gym.make("Pendulum-v1", g=10.0)`` are one task),
2. updated with the ``gym.make`` kwargs recorded in ``env.spec.kwargs``,
3. updated with the env's ``task`` attribute where it has one (the ``mistransfer/*`` envs list every parameter
   there, including the defaults of parameters derived from others).

Keyword arguments that never change the dynamics (``render_mode``) are left out. A wrapper that changes the
dynamics of the env it wraps must be part of the identity: register an id whose entry point applies it (its kwargs
are then in the spec), or give the wrapper a ``task`` property.
"""

import inspect
import json
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec

from sb3_mistransfer.common.user_warnings import warn_user

#: ``gym.make`` keyword arguments that do not change the dynamics
NON_TASK_KWARGS = frozenset({"render_mode"})


def _json_value(value: Any) -> Any:
    """A JSON-able version of a kwarg value (its ``repr`` when it has none: identity only, not rebuildable)."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, default=_builtin))
    except (TypeError, ValueError):
        return repr(value)


def _builtin(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(type(value).__name__)


def _entry_point_defaults(spec: EnvSpec) -> dict[str, Any]:
    """Keyword defaults of the spec's entry point (class ``__init__`` or function), ``{}`` if unreadable."""
    entry = spec.entry_point
    try:
        creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        if creator is None:
            return {}
        signature = inspect.signature(creator)
    except (AttributeError, ImportError, ModuleNotFoundError, TypeError, ValueError):
        return {}
    return {
        name: parameter.default
        for name, parameter in signature.parameters.items()
        if parameter.default is not inspect.Parameter.empty
        and parameter.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }


def task_parameters(spec: EnvSpec | None, task: Mapping[str, Any] | None) -> dict[str, Any]:
    """
    The task parameters of an env (see the module docstring).

    :param spec: ``env.spec`` (``None`` for an env built without ``gym.make``)
    :param task: the env's ``task`` attribute, if it has one
    :return: JSON-able parameters
    """
    parameters: dict[str, Any] = {}
    if spec is not None:
        parameters.update(_entry_point_defaults(spec))
        parameters.update(spec.kwargs or {})
    if task:
        parameters.update(task)
    return {str(k): _json_value(v) for k, v in parameters.items() if k not in NON_TASK_KWARGS}


def env_identity(env: gym.Env) -> tuple[str, dict[str, Any]]:
    """
    Env id and task parameters of a (possibly wrapped) gymnasium env.

    :param env: the env
    :return: ``(env_id, task)``; an env without a spec is named by its class
    """
    spec = env.spec
    task = _wrapper_attr(env, "task")
    if spec is None and not task:
        warn_unknown_task(type(env.unwrapped).__name__)
    env_id = spec.id if spec is not None else type(env.unwrapped).__name__
    return env_id, task_parameters(spec, task if isinstance(task, Mapping) else None)


def _wrapper_attr(env: gym.Env, name: str) -> Any:
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return None


def first_env_attr(env: Any, name: str, default: Any = None) -> Any:
    """
    An attribute the env may or may not have, read through its wrappers: of a gymnasium env, or of a VecEnv's first
    sub-env. ``has_attr`` asks first, because a missing attribute in ``get_attr`` kills a ``SubprocVecEnv``'s worker.

    :param env: a gymnasium env or an SB3 VecEnv (in-process or subprocess)
    :param name: attribute name
    :param default: returned when the env has no such attribute
    :return: the attribute's value or ``default``
    """
    if not hasattr(env, "get_attr"):
        value = _wrapper_attr(env, name)
        return default if value is None else value
    if not env.has_attr(name):
        return default
    try:
        return env.get_attr(name, indices=[0])[0]
    except AttributeError:  # sub-envs that differ: only some have it
        return default


def warn_unknown_task(name: str) -> None:
    """Warn that an env's task parameters cannot be read (no ``gym.make`` spec, no ``task`` attribute)."""
    warn_user(
        f"cannot tell the task parameters of {name}: it was not built with gym.make and has no `task` attribute, so "
        "its trajectories are treated as a task of their own (never the same dynamics as recorded source data)",
    )


def describe_task(env_id: str, task: Mapping[str, Any]) -> str:
    """:return: ``env_id`` with its parameters, for messages (``Pendulum-v1 {'g': 2.0}``)."""
    return f"{env_id} {dict(task)}"


__all__ = ["NON_TASK_KWARGS", "describe_task", "env_identity", "first_env_attr", "task_parameters", "warn_unknown_task"]
