"""Quantities of the stored trajectories at the *current* policy parameters, computed once per (parameters, rows)."""

from collections.abc import Callable

import numpy as np

from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.log_space import policy_prefix
from sb3_mistransfer.common.trajectory_storage import TrajectoryStorage

#: ``(family, params, rows) -> (n, T, ...)`` array of the stored rows ``rows``
RowQuantity = Callable[[PolicyDensity, np.ndarray, slice], np.ndarray]


class _RowCache:
    """
    One quantity ``(n, T, ...)`` of a contiguous row range at one signature: rows appended after a query are
    evaluated incrementally at the same signature; an eviction compacts the cached rows; any other change (another
    signature, another start, fewer rows) recomputes.
    """

    def __init__(self, compute: RowQuantity) -> None:
        self.compute = compute
        self.key: str | None = None
        self.start = 0
        self.stop = 0
        self.values: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return 0 if self.values is None else int(self.values.nbytes)

    def get(self, key: str, family: PolicyDensity, params: np.ndarray, start: int, stop: int) -> np.ndarray:
        if key != self.key or start != self.start or stop < self.stop or self.values is None:
            self.key, self.start, self.stop, self.values = key, start, start, None
        if stop > self.stop or self.values is None:
            new = self.compute(family, params, slice(self.stop, stop))
            self.values = new if self.values is None else np.concatenate([self.values, new])
            self.stop = stop
        return self.values[: stop - start]

    def evict(self, keep: np.ndarray) -> None:
        if self.key is None or self.values is None:
            return
        if self.stop > keep.shape[0]:
            self.key = None
            return
        kept = keep[self.start : self.stop]
        self.values = self.values[kept]
        self.start = int(np.count_nonzero(keep[: self.start]))
        self.stop = self.start + int(np.count_nonzero(kept))


class CurrentPolicyCache:
    """
    Policy prefix log-density ``(n, T)`` and cumulative scores ``(n, T, d)`` of a row range at given parameters,
    each computed when first asked for (importance weights at a candidate policy need the prefix only).

    Rows appended after a query are evaluated incrementally at the same parameters; an eviction compacts the
    cached rows (:meth:`evict`, called by the buffer); any other change (new parameters, another row range)
    recomputes.

    :param storage: the trajectories
    """

    def __init__(self, storage: TrajectoryStorage) -> None:
        self.storage = storage
        self._prefix = _RowCache(self._compute_prefix)
        self._scores = _RowCache(self._compute_scores)

    def clear(self) -> None:
        self._prefix.key = self._scores.key = None

    @property
    def nbytes(self) -> int:
        return self._prefix.nbytes + self._scores.nbytes

    def evict(self, keep: np.ndarray) -> None:
        """
        Drop the cached rows of evicted trajectories, after the storage compacted its arrays.

        The kept rows of a cached contiguous range stay contiguous, so the cache stays valid for the same
        parameters (without this, an eviction followed by as many new rows would return stale rows).

        :param keep: ``(N_old,)`` mask of the rows the storage kept
        """
        self._prefix.evict(keep)
        self._scores.evict(keep)

    @staticmethod
    def _signature(family: PolicyDensity, params: np.ndarray) -> str:
        # Everything the prefix and the scores depend on, incl. whether the scores carry log-std terms.
        return repr((np.asarray(params, dtype=np.float64).tobytes(), family.key, family.n_gradient))

    def _compute_prefix(self, family: PolicyDensity, params: np.ndarray, rows: slice) -> np.ndarray:
        storage = self.storage
        return policy_prefix(family, params, storage.observations[rows], storage.actions[rows], storage.mask[rows])

    def _compute_scores(self, family: PolicyDensity, params: np.ndarray, rows: slice) -> np.ndarray:
        storage = self.storage
        obs, act, mask = storage.observations[rows], storage.actions[rows], storage.mask[rows]
        scores = np.zeros((*mask.shape, family.n_gradient))
        scores[mask] = family.score(params, obs[mask], act[mask])
        return np.cumsum(scores, axis=1)

    def _range(self, rows: slice | None) -> tuple[int, int]:
        return (0, self.storage.n) if rows is None else (rows.start or 0, rows.stop)

    def prefix(self, family: PolicyDensity, params: np.ndarray, rows: slice | None = None) -> np.ndarray:
        """
        :param family: density family of the current policy
        :param params: its flat mean parameters
        :param rows: a contiguous row range (default: every stored trajectory)
        :return: prefix log-density ``(n, T)`` of the policy part
        """
        return self._prefix.get(self._signature(family, params), family, params, *self._range(rows))

    def scores(self, family: PolicyDensity, params: np.ndarray, rows: slice | None = None) -> np.ndarray:
        """
        :param family: density family of the current policy
        :param params: its flat mean parameters
        :param rows: a contiguous row range (default: every stored trajectory)
        :return: cumulative scores ``(n, T, d)`` (frozen after each episode's end)
        """
        return self._scores.get(self._signature(family, params), family, params, *self._range(rows))

    def evaluate(self, family: PolicyDensity, params: np.ndarray, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:return: :meth:`prefix` and :meth:`scores` of ``rows`` at ``params``."""
        return self.prefix(family, params, rows), self.scores(family, params, rows)
