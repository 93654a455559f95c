"""
TrajectoryBuffer: every trajectory a MISGPOMDP learner uses, and the queries its estimators make.

It is the storage plus two caches, each with one job:

- :class:`~sb3_mistransfer.common.trajectory_storage.TrajectoryStorage`: the padded trajectories and components;
- :class:`~sb3_mistransfer.common.mixture_cache.MixtureCache`: incremental log-density caches of the MIS
  estimators (absent for on-policy estimators such as GPOMDP, which need no densities);
- :class:`~sb3_mistransfer.common.policy_cache.CurrentPolicyCache`: prefix log-densities and scores at the current
  policy parameters.

Every estimator reads its data through this one path: the MIS estimators use all rows, GPOMDP and REINFORCE the
rows of the last target batch.

An optional cap (``max_trajectories``, ``max_components``) bounds the stored data: after each added component,
whole components are evicted -- the learner's past target batches oldest first, then the sources in the order they
were added, the newest target batch only if nothing else is left, never the component just added -- and every
cache shrinks with the storage (see :func:`~sb3_mistransfer.common.eviction.components_to_evict` for
why the rule keeps the estimators unbiased).
"""

from collections.abc import Callable, Sequence

import numpy as np

from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.episodes import EpisodeBatch
from sb3_mistransfer.common.eviction import Eviction, validate_cap
from sb3_mistransfer.common.mixture_cache import CV_GROUPINGS, CVGroups, MixtureCache, Task, check_cv_groups
from sb3_mistransfer.common.policy_cache import CurrentPolicyCache
from sb3_mistransfer.common.trajectory_storage import BehaviourCheck, RewardFn, TrajectoryStorage
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.estimators import log_balance_weights

__all__ = ["CV_GROUPINGS", "CVGroups", "TrajectoryBuffer"]


