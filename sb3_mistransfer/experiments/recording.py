"""
Callbacks that record a learning run iteration by iteration and stop it on a budget of target episodes.

One row per iteration k: the policy theta_k, the target episodes collected before it (the x-axis of every figure),
the batch collected with theta_k (size and mean undiscounted return) and the statistics of the gradient step taken
at theta_k (ESS, importance-weight statistics, the share of the weight mass carried by each task). A last row holds
the final parameters after the budget is spent. Rows are plain dicts of floats.
"""

import math
import time
from collections.abc import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mistransfer.estimators import task_weight_statistics

PolicyMetrics = Callable[[np.ndarray], dict[str, float]]
#: the current policy's return on fresh episodes, given the grid point it is measured for (seeds its episodes)
Evaluator = Callable[[float], float]


class ParameterTracker(BaseCallback):
    """
    Records the flat policy parameters before every batch and after the last step; stops after ``max_iterations``
    gradient steps (``thetas`` then holds ``max_iterations + 1`` vectors: the initial one and one per step).

    :param max_iterations: number of gradient steps to run (None: until ``learn``'s own budget)
    """

    def __init__(self, max_iterations: int | None = None) -> None:
        super().__init__()
        self.max_iterations = max_iterations
        self.thetas: list[np.ndarray] = []
        self._stopping = False

    def _params(self) -> np.ndarray:
        return np.array(self.model.get_policy_params(), dtype=np.float64)  # type: ignore[attr-defined]

    def _on_rollout_start(self) -> None:
        self.thetas.append(self._params())
        if self.max_iterations is not None and len(self.thetas) > self.max_iterations:
            self._stopping = True

    def _on_step(self) -> bool:
        # Returning False on the first step of a batch ends learn() before the batch is used (it is discarded).
        return not self._stopping

    def _on_training_end(self) -> None:
        if not self._stopping:
            self.thetas.append(self._params())


