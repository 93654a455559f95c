"""
TrajectoryStorage: the trajectories a learner holds, padded to the target horizon, grouped in components.

Storage only: no densities are evaluated here (the mixture caches live in :mod:`sb3_mistransfer.common.mixture_cache`).
Rows are appended one component at a time and can be evicted by whole components; arrays double when full.

Eviction (an opt-in cap on the stored data) follows a rule that looks only at the order in which components were
added and at their metadata (origin, task, size), never at their trajectories, rewards or weights: see
:func:`~sb3_mistransfer.common.eviction.components_to_evict`.
"""

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np

from sb3_mistransfer.common.behaviour_check import BehaviourPolicyMismatchWarning
from sb3_mistransfer.common.components import Component
from sb3_mistransfer.common.distributions import PolicyDensity, density_family
from sb3_mistransfer.common.episodes import EPISODE_ARRAYS, EpisodeBatch
from sb3_mistransfer.common.eviction import Eviction, compact_rows, components_to_evict
from sb3_mistransfer.common.user_warnings import warn_user

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
#: what :meth:`TrajectoryStorage.prepare` does when a component's actions do not fit its recorded behaviour policy
BehaviourCheck = Literal["off", "warn", "error"]
#: where the storage keeps the rewards an episode recorded in its own task (``rewards`` are the target's)
_RECORDED_REWARDS = "raw_rewards"
_STEP_ARRAYS = ("observations", "actions", "next_observations", _RECORDED_REWARDS, "rewards", "mask")
_ROW_ARRAYS = ("lengths", "terminated", "truncated", "component")


@dataclass
class StoredComponent:
    """One component in storage: its metadata, density family, task, rows and an id unique within the storage."""

    meta: Component
    family: PolicyDensity
    task_index: int
    rows: slice
    uid: int = -1

    @property
    def size(self) -> int:
        return self.rows.stop - self.rows.start

    @property
    def params(self) -> np.ndarray:
        return self.meta.policy_params

    @cached_property
    def family_key(self) -> str:
        """Identity of the density family (features, std, action dimension): components sharing it are vectorised."""
        return self.family.key


@dataclass
class PreparedComponent:
    """
    A validated component fitted to the storage horizon, not yet stored (see :meth:`TrajectoryStorage.prepare`).

    :param episodes: its episodes at the storage horizon, zero on padded steps, with their recorded rewards
    :param mask: ``(n, T)`` their valid steps
    :param rewards: ``(n, T)`` their rewards under the target's reward function
    """

    meta: Component
    family: PolicyDensity
    task_index: int
    new_task_key: str | None
    episodes: EpisodeBatch
    mask: np.ndarray
    rewards: np.ndarray

    @property
    def size(self) -> int:
        return self.episodes.n

    @property
    def is_target(self) -> bool:
        return self.task_index == 0


