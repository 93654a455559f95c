"""
EpisodeBatch: whole episodes padded to a common horizon -- the one record every part of the package passes around.

A recorded batch of the learner, a block of collected source episodes, the arrays of a dataset, a component being
added to the buffer and the trajectories simulated in a model are all this record (simulated ones add the index
of their behaviour policy, :class:`~sb3_mistransfer.models.simulation.Rollouts`).
"""

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, TypeVar

import numpy as np

SelfEpisodeBatch = TypeVar("SelfEpisodeBatch", bound="EpisodeBatch")

#: the record's arrays, in constructor order (also the array names of a saved dataset)
EPISODE_ARRAYS = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated")
_STEP_ARRAYS = ("observations", "actions", "next_observations", "rewards")


@dataclass
class EpisodeBatch:
    """
    ``n`` whole episodes padded to ``T`` steps (any value on padded steps unless :meth:`zero_padding` was called).

    :param observations: ``(n, T, obs_dim)`` states s_t
    :param actions: ``(n, T, action_dim)`` unclipped actions a_t
    :param rewards: ``(n, T)`` rewards r_t as the episode's own task returned them
    :param next_observations: ``(n, T, obs_dim)`` next states s_{t+1} (the true last state of an episode, not a reset)
    :param lengths: ``(n,)`` valid steps per episode
    :param terminated: ``(n,)`` whether each episode ended in a terminal state
    :param truncated: ``(n,)`` whether it was cut by a time limit
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    @classmethod
    def empty(cls, n: int, horizon: int, obs_dim: int, action_dim: int) -> "EpisodeBatch":
        """:return: ``n`` zero-filled episodes of length 0, to be written in place."""
        return cls(
            np.zeros((n, horizon, obs_dim)),
            np.zeros((n, horizon, action_dim)),
            np.zeros((n, horizon)),
            np.zeros((n, horizon, obs_dim)),
            np.zeros(n, dtype=np.int64),
            np.zeros(n, dtype=bool),
            np.zeros(n, dtype=bool),
        )

    @classmethod
    def from_arrays(
        cls,
        observations: Any,
        actions: Any,
        rewards: Any,
        next_observations: Any,
        lengths: Any,
        terminated: Any,
        truncated: Any,
        obs_dim: int | None = None,
        action_dim: int | None = None,
    ) -> "EpisodeBatch":
        """
        A batch from array-likes, as float64 / int64 / bool copies, trailing dimensions flattened.

        :param obs_dim: flat observation dimension (default: the product of the trailing dimensions)
        :param action_dim: flat action dimension (same default)
        :raises ValueError: when the arrays' shapes do not describe the same ``n`` episodes of ``T`` steps
        """
        lengths = np.array(lengths, dtype=np.int64).reshape(-1)
        n = lengths.shape[0]

        def steps(values: Any, name: str, dim: int | None) -> np.ndarray:
            array = np.array(values, dtype=np.float64)
            if array.ndim < 2 or array.shape[0] != n:
                raise ValueError(f"{name} must be an (n, T, ...) array for {n} episodes, got shape {array.shape}")
            flat = int(np.prod(array.shape[2:], dtype=np.int64))
            if dim is not None and flat != dim:
                raise ValueError(f"{name} have {flat} values per step (shape {array.shape}), expected {dim}")
            return array.reshape(n, array.shape[1], flat)

        batch = cls(
            steps(observations, "observations", obs_dim),
            steps(actions, "actions", action_dim),
            steps(rewards, "rewards", 1)[..., 0],
            steps(next_observations, "next_observations", obs_dim),
            lengths,
            np.array(terminated, dtype=bool).reshape(-1),
            np.array(truncated, dtype=bool).reshape(-1),
        )
        batch.check_shapes()
        return batch

    # -- shape ----------------------------------------------------------------------------------------------------

    @property
    def n(self) -> int:
        return int(self.lengths.shape[0])

    def __len__(self) -> int:
        return self.n

    @property
    def horizon(self) -> int:
        return int(self.observations.shape[1])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[2])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[2])

    @property
    def mask(self) -> np.ndarray:
        """``(n, T)`` True on valid steps."""
        return np.arange(self.horizon)[None, :] < self.lengths[:, None]

    def check_shapes(self) -> None:
        """:raises ValueError: naming the first array whose shape does not fit ``observations``."""
        obs, actions = self.observations, self.actions
        if obs.ndim != 3 or actions.ndim != 3:
            raise ValueError(f"observations and actions must be (N, T, dim) arrays, got {obs.shape} and {actions.shape}")
        n, horizon = obs.shape[:2]
        expected = {
            "actions": (n, horizon, actions.shape[2]),
            "rewards": (n, horizon),
            "next_observations": obs.shape,
            "lengths": (n,),
            "terminated": (n,),
            "truncated": (n,),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")

    def first_nonfinite(self) -> tuple[str, int] | None:
        """:return: the first step array with a non-finite value on a valid step and that episode, or None."""
        mask = self.mask
        for name in _STEP_ARRAYS:
            values = getattr(self, name)
            bad = ~np.isfinite(values) if values.ndim == 2 else ~np.isfinite(values).all(axis=2)
            episodes = np.flatnonzero((bad & mask).any(axis=1))
            if episodes.size:
                return name, int(episodes[0])
        return None

    # -- transformations ----------------------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        """:return: the episode arrays by name (:data:`EPISODE_ARRAYS`; the same objects, not copies)."""
        return {name: getattr(self, name) for name in EPISODE_ARRAYS}

    def select(self: SelfEpisodeBatch, rows: slice | np.ndarray) -> SelfEpisodeBatch:
        """:return: the episodes of ``rows`` (views for a slice), with every per-episode field of a subclass."""
        return replace(self, **{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def valid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``observations``, ``actions``, ``next_observations`` of the valid steps, ``(m, dim)`` each, (row, time) order."""
        mask = self.mask
        return self.observations[mask], self.actions[mask], self.next_observations[mask]

    def zero_padding(self) -> None:
        """Set every array to zero on padded steps, in place (so that sums over time ignore them)."""
        mask = self.mask
        for name in _STEP_ARRAYS:
            getattr(self, name)[~mask] = 0.0

    def with_horizon(self: SelfEpisodeBatch, horizon: int) -> SelfEpisodeBatch:
        """
        The batch padded (with zeros) or cut to ``horizon`` steps; an episode cut short is truncated, not terminated.

        :param horizon: new horizon
        :return: a new batch with copied arrays, or ``self`` itself when the horizon is already ``horizon`` (copy
            before writing into the result)
        """
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if horizon == self.horizon:
            return self
        steps: dict[str, np.ndarray] = {}
        for name in _STEP_ARRAYS:
            array = getattr(self, name)
            if horizon < self.horizon:
                steps[name] = array[:, :horizon].copy()
            else:
                steps[name] = np.pad(array, [(0, 0), (0, horizon - self.horizon)] + [(0, 0)] * (array.ndim - 2))
        cut = self.lengths > horizon
        return replace(
            self,
            **steps,
            lengths=np.minimum(self.lengths, horizon),
            terminated=self.terminated & ~cut,
            truncated=self.truncated | cut,
        )

    @classmethod
    def concatenate(cls, batches: Sequence["EpisodeBatch"], horizon: int | None = None) -> "EpisodeBatch":
        """
        The episodes of several batches in order, padded to ``horizon`` (default: the longest batch).

        :param batches: batches with the same observation and action dimensions
        :param horizon: common horizon (longer batches are cut)
        """
        if not batches:
            raise ValueError("no episode batches to concatenate")
        horizon = max(b.horizon for b in batches) if horizon is None else int(horizon)
        fitted = [b.with_horizon(horizon) for b in batches]
        # a plain batch, also from subclasses (their extra fields are not episode arrays)
        return EpisodeBatch(*(np.concatenate([getattr(b, name) for b in fitted]) for name in EPISODE_ARRAYS))


__all__ = ["EPISODE_ARRAYS", "EpisodeBatch"]
