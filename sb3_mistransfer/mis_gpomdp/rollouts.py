"""Recording whole episodes from a VecEnv into one batch, with a fixed episode quota per sub-env."""

from typing import Any

import numpy as np


def episode_quotas(n_episodes: int, n_envs: int) -> np.ndarray:
    """
    Episodes each sub-env contributes (as SB3's ``evaluate_policy``), so short episodes are not over-sampled.

    :param n_episodes: episodes of the batch
    :param n_envs: sub-envs
    :return: ``(n_envs,)`` quotas summing to ``n_episodes``
    """
    return np.array([(n_episodes + i) // n_envs for i in range(n_envs)], dtype=np.int64)


class EpisodeRecorder:
    """
    Accumulates the steps of every sub-env into per-episode rows of preallocated ``(n, T, ...)`` arrays.

    Each sub-env records its first ``quota`` episodes after the batch starts (steps after that are ignored). An
    episode that reaches the horizon without ending is cut there (truncated) and the sub-env's remaining steps of
    that episode are skipped until it ends.

    :param quotas: episodes per sub-env
    :param horizon: episode horizon T
    :param obs_dim: flat observation dimension
    :param action_dim: flat action dimension
    """

    def __init__(self, quotas: np.ndarray, horizon: int, obs_dim: int, action_dim: int) -> None:
        self.quotas = np.asarray(quotas, dtype=np.int64)
        self.horizon = int(horizon)
        n_envs, n_episodes = self.quotas.shape[0], int(self.quotas.sum())
        self.observations = np.zeros((n_episodes, horizon, obs_dim))
        self.actions = np.zeros((n_episodes, horizon, action_dim))
        self.rewards = np.zeros((n_episodes, horizon))
        self.next_observations = np.zeros((n_episodes, horizon, obs_dim))
        self.lengths = np.zeros(n_episodes, dtype=np.int64)
        self.terminated = np.zeros(n_episodes, dtype=bool)
        self.truncated = np.zeros(n_episodes, dtype=bool)
        # Row of the episode each sub-env is recording: sub-env i fills rows offsets[i] .. offsets[i] + quota_i - 1.
        self._offsets = np.concatenate([[0], np.cumsum(self.quotas)[:-1]]).astype(np.int64)
        self._counted = np.zeros(n_envs, dtype=np.int64)
        self._steps = np.zeros(n_envs, dtype=np.int64)
        self._skipping = np.zeros(n_envs, dtype=bool)

    @property
    def complete(self) -> bool:
        return bool(np.all(self._counted >= self.quotas))

    def record(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        new_obs: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> list[dict[str, Any]]:
        """
        Record one ``VecEnv.step`` of every sub-env.

        :param obs: ``(n_envs, obs_dim)`` observations the actions were taken in
        :param actions: ``(n_envs, action_dim)`` unclipped actions
        :param rewards: ``(n_envs,)``
        :param new_obs: ``(n_envs, obs_dim)`` observations returned by the step (reset observations after an end)
        :param dones: ``(n_envs,)``
        :param infos: the step's infos (``terminal_observation`` and ``TimeLimit.truncated`` are read)
        :return: the infos of the recorded episodes that ended at this step (for the Monitor statistics)
        """
        dones = np.asarray(dones, dtype=bool)
        active = (self._counted < self.quotas) & ~self._skipping
        self._skipping &= ~dones
        envs = np.flatnonzero(active)
        if envs.size == 0:
            return []
        rows, steps = self._offsets[envs] + self._counted[envs], self._steps[envs]
        next_obs = new_obs[envs].copy()
        for k in np.flatnonzero(dones[envs]):
            next_obs[k] = np.asarray(infos[envs[k]]["terminal_observation"], dtype=np.float64).reshape(-1)
        self.observations[rows, steps] = obs[envs]
        self.actions[rows, steps] = actions[envs]
        self.rewards[rows, steps] = rewards[envs]
        self.next_observations[rows, steps] = next_obs
        self._steps[envs] += 1
        cut = (self._steps[envs] >= self.horizon) & ~dones[envs]
        finished: list[dict[str, Any]] = []
        for k in np.flatnonzero(dones[envs] | cut):
            i, row = envs[k], rows[k]
            truncated = bool(infos[i].get("TimeLimit.truncated", False)) or bool(cut[k])
            self.lengths[row] = self._steps[i]
            self.truncated[row] = truncated
            self.terminated[row] = bool(dones[i]) and not truncated
            self._counted[i] += 1
            self._steps[i] = 0
            self._skipping[i] = bool(cut[k])
            if dones[i]:
                finished.append(infos[i])
        return finished
