"""``load`` without ``sources`` warns when the saved model held trajectories a transfer estimator would reuse."""

import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
from stable_baselines3.common.save_util import load_from_zip_file

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset

LQG = "mistransfer/LQG1D-v0"
LEFT_OUT = r"the saved model held {n} trajectories .*starts from an empty buffer.*model\.save_dataset\(file\).*sources=file"


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    return collect_dataset(LQG, tasks=[{"A": 0.8}, {"A": 1.2}], policy_params=[[-0.2]], episodes_per_pair=3, seed=0)


def _trained(tmp_path: Path, sources: TrajectoryDataset | None, **kwargs: Any) -> tuple[MISGPOMDP, Path]:
    model = MISGPOMDP("LinearPolicy", LQG, sources=sources, n_min=3, ess_min=5, seed=0, **kwargs)
    model.learn(1)  # one batch
    path = tmp_path / "agent.zip"
    model.save(path)
    return model, path


def test_load_with_an_env_and_no_sources_warns(tmp_path: Path, sources: TrajectoryDataset) -> None:
    model, path = _trained(tmp_path, sources)
    held = model.dataset_size()
    assert held == len(sources) + 3
    assert load_from_zip_file(path)[0]["_saved_dataset_size"] == held  # recorded by save
    with pytest.warns(UserWarning, match=LEFT_OUT.format(n=held)) as caught:
        loaded = MISGPOMDP.load(path, env=gym.make(LQG))
    assert len(caught) == 1 and caught[0].filename == __file__  # points at the load call
    assert loaded.dataset_size() == 0


def test_load_with_sources_does_not_warn(tmp_path: Path, sources: TrajectoryDataset) -> None:
    model, path = _trained(tmp_path, sources)
    model.save_dataset(tmp_path / "data.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = MISGPOMDP.load(path, env=gym.make(LQG), sources=str(tmp_path / "data.npz"))
    assert loaded.dataset_size() == model.dataset_size()


def test_load_without_env_warns_when_set_env_builds_the_buffer(tmp_path: Path) -> None:
    model, path = _trained(tmp_path, None)  # sample reuse: its own target batch only
    assert model.dataset_size() == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = MISGPOMDP.load(path)  # e.g. to predict: no buffer yet, nothing to say
    with pytest.warns(UserWarning, match=LEFT_OUT.format(n=3)) as caught:
        loaded.set_env(gym.make(LQG))
    assert len(caught) == 1 and caught[0].filename == __file__
    assert loaded.dataset_size() == 0


@pytest.mark.parametrize("case", ["gpomdp", "nothing-stored"])
def test_no_warning_without_data_a_transfer_estimator_would_reuse(tmp_path: Path, case: str) -> None:
    if case == "gpomdp":
        model, path = _trained(tmp_path, None, estimator="GPOMDP", batch_episodes=3)
        assert model.dataset_size() > 0  # its last batch, which GPOMDP never reuses
    else:
        model = MISGPOMDP("LinearPolicy", LQG, seed=0)
        path = tmp_path / "agent.zip"
        model.save(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = MISGPOMDP.load(path, env=gym.make(LQG))
    assert loaded.dataset_size() == 0
