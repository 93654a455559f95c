"""Recording whole episodes from a VecEnv into one batch, with a fixed episode quota per sub-env."""

from typing import Any

import numpy as np

from sb3_mistransfer.common.episodes import EpisodeBatch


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
    Accumulates the steps of every sub-env into the rows of a preallocated batch of episodes (``episodes``).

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
        self.episodes = EpisodeBatch.empty(n_episodes, horizon, obs_dim, action_dim)
        # Row of the episode each sub-env is recording: sub-env i fills rows offsets[i] .. offsets[i] + quota_i - 1.
        self._offsets = np.concatenate([[0], np.cumsum(self.quotas)[:-1]]).astype(np.int64)
        self._counted = np.zeros(n_envs, dtype=np.int64)
        self._steps = np.zeros(n_envs, dtype=np.int64)
        self._skipping = np.zeros(n_envs, dtype=bool)
        # Kept up to date at episode ends only, so that an ordinary step costs a few array writes.
        self._rows = self._offsets.copy()
        self._complete = False
        self._longest = 0  # steps recorded so far in the longest current episode
        self._update_recording()
        # One sub-env (the common SB3 case): the same bookkeeping on Python ints, a fraction of the array cost.
        self._single = n_envs == 1
        self._row = self._step = self._done_episodes = 0
        self._skip = False

    def _update_recording(self) -> None:
        """The sub-envs whose steps are recorded: quota not reached and not skipping the rest of a cut episode."""
        recording = (self._counted < self.quotas) & ~self._skipping
        self._envs = np.flatnonzero(recording)
        self._all_recording = bool(recording.all())
        self._complete = bool(np.all(self._counted >= self.quotas))

    @property
    def complete(self) -> bool:
        return self._complete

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
        if self._single:
            return self._record_single(obs, actions, rewards, new_obs, bool(dones[0]), infos[0])
        dones = np.asarray(dones, dtype=bool)
        rewards = np.asarray(rewards, dtype=np.float64)
        finished: list[dict[str, Any]] = []
        envs: slice | np.ndarray = slice(None) if self._all_recording else self._envs
        if self._all_recording or self._envs.size:
            batch = self.episodes
            steps = self._steps[envs]
            rows = self._rows[envs]
            batch.observations[rows, steps] = obs[envs]
            batch.actions[rows, steps] = actions[envs]
            batch.rewards[rows, steps] = rewards[envs]
            batch.next_observations[rows, steps] = new_obs[envs]
            self._steps[envs] += 1
            self._longest += 1
            if self._longest >= self.horizon or dones[envs].any():
                finished = self._end_episodes(np.arange(self.quotas.shape[0])[envs], dones, infos)
        if self._skipping.any():
            # A sub-env whose episode was cut at the horizon ignores the rest of it; it records again from its next one.
            skipping = self._skipping & ~dones
            if (skipping != self._skipping).any():
                self._skipping = skipping
                self._update_recording()
        return finished

    def _end_episodes(self, env_ids: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Close the recorded episodes that ended or reached the horizon at this step."""
        finished: list[dict[str, Any]] = []
        batch = self.episodes
        cuts = []
        for i in env_ids:
            done, cut = bool(dones[i]), bool(self._steps[i] >= self.horizon and not dones[i])
            if not (done or cut):
                continue
            row, length = self._rows[i], self._steps[i]
            if done:
                terminal = np.asarray(infos[i]["terminal_observation"], dtype=np.float64).reshape(-1)
                batch.next_observations[row, length - 1] = terminal
                finished.append(infos[i])
            truncated = bool(infos[i].get("TimeLimit.truncated", False)) or cut
            batch.lengths[row] = length
            batch.truncated[row] = truncated
            batch.terminated[row] = done and not truncated
            self._counted[i] += 1
            self._steps[i] = 0
            self._rows[i] = self._offsets[i] + self._counted[i]
            if cut:
                cuts.append(i)
        # Cut episodes go on in their sub-env: skip their remaining steps (set after this step's own dones were read).
        self._skipping[cuts] = True
        self._update_recording()
        self._longest = int(self._steps[self._envs].max()) if self._envs.size else 0
        return finished

    def _record_single(
        self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, new_obs: np.ndarray, done: bool, info: dict[str, Any]
    ) -> list[dict[str, Any]]:
        """:meth:`record` for one sub-env (same rules as the array path)."""
        if self._skip:
            self._skip = not done
            return []
        if self._complete:
            return []
        row, step, batch = self._row, self._step, self.episodes
        batch.observations[row, step] = obs[0]
        batch.actions[row, step] = actions[0]
        batch.rewards[row, step] = rewards[0]
        batch.next_observations[row, step] = new_obs[0]
        step += 1
        cut = step >= self.horizon and not done
        if not (done or cut):
            self._step = step
            return []
        if done:
            batch.next_observations[row, step - 1] = np.asarray(info["terminal_observation"], dtype=np.float64).reshape(-1)
        truncated = bool(info.get("TimeLimit.truncated", False)) or cut
        batch.lengths[row] = step
        batch.truncated[row] = truncated
        batch.terminated[row] = done and not truncated
        self._done_episodes += 1
        self._row, self._step, self._skip = row + 1, 0, cut
        self._complete = self._done_episodes >= int(self.quotas[0])
        return [info] if done else []
