"""
Reproducible resume: ``save`` then ``load`` then ``learn`` continues exactly as the uninterrupted run.

The uninterrupted run calls ``learn`` a second time in the same process; the resumed one is rebuilt from the zip and
the dataset file and calls the same ``learn``. Both must draw the same actions, the same initial states and the same
transition noise, so their parameters after several more iterations are bit-identical. Before the streams were
saved, ``load`` restarted the action sampler (and the envs) from the run's seed: one GPOMDP iteration after ``load``
moved theta to 0.050 where the uninterrupted run went to -0.260.
"""

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset

LQG, CARTPOLE, MINIGOLF = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}


def sources_of(env_id: str) -> TrajectoryDataset:
    if env_id == LQG:
        return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}], [[-0.2], [-0.4]], episodes_per_pair=5, seed=0)
    if env_id == CARTPOLE:
        return collect_dataset(CARTPOLE, [{"masscart": 0.9}], [[0.0, 0.0, 1.0, 0.0]], episodes_per_pair=3, seed=0)
    return collect_dataset(
        MINIGOLF, [{"friction": 0.12}], [[1.0, 1.0, 0.0, 0.0]], episodes_per_pair=5, seed=0, policy_kwargs=MINIGOLF_POLICY
    )


#: label -> (env id, with sources, MISGPOMDP kwargs, steps before the save, steps after it)
CASES: dict[str, tuple[str, bool, dict[str, Any], int, int]] = {
    "lqg-pdcv-sources": (LQG, True, {"estimator": "PDCV", "learning_rate": 1e-4, "n_min": 3, "ess_min": 6}, 200, 300),
    "lqg-gpomdp": (LQG, False, {"estimator": "GPOMDP", "learning_rate": 1e-4, "batch_episodes": 5}, 200, 400),
    "cartpole-pd-mis-sources": (
        CARTPOLE,
        True,
        {"estimator": "PD-MIS", "learning_rate": 1e-3, "n_min": 3, "ess_min": 5},
        400,
        400,
    ),
    "cartpole-pd-mis-reuse": (
        CARTPOLE,
        False,
        {"estimator": "PD-MIS", "learning_rate": 1e-3, "n_min": 3, "ess_min": 5},
        400,
        400,
    ),
    "minigolf-pdcv-sources": (
        MINIGOLF,
        True,
        {
            "estimator": "PDCV",
            "optimizer": "adam",
            "learning_rate": 1e-2,
            "n_min": 3,
            "ess_min": 5,
            "policy_kwargs": {**MINIGOLF_POLICY, "theta_init": [1.0, 1.0, 0.0, 0.0]},
        },
        150,
        150,
    ),
    "minigolf-reinforce": (
        MINIGOLF,
        False,
        {
            "estimator": "REINFORCE",
            "batch_episodes": 3,
            "learning_rate": 1e-2,
            "policy_kwargs": {**MINIGOLF_POLICY, "theta_init": [1.0, 1.0, 0.0, 0.0]},
        },
        150,
        150,
    ),
}


