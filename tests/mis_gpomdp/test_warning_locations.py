"""Every warning of the package points at the user's line (the first caller outside sb3_mistransfer and SB3)."""

import re
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.behaviour_check import BehaviourPolicyMismatchWarning
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.models.pseudo_likelihood import DeterministicDynamicsWarning

LQG = "mistransfer/LQG1D-v0"


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    return collect_dataset(LQG, tasks=[{"A": 0.8}], policy_params=[[-0.2]], episodes_per_pair=4, seed=0)


@pytest.fixture(scope="module")
def mislabelled(sources: TrajectoryDataset) -> TrajectoryDataset:
    """The sources with another recorded behaviour gain than the one that drew their actions."""
    wrong = collect_dataset(LQG, tasks=[{"A": 0.8}], policy_params=[[-0.9]], episodes_per_pair=1, seed=0)
    return TrajectoryDataset.from_batch(sources.episodes, sources.component, wrong.components)


def caught_from_here(category: type[Warning], match: str, call: Callable[[], Any]) -> warnings.WarningMessage:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        call()
    mine = [w for w in caught if issubclass(w.category, category) and re.search(match, str(w.message))]
    assert len(mine) == 1, [str(w.message)[:80] for w in caught]
    return mine[0]


def test_sources_ignored_by_gpomdp(sources: TrajectoryDataset) -> None:
    found = caught_from_here(UserWarning, "sources are ignored", lambda: MISGPOMDP(LQG, sources=sources, estimator="GPOMDP"))
    assert found.filename == __file__


def test_a_mislabelled_source_in_the_constructor_and_in_load_dataset(mislabelled: TrajectoryDataset) -> None:
    found = caught_from_here(BehaviourPolicyMismatchWarning, "not explained", lambda: MISGPOMDP(LQG, sources=mislabelled))
    assert found.filename == __file__
    model = MISGPOMDP(LQG, seed=0)
    found = caught_from_here(BehaviourPolicyMismatchWarning, "not explained", lambda: model.load_dataset(mislabelled))
    assert found.filename == __file__


def test_deterministic_dynamics() -> None:
    deterministic = collect_dataset(LQG, [{"A": 0.8, "noise_std": 0.0}], [[-0.2]], episodes_per_pair=4, seed=0)

    def run() -> None:
        model = MISGPOMDP(gym.make(LQG, noise_std=0.0), sources=deterministic, n_min=3, ess_min=3, seed=0)
        model.learn(2 * 3 * 20)
        assert np.all(np.isfinite(model.get_policy_params()))

    found = caught_from_here(DeterministicDynamicsWarning, "deterministic", run)
    assert found.filename == __file__


def test_the_batch_cap_warning_during_learn(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, n_min=2, ess_min=50, max_batch_episodes=3, seed=0)
    found = caught_from_here(UserWarning, "max_batch_episodes", lambda: model.learn(3 * 20))
    assert found.filename == __file__


def test_a_direct_call_points_at_its_caller() -> None:
    found = caught_from_here(UserWarning, "direct", lambda: warn_user("direct"))
    assert found.filename == __file__
