"""
TrajectoryBuffer: every trajectory a MISGPOMDP learner uses, with incremental log-density caches.

Trajectory prefix log-density of trajectory i under component j (the initial-state density cancels):
``L_j(i, t) = Pi_j(i, t) + P_{task(j)}(i, t)`` with the policy part ``Pi_j`` and the model part ``P_k`` (prefix
sums over steps ``<= t``, frozen after an episode's last step). The cache keeps, per (i, t), in log space:

- ``P_k`` for every task k (the target task's column is recomputed when an estimated target model changes);
- ``A_g = log sum_{j in g} n_j exp(Pi_j)`` for every control-variate group g (policy part only);
- ``F = log sum_{j: task(j) != target} n_j exp(L_j)``, the source part of the balance-heuristic denominator;
- ``A_T = log sum_{j: task(j) == target} n_j exp(Pi_j)``, its target part without the model.

A component's terms never change once it exists (its n_j is fixed), so adding a component costs one new column
for the old rows (one ``logaddexp`` each) and all components for the new rows; nothing is recomputed. The
denominator is ``log sum_j n_j q_j = logaddexp(F, A_T + P_target)``, an O(N T) operation per query.
"""

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sb3_mistransfer.common.linear_gaussian import LinearGaussianFamily, density_family
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.estimators import log_balance_weights, mixture_control_variates
from sb3_mistransfer.models.base import TransitionModel

CVGroups = Literal["task", "component", "none"]
RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
CV_GROUPINGS = ("task", "component", "none")


@dataclass
class _ComponentState:
    meta: Component
    family: LinearGaussianFamily
    task_index: int
    rows: slice
    group: int

    @property
    def size(self) -> int:
        return self.rows.stop - self.rows.start

    @property
    def params(self) -> np.ndarray:
        return self.meta.policy_params


@dataclass
class _Task:
    key: str
    model: TransitionModel
    is_target: bool


