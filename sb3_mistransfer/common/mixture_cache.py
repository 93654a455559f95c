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
for the old rows (one log-space addition each) and all components for the new rows; nothing is recomputed. The
denominator is ``log sum_j n_j q_j = log(e^F + e^(A_T + P_target))``, an O(N T) operation per query.

Evicting components (:meth:`MixtureCache.evict`) drops their rows and subtracts their terms from the sums of the
kept rows in log space (one policy evaluation of the evicted components on the kept rows; models are cached).
A subtraction ``log(e^a - e^b)`` loses precision when the removed mass dominates the sum: its relative error is
about the rounding of the terms times the condition number ``(kept + 2 removed) / kept`` of everything removed
from that entry since it was last computed exactly. The cache tracks the removed mass per entry (allocated at the
first eviction) and recomputes from the remaining components, exactly, only the rows where that number exceeds
:data:`~sb3_mistransfer.common.log_space.CONDITION_LIMIT`, so every entry stays within about ``1e-10`` relative
of a fresh computation.
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sb3_mistransfer.common.components import Component
from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.eviction import Eviction, compact_rows
from sb3_mistransfer.common.log_space import (
    ill_conditioned,
    log_add,
    log_subtract,
    log_sum_exp,
    policy_prefix,
    prefix_log_density,
)
from sb3_mistransfer.common.trajectory_storage import PreparedComponent, StoredComponent, TrajectoryStorage
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.estimators import mixture_control_variates

CVGroups = Literal["task", "component", "none"]
CV_GROUPINGS = ("task", "component", "none")
Rows = slice | np.ndarray

# log-sum arrays, their removed-mass twins and fill values of unused entries
_LOG_SUMS = {"group_policy": "group_removed", "source_mixture": "source_removed", "target_policy_mixture": "target_removed"}
_FILL = {"own_policy": 0.0, "model_prefix": 0.0} | dict.fromkeys([*_LOG_SUMS, *_LOG_SUMS.values()], -np.inf)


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


def check_cv_groups(cv_groups: Any) -> CVGroups:
    """
    :param cv_groups: ``"task"``, ``"component"`` or ``"none"``
    :return: it, checked
    """
    if cv_groups not in CV_GROUPINGS:
        raise ValueError(f"unknown cv_groups {cv_groups!r}; expected one of {CV_GROUPINGS}")
    return cv_groups


def _family_batches(comps: list[StoredComponent]) -> list[list[StoredComponent]]:
    """Components grouped by density family (same features, std and action dimension), in order."""
    by_family: dict[str, list[StoredComponent]] = {}
    for comp in comps:
        by_family.setdefault(comp.family_key, []).append(comp)
    return list(by_family.values())


