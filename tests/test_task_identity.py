"""
Task identity: env id plus ``gym.make`` kwargs (with the entry point's defaults), then the env's ``task``
attribute. Without it, sources of another task were weighted as the target's own dynamics.
"""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.tasks import env_identity, task_parameters
from sb3_mistransfer.dataset import task_key
from sb3_mistransfer.mis_gpomdp.target import describe_target

LQG = "mistransfer/LQG1D-v0"


def test_gym_make_kwargs_and_defaults_identify_a_task() -> None:
    assert env_identity(gym.make("Pendulum-v1")) == ("Pendulum-v1", {"g": 10.0})
    assert env_identity(gym.make("Pendulum-v1", g=10.0)) == ("Pendulum-v1", {"g": 10.0})  # the default, spelled out
    assert env_identity(gym.make("Pendulum-v1", g=2.0)) == ("Pendulum-v1", {"g": 2.0})
    assert env_identity(gym.make("Pendulum-v1", g=2.0, render_mode="rgb_array"))[1] == {"g": 2.0}  # not a task parameter


def test_the_task_attribute_completes_the_kwargs() -> None:
    env = gym.make(LQG, A=0.9)
    env_id, task = env_identity(env)
    assert env_id == LQG and task == env.unwrapped.task and task["A"] == 0.9 and task["noise_std"] == 0.3
    assert env_identity(gym.make(LQG)) == env_identity(gym.make(LQG, A=1.0))


def test_an_env_without_spec_or_task_is_its_own_task() -> None:
    with pytest.warns(UserWarning, match="cannot tell the task parameters of PendulumEnv"):
        env_id, task = env_identity(PendulumEnv(g=2.0))
    assert env_id == "PendulumEnv" and task == {}
    assert task_parameters(None, {"g": 2.0}) == {"g": 2.0}


def test_target_and_recorded_sources_use_the_same_identity() -> None:
    sources = collect_dataset("Pendulum-v1", [{"g": 2.0}, {}], [[0.0, 0.0, 0.0]], episodes_per_pair=1, seed=0)
    assert [c.task for c in sources.components] == [{"g": 2.0}, {"g": 10.0}]
    target = describe_target(DummyVecEnv([lambda: gym.make("Pendulum-v1", g=2.0)]), None)
    assert target.task == {"g": 2.0} and target.key == sources.components[0].task_key
    assert target.key != sources.components[1].task_key
    assert target.key == task_key("Pendulum-v1", {"g": 2.0})


def test_sources_of_another_gravity_are_not_the_targets_dynamics() -> None:
    # g = 10 data into a g = 2 target used to be weighted as sample reuse (task read as {} for both): now refused.
    sources = collect_dataset("Pendulum-v1", [{}], [[0.0, -1.0, -0.5]], episodes_per_pair=2, seed=0)
    with pytest.raises(ValueError, match=r"target task Pendulum-v1 \{'g': 2.0\}.*Pendulum-v1 \{'g': 10.0\}"):
        MISGPOMDP(gym.make("Pendulum-v1", g=2.0), sources=sources)
    same = collect_dataset("Pendulum-v1", [{"g": 2.0}], [[0.0, -1.0, -0.5]], episodes_per_pair=2, seed=0)
    model = MISGPOMDP(gym.make("Pendulum-v1", g=2.0), sources=same, estimator="PD-MIS", seed=0)
    assert model.trajectory_buffer.task_of_rows().tolist() == [0, 0]  # sample reuse of the target's own task
    assert np.isfinite(model.estimate_gradient()).all()
