"""
Rollouts of MISGPOMDP on the batched envs (``envs.make_vec_env``) and on the lean single-env path
(``LeanDummyVecEnv``): the same learning as SB3's DummyVecEnv given the same random streams, Monitor statistics in
the logs, one array pass per time step, and the episode recorder's single-env path against its array path.
"""

import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from envs.vec_env import copy_seeds
from mis_gpomdp.test_sb3_contract import EpisodeTracker, Recorder
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.lean_vec_env import LeanDummyVecEnv
from sb3_mistransfer.mis_gpomdp.rollouts import EpisodeRecorder

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}


class CopySeededDummyVecEnv(DummyVecEnv):
    """SB3's DummyVecEnv with the batched env's seeding (copy_seeds) and float64 rewards: the same random streams."""

    def __init__(self, env_fns: list[Any]) -> None:
        super().__init__(env_fns)
        self.buf_rews = np.zeros(self.num_envs, dtype=np.float64)

    def seed(self, seed: int | None = None) -> list[int | None]:  # type: ignore[override]
        self._seeds = list(copy_seeds(seed, self.num_envs))
        return list(self._seeds)


def dummy_of(env_id: str, n_envs: int, task: dict[str, Any]) -> CopySeededDummyVecEnv:
    return CopySeededDummyVecEnv([lambda: Monitor(gym.make(env_id, **task)) for _ in range(n_envs)])


SETTINGS = {
    # env, n_envs, task, hyper-parameters, sources
    "cartpole_gpomdp": (CARTPOLE, 4, {"masscart": 0.9}, {"estimator": "GPOMDP", "batch_episodes": 6, "learning_rate": 1e-2}),
    "minigolf_pdcv": (
        MINIGOLF,
        3,
        {},
        {
            "estimator": "PDCV",
            "n_min": 4,
            "ess_min": 8,
            "optimizer": "adam",
            "learning_rate": 1e-2,
            "policy_kwargs": MINIGOLF_POLICY,
        },
    ),
    "lqg_pdmis_more_copies_than_episodes": (
        LQG,
        8,
        {"max_episode_steps": 15},
        {"estimator": "PD-MIS", "n_min": 3, "ess_min": 6, "learning_rate": 1e-4, "policy_kwargs": {"theta_init": [-0.2]}},
    ),
}


def sources_for(env_id: str) -> TrajectoryDataset:
    if env_id == MINIGOLF:
        return collect_dataset(
            MINIGOLF, [{"friction": 0.1}], [[0.5, 2.0, 0.5, 0.0]], episodes_per_pair=6, seed=1, policy_kwargs=MINIGOLF_POLICY
        )
    return collect_dataset(env_id, [{"A": 0.9, "B": 1.1, "max_episode_steps": 15}], [[-0.3]], episodes_per_pair=6, seed=1)


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_batched_env_learns_exactly_as_dummy_vec_env_with_the_same_streams(setting: str) -> None:
    env_id, n_envs, task, params = SETTINGS[setting]
    sources = None if params["estimator"] == "GPOMDP" else sources_for(env_id)
    models = []
    for env in (envs.make_vec_env(env_id, n_envs=n_envs, **task), dummy_of(env_id, n_envs, task)):
        model = MISGPOMDP("LinearPolicy", env, sources=sources, seed=5, **params)
        model.learn(1)
        for _ in range(3):
            model.learn(1, reset_num_timesteps=False)
        models.append(model)
    batched, dummy = models
    assert batched._n_updates == dummy._n_updates == 4
    np.testing.assert_array_equal(batched.get_policy_params(), dummy.get_policy_params())
    assert batched.num_timesteps == dummy.num_timesteps
    assert [(e["r"], e["l"]) for e in batched.ep_info_buffer] == [(e["r"], e["l"]) for e in dummy.ep_info_buffer]
    data, data_d = batched.dataset(), dummy.dataset()
    for key in ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(data, key), getattr(data_d, key), err_msg=key)