def interrupted_and_uninterrupted(
    tmp_path: Path, make_env: Callable[[], Any], sources: TrajectoryDataset | None, kwargs: dict[str, Any], before: int,
    after: int, reset_num_timesteps: bool,
) -> tuple[MISGPOMDP, MISGPOMDP]:  # fmt: skip
    """:return: the model that went on learning after its save, and the one loaded from that save that did the same."""
    model = MISGPOMDP(make_env(), sources=sources, seed=3, **kwargs)
    model.learn(before)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    updates_at_save = model._n_updates
    model.learn(after, reset_num_timesteps=reset_num_timesteps)
    assert model._n_updates >= updates_at_save + 3, f"{model._n_updates - updates_at_save} iterations after the save"
    loaded = MISGPOMDP.load(
        tmp_path / "agent.zip",
        env=make_env(),
        sources=TrajectoryDataset.load(tmp_path / "data.npz") if model.is_transfer else None,
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("error", "the random streams")  # restored, so no warning that they could not be
        loaded.learn(after, reset_num_timesteps=reset_num_timesteps)
    return model, loaded


def assert_same_run(model: MISGPOMDP, loaded: MISGPOMDP) -> None:
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
    assert (loaded.num_timesteps, loaded._n_updates) == (model.num_timesteps, model._n_updates)
    mine, theirs = model.trajectory_buffer.to_dataset(), loaded.trajectory_buffer.to_dataset()
    if not model.is_transfer:  # GPOMDP / REINFORCE: the loaded model was given no data, only the last batch counts
        mine, theirs = (d.select_components([d.n_components - 1]) for d in (mine, theirs))
    for name in ("observations", "actions", "rewards", "lengths"):
        np.testing.assert_array_equal(getattr(theirs, name), getattr(mine, name), err_msg=name)


@pytest.mark.parametrize("reset_num_timesteps", [True, False], ids=["reset", "continue"])
@pytest.mark.parametrize("case", list(CASES))
def test_learn_after_load_continues_the_uninterrupted_run(case: str, reset_num_timesteps: bool, tmp_path: Path) -> None:
    env_id, with_sources, kwargs, before, after = CASES[case]
    sources = sources_of(env_id) if with_sources else None
    model, loaded = interrupted_and_uninterrupted(
        tmp_path, lambda: env_id, sources, kwargs, before, after, reset_num_timesteps
    )
    assert_same_run(model, loaded)


def test_a_model_estimator_continues_its_stream(tmp_path: Path) -> None:
    # The GP plug-in refits deterministically on the loaded data; its own stream (sub-sampling) continues.
    kwargs = {"estimator": "PD-MIS", "learning_rate": 1e-4, "n_min": 3, "ess_min": 6, "model_estimator": "gp"}
    model, loaded = interrupted_and_uninterrupted(tmp_path, lambda: LQG, sources_of(LQG), kwargs, 200, 300, True)
    assert_same_run(model, loaded)


def test_a_vec_env_with_settable_streams_resumes_exactly(tmp_path: Path) -> None:
    # A DummyVecEnv of two sub-envs: every learn() starts from a reset, which draws from the restored streams.
    kwargs = {"estimator": "PDCV", "learning_rate": 1e-4, "n_min": 4, "ess_min": 6}
    model, loaded = interrupted_and_uninterrupted(
        tmp_path, lambda: DummyVecEnv([lambda: gym.make(LQG)] * 2), sources_of(LQG), kwargs, 200, 300, True
    )
    assert_same_run(model, loaded)


def test_saving_a_loaded_model_before_it_learns_keeps_the_streams(tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, learning_rate=1e-4, seed=3)
    model.learn(200)
    model.save(tmp_path / "first.zip")
    model.learn(300)
    MISGPOMDP.load(tmp_path / "first.zip", env=LQG).save(tmp_path / "second.zip")  # streams not used yet
    loaded = MISGPOMDP.load(tmp_path / "second.zip", env=LQG)
    loaded.learn(300)
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())


def test_streams_that_cannot_be_restored_are_said_and_the_env_is_seeded(tmp_path: Path) -> None:
    # Saved with one env, loaded with two sub-envs: nothing to continue them from. The run stays reproducible.
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, seed=3)
    model.learn(100)
    model.save(tmp_path / "agent.zip")
    thetas = []
    for _ in range(2):
        loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=DummyVecEnv([lambda: gym.make(LQG)] * 2))
        with pytest.warns(UserWarning, match=r"random streams of the env \(DummyVecEnv\) could not be restored"):
            loaded.learn(100)
        thetas.append(loaded.get_policy_params())
    np.testing.assert_array_equal(thetas[0], thetas[1])


def test_a_loaded_model_saved_again_without_an_env_keeps_the_env_streams(tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, learning_rate=1e-4, seed=3)
    model.learn(200)
    model.save(tmp_path / "agent.zip")
    model.learn(300)
    MISGPOMDP.load(tmp_path / "agent.zip").save(tmp_path / "no_env.zip")  # e.g. a copy made for predict()
    loaded = MISGPOMDP.load(tmp_path / "no_env.zip", env=LQG)
    loaded.learn(300)
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
