"""
Sources collected in other spaces are refused by name before anything is fitted, and unsupported spaces say what
is supported. Before: Pendulum-v1 sources given to CartPole-v1 with estimated source models failed inside the GP
fit ("stored actions of a Discrete(2) space must be indices of width 1"), since ``Box(1,)`` and ``Discrete(2)`` are
both "action width 1" in a dataset; ``MultiDiscrete`` actions got SB3's bare ``AssertionError``.
"""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import envs  # noqa: F401  (registers mistransfer/*)
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.spaces import space_mismatch
from sb3_mistransfer.mis_gpomdp import task_models


@pytest.fixture
def no_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any estimated source model fitted during the test fails it: the check must come first."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a source model was fitted before the spaces were checked")

    monkeypatch.setattr(task_models, "fit_source_models", refuse)


def test_pendulum_sources_for_cartpole_are_refused_naming_both_spaces(no_fit: None) -> None:
    sources = collect_dataset("Pendulum-v1", tasks=[{"g": 8.0}], policy_params=[[0.0, 0.0, 0.0]], episodes_per_pair=2, seed=0)
    with pytest.raises(ValueError, match=r"Pendulum-v1 .*observation space Box.*\(3,\).*the target's is Box.*\(4,\)"):
        MISGPOMDP("CartPole-v1", sources=sources, estimator="PD-MIS", model_estimator="gp", source_models="estimated")


def test_continuous_cartpole_sources_for_the_discrete_cartpole_are_refused(no_fit: None) -> None:
    sources = collect_dataset(
        "mistransfer/ContinuousCartPole-v0", tasks=[{}], policy_params=[[0.0, 0.0, 1.0, 0.0]], episodes_per_pair=2, seed=0
    )
    with pytest.raises(ValueError, match=r"action space Box\(-1\.0, 1\.0, \(1,\).*the target's is Discrete\(2\)"):
        MISGPOMDP("mistransfer/DiscreteCartPole-v0", sources=sources, estimator="PD-MIS")


def test_the_same_refusal_when_the_data_come_later() -> None:
    model = MISGPOMDP("mistransfer/DiscreteCartPole-v0", estimator="PD-MIS", seed=0)
    sources = collect_dataset(
        "mistransfer/ContinuousCartPole-v0", tasks=[{}], policy_params=[[0.0, 0.0, 1.0, 0.0]], episodes_per_pair=2, seed=0
    )
    with pytest.raises(ValueError, match="Discrete"):
        model.load_dataset(sources)
    assert model.dataset_size() == 0


def test_sources_of_the_same_spaces_in_another_task_are_accepted() -> None:
    sources = collect_dataset("Pendulum-v1", tasks=[{"g": 8.0}], policy_params=[[0.0, 0.0, 0.0]], episodes_per_pair=2, seed=0)
    model = MISGPOMDP("Pendulum-v1", sources=sources, estimator="PD-MIS", model_estimator="gp", source_models="estimated")
    assert model.dataset_size() == 2


@pytest.mark.parametrize(
    ("source", "target", "expected"),
    [
        (spaces.Box(-1, 1, (1,)), spaces.Discrete(2), "a Box space where the target has a Discrete one"),
        (spaces.Discrete(3), spaces.Discrete(2), "3 actions where the target has 2"),
        (spaces.Box(-1, 1, (2, 2)), spaces.Box(-1, 1, (4,)), "shape (2, 2) where the target has (4,)"),
        (spaces.Box(-2, 2, (1,)), spaces.Box(-1, 1, (1,)), None),  # bounds: each task clips with its own
        (spaces.Discrete(2), spaces.Discrete(2), None),
    ],
)
def test_space_mismatch_by_hand(source: spaces.Space, target: spaces.Space, expected: str | None) -> None:
    assert space_mismatch(source, target) == expected


class _MultiDiscreteEnv(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float64)
    action_space = spaces.MultiDiscrete([2, 3])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2), 0.0, False, True, {}


class _DictObservationEnv(_MultiDiscreteEnv):
    observation_space = spaces.Dict({"x": spaces.Box(-1.0, 1.0, (2,), dtype=np.float64)})  # type: ignore[assignment]
    action_space = spaces.Discrete(2)  # type: ignore[assignment]


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (_MultiDiscreteEnv(), r"supports Box actions .* and Discrete actions .*, not MultiDiscrete\(\[2 3\]\)"),
        (_DictObservationEnv(), r"supports Box observations .*, not Dict\("),
    ],
)
def test_unsupported_spaces_say_what_is_supported(env: gym.Env, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MISGPOMDP(gym.wrappers.TimeLimit(env, 5), estimator="GPOMDP")