def test_rollout_statistics_reach_the_logger(tmp_path: Path) -> None:
    model = MISGPOMDP(envs.make_vec_env(CARTPOLE, n_envs=3), estimator="GPOMDP", batch_episodes=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(1)
    model.learn(1, reset_num_timesteps=False)
    with open(tmp_path / "progress.csv") as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 2
    returns = [e["r"] for e in model.ep_info_buffer]
    assert len(returns) == 10  # the recorded episodes only (quota per copy), as with any VecEnv
    assert float(rows[-1]["rollout/ep_rew_mean"]) == pytest.approx(np.mean(returns))
    assert float(rows[-1]["rollout/ep_len_mean"]) == pytest.approx(np.mean([e["l"] for e in model.ep_info_buffer]))
    assert all(r == pytest.approx(length) for r, length in ((e["r"], e["l"]) for e in model.ep_info_buffer))  # 1 per step


class StepsPerRollout(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.counts: list[int] = []

    def _on_rollout_start(self) -> None:
        self.counts.append(0)

    def _on_step(self) -> bool:
        self.counts[-1] += 1
        return True


@pytest.mark.parametrize("env_id", [LQG, CARTPOLE])
def test_a_batch_with_enough_copies_takes_one_array_pass_per_time_step(env_id: str) -> None:
    """n_envs >= n_0: every copy records (at most) its first episode, so a batch is as many VecEnv steps as its longest one."""
    horizon = 20 if env_id == LQG else 200
    steps, tracker = StepsPerRollout(), EpisodeTracker(horizon)
    model = MISGPOMDP(envs.make_vec_env(env_id, n_envs=12), estimator="GPOMDP", batch_episodes=10, seed=1)
    model.learn(1, callback=CallbackList([steps, tracker]))
    model.learn(1, callback=CallbackList([steps, tracker]), reset_num_timesteps=False)
    assert tracker.quotas == [[0] * 2 + [1] * 10] * 2
    buffer = model.trajectory_buffer
    for k, count in enumerate(steps.counts):
        lengths = buffer.lengths[10 * k : 10 * (k + 1)]
        assert count == lengths.max(), "one VecEnv step per time step of the longest episode"
    if env_id == LQG:
        assert steps.counts == [20, 20]


def test_callbacks_see_every_step_of_the_batched_env() -> None:
    recorder = Recorder()
    model = MISGPOMDP(envs.make_vec_env(MINIGOLF, n_envs=4), estimator="GPOMDP", batch_episodes=9, seed=0)
    model.learn(50, callback=recorder)
    assert recorder.steps * 4 == model.num_timesteps
    assert {"new_obs", "rewards", "dones", "infos", "actions"} <= recorder.locals_keys
    assert recorder.rollout_starts == recorder.rollout_ends == model._n_updates >= 1


# -- the lean single-env path ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", [LQG, CARTPOLE, MINIGOLF])
def test_single_env_path_learns_exactly_as_dummy_vec_env(env_id: str) -> None:
    params: dict[str, Any] = {"estimator": "PD-MIS", "n_min": 3, "ess_min": 6, "seed": 2, "learning_rate": 1e-3}
    if env_id == MINIGOLF:
        params["policy_kwargs"] = MINIGOLF_POLICY
    lean = MISGPOMDP("LinearPolicy", gym.make(env_id), **params)
    reference = MISGPOMDP("LinearPolicy", DummyVecEnv([lambda: Monitor(gym.make(env_id))]), **params)
    assert type(lean.env) is LeanDummyVecEnv and type(reference.env) is DummyVecEnv
    assert lean.env.env_is_wrapped(Monitor) == [True]
    for model in (lean, reference):
        model.learn(1)
        for _ in range(3):
            model.learn(1, reset_num_timesteps=False)
    np.testing.assert_array_equal(lean.get_policy_params(), reference.get_policy_params())
    assert list(lean.ep_info_buffer)[-1]["r"] == list(reference.ep_info_buffer)[-1]["r"]
    assert [e["l"] for e in lean.ep_info_buffer] == [e["l"] for e in reference.ep_info_buffer]
    np.testing.assert_array_equal(lean.dataset().next_observations, reference.dataset().next_observations)


class ReusedInfoEnv(gym.Wrapper):
    """Returns one info dict object at every step (allowed by gymnasium, though its checker warns)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.info: dict[str, Any] = {"calls": 0}

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, _ = self.env.step(action)
        self.info["calls"] += 1
        return obs, reward, terminated, truncated, self.info


def test_lean_dummy_vec_env_returns_what_dummy_vec_env_returns_without_aliasing() -> None:
    lean = LeanDummyVecEnv([lambda: Monitor(gym.make(CARTPOLE)) for _ in range(2)])
    reference = DummyVecEnv([lambda: Monitor(gym.make(CARTPOLE)) for _ in range(2)])
    lean.seed(3)
    reference.seed(3)
    np.testing.assert_array_equal(lean.reset(), reference.reset())
    rng = np.random.default_rng(0)
    for _ in range(80):
        actions = rng.uniform(-1, 1, size=(2, 1)).astype(np.float32)
        obs, rewards, dones, infos = lean.step(actions)
        obs_r, rewards_r, dones_r, infos_r = reference.step(actions)
        np.testing.assert_array_equal(obs, obs_r)
        assert rewards.dtype == rewards_r.dtype == np.float32
        np.testing.assert_array_equal(rewards, rewards_r)
        np.testing.assert_array_equal(dones, dones_r)
        for info, info_r in zip(infos, infos_r, strict=True):
            assert info.keys() == info_r.keys()
            if "terminal_observation" in info:
                np.testing.assert_array_equal(info["terminal_observation"], info_r["terminal_observation"])
                assert info["episode"]["r"] == info_r["episode"]["r"]
        obs[:] = 99.0  # callers may modify what they get
    assert np.all(np.abs(lean.buf_obs[None]) < 99.0)
    reused = LeanDummyVecEnv([lambda: ReusedInfoEnv(gym.make(LQG))])
    reused.reset()
    first = reused.step(np.zeros((1, 1)))[3][0]
    second = reused.step(np.zeros((1, 1)))[3][0]
    assert first["calls"] == 1 and second["calls"] == 2, "an earlier info must not change afterwards"
    assert "TimeLimit.truncated" not in reused.envs[0].info, "the env's own dict is not modified"


def test_load_with_an_env_id(tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=3, seed=0).learn(60)
    model.save(tmp_path / "agent.zip")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG)
    assert type(loaded.env) is LeanDummyVecEnv
    loaded.learn(60)
    assert loaded._n_updates == 2


# -- the episode recorder -------------------------------------------------------------------------------------------


def feed(recorder: EpisodeRecorder, n_envs: int, steps: int, horizon: int, seed: int) -> EpisodeRecorder:
    """Random episodes of lengths 1..horizon+3 on sub-env 0 (others: junk), ended by termination or a time limit."""
    rng = np.random.default_rng(seed)
    ends_in = int(rng.integers(1, horizon + 4))
    t = 0
    for _ in range(steps):
        if recorder.complete:
            break
        t += 1
        done = t == ends_in
        infos = [{"TimeLimit.truncated": False} for _ in range(n_envs)]
        dones = np.zeros(n_envs, dtype=bool)
        dones[0] = done
        if done:
            infos[0]["TimeLimit.truncated"] = bool(rng.random() < 0.5)
            infos[0]["terminal_observation"] = rng.normal(size=2)
            t, ends_in = 0, int(rng.integers(1, horizon + 4))
        # The same draws whatever n_envs, so that sub-env 0 sees the same data in both recorders.
        obs, actions, rewards, new_obs = (
            rng.normal(size=(2, 2)),
            rng.normal(size=(2, 1)),
            rng.normal(size=2),
            rng.normal(size=(2, 2)),
        )
        recorder.record(obs[:n_envs], actions[:n_envs], rewards[:n_envs], new_obs[:n_envs], dones, infos)
    return recorder


@pytest.mark.parametrize("seed", range(6))
def test_single_env_recorder_path_equals_the_array_path(seed: int) -> None:
    """Episodes longer than the horizon are cut (and the rest skipped), shorter ones end terminated or truncated."""
    horizon, quota = 5, 7
    single = feed(EpisodeRecorder(np.array([quota]), horizon, 2, 1), 1, 400, horizon, seed)
    array = feed(EpisodeRecorder(np.array([quota, 0]), horizon, 2, 1), 2, 400, horizon, seed)
    assert single._single and not array._single
    assert single.complete and array.complete
    for key in ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(single.episodes, key), getattr(array.episodes, key), err_msg=key)
    episodes = single.episodes
    assert np.all(episodes.terminated != episodes.truncated)
    assert np.any(episodes.lengths == horizon) and np.any(episodes.lengths < horizon)