class TrajectoryStorage:
    """
    Padded ``(N, T, ...)`` arrays of every stored trajectory, with masks, component and task bookkeeping.

    Task 0 is the target task; other tasks are numbered in order of appearance. Trajectories of other tasks
    are re-scored with the target's reward function (the recorded rewards are kept for export).

    :param horizon: episode horizon T of the target task (longer trajectories are cut, shorter ones padded)
    :param obs_dim: flat observation dimension
    :param action_dim: flat action dimension
    :param gamma: discount factor
    :param target_key: task key (:func:`sb3_mistransfer.common.components.task_key`) of the target task
    :param target_reward_fn: the target's ``reward_fn(s, a, s')`` (None keeps recorded rewards, i.e. assumes every
        task shares the reward function)
    :param initial_capacity: preallocated trajectories
    """

    def __init__(
        self,
        horizon: int,
        obs_dim: int,
        action_dim: int,
        gamma: float,
        target_key: str,
        target_reward_fn: RewardFn | None = None,
        initial_capacity: int = 64,
    ) -> None:
        self.horizon = int(horizon)
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.gamma = float(gamma)
        self.target_key = target_key
        self.target_reward_fn = target_reward_fn
        self.task_keys: list[str] = [target_key]
        self.components: list[StoredComponent] = []
        self._next_uid = 0  # ids of stored components, never reused
        self.n = 0
        self.n_evicted_trajectories = 0
        self.n_evicted_components = 0
        self._discounts = self.gamma ** np.arange(self.horizon)
        self._arrays: dict[str, np.ndarray] = {}
        self._capacity = 0
        self._allocate(max(1, int(initial_capacity)))

    # -- allocation ---------------------------------------------------------------------------------------------

    def _allocate(self, capacity: int) -> None:
        shape = (capacity, self.horizon)
        arrays = {
            "observations": np.zeros((*shape, self.obs_dim)),
            "actions": np.zeros((*shape, self.action_dim)),
            "next_observations": np.zeros((*shape, self.obs_dim)),
            _RECORDED_REWARDS: np.zeros(shape),
            "rewards": np.zeros(shape),
            "mask": np.zeros(shape, dtype=bool),
            "lengths": np.zeros(capacity, dtype=np.int64),
            "terminated": np.zeros(capacity, dtype=bool),
            "truncated": np.zeros(capacity, dtype=bool),
            "component": np.zeros(capacity, dtype=np.int64),
        }
        for key, array in self._arrays.items():
            arrays[key][: self.n] = array[: self.n]
        self._arrays = arrays
        self._capacity = capacity

    def capacity_for(self, n_new: int) -> int:
        """:return: the capacity after room is made for ``n_new`` more rows (doubling)."""
        if self.n + n_new <= self._capacity:
            return self._capacity
        return max(self.n + n_new, 2 * self._capacity)

    # -- views --------------------------------------------------------------------------------------------------

    def view(self, key: str) -> np.ndarray:
        return self._arrays[key][: self.n]

    @property
    def nbytes(self) -> int:
        """Bytes held by the storage arrays (allocated capacity, not only the used rows)."""
        return sum(array.nbytes for array in self._arrays.values())

    @property
    def episodes(self) -> EpisodeBatch:
        """The stored episodes with their recorded rewards (views of the storage arrays)."""
        names = {key: _RECORDED_REWARDS if key == "rewards" else key for key in EPISODE_ARRAYS}
        return EpisodeBatch(**{key: self.view(stored) for key, stored in names.items()})

    @property
    def observations(self) -> np.ndarray:
        return self.view("observations")

    @property
    def actions(self) -> np.ndarray:
        return self.view("actions")

    @property
    def next_observations(self) -> np.ndarray:
        return self.view("next_observations")

    @property
    def rewards(self) -> np.ndarray:
        """``(N, T)`` rewards under the *target* reward function (zero on padded steps)."""
        return self.view("rewards")

    @property
    def raw_rewards(self) -> np.ndarray:
        """``(N, T)`` rewards as recorded in each trajectory's own task."""
        return self.view(_RECORDED_REWARDS)

    @property
    def mask(self) -> np.ndarray:
        return self.view("mask")

    @property
    def lengths(self) -> np.ndarray:
        return self.view("lengths")

    @property
    def component(self) -> np.ndarray:
        return self.view("component")

    @property
    def n_components(self) -> int:
        return len(self.components)

    @property
    def component_sizes(self) -> np.ndarray:
        return np.array([c.size for c in self.components], dtype=np.int64)

    @property
    def n_target_components(self) -> int:
        return sum(1 for c in self.components if c.task_index == 0)

    def rows_of(self, j: int) -> slice:
        return self.components[j].rows

    def task_of_rows(self) -> np.ndarray:
        """``(N,)`` task index of every stored trajectory."""
        return np.array([c.task_index for c in self.components], dtype=np.int64)[self.component]

    def discounted_rewards(self, rows: slice | None = None) -> np.ndarray:
        """``(n, T)`` ``gamma^t r_t`` with target rewards, zero on padded steps, of ``rows`` (default all)."""
        rewards = self.rewards if rows is None else self.rewards[rows]
        return rewards * self._discounts[None, :]

    def __len__(self) -> int:
        return self.n

    def last_target_component(self) -> int:
        """:return: index of the most recent component collected in the target task."""
        for j in range(len(self.components) - 1, -1, -1):
            if self.components[j].task_index == 0:
                return j
        raise ValueError("no trajectories of the target task are stored yet")

    # -- adding data --------------------------------------------------------------------------------------------

    def prepare(
        self, meta: Component, episodes: EpisodeBatch, behaviour_check: BehaviourCheck = "off", name: str | None = None
    ) -> PreparedComponent:
        """
        Validate one component and fit it to the horizon without storing anything.

        :param meta: the component's metadata
        :param episodes: its episodes (longer ones are cut at the horizon and marked truncated, shorter ones padded)
        :param behaviour_check: test whether the recorded behaviour policy explains the actions
            (:meth:`~sb3_mistransfer.common.distributions.PolicyDensity.behaviour_test`): "warn" issues a
            :class:`~sb3_mistransfer.common.behaviour_check.BehaviourPolicyMismatchWarning`, "error" raises a
            ``ValueError``, "off" skips the test (batches the learner sampled itself)
        :param name: how messages name the component (default: its env id and task)
        :return: the prepared component, to be stored with :meth:`commit`
        """
        name = f"component {meta.env_id} {meta.task}" if name is None else name
        if not isinstance(episodes, EpisodeBatch):
            raise TypeError(f"{name}: episodes must be an EpisodeBatch, got {type(episodes).__name__}")
        if episodes.n == 0:
            raise ValueError("a component needs at least one trajectory")
        family = density_family(meta.policy, meta.policy_kwargs, self.obs_dim, self.action_dim)
        if meta.policy_params.shape[0] != family.n_params:
            raise ValueError(
                f"{name}: behaviour parameters have {meta.policy_params.shape[0]} entries, "
                f"policy {meta.policy} {meta.policy_kwargs} expects {family.n_params}"
            )
        # Copies in float64 (the caller's arrays are never written), then cut or padded to the horizon.
        try:
            fitted = EpisodeBatch.from_arrays(**episodes.arrays(), obs_dim=self.obs_dim, action_dim=self.action_dim)
        except ValueError as error:
            raise ValueError(f"{name}: {error}") from error
        fitted = fitted.with_horizon(self.horizon)
        bad = fitted.first_nonfinite()
        if bad is not None:
            raise ValueError(f"{bad[0]} of {name} contain non-finite values (first in trajectory {bad[1]})")
        mask = fitted.mask
        if behaviour_check != "off":
            self.check_behaviour(meta, fitted, behaviour_check, name)
        key = meta.task_key
        task_index = self.task_keys.index(key) if key in self.task_keys else len(self.task_keys)
        fitted.zero_padding()
        return PreparedComponent(
            meta=meta,
            family=family,
            task_index=task_index,
            new_task_key=None if task_index < len(self.task_keys) else key,
            episodes=fitted,
            mask=mask,
            rewards=fitted.rewards if task_index == 0 else self._target_rewards(fitted, mask),
        )

    def check_behaviour(self, meta: Component, episodes: EpisodeBatch, mode: BehaviourCheck, name: str) -> None:
        """
        Warn (``mode="warn"``) or raise (``"error"``) when the recorded behaviour policy of a component does not
        explain its actions (:meth:`~sb3_mistransfer.common.distributions.PolicyDensity.behaviour_test`).

        :param meta: the component's metadata
        :param episodes: its episodes (observations flat at the storage's ``obs_dim``, unclipped actions)
        :param mode: "off", "warn" or "error"
        :param name: how the message names the component
        """
        if mode == "off":
            return
        family = density_family(meta.policy, meta.policy_kwargs, self.obs_dim, self.action_dim)
        bad = episodes.first_nonfinite()
        if meta.policy_params.shape[0] != family.n_params or (bad is not None and bad[0] in ("observations", "actions")):
            return  # prepare() refuses such a component with the precise reason
        outcome = family.behaviour_test(meta.policy_params, episodes.observations, episodes.actions, episodes.mask)
        if outcome is None or not outcome.rejected:
            return
        message = (
            f"{name}: its actions are not explained by its recorded behaviour policy ({meta.policy}, policy_params "
            f"{meta.params_summary}, {meta.policy_kwargs}): {outcome.describe()}; its importance weights would "
            "be wrong (check the component's policy_params and log_std_init)"
        )
        if mode == "error":
            raise ValueError(message)
        warn_user(message, BehaviourPolicyMismatchWarning)

    def _target_rewards(self, episodes: EpisodeBatch, mask: np.ndarray) -> np.ndarray:
        """``(n, T)`` the episodes' rewards under the target's reward function (zero on padded steps)."""
        if self.target_reward_fn is None:
            return episodes.rewards
        rescored = np.zeros(mask.shape)
        values = np.asarray(
            self.target_reward_fn(episodes.observations[mask], episodes.actions[mask], episodes.next_observations[mask]),
            dtype=np.float64,
        )
        if values.shape != (int(mask.sum()),) or not np.all(np.isfinite(values)):
            raise ValueError("the target reward_fn must return one finite reward per transition")
        rescored[mask] = values
        return rescored

    def commit(self, prepared: PreparedComponent) -> StoredComponent:
        """
        Store a prepared component (its task is registered if new).

        :return: the stored component record
        """
        if prepared.new_task_key is not None:
            if prepared.task_index != len(self.task_keys):
                raise RuntimeError("a prepared component is stale: storage changed since prepare()")
            self.task_keys.append(prepared.new_task_key)
        capacity = self.capacity_for(prepared.size)
        if capacity != self._capacity:
            self._allocate(capacity)
        rows = slice(self.n, self.n + prepared.size)
        arrays = self._arrays
        for key, values in prepared.episodes.arrays().items():
            arrays[_RECORDED_REWARDS if key == "rewards" else key][rows] = values
        arrays["rewards"][rows] = prepared.rewards
        arrays["mask"][rows] = prepared.mask
        arrays["component"][rows] = len(self.components)
        record = StoredComponent(prepared.meta, prepared.family, prepared.task_index, rows, uid=self._next_uid)
        self._next_uid += 1
        self.components.append(record)
        self.n = rows.stop
        return record

    # -- eviction -----------------------------------------------------------------------------------------------

    def components_over_cap(self, max_trajectories: int | None, max_components: int | None) -> list[int]:
        """
        The components to evict so that the storage holds at most ``max_trajectories`` trajectories and
        ``max_components`` components (see :func:`~sb3_mistransfer.common.eviction.components_to_evict` for the rule).

        :return: component indices, in eviction order
        """
        return components_to_evict(
            [c.size for c in self.components],
            [c.task_index == 0 and c.meta.origin == "target" for c in self.components],
            max_trajectories,
            max_components,
        )

    def keep_rows_mask(self, evicted: list[int]) -> np.ndarray:
        """:return: ``(N,)`` True for the rows that survive evicting the given components."""
        keep = np.ones(self.n, dtype=bool)
        for j in evicted:
            keep[self.components[j].rows] = False
        return keep

    def check_eviction(self, evicted: Sequence[int]) -> list[int]:
        """
        :param evicted: component indices
        :return: the indices as sorted Python ints
        :raises ValueError: for indices that are not integers, out of range or repeated
        """
        indices = []
        for j in evicted:
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)):
                raise ValueError(f"component indices to evict must be integers, got {j!r}")
            if not 0 <= int(j) < len(self.components):
                raise ValueError(f"cannot evict component {int(j)}: the storage holds {len(self.components)} components")
            indices.append(int(j))
        if len(set(indices)) != len(indices):
            raise ValueError(f"component indices to evict are repeated: {sorted(indices)}")
        return sorted(indices)

    def evict(self, evicted: Sequence[int]) -> Eviction:
        """
        Remove whole components and compact the arrays; the others keep their order and are renumbered.
        (:class:`~sb3_mistransfer.buffer.TrajectoryBuffer` overrides this to shrink its caches too.)

        :param evicted: component indices
        :return: the removed records and the ``(N_old,)`` mask of the kept rows
        """
        indices = self.check_eviction(evicted)
        keep = self.keep_rows_mask(indices)
        n_kept = int(keep.sum())
        if indices:
            for key in (*_STEP_ARRAYS, *_ROW_ARRAYS):
                compact_rows(self._arrays[key], keep)
        removed_set = set(indices)
        removed = [self.components[j] for j in indices]
        survivors = [c for j, c in enumerate(self.components) if j not in removed_set]
        start = 0
        for index, comp in enumerate(survivors):
            comp.rows = slice(start, start + comp.size)
            self._arrays["component"][comp.rows] = index
            start = comp.rows.stop
        self.components = survivors
        self.n = n_kept
        self.n_evicted_trajectories += sum(c.size for c in removed)
        self.n_evicted_components += len(removed)
        return Eviction(removed, keep)

    # -- export -------------------------------------------------------------------------------------------------

    def component_metadata(self) -> list[Mapping[str, Any]]:
        return [c.meta.to_json() | {"episodes": c.size} for c in self.components]
