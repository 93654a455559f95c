"""A ``DummyVecEnv`` without the per-step deep copies, for the single envs MISGPOMDP wraps itself."""

import copy
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_mistransfer.common.seeding import GeneratorState, generator_state


class LeanDummyVecEnv(DummyVecEnv):
    """
    ``DummyVecEnv`` that returns the same values for less: SB3's ``step_wait`` deep-copies the observation buffer
    and every info dict at every step, which costs more than a small env's own ``step``.

    Each step hands out a fresh copy of the observation buffer, a fresh dict per sub-env (a shallow copy of the env's
    info, so the env's own dict is never modified and earlier infos never change) and ``terminal_observation`` as a
    copy. Values are exactly ``DummyVecEnv``'s, float32 rewards included, so a run gives the same results with
    either. Dict or Tuple observation spaces use the parent's copies unchanged.

    It also keeps, per sub-env, the state of its ``np_random`` just before its last automatic reset
    (``episode_start_streams``): a learner resumed after ``save``/``load`` replays that reset to continue exactly
    where an uninterrupted run would.

    :param env_fns: functions that build the sub-envs
    """

    def __init__(self, env_fns: list[Any]) -> None:
        super().__init__(env_fns)
        self._flat = self.keys == [None]
        #: per sub-env: ``np_random`` state before its last automatic reset (``None`` until one happened)
        self.episode_start_streams: list[GeneratorState | None] = [None] * self.num_envs

    def step_wait(self) -> VecEnvStepReturn:
        for env_idx, env in enumerate(self.envs):
            obs, reward, terminated, truncated, env_info = env.step(self.actions[env_idx])
            info = dict(env_info)
            self.buf_rews[env_idx] = reward
            done = terminated or truncated
            self.buf_dones[env_idx] = done
            info["TimeLimit.truncated"] = truncated and not terminated
            if done:
                info["terminal_observation"] = np.array(obs) if self._flat else copy.deepcopy(obs)
                self.episode_start_streams[env_idx] = generator_state(env.np_random)
                obs, self.reset_infos[env_idx] = env.reset()
            self.buf_infos[env_idx] = info
            self._save_obs(env_idx, obs)
        return self._obs_from_buf(), self.buf_rews.copy(), self.buf_dones.copy(), list(self.buf_infos)

    def _obs_from_buf(self) -> VecEnvObs:
        if self._flat:
            return self.buf_obs[None].copy()  # type: ignore[index]
        return super()._obs_from_buf()


def wrap_env(env: GymEnv | str, verbose: int = 0, monitor_wrapper: bool = True) -> GymEnv:
    """
    What ``BaseAlgorithm._wrap_env`` does to a single env (``Monitor``, then a one-env VecEnv), with
    :class:`LeanDummyVecEnv` in place of ``DummyVecEnv``; VecEnvs are returned unchanged. An env id is made as the
    constructor makes it (``BaseAlgorithm.load(path, env=<id>)`` passes ids here).

    :param env: a gymnasium env, its id, or a VecEnv
    :param verbose: print the wrappers used
    :param monitor_wrapper: add a ``Monitor`` unless the env already has one
    :return: a VecEnv
    """
    if isinstance(env, VecEnv):
        return env
    single = _patch_env(maybe_make_env(env, verbose))
    if monitor_wrapper and not is_wrapped(single, Monitor):
        if verbose >= 1:
            print("Wrapping the env with a `Monitor` wrapper")
        single = Monitor(single)
    if verbose >= 1:
        print("Wrapping the env in a LeanDummyVecEnv.")
    return LeanDummyVecEnv([lambda: single])
