"""
Envs whose ``reset(seed=None)`` takes no ``options``, as in SB3's own tests: SB3's ``DummyVecEnv`` and ``Monitor`` pass
``options`` only when they are set, so these envs train with SB3's algorithms and must train with MISGPOMDP, whose
time limit (added to an env without one) must not pass ``options=None`` on.

``test_fps_logger`` and ``test_subclassed_space_env`` are SB3's (``tests/test_logger.py``, ``tests/test_predict.py``)
with the same assertions; the env of the first has a Box action space (MISGPOMDP's policies are Gaussian).
"""

import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.target import DEFAULT_HORIZON, DefaultTimeLimit

#: the estimators of the ported tests: the default transfer estimator and the no-transfer baseline
ESTIMATORS = ("PDCV", "GPOMDP")

pytestmark = pytest.mark.filterwarnings("ignore:.*(no episode limit|cannot tell the task parameters).*:UserWarning")


class TimeDelayEnv(gym.Env):
    """SB3's env for testing FPS logging (one-step episodes), with a Box action space."""

    def __init__(self, delay: float = 0.01) -> None:
        super().__init__()
        self.delay = delay
        self.observation_space = spaces.Box(low=-20.0, high=20.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:  # type: ignore[override]
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        time.sleep(self.delay)
        obs = self.observation_space.sample()
        return obs, 0.0, True, False, {}


class SubClassedBox(spaces.Box):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)


class CustomSubClassedSpaceEnv(gym.Env):
    """SB3's env with subclassed Box spaces; its episodes end at random."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = SubClassedBox(-1, 1, shape=(2,), dtype=np.float32)
        self.action_space = SubClassedBox(-1, 1, shape=(2,), dtype=np.float32)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:  # type: ignore[override]
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, np.random.rand() > 0.5, False, {}


class NeverEndingEnv(CustomSubClassedSpaceEnv):
    """Never ends its episodes; declares ``horizon`` (as the mistransfer envs built without ``gym.make`` do)."""

    horizon = 5

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


class InMemoryLogger(Logger):
    """Logger that keeps key/value pairs in memory without any writers."""

    def __init__(self) -> None:
        super().__init__("", [])

    def dump(self, step: int = 0) -> None:
        pass


@pytest.mark.parametrize("env_cls", [TimeDelayEnv, CustomSubClassedSpaceEnv])
def test_env(env_cls: type[gym.Env]) -> None:
    check_env(env_cls(), skip_render_check=True)


# ``horizon``: None lets MISGPOMDP add its default time limit; one-step episodes keep PDCV's arrays small
@pytest.mark.parametrize(("estimator", "horizon"), [("GPOMDP", None), ("PDCV", 1)], ids=["GPOMDP", "PDCV-horizon-1"])
def test_fps_logger(estimator: str, horizon: int | None) -> None:
    logger = InMemoryLogger()
    max_fps = 1000
    env = TimeDelayEnv(1 / max_fps)
    model = MISGPOMDP("LinearPolicy", env, estimator=estimator, horizon=horizon, verbose=1)
    model.set_logger(logger)

    # fps should be at most max_fps
    model.learn(100, log_interval=1)
    assert max_fps / 10 <= logger.name_to_value["time/fps"] <= max_fps

    # second time, FPS should be the same
    model.learn(100, log_interval=1)
    assert max_fps / 10 <= logger.name_to_value["time/fps"] <= max_fps

    # Artificially increase num_timesteps to check that fps computation is reset at each call to learn()
    model.num_timesteps = 20_000

    # third time, FPS should be the same
    model.learn(100, log_interval=1, reset_num_timesteps=False)
    assert max_fps / 10 <= logger.name_to_value["time/fps"] <= max_fps


# how the episodes are limited: not at all (MISGPOMDP's DEFAULT_HORIZON), by the horizon argument, in a VecEnv
SUBCLASSED_RUNS = {
    "GPOMDP-no-limit": ("GPOMDP", None, 1),
    "PDCV-horizon-argument": ("PDCV", 10, 1),
    "PDCV-vec-env": ("PDCV", 10, 2),
}


@pytest.mark.parametrize("name", sorted(SUBCLASSED_RUNS))
def test_subclassed_space_env(name: str) -> None:
    estimator, horizon, n_envs = SUBCLASSED_RUNS[name]
    env = CustomSubClassedSpaceEnv()
    target = env if n_envs == 1 else DummyVecEnv([CustomSubClassedSpaceEnv] * n_envs)
    model = MISGPOMDP("LinearPolicy", target, estimator=estimator, horizon=horizon)
    model.learn(300)
    assert model.num_timesteps >= 300 and model._n_updates >= 1
    obs, _ = env.reset()
    action, _ = model.predict(obs)
    assert env.action_space.contains(action)
    env.step(action)


def test_the_added_time_limit_truncates_and_resets_an_env_without_options() -> None:
    # the env declares its horizon, so MISGPOMDP limits its episodes there (no warning) and resets it after each
    model = MISGPOMDP("LinearPolicy", NeverEndingEnv(), n_min=2, ess_min=2, seed=0)
    model.learn(4 * NeverEndingEnv.horizon)
    buffer = model.trajectory_buffer
    assert buffer.horizon == NeverEndingEnv.horizon and len(buffer.lengths) >= 4
    assert np.all(buffer.lengths == NeverEndingEnv.horizon) and np.all(buffer.view("truncated"))


class OptionsRecorder(gym.Env):
    """Records the keyword arguments of every reset."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:  # type: ignore[override]
        self.calls.append(kwargs)
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(1, np.float32), 0.0, False, False, {}


def test_default_time_limit_passes_options_only_when_set() -> None:
    env = OptionsRecorder()
    limited = DefaultTimeLimit(env, 3)
    limited.reset(seed=4)
    limited.reset(seed=None, options={"initial_state": [0.5]})
    assert env.calls == [{"seed": 4}, {"seed": None, "options": {"initial_state": [0.5]}}]
    # otherwise gymnasium's TimeLimit: truncation at the limit, the step count restarts at every reset
    assert [limited.step(np.zeros(1))[3] for _ in range(3)] == [False, False, True]
    limited.reset()
    assert not limited.step(np.zeros(1))[3]
    assert isinstance(limited, TimeLimit)


def test_no_limit_means_the_default_horizon() -> None:
    with pytest.warns(UserWarning, match="no episode limit"):
        model = MISGPOMDP("LinearPolicy", CustomSubClassedSpaceEnv(), estimator="GPOMDP")
    assert model.trajectory_buffer.horizon == DEFAULT_HORIZON
