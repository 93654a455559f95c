"""Quantities of the stored trajectories at the *current* policy parameters, computed once per (parameters, rows)."""

import numpy as np

from sb3_mistransfer.common.linear_gaussian import LinearGaussianFamily
from sb3_mistransfer.common.mixture_cache import policy_prefix
from sb3_mistransfer.common.trajectory_storage import TrajectoryStorage


class CurrentPolicyCache:
    """
    Policy prefix log-density ``(n, T)`` and cumulative scores ``(n, T, d)`` of a row range at given parameters.

    Rows appended after a query are evaluated incrementally at the same parameters; an eviction compacts the
    cached rows (:meth:`evict`, called by the buffer); any other change (new parameters, another row range)
    recomputes.

    :param storage: the trajectories
    """

    def __init__(self, storage: TrajectoryStorage) -> None:
        self.storage = storage
        self._key: str | None = None
        self._start = 0
        self._stop = 0
        self._prefix = np.zeros((0, storage.horizon))
        self._scores = np.zeros((0, storage.horizon, 0))

    def clear(self) -> None:
        self._key = None

    @property
    def nbytes(self) -> int:
        return int(self._prefix.nbytes + self._scores.nbytes)

    def evict(self, keep: np.ndarray) -> None:
        """
        Drop the cached rows of evicted trajectories, after the storage compacted its arrays.

        The kept rows of a cached contiguous range stay contiguous, so the cache stays valid for the same
        parameters (without this, an eviction followed by as many new rows would return stale rows).

        :param keep: ``(N_old,)`` mask of the rows the storage kept
        """
        if self._key is None:
            return
        if self._stop > keep.shape[0]:
            self.clear()
            return
        kept = keep[self._start : self._stop]
        self._prefix = self._prefix[kept]
        self._scores = self._scores[kept]
        self._start = int(np.count_nonzero(keep[: self._start]))
        self._stop = self._start + int(np.count_nonzero(kept))

    @staticmethod
    def _signature(family: LinearGaussianFamily, params: np.ndarray) -> str:
        # Everything the prefix and the scores depend on, incl. whether the scores carry log-std terms.
        return repr(
            (
                np.asarray(params, dtype=np.float64).tobytes(),
                family.log_std.tobytes(),
                family.feature_map.config(),
                family.learn_log_std,
            )
        )

    def evaluate(
        self, family: LinearGaussianFamily, params: np.ndarray, rows: slice | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :param family: density family of the current policy
        :param params: its flat mean parameters
        :param rows: a contiguous row range (default: every stored trajectory)
        :return: prefix log-density ``(n, T)`` and cumulative scores ``(n, T, d)`` (frozen after each episode's end)
        """
        start, stop = (0, self.storage.n) if rows is None else (rows.start or 0, rows.stop)
        key = self._signature(family, params)
        if key != self._key or start != self._start or stop < self._stop:
            self._key, self._start, self._stop = key, start, start
            self._prefix = np.zeros((0, self.storage.horizon))
            self._scores = np.zeros((0, self.storage.horizon, family.n_params))
        if stop > self._stop:
            new = slice(self._stop, stop)
            obs, act, mask = self.storage.observations[new], self.storage.actions[new], self.storage.mask[new]
            prefix = policy_prefix(family, params, obs, act, mask)
            scores = np.zeros((*mask.shape, family.n_params))
            scores[mask] = family.score(params, obs[mask], act[mask])
            self._prefix = np.concatenate([self._prefix, prefix])
            self._scores = np.concatenate([self._scores, np.cumsum(scores, axis=1)])
            self._stop = stop
        return self._prefix[: stop - start], self._scores[: stop - start]