class TrajectoryBuffer:
    """
    Trajectories of all components (sources and target batches), padded to the horizon, with the caches above.

    :param horizon: episode horizon T of the target task (longer trajectories are cut, shorter ones padded)
    :param obs_dim: flat observation dimension
    :param action_dim: flat action dimension
    :param gamma: discount factor
    :param target_key: task key (:func:`sb3_mistransfer.dataset.task_key`) of the target task
    :param target_model: log-density provider of the target task (exact or estimated)
    :param model_resolver: returns the exact model of a non-target task from a component's metadata
    :param target_reward_fn: the target's ``reward_fn(s, a, s')``; trajectories of other tasks are re-scored with
        it (None keeps recorded rewards, i.e. assumes every task shares the reward function)
    :param cv_groups: control-variate groups: ``"task"`` (one per source task, past target batches, current
        batch), ``"component"`` (one per component, the paper's literal choice) or ``"none"``
    :param initial_capacity: preallocated trajectories (the arrays double when full)
    """

    def __init__(
        self,
        horizon: int,
        obs_dim: int,
        action_dim: int,
        gamma: float,
        target_key: str,
        target_model: TransitionModel,
        model_resolver: Callable[[Component], TransitionModel],
        target_reward_fn: RewardFn | None = None,
        cv_groups: CVGroups = "task",
        initial_capacity: int = 64,
    ) -> None:
        if cv_groups not in CV_GROUPINGS:
            raise ValueError(f"unknown cv_groups {cv_groups!r}; expected one of {CV_GROUPINGS}")
        self.horizon = int(horizon)
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.gamma = float(gamma)
        self.target_key = target_key
        self.model_resolver = model_resolver
        self.target_reward_fn = target_reward_fn
        self.cv_groups = cv_groups
        self.n = 0
        self.components: list[_ComponentState] = []
        self.tasks: list[_Task] = [_Task(target_key, target_model, is_target=True)]
        self.group_sizes: list[int] = []
        self.group_tasks: list[int] = []
        self._task_groups: dict[int, int] = {}
        self._past_target_group: int | None = None
        self._current_target_group: int | None = None
        self._capacity = 0
        self._group_capacity = 0
        self._allocate(max(1, int(initial_capacity)), 4)
        self._discounts = self.gamma ** np.arange(self.horizon)
        self._policy_cache: dict[str, Any] = {}
        # Policy-independent queries (mixture denominator, control variates), valid until the data or models change.
        self._data_cache: dict[str, Any] = {}

    # -- storage ------------------------------------------------------------------------------------------------

    def _allocate(self, capacity: int, group_capacity: int) -> None:
        shape = (capacity, self.horizon)
        old = self.__dict__.get("_arrays")
        arrays = {
            "observations": np.zeros((*shape, self.obs_dim)),
            "actions": np.zeros((*shape, self.action_dim)),
            "next_observations": np.zeros((*shape, self.obs_dim)),
            "raw_rewards": np.zeros(shape),
            "rewards": np.zeros(shape),
            "mask": np.zeros(shape, dtype=bool),
            "lengths": np.zeros(capacity, dtype=np.int64),
            "terminated": np.zeros(capacity, dtype=bool),
            "truncated": np.zeros(capacity, dtype=bool),
            "component": np.zeros(capacity, dtype=np.int64),
            "own_policy": np.zeros(shape),
            "model_prefix": np.zeros((*shape, max(1, len(self.tasks)))),
            "group_policy": np.full((*shape, group_capacity), -np.inf),
            "source_mixture": np.full(shape, -np.inf),
            "target_policy_mixture": np.full(shape, -np.inf),
        }
        if old is not None:
            for key, array in old.items():
                index = (
                    (slice(0, self.n),) + (slice(None),) * min(array.ndim - 1, 1) + tuple(slice(0, s) for s in array.shape[2:])
                )
                arrays[key][index] = array[index]
        self._arrays = arrays
        self._capacity = capacity
        self._group_capacity = group_capacity

    def _reserve(self, n_new: int, n_groups: int, n_tasks: int) -> None:
        capacity, group_capacity = self._capacity, self._group_capacity
        if self.n + n_new > capacity:
            capacity = max(self.n + n_new, 2 * capacity)
        if n_groups > group_capacity:
            group_capacity = max(n_groups, 2 * group_capacity)
        if capacity != self._capacity or group_capacity != self._group_capacity:
            self._allocate(capacity, group_capacity)
        if n_tasks > self._arrays["model_prefix"].shape[2]:
            extra = np.zeros((self._capacity, self.horizon, n_tasks - self._arrays["model_prefix"].shape[2]))
            self._arrays["model_prefix"] = np.concatenate([self._arrays["model_prefix"], extra], axis=2)

    def _view(self, key: str) -> np.ndarray:
        return self._arrays[key][: self.n]

    # -- public views -------------------------------------------------------------------------------------------

    @property
    def observations(self) -> np.ndarray:
        return self._view("observations")

    @property
    def actions(self) -> np.ndarray:
        return self._view("actions")

    @property
    def next_observations(self) -> np.ndarray:
        return self._view("next_observations")

    @property
    def rewards(self) -> np.ndarray:
        """``(N, T)`` rewards under the *target* reward function (zero on padded steps)."""
        return self._view("rewards")

    @property
    def mask(self) -> np.ndarray:
        return self._view("mask")

    @property
    def lengths(self) -> np.ndarray:
        return self._view("lengths")

    @property
    def component(self) -> np.ndarray:
        return self._view("component")

    @property
    def n_components(self) -> int:
        return len(self.components)

    @property
    def component_sizes(self) -> np.ndarray:
        return np.array([c.size for c in self.components], dtype=np.int64)

    @property
    def n_target_components(self) -> int:
        return sum(1 for c in self.components if self.tasks[c.task_index].is_target)

    def rows_of(self, j: int) -> slice:
        return self.components[j].rows

    def discounted_rewards(self) -> np.ndarray:
        """``(N, T)`` ``gamma^t r_t`` with target rewards, zero on padded steps."""
        return self.rewards * self._discounts[None, :]

    def __len__(self) -> int:
        return self.n

    # -- adding data --------------------------------------------------------------------------------------------

    def add_dataset(self, dataset: TrajectoryDataset) -> None:
        """
        Add every component of a dataset (in order).

        :param dataset: trajectories whose spaces match the buffer's; horizons longer than the buffer's are cut,
            shorter ones are refused (their missing steps would bias every estimate)
        """
        if (dataset.obs_dim, dataset.action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(
                f"dataset spaces (obs_dim {dataset.obs_dim}, action_dim {dataset.action_dim}) differ from the target's "
                f"(obs_dim {self.obs_dim}, action_dim {self.action_dim})"
            )
        for j, meta in enumerate(dataset.components):
            rows = dataset.rows(j)
            recorded = meta.info.get("max_episode_steps")
            if recorded is not None and int(recorded) < self.horizon:
                raise ValueError(
                    f"source component {j} ({meta.env_id} {meta.task}) was collected with horizon {recorded}, shorter "
                    f"than the target horizon {self.horizon}; its missing steps would bias the estimates"
                )
            if dataset.horizon < self.horizon and not np.all(dataset.terminated[rows]):
                raise ValueError(
                    f"dataset horizon {dataset.horizon} is shorter than the target horizon {self.horizon} and component "
                    f"{j} has episodes that did not terminate; their missing steps would bias the estimates"
                )
            self.add_component(
                meta,
                dataset.observations[rows],
                dataset.actions[rows],
                dataset.rewards[rows],
                dataset.next_observations[rows],
                dataset.lengths[rows],
                dataset.terminated[rows],
                dataset.truncated[rows],
            )

    def _task_index(self, meta: Component) -> int:
        key = meta.task_key
        for k, task in enumerate(self.tasks):
            if task.key == key:
                return k
        self.tasks.append(_Task(key, self.model_resolver(meta), is_target=False))
        return len(self.tasks) - 1

    def _fit_horizon(self, array: np.ndarray) -> np.ndarray:
        length = array.shape[1]
        if length >= self.horizon:
            return array[:, : self.horizon]
        pad = [(0, 0), (0, self.horizon - length)] + [(0, 0)] * (array.ndim - 2)
        return np.pad(array, pad)

    def add_component(
        self,
        meta: Component,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        lengths: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> int:
        """
        Append one component with its ``n_j`` trajectories and update every cache incrementally.

        Everything is validated and computed before the buffer changes, so a refused component leaves it intact.

        :return: the new component's index
        """
        n_new = int(np.asarray(lengths).shape[0])
        if n_new == 0:
            raise ValueError("a component needs at least one trajectory")
        family = density_family(meta.policy, meta.policy_kwargs, self.obs_dim, self.action_dim)
        if meta.policy_params.shape[0] != family.n_mean_params:
            raise ValueError(
                f"component {meta.env_id} {meta.task}: behaviour parameters have {meta.policy_params.shape[0]} entries, "
                f"policy {meta.policy} {meta.policy_kwargs} expects {family.n_mean_params}"
            )
        recorded_lengths = np.asarray(lengths, dtype=np.int64)
        cut = recorded_lengths > self.horizon
        lengths = np.minimum(recorded_lengths, self.horizon)
        obs = self._fit_horizon(np.asarray(observations, dtype=np.float64).reshape(n_new, -1, self.obs_dim))
        act = self._fit_horizon(np.asarray(actions, dtype=np.float64).reshape(n_new, -1, self.action_dim))
        nxt = self._fit_horizon(np.asarray(next_observations, dtype=np.float64).reshape(n_new, -1, self.obs_dim))
        raw = self._fit_horizon(np.asarray(rewards, dtype=np.float64).reshape(n_new, -1))
        mask = np.arange(self.horizon)[None, :] < lengths[:, None]
        for name, values in (("observations", obs), ("actions", act), ("next_observations", nxt), ("rewards", raw)):
            if not np.all(np.isfinite(values[mask])):
                raise ValueError(f"{name} of component {meta.env_id} {meta.task} contain non-finite values")

        # Compute everything about the new rows first (nothing is modified until all checks passed).
        key = meta.task_key
        task_index = next((k for k, task in enumerate(self.tasks) if task.key == key), len(self.tasks))
        new_task = None if task_index < len(self.tasks) else _Task(key, self.model_resolver(meta), is_target=False)
        tasks = self.tasks if new_task is None else [*self.tasks, new_task]
        is_target = tasks[task_index].is_target
        model_prefix = np.stack([self._prefix(t.model.log_prob, obs, act, nxt, mask) for t in tasks], axis=2)
        own_policy = self._policy_prefix(family, meta.policy_params, obs, act, mask)
        own = own_policy[:, -1] + model_prefix[:, -1, task_index]
        if not np.all(np.isfinite(own)):
            bad = int(np.flatnonzero(~np.isfinite(own))[0])
            raise ValueError(
                f"trajectory {bad} of component {meta.env_id} {meta.task} (theta {meta.policy_params.tolist()}) has zero "
                "density under its own behaviour policy and task model: the data do not match their metadata"
            )
        target_rewards = self._target_rewards(obs, act, nxt, raw, mask, is_target)
        old_model_prefix = None
        if new_task is not None and self.n:
            old_model_prefix = self._prefix(
                new_task.model.log_prob, self.observations, self.actions, self.next_observations, self.mask
            )

        # Commit.
        if new_task is not None:
            self.tasks.append(new_task)
        group = self._assign_group(task_index, is_target, n_new)
        self._reserve(n_new, len(self.group_sizes), len(self.tasks))
        arrays = self._arrays
        if old_model_prefix is not None:
            arrays["model_prefix"][: self.n, :, task_index] = old_model_prefix
        start, stop = self.n, self.n + n_new
        rows = slice(start, stop)
        arrays["observations"][rows] = np.where(mask[..., None], obs, 0.0)
        arrays["actions"][rows] = np.where(mask[..., None], act, 0.0)
        arrays["next_observations"][rows] = np.where(mask[..., None], nxt, 0.0)
        arrays["raw_rewards"][rows] = np.where(mask, raw, 0.0)
        arrays["rewards"][rows] = target_rewards
        arrays["mask"][rows] = mask
        arrays["lengths"][rows] = lengths
        arrays["terminated"][rows] = np.asarray(terminated, dtype=bool) & ~cut
        arrays["truncated"][rows] = np.asarray(truncated, dtype=bool) | cut
        arrays["component"][rows] = len(self.components)
        arrays["model_prefix"][rows, :, : len(self.tasks)] = model_prefix
        arrays["own_policy"][rows] = own_policy
        state = _ComponentState(meta, family, task_index, rows, group)
        self.components.append(state)
        self.n = stop
        # Policy part of the new rows under every earlier component, and of all rows under the new one.
        self._accumulate_many(rows, self.components[:-1], obs, act, mask)
        everything = slice(0, stop)
        self._accumulate_many(
            everything, [state], arrays["observations"][everything], arrays["actions"][everything], arrays["mask"][everything]
        )
        self._data_cache.clear()
        return len(self.components) - 1

    def _assign_group(self, task_index: int, is_target: bool, n_new: int) -> int:
        """Choose (and register) the control-variate group of a new component."""
        if self.cv_groups == "component" or (self.cv_groups == "none" and not self.group_sizes):
            return self._new_group(task_index, n_new)
        if self.cv_groups == "none":
            self.group_sizes[0] += n_new
            return 0
        if not is_target:
            if task_index not in self._task_groups:
                self._task_groups[task_index] = self._new_group(task_index, 0)
            group = self._task_groups[task_index]
            self.group_sizes[group] += n_new
            return group
        # Target task: the new batch is the "current" group; the previous current batch joins "past batches".
        current = self._current_target_group
        if current is None:
            self._current_target_group = self._new_group(task_index, n_new)
            return self._current_target_group
        if self._past_target_group is None:
            self._past_target_group = current
            self._current_target_group = self._new_group(task_index, n_new)
            return self._current_target_group
        past = self._past_target_group
        group_policy = self._arrays["group_policy"][: self.n]
        group_policy[:, :, past] = np.logaddexp(group_policy[:, :, past], group_policy[:, :, current])
        group_policy[:, :, current] = -np.inf
        self.group_sizes[past] += self.group_sizes[current]
        for comp in self.components:
            if comp.group == current:
                comp.group = past
        self.group_sizes[current] = n_new
        return current

    def _new_group(self, task_index: int, size: int) -> int:
        self.group_sizes.append(size)
        self.group_tasks.append(task_index)
        return len(self.group_sizes) - 1

    def _accumulate_many(
        self, rows: slice, comps: list[_ComponentState], obs: np.ndarray, act: np.ndarray, mask: np.ndarray
    ) -> None:
        """
        Add the policy part of ``rows`` under ``comps`` to the group, target and source mixtures (vectorised over
        components sharing a density).
        """
        by_family: dict[str, list[_ComponentState]] = {}
        for comp in comps:
            signature = repr((comp.family.feature_map.config(), comp.family.log_std.tobytes(), comp.family.action_dim))
            by_family.setdefault(signature, []).append(comp)
        arrays = self._arrays
        for members in by_family.values():
            family = members[0].family
            per_step = family.log_prob_many(np.stack([c.params for c in members]), obs, act)  # (n, T, m)
            per_step[~mask] = 0.0
            log_weighted = np.cumsum(per_step, axis=1) + np.log([c.size for c in members])
            groups = np.array([c.group for c in members])
            for group in np.unique(groups):
                gp = arrays["group_policy"]
                gp[rows, :, group] = np.logaddexp(
                    gp[rows, :, group], np.logaddexp.reduce(log_weighted[:, :, groups == group], axis=2)
                )
            is_target = np.array([self.tasks[c.task_index].is_target for c in members])
            if is_target.any():
                target_part = np.logaddexp.reduce(log_weighted[:, :, is_target], axis=2)
                arrays["target_policy_mixture"][rows] = np.logaddexp(arrays["target_policy_mixture"][rows], target_part)
            if (~is_target).any():
                tasks = np.array([c.task_index for c in members])[~is_target]
                full = log_weighted[:, :, ~is_target] + arrays["model_prefix"][rows][:, :, tasks]
                arrays["source_mixture"][rows] = np.logaddexp(
                    arrays["source_mixture"][rows], np.logaddexp.reduce(full, axis=2)
                )

    def _target_rewards(
        self, obs: np.ndarray, act: np.ndarray, nxt: np.ndarray, raw: np.ndarray, mask: np.ndarray, is_target: bool
    ) -> np.ndarray:
        if is_target or self.target_reward_fn is None:
            return np.where(mask, raw, 0.0)
        rescored = np.zeros(mask.shape)
        values = np.asarray(self.target_reward_fn(obs[mask], act[mask], nxt[mask]), dtype=np.float64)
        if values.shape != (int(mask.sum()),) or not np.all(np.isfinite(values)):
            raise ValueError("the target reward_fn must return one finite reward per transition")
        rescored[mask] = values
        return rescored

    # -- prefix log-densities -----------------------------------------------------------------------------------

    def _prefix(
        self,
        log_prob: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
        obs: np.ndarray,
        act: np.ndarray,
        nxt: np.ndarray,
        mask: np.ndarray,
    ) -> np.ndarray:
        """Prefix sums over valid steps of a transition log-density (evaluated on valid steps only)."""
        per_step = np.zeros(mask.shape)
        if mask.any():
            values = np.asarray(log_prob(obs[mask], act[mask], nxt[mask]), dtype=np.float64)
            if values.shape != (int(mask.sum()),):
                raise ValueError(f"transition model log_prob returned shape {values.shape}, expected ({int(mask.sum())},)")
            if np.any(np.isnan(values)) or np.any(values == np.inf):
                raise ValueError("transition model log_prob returned NaN or +inf")
            per_step[mask] = values
        return np.cumsum(per_step, axis=1)

    def _policy_prefix(
        self, family: LinearGaussianFamily, params: np.ndarray, obs: np.ndarray, act: np.ndarray, mask: np.ndarray
    ) -> np.ndarray:
        per_step = np.zeros(mask.shape)
        per_step[mask] = family.log_prob(params, obs[mask], act[mask])
        return np.cumsum(per_step, axis=1)

    def set_target_model(self, model: TransitionModel) -> None:
        """
        Replace the target task's model and recompute its column of the cache (estimated models).

        :param model: new target log-density provider
        """
        self.tasks[0].model = model
        self._data_cache.clear()
        if self.n:
            arrays = self._arrays
            arrays["model_prefix"][: self.n, :, 0] = self._prefix(
                model.log_prob, self.observations, self.actions, self.next_observations, self.mask
            )
            own_target = np.array([self.tasks[c.task_index].is_target for c in self.components])[self.component]
            own = self._view("own_policy")[own_target, -1] + self._view("model_prefix")[own_target, -1, 0]
            if np.any(np.isnan(own)):
                raise ValueError("the target model gives NaN log-densities on target trajectories")

    # -- queries at the current policy --------------------------------------------------------------------------

    def _current(self, family: LinearGaussianFamily, params: np.ndarray) -> dict[str, Any]:
        """Policy prefix log-density and cumulative scores at ``params``, computed once per (params, data)."""
        # Everything the prefix and the scores depend on, incl. whether the scores carry log-std terms.
        key = repr(
            (
                np.asarray(params, dtype=np.float64).tobytes(),
                family.log_std.tobytes(),
                family.feature_map.config(),
                family.learn_log_std,
            )
        )
        cache = self._policy_cache
        if cache.get("key") != key:
            cache.clear()
            cache.update(key=key, rows=0)
        done = cache["rows"]
        if done < self.n:
            rows = slice(done, self.n)
            obs, act, mask = self.observations[rows], self.actions[rows], self.mask[rows]
            prefix = self._policy_prefix(family, params, obs, act, mask)
            scores = np.zeros((*mask.shape, family.n_params))
            scores[mask] = family.score(params, obs[mask], act[mask])
            cumulative = np.cumsum(scores, axis=1)
            if done:
                prefix = np.concatenate([cache["prefix"], prefix])
                cumulative = np.concatenate([cache["scores"], cumulative])
            cache.update(prefix=prefix, scores=cumulative, rows=self.n)
        return cache

    def log_mixture(self) -> np.ndarray:
        """``(N, T)`` ``log sum_j n_j q_j`` of every prefix (unnormalised balance-heuristic denominator; read-only)."""
        if "mixture" not in self._data_cache:
            target_model = self._view("model_prefix")[:, :, 0]
            mixture = np.logaddexp(self._view("source_mixture"), self._view("target_policy_mixture") + target_model)
            mixture.flags.writeable = False
            self._data_cache["mixture"] = mixture
        return self._data_cache["mixture"]

    def log_target(self, family: LinearGaussianFamily, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` prefix log-density under the target policy ``params`` and the target model."""
        return self._current(family, params)["prefix"] + self._view("model_prefix")[:, :, 0]

    def log_mis_weights(self, family: LinearGaussianFamily, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` balance-heuristic log-weights of every prefix (the last column is the trajectory weight)."""
        if self.n == 0:
            return np.zeros((0, self.horizon))
        return log_balance_weights(self.log_target(family, params), self.log_mixture(), self.n)

    def log_is_weights(self, family: LinearGaussianFamily, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` own-component log-weights ``L_theta - L_{j(i)}`` of every prefix."""
        if self.n == 0:
            return np.zeros((0, self.horizon))
        task_of_row = np.array([c.task_index for c in self.components], dtype=np.int64)[self.component]
        own_model = np.take_along_axis(self._view("model_prefix"), task_of_row[:, None, None], axis=2)[:, :, 0]
        return self.log_target(family, params) - (self._view("own_policy") + own_model)

    def cumulative_scores(self, family: LinearGaussianFamily, params: np.ndarray) -> np.ndarray:
        """``(N, T, d)`` prefix sums of the score at ``params`` (frozen after each episode's end)."""
        return self._current(family, params)["scores"]

    def control_variates(self) -> tuple[np.ndarray, np.ndarray]:
        """
        Mixture control variates of the non-empty groups.

        :return: ``psi`` ``(N, T, K)`` (read-only) and the group proportions ``(K,)``
        """
        if "control_variates" not in self._data_cache:
            self._data_cache["control_variates"] = self._compute_control_variates()
        psi, alpha = self._data_cache["control_variates"]
        return psi, alpha.copy()

    def _compute_control_variates(self) -> tuple[np.ndarray, np.ndarray]:
        sizes = np.array(self.group_sizes, dtype=np.float64)
        active = np.flatnonzero(sizes > 0)
        if self.n == 0 or self.cv_groups == "none":
            return np.zeros((self.n, self.horizon, 0)), np.zeros(0)
        model = self._view("model_prefix")
        tasks = np.array(self.group_tasks, dtype=np.int64)[active]
        log_groups = self._view("group_policy")[:, :, active] + model[:, :, tasks]
        psi = mixture_control_variates(log_groups, sizes[active], self.log_mixture(), self.n)
        psi.flags.writeable = False
        return psi, sizes[active] / self.n

    # -- export -------------------------------------------------------------------------------------------------

    def to_dataset(self) -> TrajectoryDataset:
        """All trajectories with their recorded (not re-scored) rewards and component metadata."""
        if self.n == 0:
            raise ValueError("the buffer holds no trajectories")
        return TrajectoryDataset(
            self.observations,
            self.actions,
            self._view("raw_rewards"),
            self.next_observations,
            self.lengths,
            self._view("terminated"),
            self._view("truncated"),
            self.component,
            [c.meta for c in self.components],
        )

    def component_metadata(self) -> list[Mapping[str, Any]]:
        return [c.meta.to_json() | {"episodes": c.size, "group": c.group} for c in self.components]
