"""
SB3's contracts on envs other than the shipped ones: predict's dtype, horizons from hand-made time limits or none at
all, multi-dimensional Box spaces, SB3's way of choosing the optimizer, env ids in ``load`` and ``set_env``.
"""

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401  (registers the mistransfer/* ids)
from envs.lqg import LQG1DEnv
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.mis_gpomdp.target import DEFAULT_HORIZON

LQG = "mistransfer/LQG1D-v0"
LQG_T = 20


class Walk(gym.Env):
    """
    A noisy walk ``s' = 0.9 s + 0.1 * mean(a) + noise`` with Box spaces of any shape and dtype, no registration and no
    time limit; it ends when ``|s| > 2`` (if ``ends``), after some tens of steps from the start at 0.
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...] = (1,),
        action_shape: tuple[int, ...] = (1,),
        dtype: Any = np.float32,
        ends: bool = True,
    ) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-10.0, 10.0, obs_shape, dtype)
        self.action_space = spaces.Box(-1.0, 1.0, action_shape, dtype)
        self.ends = ends
        self._state = np.zeros(obs_shape)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._state = np.zeros(self.observation_space.shape)
        return self._state.astype(self.observation_space.dtype), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.action_space.contains(np.asarray(action, dtype=self.action_space.dtype)), action
        noise = self.np_random.normal(0.0, 0.5, self._state.shape)
        self._state = np.clip(0.9 * self._state + 0.1 * float(np.mean(action)) + noise, -10.0, 10.0)
        terminated = self.ends and bool(np.abs(self._state).max() > 2.0)
        return self._state.astype(self.observation_space.dtype), -float(np.sum(self._state**2)), terminated, False, {}


def walk_model(env: Any, **kwargs: Any) -> MISGPOMDP:
    return MISGPOMDP(env, **{"n_min": 2, "ess_min": 3, "learning_rate": 1e-3, "seed": 0, **kwargs})


# -- predict ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("deterministic", [True, False])
def test_predict_returns_actions_of_the_action_space(dtype: Any, deterministic: bool) -> None:
    env = TimeLimit(Walk(action_shape=(3,), dtype=dtype), 20)
    model = walk_model(env, policy_kwargs={"theta_init": [5.0, -5.0, 0.1]})  # the first two actions clip
    obs, _ = env.reset(seed=0)
    obs = obs + 1.0
    action, state = model.predict(obs, deterministic=deterministic)
    assert state is None
    assert action.shape == (3,) and action.dtype == dtype
    assert env.action_space.contains(action)
    batch = np.stack([obs, -obs, 2 * obs])
    actions, _ = model.predict(batch, deterministic=deterministic)
    assert actions.shape == (3, 3) and actions.dtype == dtype
    assert all(env.action_space.contains(a) for a in actions)


def test_predict_on_the_lqg_is_float32_like_ppo() -> None:
    model = MISGPOMDP(LQG, policy_kwargs={"theta_init": [-0.4]}, seed=0)
    env = gym.make(LQG)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.dtype == np.float32 == env.action_space.dtype
    assert env.action_space.contains(action)
    np.testing.assert_allclose(action, np.clip(-0.4 * obs, -8, 8), rtol=1e-6)
    vec_obs = DummyVecEnv([lambda: gym.make(LQG)] * 2).reset()
    actions, _ = model.predict(vec_obs)
    assert actions.shape == (2, 1) and actions.dtype == np.float32


# -- horizons -----------------------------------------------------------------------------------------------------


def test_horizon_from_a_time_limit_wrapped_by_hand() -> None:
    env = TimeLimit(Walk(ends=False), 30)
    assert env.spec is None
    model = walk_model(env)
    assert model.trajectory_buffer.horizon == 30
    model.learn(1)
    buffer = model.trajectory_buffer
    assert np.all(buffer.lengths == 30) and np.all(buffer.view("truncated"))


@pytest.mark.parametrize(("limit", "horizon"), [(7, 7), (50, 20)])
def test_the_tightest_time_limit_of_the_wrapper_chain(limit: int, horizon: int) -> None:
    # gym.make's own TimeLimit (20 steps) and one added by hand: episodes end at the first one reached
    model = MISGPOMDP(TimeLimit(gym.make(LQG), limit), n_min=3, ess_min=3, seed=0)
    assert model.trajectory_buffer.horizon == horizon
    model.learn(1)
    assert np.all(model.trajectory_buffer.lengths == horizon)


@pytest.mark.parametrize("ends", [True, False], ids=["terminating", "never-ending"])
def test_an_env_without_any_limit_gets_the_default_horizon(ends: bool) -> None:
    with pytest.warns(UserWarning, match=rf"no episode limit .*truncated after DEFAULT_HORIZON={DEFAULT_HORIZON} steps"):
        model = walk_model(Walk(ends=ends))
    assert model.trajectory_buffer.horizon == DEFAULT_HORIZON == 1000
    model.learn(1)
    lengths = model.trajectory_buffer.lengths
    assert lengths.shape == (2,)
    if ends:
        assert np.all(lengths < DEFAULT_HORIZON) and np.all(model.trajectory_buffer.view("terminated"))
    else:
        assert np.all(lengths == DEFAULT_HORIZON) and np.all(model.trajectory_buffer.view("truncated"))
    assert len(model.ep_info_buffer) == 2  # the Monitor saw both episodes end


@pytest.mark.timeout(120)
def test_a_vec_env_of_never_ending_envs_gets_the_default_horizon() -> None:
    with pytest.warns(UserWarning, match=r"no episode limit"):
        model = walk_model(make_vec_env(lambda: Walk(ends=False), n_envs=2, seed=0))
    assert model.trajectory_buffer.horizon == DEFAULT_HORIZON
    model.learn(1)  # the sub-envs are truncated at the horizon (under their Monitor), so the batch ends
    assert np.all(model.trajectory_buffer.lengths == DEFAULT_HORIZON)
    assert len(model.ep_info_buffer) >= 2


@pytest.mark.timeout(120)
def test_a_shipped_env_built_without_gym_make_ends_at_its_horizon() -> None:
    model = MISGPOMDP(LQG1DEnv(), n_min=3, ess_min=3, seed=0)  # no TimeLimit: it declares horizon 20
    assert model.trajectory_buffer.horizon == LQG_T
    model.learn(2 * 3 * LQG_T)
    assert model._n_updates == 2 and np.all(model.trajectory_buffer.lengths == LQG_T)


# -- Box spaces of any shape --------------------------------------------------------------------------------------


def test_multi_dimensional_box_spaces_are_flattened(tmp_path: Path) -> None:
    env_id = "hardening/Walk2x2-v0"
    gym.register(env_id, entry_point=lambda **kwargs: Walk((2, 2), (2, 2), **kwargs), max_episode_steps=15)
    try:
        sources = collect_dataset(env_id, tasks=[{}], policy_params=[np.full(16, 0.1)], episodes_per_pair=4, seed=0)
        assert (sources.obs_dim, sources.action_dim) == (4, 4)
        model = MISGPOMDP(env_id, sources=sources, estimator="PDCV", n_min=2, ess_min=3, learning_rate=1e-3, seed=0)
        assert model.get_policy_params().shape == (16,)
        model.learn(2 * 2 * 15)
        assert model._n_updates >= 2
        buffer = model.trajectory_buffer
        assert buffer.actions.shape[2] == 4 and np.any(buffer.actions != 0)
        assert np.all(np.isfinite(model.get_policy_params()))
        obs = np.full((2, 2), 0.5, dtype=np.float32)
        action, _ = model.predict(obs)
        assert action.shape == (2, 2) and model.action_space.contains(action)
        model.save(tmp_path / "agent.zip")
        loaded = MISGPOMDP.load(tmp_path / "agent.zip")
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    finally:
        gym.registry.pop(env_id)


# -- optimizers ---------------------------------------------------------------------------------------------------


def test_sb3_optimizer_class_and_kwargs(tmp_path: Path) -> None:
    alpha, lr = 0.9, 1e-3
    policy_kwargs = {"theta_init": [-0.3], "optimizer_class": th.optim.RMSprop, "optimizer_kwargs": {"alpha": alpha}}
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=4, learning_rate=lr, policy_kwargs=policy_kwargs, seed=0)
    assert type(model.policy.optimizer) is th.optim.RMSprop
    assert model.policy.optimizer.param_groups[0]["alpha"] == alpha
    model.learn(4 * LQG_T)
    theta = model.get_policy_params()
    model.set_policy_params([-0.3])
    gradient = model.estimate_gradient()  # what the step used: the same batch at theta_0
    # RMSprop's first step on the ascent direction g: v = (1 - alpha) g^2, theta += lr g / (sqrt(v) + eps)
    expected = -0.3 + lr * gradient / (np.sqrt((1 - alpha) * gradient**2) + 1e-8)
    np.testing.assert_allclose(theta, expected, rtol=1e-9)
    model.set_policy_params(theta)
    model.save(tmp_path / "agent.zip")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG)
    assert type(loaded.policy.optimizer) is th.optim.RMSprop
    assert loaded.policy.optimizer.param_groups[0]["alpha"] == alpha
    assert loaded.policy.optimizer.state_dict()["state"][0]["step"] == 1
    loaded.learn(4 * LQG_T, reset_num_timesteps=False)
    assert loaded._n_updates == 2


def test_the_optimizer_shortcut_is_the_same_as_policy_kwargs() -> None:
    def run(**kwargs: Any) -> np.ndarray:
        model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=4, learning_rate=1e-2, seed=3, **kwargs)
        return model.learn(3 * 4 * LQG_T).get_policy_params()

    adam = run()  # neither: Adam
    np.testing.assert_array_equal(run(optimizer="adam"), adam)
    np.testing.assert_array_equal(run(policy_kwargs={"optimizer_class": th.optim.Adam}), adam)
    np.testing.assert_array_equal(run(optimizer="Adam", policy_kwargs={"optimizer_class": th.optim.Adam}), adam)
    sgd = run(optimizer="sgd")
    np.testing.assert_array_equal(run(optimizer="SGD", policy_kwargs={"optimizer_class": th.optim.SGD}), sgd)
    np.testing.assert_array_equal(run(policy_kwargs={"optimizer_class": th.optim.SGD}), sgd)
    assert not np.array_equal(adam, sgd)


# -- env ids in load and set_env ----------------------------------------------------------------------------------


def test_load_and_set_env_take_env_ids(tmp_path: Path) -> None:
    sources = collect_dataset(LQG, tasks=[{"A": 0.9}], policy_params=[[-0.2]], episodes_per_pair=4, seed=0)
    model = MISGPOMDP(LQG, sources=sources, n_min=3, ess_min=3, seed=0).learn(1)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG, sources=TrajectoryDataset.load(tmp_path / "data.npz"))
    assert loaded.env is not None and loaded.env.num_envs == 1
    assert len(loaded.trajectory_buffer) == len(model.trajectory_buffer)
    buffer = loaded.trajectory_buffer
    loaded.set_env(LQG)  # the same task: the data stays as it is
    assert loaded.trajectory_buffer is buffer
    loaded.learn(1, reset_num_timesteps=False)
    assert loaded._n_updates == 2
    loaded.set_env("mistransfer/LQG1D-v0")
    with pytest.raises(ValueError, match=r"[Oo]bservation spaces do not match"):
        loaded.set_env("mistransfer/ContinuousCartPole-v0")
    assert math.isfinite(loaded.estimate_gradient()[0])