class IterationRecorder(BaseCallback):
    """
    One row per iteration of a MISGPOMDP run, and a stop once ``budget`` target episodes have been collected
    (the batch that crosses the budget is completed, as ``learn`` always completes its batches).

    Row ``k`` holds ``iteration``, ``target_episodes`` (collected before theta_k), ``theta_*``, the
    ``policy_metrics`` of theta_k, ``batch_episodes`` and ``batch_return`` (mean undiscounted return of the batch
    collected with theta_k), then, from the gradient step at theta_k: ``ess``, ``n_trajectories`` (used by the
    estimator), ``weights_mean|max|min|var`` (trajectory weights) and ``share_target``, ``share_source_<j>``
    (fraction of the sum of trajectory weights carried by the target task's batches and by source task ``j`` in the
    learner's task order), and ``wall_time`` (seconds since training started). Values that do not exist for a row
    (no batch after the final parameters, no step after a failure) are NaN.

    With an ``evaluator``, the learning curve on fresh episodes: ``eval_at`` and ``eval_return`` of row ``k`` are the
    first evaluation point (a multiple of ``evaluate_every``, or the budget) in ``[episodes before theta_k,
    episodes after its batch)`` and theta_k's return on fresh episodes measured for it (NaN when no point falls in
    that range); those episodes are not counted in the budget.

    :param budget: target episodes after which no new batch is started
    :param policy_metrics: extra columns computed from theta (e.g. the exact distance to the optimum)
    :param n_source_tasks: number of source tasks (fixes the share columns)
    :param evaluator: the current policy's return on fresh episodes (None: no learning curve on fresh episodes)
    :param evaluate_every: evaluation points every this many target episodes (and at the budget)
    """

    def __init__(
        self,
        budget: int,
        policy_metrics: PolicyMetrics | None = None,
        n_source_tasks: int = 0,
        evaluator: Evaluator | None = None,
        evaluate_every: int = 50,
    ) -> None:
        super().__init__()
        self.budget = int(budget)
        self.policy_metrics = policy_metrics
        self.n_source_tasks = int(n_source_tasks)
        self.evaluator = evaluator
        self.evaluate_every = int(evaluate_every)
        if evaluator is not None and self.evaluate_every < 1:
            raise ValueError(f"evaluate_every must be at least 1, got {evaluate_every}")
        self.rows: list[dict[str, float]] = []
        self.collected = 0
        self._open: dict[str, float] | None = None
        self._weights_at_batch: object = None
        self._stopping = False
        self._finished = False
        self._start = time.perf_counter()

    # -- row construction ---------------------------------------------------------------------------------------

    def _policy_row(self) -> dict[str, float]:
        theta = np.array(self.model.get_policy_params(), dtype=np.float64)  # type: ignore[attr-defined]
        row: dict[str, float] = {"iteration": float(len(self.rows)), "target_episodes": float(self.collected)}
        if self.policy_metrics is not None:
            row.update(self.policy_metrics(theta))
        row.update({f"theta_{k}": float(v) for k, v in enumerate(theta)})
        row.update({"batch_episodes": np.nan, "batch_return": np.nan})
        row.update(self._step_statistics(None))
        if self.evaluator is not None:
            row.update({"eval_at": np.nan, "eval_return": np.nan})
        return row

    def evaluation_point(self, start: float, end: float) -> float | None:
        """:return: the first evaluation point in ``[start, end)`` within the budget, or None."""
        every = self.evaluate_every
        point = math.ceil(start / every) * every
        if point > self.budget:
            point = self.budget  # the budget is a point even when it is not a multiple
        return float(point) if start <= point < end and point <= self.budget else None

    def _step_statistics(self, weights: np.ndarray | None) -> dict[str, float]:
        names = ["ess", "n_trajectories", "weights_mean", "weights_max", "weights_min", "weights_var", "share_target"]
        names += [f"share_source_{j}" for j in range(1, self.n_source_tasks + 1)]
        stats = dict.fromkeys(names, np.nan)
        if weights is None:
            return stats
        trajectory_weights = np.asarray(weights, dtype=np.float64)[:, -1]
        stats.update(
            ess=float(self.model.last_ess),  # type: ignore[attr-defined]
            n_trajectories=float(trajectory_weights.shape[0]),
            weights_mean=float(trajectory_weights.mean()),
            weights_max=float(trajectory_weights.max()),
            weights_min=float(trajectory_weights.min()),
            weights_var=float(trajectory_weights.var()),
        )
        buffer = self.model.trajectory_buffer  # type: ignore[attr-defined]
        if trajectory_weights.shape[0] == len(buffer):
            tasks = buffer.task_of_rows()
        else:  # GPOMDP / REINFORCE: the last target batch only
            tasks = np.zeros(trajectory_weights.shape[0], dtype=np.int64)
        shares, _ = task_weight_statistics(trajectory_weights, tasks, max(self.n_source_tasks + 1, int(tasks.max()) + 1))
        if np.all(np.isfinite(shares)):
            stats["share_target"] = float(shares[0])
            for j in range(1, self.n_source_tasks + 1):
                stats[f"share_source_{j}"] = float(shares[j])
        return stats

    def _close_row(self) -> None:
        if self._open is None:
            return
        weights = self.model.last_weights  # type: ignore[attr-defined]
        if weights is not None and weights is not self._weights_at_batch:
            self._open.update(self._step_statistics(weights))
        self._open["wall_time"] = time.perf_counter() - self._start
        self.rows.append(self._open)
        self._open = None

    # -- callback hooks -----------------------------------------------------------------------------------------

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        self._close_row()
        if self.collected >= self.budget:
            self._stopping = True
            return
        self._open = self._policy_row()

    def _on_step(self) -> bool:
        # False on the first step of a batch beyond the budget: learn() stops and discards that step.
        return not self._stopping

    def _on_rollout_end(self) -> None:
        assert self._open is not None
        buffer = self.model.trajectory_buffer  # type: ignore[attr-defined]
        rows = buffer.rows_of(buffer.last_target_component())
        returns = buffer.raw_rewards[rows].sum(axis=1)
        n_episodes = int(returns.shape[0])
        self._open["batch_episodes"] = float(n_episodes)
        self._open["batch_return"] = float(returns.mean())
        before = self.collected
        self.collected += n_episodes
        point = None if self.evaluator is None else self.evaluation_point(before, self.collected)
        if point is not None:
            # theta_k is still the policy: the gradient step on this batch comes after this hook
            self._open["eval_at"] = point
            self._open["eval_return"] = self.evaluator(point)  # type: ignore[misc]
        # The weights object present now belongs to the previous step: the next one is this batch's.
        self._weights_at_batch = self.model.last_weights  # type: ignore[attr-defined]

    def _on_training_end(self) -> None:
        self.finish()

    def finish(self) -> None:
        """Close the open row and add the final parameters (idempotent; call it after ``learn`` raised, too)."""
        if self._finished:
            return
        self._finished = True
        if getattr(self, "model", None) is None:  # learn() failed before the callback was set up
            return
        self._close_row()
        row = self._policy_row()
        point = None if self.evaluator is None else self.evaluation_point(self.collected, math.inf)
        if point is not None:  # the final parameters hold from here (a run that stopped before the budget)
            row["eval_at"] = point
            row["eval_return"] = self.evaluator(point)  # type: ignore[misc]
        row["wall_time"] = time.perf_counter() - self._start
        self.rows.append(row)


__all__ = ["Evaluator", "IterationRecorder", "ParameterTracker", "PolicyMetrics"]