@dataclass
class _TermSums:
    """Log-sums of ``n_j exp(.)`` terms of some components on some rows: per group, target part, source part."""

    groups: dict[int, np.ndarray]
    target: np.ndarray | None
    source: np.ndarray | None

    def merge(self, other: "_TermSums") -> "_TermSums":
        def combine(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
            return b if a is None else a if b is None else log_add(a, b)

        groups = dict(self.groups)
        for group, part in other.groups.items():
            groups[group] = part if group not in groups else log_add(groups[group], part)
        return _TermSums(groups, combine(self.target, other.target), combine(self.source, other.source))


class MixtureCache:
    """
    The caches above for one storage; every change of the storage goes through :meth:`prepare` / :meth:`commit`
    (adding a component) or :meth:`evict` (removing components).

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
        self.storage = storage  # cv_groups was checked by the buffer (check_cv_groups)
        self.model_resolver = model_resolver
        self.cv_groups = cv_groups
        self.tasks: list[Task] = [Task(storage.target_key, target_model, is_target=True)]
        self.group_sizes: list[int] = []
        self.group_tasks: list[int] = []
        self._task_groups: dict[int, int] = {}
        #: control-variate group of each stored component (by its ``uid``)
        self._group_of: dict[int, int] = {}
        self._past_target_group: int | None = None
        self._current_target_group: int | None = None
        self._arrays: dict[str, np.ndarray] = {}
        self._capacity = 0
        self._tracks_removed = False  # removed-mass twins exist only once something was evicted
        self._ill_rows = np.zeros(0, dtype=bool)  # rows to recompute after the eviction under way
        self.n_recomputed_rows = 0
        self._allocate(storage.capacity_for(0), n_groups=4, n_tasks=1)
        if storage.n:
            raise ValueError("a MixtureCache must be attached to an empty storage")
        self._mixture: np.ndarray | None = None
        self._control_variates: tuple[np.ndarray, np.ndarray] | None = None
        #: ``(family, params, rows) -> (n, T)`` policy prefix of stored rows (replaced by the buffer's cache)
        self.prefix_of: Callable[[PolicyDensity, np.ndarray, slice], np.ndarray] = self._policy_prefix

    def _policy_prefix(self, family: PolicyDensity, params: np.ndarray, rows: slice) -> np.ndarray:
        storage = self.storage
        return policy_prefix(family, params, storage.observations[rows], storage.actions[rows], storage.mask[rows])

    # -- allocation ---------------------------------------------------------------------------------------------

    def _allocate(self, capacity: int, n_groups: int, n_tasks: int) -> None:
        horizon = self.storage.horizon
        old = self._arrays
        shapes = {
            "own_policy": (capacity, horizon),
            "model_prefix": (capacity, horizon, n_tasks),
            "group_policy": (capacity, horizon, n_groups),
            "source_mixture": (capacity, horizon),
            "target_policy_mixture": (capacity, horizon),
        }
        if self._tracks_removed:
            shapes |= {twin: shapes[key] for key, twin in _LOG_SUMS.items()}
        arrays = {key: np.full(shape, _FILL[key]) for key, shape in shapes.items()}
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

    @property
    def nbytes(self) -> int:
        """Bytes held by the cache arrays (allocated capacity) and the cached queries."""
        queries = 0 if self._mixture is None else self._mixture.nbytes
        if self._control_variates is not None:
            queries += self._control_variates[0].nbytes
        return sum(array.nbytes for array in self._arrays.values()) + queries

    # -- adding a component -------------------------------------------------------------------------------------

    def prepare(self, prepared: PreparedComponent) -> _PreparedDensities:
        """Densities of a prepared component's rows (and of old rows under a new task); validates, stores nothing."""
        storage = self.storage
        new_task = None
        if prepared.new_task_key is not None:
            new_task = Task(prepared.new_task_key, self.model_resolver(prepared.meta), is_target=False)
        tasks = self.tasks if new_task is None else [*self.tasks, new_task]
        episodes, mask = prepared.episodes, prepared.mask
        obs, act, nxt = episodes.observations, episodes.actions, episodes.next_observations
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
                f"trajectory {bad} of component {meta.env_id} {meta.task} (theta {meta.params_summary}) has zero "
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
        is_target = self.tasks[record.task_index].is_target
        self._group_of[record.uid] = self._assign_group(record.task_index, is_target, record.size)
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
        # The learner's own batch was drawn from the current policy, whose prefix on every row the gradient step
        # needs next: one evaluation serves both (``prefix_of``, the buffer's current-policy cache).
        prefix = self.prefix_of(record.family, record.params, everything)[:, :, None]
        self._accumulate(everything, [record], [self._sums_of_prefixes(everything, [record], prefix)])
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
        # The current group holds one component, so nothing was ever removed from it: its removed mass is nil.
        group_policy = self.view("group_policy")
        group_policy[:, :, past] = log_add(group_policy[:, :, past], group_policy[:, :, current])
        group_policy[:, :, current] = -np.inf
        self.group_sizes[past] += self.group_sizes[current]
        for uid, group in self._group_of.items():
            if group == current:
                self._group_of[uid] = past
        self.group_sizes[current] = n_new
        return current

    def _new_group(self, task_index: int, size: int) -> int:
        self.group_sizes.append(size)
        self.group_tasks.append(task_index)
        self._reserve()
        return len(self.group_sizes) - 1

    def _term_sums(self, rows: Rows, comps: list[StoredComponent]) -> list[_TermSums]:
        """
        Log-sums of the terms ``n_j exp(Pi_j)`` (groups, target part) and ``n_j exp(L_j)`` (source part) of
        ``comps`` on ``rows``, one :class:`_TermSums` per density family (vectorised over its components).
        """
        storage = self.storage
        obs, act, mask = storage.observations[rows], storage.actions[rows], storage.mask[rows]
        sums = []
        for members in _family_batches(comps):
            family = members[0].family
            per_step = family.log_prob_many(np.stack([c.params for c in members]), obs, act)  # (n, T, m)
            per_step[~mask] = 0.0
            sums.append(self._sums_of_prefixes(rows, members, np.cumsum(per_step, axis=1)))
        return sums

    def _sums_of_prefixes(self, rows: Rows, members: list[StoredComponent], prefixes: np.ndarray) -> _TermSums:
        """:meth:`_term_sums` of components of one family from their policy prefixes ``(n, T, m)`` on ``rows``."""
        log_weighted = prefixes + np.log([c.size for c in members])
        groups = np.array([self._group_of[c.uid] for c in members])
        group_parts = {int(group): log_sum_exp(log_weighted[:, :, groups == group]) for group in np.unique(groups)}
        is_target = np.array([self.tasks[c.task_index].is_target for c in members])
        target = log_sum_exp(log_weighted[:, :, is_target]) if is_target.any() else None
        source = None
        if (~is_target).any():
            tasks = np.array([c.task_index for c in members])[~is_target]
            source = log_sum_exp(log_weighted[:, :, ~is_target] + self._arrays["model_prefix"][rows][:, :, tasks])
        return _TermSums(group_parts, target, source)

    def _accumulate(self, rows: Rows, comps: list[StoredComponent], sums_list: list[_TermSums] | None = None) -> None:
        """Add the terms of ``comps`` on ``rows`` (or the given ones) to the group, target and source mixtures."""
        arrays = self._arrays
        for sums in self._term_sums(rows, comps) if sums_list is None else sums_list:
            group_policy = arrays["group_policy"]
            for group, part in sums.groups.items():
                group_policy[rows, :, group] = log_add(group_policy[rows, :, group], part)
            if sums.target is not None:
                arrays["target_policy_mixture"][rows] = log_add(arrays["target_policy_mixture"][rows], sums.target)
            if sums.source is not None:
                arrays["source_mixture"][rows] = log_add(arrays["source_mixture"][rows], sums.source)

    # -- eviction -----------------------------------------------------------------------------------------------

    def evict(self, eviction: Eviction) -> None:
        """
        Follow an eviction of the storage (:meth:`TrajectoryStorage.evict`, already applied): drop the removed
        rows, subtract the removed components' terms from the kept rows, drop emptied control-variate groups and
        recompute exactly the rows whose subtraction was ill-conditioned.

        :param eviction: the storage's record of the eviction
        """
        removed, keep = eviction.removed, eviction.keep
        if not removed:
            return
        if not self._tracks_removed:
            self._tracks_removed = True
            for key, twin in _LOG_SUMS.items():
                self._arrays[twin] = np.full(self._arrays[key].shape, -np.inf)
        self._compact_rows(keep)
        self._ill_rows = np.zeros(self.storage.n, dtype=bool)
        for comp in removed:
            self.group_sizes[self._group_of[comp.uid]] -= comp.size
        emptied = sorted({self._group_of[c.uid] for c in removed if self.group_sizes[self._group_of[c.uid]] == 0})
        rows = slice(0, self.storage.n)
        if self.storage.n:
            terms = _TermSums({}, None, None)
            for sums in self._term_sums(rows, removed):
                terms = terms.merge(sums)
            for group, part in terms.groups.items():
                if group not in emptied:
                    self._subtract("group_policy", (rows, slice(None), group), part)
            if terms.target is not None:
                self._subtract("target_policy_mixture", rows, terms.target)
            if terms.source is not None:
                self._subtract("source_mixture", rows, terms.source)
        for comp in removed:
            del self._group_of[comp.uid]
        self._drop_groups(emptied)
        self._restore_current_target_group()
        self._order_groups_as_built()
        self._recompute_ill_conditioned_rows()
        self._forget_queries()

    def _compact_rows(self, keep: np.ndarray) -> None:
        for key, array in self._arrays.items():
            compact_rows(array, keep, _FILL[key])

    def _subtract(self, key: str, index: slice | tuple[slice, slice, int], log_part: np.ndarray) -> None:
        """Remove terms from a log-sum in place and flag the rows where that left too few exact digits."""
        array, removed = self._arrays[key], self._arrays[_LOG_SUMS[key]]
        value = log_subtract(array[index], log_part)
        mass = log_add(removed[index], log_part)
        array[index], removed[index] = value, mass
        self._ill_rows |= ill_conditioned(value, mass).any(axis=1)

    def _drop_groups(self, emptied: list[int]) -> None:
        """Remove the columns of emptied control-variate groups and renumber the others."""
        if emptied:
            self._select_groups([g for g in range(len(self.group_sizes)) if g not in set(emptied)])

    def _order_groups_as_built(self) -> None:
        """
        Order the ``cv_groups="task"`` columns as a buffer built from the kept components would (groups appear with
        the first source component of their task, "past batches" with the first target-task component, "current
        batch" with the second), so both feed the regressions identical designs.
        """
        if self.cv_groups != "task":
            return
        first: dict[int, int] = {}
        target_positions = []
        for position, comp in enumerate(self.storage.components):
            first.setdefault(self._group_of[comp.uid], position)
            if self.tasks[comp.task_index].is_target:
                target_positions.append(position)
        if self._past_target_group is not None and self._current_target_group is not None:
            first[self._past_target_group], first[self._current_target_group] = target_positions[0], target_positions[1]
        order = sorted(range(len(self.group_sizes)), key=lambda g: first[g])
        if order != list(range(len(order))):
            self._select_groups(order)

    def _select_groups(self, kept: list[int]) -> None:
        """Keep the control-variate groups ``kept``, in that order, and renumber everything that refers to them."""
        remap = {old: new for new, old in enumerate(kept)}
        n = self.storage.n
        for key in ("group_policy", "group_removed"):
            columns = self._arrays[key]
            columns[:n, :, : len(kept)] = columns[:n, :, kept]
            columns[:n, :, len(kept) :] = -np.inf
        self.group_sizes = [self.group_sizes[g] for g in kept]
        self.group_tasks = [self.group_tasks[g] for g in kept]
        self._group_of = {comp.uid: remap[self._group_of[comp.uid]] for comp in self.storage.components}
        self._task_groups = {task: remap[g] for task, g in self._task_groups.items() if g in remap}
        past, current = self._past_target_group, self._current_target_group
        self._past_target_group = None if past is None else remap.get(past)
        self._current_target_group = None if current is None else remap.get(current)

    def _restore_current_target_group(self) -> None:
        """
        With ``cv_groups="task"``, keep the newest target-task component as the "current batch" group and the
        others as "past batches" (as a fresh buffer would group the kept components) after the current one left.
        """
        if self.cv_groups != "task" or self._current_target_group is not None or self._past_target_group is None:
            return
        past = self._past_target_group
        members = [c for c in self.storage.components if self._group_of[c.uid] == past]
        newest = members[-1]
        if len(members) == 1:
            self._current_target_group, self._past_target_group = past, None
            return
        rows = slice(0, self.storage.n)
        (sums,) = self._term_sums(rows, [newest])
        part = sums.groups[past]
        self.group_sizes[past] -= newest.size
        self._subtract("group_policy", (rows, slice(None), past), part)
        current = self._new_group(newest.task_index, newest.size)
        self._arrays["group_policy"][rows, :, current] = part
        self._arrays["group_removed"][rows, :, current] = -np.inf
        self._group_of[newest.uid] = current
        self._current_target_group = current

    def _recompute_ill_conditioned_rows(self) -> None:
        """Recompute exactly, from the remaining components, every cached sum of the rows flagged by :meth:`_subtract`."""
        rows = np.flatnonzero(self._ill_rows)
        if rows.size == 0:
            return
        arrays = self._arrays
        for key, twin in _LOG_SUMS.items():
            arrays[key][rows] = -np.inf
            arrays[twin][rows] = -np.inf
        self._accumulate(rows, self.storage.components)
        self.n_recomputed_rows += int(rows.size)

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
            mixture = log_add(self.view("source_mixture"), self.view("target_policy_mixture") + self.target_model_prefix())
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
