"""
The transition-model protocol, beside the policy-density one (:mod:`sb3_mistransfer.common.distributions`): what the
buffer, the mixture cache and the estimators need of a task's dynamics, and how a model sees an action.
"""

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces


@runtime_checkable
class TransitionModel(Protocol):
    """A task's transition density, batched over the first axis (float64); actions are the stored (unclipped) ones."""

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class SamplingModel(TransitionModel, Protocol):
    """A transition model that can also draw next states (needed to simulate trajectories)."""

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...


#: ``is_terminal(next_obs) -> (N,) bool`` of an env family
TerminalFn = Callable[[np.ndarray], np.ndarray]


def action_bounds(space: spaces.Space) -> tuple[np.ndarray, np.ndarray]:
    """
    :param space: an action space (``Box`` or ``Discrete``)
    :return: the flat float64 bounds the dynamics clip a stored action to; ``±inf`` for a ``Discrete`` space, whose
        stored actions are indices, never clipped
    """
    if isinstance(space, spaces.Discrete):
        return np.full(1, -np.inf), np.full(1, np.inf)
    if isinstance(space, spaces.Box):
        return np.asarray(space.low, dtype=np.float64).reshape(-1), np.asarray(space.high, dtype=np.float64).reshape(-1)
    raise ValueError(f"action spaces must be Box or Discrete, got {space}")


def env_actions(space: spaces.Space, batch: int | None = None) -> Callable[[np.ndarray], Any]:
    """
    What ``env.step`` takes for a sampled (stored, unclipped) action, resolved once per space.

    :param space: the env's action space (``Box``: clipped to its bounds and given its shape; ``Discrete``: the index
        as an integer)
    :param batch: ``None``: one action ``(action_dim,)``; an integer ``n``: ``(n, action_dim)`` actions of a VecEnv
    :return: the conversion
    """
    if isinstance(space, spaces.Discrete):
        if batch is None:
            return lambda action: int(np.asarray(action).reshape(-1)[0])
        return lambda actions: np.asarray(actions).reshape(batch).astype(np.int64)
    low, high = action_bounds(space)
    shape = tuple(space.shape or ()) if batch is None else (batch, *(space.shape or ()))
    return lambda actions: np.minimum(np.maximum(np.asarray(actions, dtype=np.float64), low), high).reshape(shape)


class ActionInputs:
    """
    A stored action as a regression model sees it: clipped to a ``Box``'s bounds (what the dynamics saw), or the
    one-hot vector of a ``Discrete`` index (an index is a category, not a magnitude).

    :param space: the env's action space
    """

    def __init__(self, space: spaces.Space) -> None:
        self.n_actions = int(space.n) if isinstance(space, spaces.Discrete) else 0
        self.low, self.high = action_bounds(space)
        self.width = self.n_actions or self.low.shape[0]

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        """:return: ``(N, width)`` model inputs of stored actions ``(N, action_dim)``"""
        actions = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
        if not self.n_actions:
            return np.clip(actions, self.low, self.high)
        indices = actions[:, 0].astype(np.int64)
        if actions.shape[1] != 1 or np.any(indices != actions[:, 0]) or np.any((indices < 0) | (indices >= self.n_actions)):
            raise ValueError(f"stored actions of a Discrete({self.n_actions}) space must be indices of width 1")
        return np.eye(self.n_actions)[indices]


__all__ = ["ActionInputs", "SamplingModel", "TerminalFn", "TransitionModel", "action_bounds", "env_actions"]