class TrajectoryBuffer(TrajectoryStorage):
    """
    Trajectories of all components (sources and target batches), padded to the horizon, with their caches.

    :param horizon: episode horizon T of the target task (longer trajectories are cut, shorter ones padded)
    :param obs_dim: flat observation dimension
    :param action_dim: flat action dimension
    :param gamma: discount factor
    :param target_key: task key (:func:`sb3_mistransfer.dataset.task_key`) of the target task
    :param target_model: log-density provider of the target task (exact or estimated); ``None`` keeps no mixture
        cache (on-policy estimators only)
    :param model_resolver: returns the model of a non-target task from a component's metadata
    :param target_reward_fn: the target's ``reward_fn(s, a, s')``; trajectories of other tasks are re-scored with
        it (None keeps recorded rewards, i.e. assumes every task shares the reward function)
    :param cv_groups: control-variate groups: ``"task"`` (one per source task, past target batches, current
        batch), ``"component"`` (one per component, the paper's literal choice) or ``"none"``
    :param initial_capacity: preallocated trajectories (the arrays double when full)
    :param max_trajectories: keep at most this many trajectories (``None``: keep everything, as the paper)
    :param max_components: keep at most this many components (``None``: keep everything)
    """

    def __init__(
        self,
        horizon: int,
        obs_dim: int,
        action_dim: int,
        gamma: float,
        target_key: str,
        target_model: TransitionModel | None,
        model_resolver: Callable[[Component], TransitionModel] | None = None,
        target_reward_fn: RewardFn | None = None,
        cv_groups: CVGroups = "task",
        initial_capacity: int = 64,
        max_trajectories: int | None = None,
        max_components: int | None = None,
    ) -> None:
        check_cv_groups(cv_groups)
        self.max_trajectories, self.max_components = validate_cap(max_trajectories, max_components)
        super().__init__(horizon, obs_dim, action_dim, gamma, target_key, target_reward_fn, initial_capacity)
        self.cv_groups = cv_groups
        self.mixture: MixtureCache | None = None
        if target_model is not None:
            if model_resolver is None:
                raise ValueError("a buffer with a target model needs a model_resolver for the source tasks")
            self.mixture = MixtureCache(self, target_model, model_resolver, cv_groups)
        self.policy_cache = CurrentPolicyCache(self)
        if self.mixture is not None:
            self.mixture.prefix_of = self.policy_cache.prefix

    @property
    def model_resolver(self) -> Callable[[Component], TransitionModel]:
        """Builds the model of a source task from a component's metadata (when the task first appears)."""
        return self._require_mixture().model_resolver

    @model_resolver.setter
    def model_resolver(self, resolver: Callable[[Component], TransitionModel]) -> None:
        self._require_mixture().model_resolver = resolver

    @property
    def tasks(self) -> list[Task]:
        return self._require_mixture().tasks

    @property
    def group_sizes(self) -> list[int]:
        return self._require_mixture().group_sizes

    @property
    def capped(self) -> bool:
        """Whether a cap bounds the stored data."""
        return self.max_trajectories is not None or self.max_components is not None

    @property
    def nbytes(self) -> int:
        """Bytes held by the storage, the mixture cache and the current-policy cache."""
        mixture = 0 if self.mixture is None else self.mixture.nbytes
        return super().nbytes + mixture + self.policy_cache.nbytes

    def _require_mixture(self) -> MixtureCache:
        if self.mixture is None:
            raise ValueError("this buffer keeps no mixture cache (built without a target model for on-policy estimators)")
        return self.mixture

    # -- adding data --------------------------------------------------------------------------------------------

    def add_dataset(self, dataset: TrajectoryDataset, strict: bool = False) -> None:
        """
        Add every component of a dataset (in order).

        Each component's actions are tested against its recorded behaviour policy (a chi-square test of the
        standardised residuals at false-alarm rate 1e-6 per component, see
        :mod:`sb3_mistransfer.common.behaviour_check`) before anything is added: a mismatch gives a
        ``BehaviourPolicyMismatchWarning`` naming the component, or a ``ValueError`` with ``strict=True`` (then
        nothing of the dataset is added).

        :param dataset: trajectories whose spaces match the buffer's; horizons longer than the buffer's are cut,
            shorter ones are refused (their missing steps would bias every estimate)
        :param strict: refuse (rather than warn about) components whose behaviour policy does not explain the actions
        """
        if (dataset.obs_dim, dataset.action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(
                f"dataset spaces (obs_dim {dataset.obs_dim}, action_dim {dataset.action_dim}) differ from the target's "
                f"(obs_dim {self.obs_dim}, action_dim {self.action_dim})"
            )
        names = [f"{meta.origin} component {j} ({meta.env_id} {meta.task})" for j, meta in enumerate(dataset.components)]
        for j, meta in enumerate(dataset.components):
            self.check_behaviour(meta, dataset.episodes_of(j), "error" if strict else "warn", names[j])
        evicted_before = self.n_evicted_components
        added_before = self.n_components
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
            self.add_component(meta, dataset.episodes_of(j), name=names[j])
        evicted = self.n_evicted_components - evicted_before
        if evicted:
            # Only components of this dataset or older ones can have been evicted while adding it.
            warn_user(
                f"the cap (max_trajectories={self.max_trajectories}, max_components={self.max_components}) evicted "
                f"{evicted} of {added_before + dataset.n_components} components while adding a dataset of "
                f"{dataset.n_components}: {len(self)} trajectories in {self.n_components} components are kept "
                "(oldest components first)",
            )

    def add_component(
        self, meta: Component, episodes: EpisodeBatch, behaviour_check: BehaviourCheck = "off", name: str | None = None
    ) -> int:
        """
        Append one component with its ``n_j`` trajectories and update every cache incrementally; with a cap, then
        evict whole components until the cap holds (:meth:`enforce_cap`).

        Everything is validated and computed before the buffer changes, so a refused component leaves it intact.

        :param meta: the component's metadata (behaviour policy, task, origin)
        :param episodes: its episodes (any horizon: longer ones are cut, shorter ones padded)
        :param behaviour_check: "off" (default, for batches the learner sampled itself), "warn" or "error" when the
            recorded behaviour policy does not explain the actions (see :meth:`TrajectoryStorage.prepare`)
        :param name: how messages name the component
        :return: the new component's index (after any eviction)
        """
        prepared = self.prepare(meta, episodes, behaviour_check=behaviour_check, name=name)
        if self.max_trajectories is not None and prepared.size > self.max_trajectories:
            raise ValueError(
                f"a component of {prepared.size} trajectories ({meta.env_id} {meta.task}, origin {meta.origin}) cannot "
                f"be stored under max_trajectories={self.max_trajectories}"
            )
        densities = None if self.mixture is None else self.mixture.prepare(prepared)
        record = self.commit(prepared)
        if self.mixture is not None:
            assert densities is not None
            self.mixture.commit(densities, record)
        self.enforce_cap()
        return self.n_components - 1

    # -- eviction -----------------------------------------------------------------------------------------------

    def enforce_cap(self) -> list[int]:
        """
        Evict whole components until at most ``max_trajectories`` trajectories and ``max_components`` components
        remain: the learner's past target batches oldest first, then the sources in the order they were added, then
        the newest target batch; the last component is kept
        (:func:`~sb3_mistransfer.common.eviction.components_to_evict`). Called by :meth:`add_component`.

        :return: the evicted components' indices before the eviction
        """
        evicted = self.components_over_cap(self.max_trajectories, self.max_components) if self.capped else []
        if evicted:
            self.evict(evicted)
        return evicted

    def evict(self, evicted: Sequence[int]) -> Eviction:
        """
        Remove whole components and shrink every cache with them (no recomputation of the kept data, except the
        few rows where a log-space subtraction would lose precision).

        Which components to remove is the caller's choice: to keep importance-sampling estimates unbiased it must
        not depend on the removed or kept components' trajectories (see :meth:`enforce_cap` for the rule).

        :param evicted: component indices (validated before anything changes)
        :return: the removed component records and the mask of the kept rows
        """
        eviction = super().evict(list(evicted))
        if self.mixture is not None:
            self.mixture.evict(eviction)
        self.policy_cache.evict(eviction.keep)
        return eviction

    def set_target_model(self, model: TransitionModel) -> None:
        """
        Replace the target task's model and recompute its column of the cache (estimated models).

        :param model: new target log-density provider
        """
        self._require_mixture().set_target_model(model)

    # -- export -------------------------------------------------------------------------------------------------

    def to_dataset(self, components: list[int] | None = None) -> TrajectoryDataset:
        """
        Trajectories with their recorded (not re-scored) rewards and component metadata.

        :param components: component indices to export (default all)
        """
        if self.n == 0:
            raise ValueError("the buffer holds no trajectories")
        dataset = TrajectoryDataset.from_batch(self.episodes, self.component, [c.meta for c in self.components])
        return dataset if components is None else dataset.select_components(components)

    # -- queries at the current policy --------------------------------------------------------------------------

    def log_mixture(self) -> np.ndarray:
        """``(N, T)`` ``log sum_j n_j q_j`` of every prefix (unnormalised balance-heuristic denominator; read-only)."""
        return self._require_mixture().log_mixture()

    def log_target(self, family: PolicyDensity, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` prefix log-density under the target policy ``params`` and the target model."""
        prefix = self.policy_cache.prefix(family, params)
        return prefix + self._require_mixture().target_model_prefix()

    def log_mis_weights(self, family: PolicyDensity, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` balance-heuristic log-weights of every prefix (the last column is the trajectory weight)."""
        if len(self) == 0:
            return np.zeros((0, self.horizon))
        return log_balance_weights(self.log_target(family, params), self.log_mixture(), len(self))

    def log_weights_many(self, policy_log_probs: np.ndarray, own_component: bool = False) -> np.ndarray:
        """
        Log-weights of every prefix under several candidate policies at once (a line search).

        :param policy_log_probs: ``(N, T, m)`` log-density of every stored action under each candidate (any value
            on padded steps)
        :param own_component: own-component (IS) weights instead of the balance heuristic
        :return: ``(N, T, m)``
        """
        if len(self) == 0:
            return np.zeros((0, self.horizon, policy_log_probs.shape[-1]))
        per_step = np.where(self.mask[:, :, None], policy_log_probs, 0.0)
        mixture = self._require_mixture()
        log_target = np.cumsum(per_step, axis=1) + mixture.target_model_prefix()[:, :, None]
        if own_component:
            return log_target - mixture.log_own()[:, :, None]
        return log_balance_weights(log_target, self.log_mixture()[:, :, None], len(self))

    def log_is_weights(self, family: PolicyDensity, params: np.ndarray) -> np.ndarray:
        """``(N, T)`` own-component log-weights ``L_theta - L_{j(i)}`` of every prefix."""
        if len(self) == 0:
            return np.zeros((0, self.horizon))
        return self.log_target(family, params) - self._require_mixture().log_own()

    def cumulative_scores(self, family: PolicyDensity, params: np.ndarray, rows: slice | None = None) -> np.ndarray:
        """``(n, T, d)`` prefix sums of the score at ``params`` (frozen after each episode's end) of ``rows``."""
        return self.policy_cache.scores(family, params, rows)

    def control_variates(self) -> tuple[np.ndarray, np.ndarray]:
        """
        Mixture control variates of the non-empty groups.

        :return: ``psi`` ``(N, T, K)`` (read-only) and the group proportions ``(K,)``
        """
        return self._require_mixture().control_variates()
