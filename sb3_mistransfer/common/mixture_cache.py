"""
MixtureCache: incremental log-density caches of a :class:`TrajectoryStorage` for multiple importance sampling.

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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sb3_mistransfer.common.linear_gaussian import LinearGaussianFamily
from sb3_mistransfer.common.trajectory_storage import PreparedComponent, StoredComponent, TrajectoryStorage
from sb3_mistransfer.dataset import Component
from sb3_mistransfer.estimators import mixture_control_variates
from sb3_mistransfer.models.base import TransitionModel

CVGroups = Literal["task", "component", "none"]
CV_GROUPINGS = ("task", "component", "none")
LogProb = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass
class Task:
    """A task's key and the transition model its densities are evaluated with."""

    key: str
    model: TransitionModel
    is_target: bool


@dataclass
class _PreparedDensities:
    model_prefix: np.ndarray  # (n_new, T, K) new rows under every task (incl. a new one)
    own_policy: np.ndarray  # (n_new, T)
    new_task: Task | None
    old_rows_new_task: np.ndarray | None  # (N, T) old rows under the new task's model


def prefix_log_density(log_prob: LogProb, obs: np.ndarray, act: np.ndarray, nxt: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """
    Prefix sums over valid steps of a transition log-density (evaluated on valid steps only).

    :param log_prob: ``log_prob(obs, actions, next_obs) -> (N,)``
    :param obs: ``(n, T, obs_dim)``
    :param act: ``(n, T, action_dim)``
    :param nxt: ``(n, T, obs_dim)``
    :param mask: ``(n, T)`` valid steps
    :return: ``(n, T)``
    """
    per_step = np.zeros(mask.shape)
    if mask.any():
        values = np.asarray(log_prob(obs[mask], act[mask], nxt[mask]), dtype=np.float64)
        if values.shape != (int(mask.sum()),):
            raise ValueError(f"transition model log_prob returned shape {values.shape}, expected ({int(mask.sum())},)")
        if np.any(np.isnan(values)) or np.any(values == np.inf):
            raise ValueError("transition model log_prob returned NaN or +inf")
        per_step[mask] = values
    return np.cumsum(per_step, axis=1)


def policy_prefix(
    family: LinearGaussianFamily, params: np.ndarray, obs: np.ndarray, act: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """``(n, T)`` prefix sums of the policy log-density at ``params`` over valid steps."""
    per_step = np.zeros(mask.shape)
    per_step[mask] = family.log_prob(params, obs[mask], act[mask])
    return np.cumsum(per_step, axis=1)


class MixtureCache:
    """
    The caches above for one storage; every change of the storage goes through :meth:`prepare` / :meth:`commit`.

    :param storage: the trajectories
    :param target_model: log-density provider of the target task (exact or estimated)
    :param model_resolver: returns the model of a non-target task from a component's metadata
    :param cv_groups: control-variate groups: ``"task"`` (one per source task, past target batches, current
        batch), ``"component"`` (one per component, the paper's literal choice) or ``"none"``
    """

    def __init__(
        self,
        storage: TrajectoryStorage,
        target_model: TransitionModel,
        model_resolver: Callable[[Component], TransitionModel],
        cv_groups: CVGroups = "task",
    ) -> None:
        if cv_groups not in CV_GROUPINGS:
            raise ValueError(f"unknown cv_groups {cv_groups!r}; expected one of {CV_GROUPINGS}")
        self.storage = storage
        self.model_resolver = model_resolver
        self.cv_groups = cv_groups
        self.tasks: list[Task] = [Task(storage.target_key, target_model, is_target=True)]
        self.group_sizes: list[int] = []
        self.group_tasks: list[int] = []
        self._task_groups: dict[int, int] = {}
        self._past_target_group: int | None = None
        self._current_target_group: int | None = None
        self._arrays: dict[str, np.ndarray] = {}
        self._capacity = 0
        self._allocate(storage.capacity_for(0), n_groups=4, n_tasks=1)
        if storage.n:
            raise ValueError("a MixtureCache must be attached to an empty storage")
        self._mixture: np.ndarray | None = None
        self._control_variates: tuple[np.ndarray, np.ndarray] | None = None

    # -- allocation ---------------------------------------------------------------------------------------------

    def _allocate(self, capacity: int, n_groups: int, n_tasks: int) -> None:
        horizon = self.storage.horizon
        old = self._arrays
        arrays = {
            "own_policy": np.zeros((capacity, horizon)),
            "model_prefix": np.zeros((capacity, horizon, n_tasks)),
            "group_policy": np.full((capacity, horizon, n_groups), -np.inf),
            "source_mixture": np.full((capacity, horizon), -np.inf),
            "target_policy_mixture": np.full((capacity, horizon), -np.inf),
        }
        n = min(self.storage.n, self._capacity)
        for key, array in old.items():
            index = (slice(0, n), slice(None), *tuple(slice(0, s) for s in array.shape[2:]))
            arrays[key][index] = array[index]
        self._arrays = arrays
        self._capacity = capacity

    def _reserve(self) -> None:
        """Grow the arrays to the storage's capacity and to the current numbers of groups and tasks."""
        have_groups = self._arrays["group_policy"].shape[2]
        have_tasks = self._arrays["model_prefix"].shape[2]
        groups = have_groups if len(self.group_sizes) <= have_groups else max(len(self.group_sizes), 2 * have_groups)
        tasks = max(have_tasks, len(self.tasks))
        capacity = max(self._capacity, self.storage.capacity_for(0))
        if capacity != self._capacity or groups != have_groups or tasks != have_tasks:
            self._allocate(capacity, groups, tasks)

    def view(self, key: str) -> np.ndarray:
        return self._arrays[key][: self.storage.n]

    # -- adding a component -------------------------------------------------------------------------------------

    def prepare(self, prepared: PreparedComponent) -> _PreparedDensities:
        """Densities of a prepared component's rows (and of old rows under a new task); validates, stores nothing."""
        storage = self.storage
        new_task = None
        if prepared.new_task_key is not None:
            new_task = Task(prepared.new_task_key, self.model_resolver(prepared.meta), is_target=False)
        tasks = self.tasks if new_task is None else [*self.tasks, new_task]
        obs, act, nxt, mask = prepared.observations, prepared.actions, prepared.next_observations, prepared.mask
        model_prefix = np.stack([prefix_log_density(t.model.log_prob, obs, act, nxt, mask) for t in tasks], axis=2)
        own_policy = policy_prefix(prepared.family, prepared.meta.policy_params, obs, act, mask)
        own = own_policy[:, -1] + model_prefix[:, -1, prepared.task_index]
        # An *estimated* target model (refitted right after this batch) may give a new target batch zero density: that
        # is a modelling failure, not data that contradict their metadata, so only exact densities are checked here.
        estimated_target = prepared.is_target and not getattr(self.tasks[0].model, "fixed", True)
        if not estimated_target and not np.all(np.isfinite(own)):
            meta = prepared.meta
            bad = int(np.flatnonzero(~np.isfinite(own))[0])
            raise ValueError(
                f"trajectory {bad} of component {meta.env_id} {meta.task} (theta {meta.policy_params.tolist()}) has zero "
                "density under its own behaviour policy and task model: the data do not match their metadata"
            )
        old_rows = None
        if new_task is not None and storage.n:
            old_rows = prefix_log_density(
                new_task.model.log_prob, storage.observations, storage.actions, storage.next_observations, storage.mask
            )
        return _PreparedDensities(model_prefix, own_policy, new_task, old_rows)

    def commit(self, densities: _PreparedDensities, record: StoredComponent) -> None:
        """
        Add the densities of a component that was just committed to the storage.

        :param densities: the output of :meth:`prepare` for it
        :param record: the storage's record of the component (its rows are the last ones)
        """
        storage = self.storage
        if densities.new_task is not None:
            self.tasks.append(densities.new_task)
        self._reserve()
        record.group = self._assign_group(record.task_index, self.tasks[record.task_index].is_target, record.size)
        self._reserve()
        arrays = self._arrays
        rows = record.rows
        if densities.old_rows_new_task is not None:
            arrays["model_prefix"][: rows.start, :, record.task_index] = densities.old_rows_new_task
        arrays["model_prefix"][rows, :, : len(self.tasks)] = densities.model_prefix
        arrays["own_policy"][rows] = densities.own_policy
        everything = slice(0, rows.stop)
        # Policy part of the new rows under every earlier component, and of all rows under the new one.
        self._accumulate(rows, storage.components[:-1])
        self._accumulate(everything, [record])
        self._forget_queries()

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
        group_policy = self.view("group_policy")
        group_policy[:, :, past] = np.logaddexp(group_policy[:, :, past], group_policy[:, :, current])
        group_policy[:, :, current] = -np.inf
        self.group_sizes[past] += self.group_sizes[current]
        for comp in self.storage.components:
            if comp.group == current:
                comp.group = past
        self.group_sizes[current] = n_new
        return current

    def _new_group(self, task_index: int, size: int) -> int:
        self.group_sizes.append(size)
        self.group_tasks.append(task_index)
        self._reserve()
        return len(self.group_sizes) - 1

    def _accumulate(self, rows: slice, comps: list[StoredComponent]) -> None:
        """
        Add the policy part of ``rows`` under ``comps`` to the group, target and source mixtures (vectorised over
        components sharing a density).
        """
        storage = self.storage
        obs, act, mask = storage.observations[rows], storage.actions[rows], storage.mask[rows]
        by_family: dict[str, list[StoredComponent]] = {}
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
            group_policy = arrays["group_policy"]
            for group in np.unique(groups):
                group_policy[rows, :, group] = np.logaddexp(
                    group_policy[rows, :, group], np.logaddexp.reduce(log_weighted[:, :, groups == group], axis=2)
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

    # -- target model -------------------------------------------------------------------------------------------

    def set_target_model(self, model: TransitionModel) -> None:
        """
        Replace the target task's model and recompute its column of the cache (estimated models).

        Computed before anything changes: a model that gives NaN on the target's own trajectories is refused and
        the cache is left as it was.

        :param model: new target log-density provider
        """
        storage = self.storage
        column = None
        if storage.n:
            column = prefix_log_density(
                model.log_prob, storage.observations, storage.actions, storage.next_observations, storage.mask
            )
            own_target = storage.task_of_rows() == 0
            if np.any(np.isnan(self.view("own_policy")[own_target, -1] + column[own_target, -1])):
                raise ValueError("the target model gives NaN log-densities on target trajectories")
        self.tasks[0].model = model
        if column is not None:
            self._arrays["model_prefix"][: storage.n, :, 0] = column
        self._forget_queries()

    # -- queries ------------------------------------------------------------------------------------------------

    def _forget_queries(self) -> None:
        # The policy-independent queries are valid until the data or a model changes.
        self._mixture = None
        self._control_variates = None

    @property
    def target_model(self) -> TransitionModel:
        return self.tasks[0].model

    def target_model_prefix(self) -> np.ndarray:
        """``(N, T)`` prefix log-density of every trajectory under the target model."""
        return self.view("model_prefix")[:, :, 0]

    def log_mixture(self) -> np.ndarray:
        """``(N, T)`` ``log sum_j n_j q_j`` of every prefix (unnormalised balance-heuristic denominator; read-only)."""
        if self._mixture is None:
            mixture = np.logaddexp(
                self.view("source_mixture"), self.view("target_policy_mixture") + self.target_model_prefix()
            )
            mixture.flags.writeable = False
            self._mixture = mixture
        return self._mixture

    def log_own(self) -> np.ndarray:
        """``(N, T)`` prefix log-density of every trajectory under its own component (policy and task model)."""
        own_model = np.take_along_axis(self.view("model_prefix"), self.storage.task_of_rows()[:, None, None], axis=2)[:, :, 0]
        return self.view("own_policy") + own_model

    def control_variates(self) -> tuple[np.ndarray, np.ndarray]:
        """
        Mixture control variates of the non-empty groups.

        :return: ``psi`` ``(N, T, K)`` (read-only) and the group proportions ``(K,)``
        """
        if self._control_variates is None:
            self._control_variates = self._compute_control_variates()
        psi, alpha = self._control_variates
        return psi, alpha.copy()

    def _compute_control_variates(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.storage.n
        sizes = np.array(self.group_sizes, dtype=np.float64)
        active = np.flatnonzero(sizes > 0)
        if n == 0 or self.cv_groups == "none":
            return np.zeros((n, self.storage.horizon, 0)), np.zeros(0)
        model = self.view("model_prefix")
        tasks = np.array(self.group_tasks, dtype=np.int64)[active]
        log_groups = self.view("group_policy")[:, :, active] + model[:, :, tasks]
        psi = mixture_control_variates(log_groups, sizes[active], self.log_mixture(), n)
        psi.flags.writeable = False
        return psi, sizes[active] / n
