"""
A policy class written outside the package works with MISGPOMDP once it implements the density protocol: an
:class:`~sb3_mistransfer.common.distributions.OutputMap` (numpy outputs and vector-Jacobian products), a
:class:`~sb3_mistransfer.mis_gpomdp.policies.DensityPolicy` subclass (its torch parameters, for the optimizer and
``predict``) and a density registered with ``register_policy_density`` (so that datasets of its behaviours are read
back).

The custom class here, ``OneUnitPolicy``, is ``a ~ N(w2 tanh(w1 s + b1) + b2, sigma^2)`` on the 1-D LQG, written
from scratch: the same density as ``MlpPolicy`` with ``net_arch=[1]`` and the same parameter order. So the same
seeded run with either class must collect the same episodes and give the same gradients, for every estimator in
both forms, through ``learn``, datasets and ``save``/``load``.
"""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from torch import nn

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.common.distributions import (
    PAPER_LOG_STD,
    POLICY_DENSITIES,
    GaussianDensity,
    OutputMap,
    PolicyDensity,
    register_policy_density,
)
from sb3_mistransfer.mis_gpomdp.policies import DensityPolicy

LQG = "mistransfer/LQG1D-v0"
THETA = np.array([-0.8, 0.1, 0.6, -0.05])  # (w1, b1, w2, b2): a stabilising mean of about -0.5 s near 0
ESTIMATORS = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE"]


class OneUnitMap(OutputMap):
    """``w2 tanh(w1 s + b1) + b2`` of a scalar state, ``theta = (w1, b1, w2, b2)``."""

    n_params, n_outputs, obs_dim = 4, 1, 1

    @staticmethod
    def _hidden(theta: np.ndarray, s: np.ndarray) -> np.ndarray:
        return np.tanh(theta[..., 0] * s + theta[..., 1])

    def outputs(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        theta = self.check_params(theta)
        return theta[2] * self._hidden(theta, np.asarray(obs, dtype=np.float64)) + theta[3]

    def outputs_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        thetas = self.check_many(thetas)
        s = np.asarray(obs, dtype=np.float64)[..., None, :]  # (..., 1, 1) against (m, 1) parameter columns
        columns = [thetas[:, k : k + 1] for k in range(4)]
        return columns[2] * np.tanh(columns[0] * s + columns[1]) + columns[3]

    def outputs_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray) -> np.ndarray:
        rows = self.check_many(thetas)[np.asarray(index)]
        s = np.asarray(obs, dtype=np.float64)[:, 0]
        return (rows[:, 2] * np.tanh(rows[:, 0] * s + rows[:, 1]) + rows[:, 3])[:, None]

    def per_sample_vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        theta = self.check_params(theta)
        s = np.asarray(obs, dtype=np.float64)[..., 0]
        c = np.asarray(cotangents, dtype=np.float64)[..., 0]
        h = self._hidden(theta, s)
        inner = c * theta[2] * (1.0 - h**2)
        return np.stack([inner * s, inner, c * h, c], axis=-1)

    def vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        return self.per_sample_vjp(theta, obs, cotangents).reshape(-1, 4).sum(axis=0)

    def config(self) -> dict[str, Any]:
        return {}


def one_unit_density(kwargs: Any, obs_dim: int, action_dim: int, learn_log_std: bool = False) -> PolicyDensity:
    if obs_dim != 1 or action_dim != 1 or set(kwargs) - {"log_std_init"}:
        raise ValueError(f"OneUnitPolicy is for scalar states and actions, without kwargs but log_std_init: {kwargs}")
    log_std = np.asarray(kwargs.get("log_std_init", PAPER_LOG_STD), dtype=np.float64)
    return GaussianDensity(OneUnitMap(), log_std, learn_log_std, "OneUnitPolicy")


class OneUnitPolicy(DensityPolicy):
    """The torch side: four scalar parameters, in the map's order."""

    policy_name = "OneUnitPolicy"

    def _build_output_map(self, n_outputs: int) -> OutputMap:
        return OneUnitMap()

    def _build_parameters(self) -> None:
        self.weights = nn.ParameterList([nn.Parameter(th.zeros(1, dtype=th.float64)) for _ in range(4)])

    def theta_parameters(self) -> list[nn.Parameter]:
        return list(self.weights)

    def _outputs(self, obs: th.Tensor) -> th.Tensor:
        w1, b1, w2, b2 = self.weights
        return w2 * th.tanh(w1 * obs + b1) + b2


@pytest.fixture(autouse=True, scope="module")
def registered() -> Any:
    register_policy_density("OneUnitPolicy", one_unit_density)
    yield
    del POLICY_DENSITIES["OneUnitPolicy"]


def sources(policy: str, policy_kwargs: dict[str, Any]) -> TrajectoryDataset:
    behaviours = [THETA + delta for delta in (0.05, -0.05)]
    tasks = [{"A": 0.95, "B": 1.05}, {"A": 1.05, "B": 0.95}]
    return collect_dataset(LQG, tasks, behaviours, 5, seed=3, policy=policy, policy_kwargs=policy_kwargs)


def run(policy: Any, estimator: str, policy_kwargs: dict[str, Any]) -> MISGPOMDP:
    name = policy if isinstance(policy, str) else "OneUnitPolicy"
    transfer = estimator not in ("GPOMDP", "REINFORCE")
    model = MISGPOMDP(
        policy,
        LQG,
        sources=sources(name, {k: v for k, v in policy_kwargs.items() if k == "net_arch"}) if transfer else None,
        estimator=estimator,
        learning_rate=1e-3,
        optimizer="adam",
        n_min=3,
        ess_min=6,
        batch_episodes=4,
        policy_kwargs={**policy_kwargs, "theta_init": THETA.tolist()},
        seed=1,
    )
    model.learn(total_timesteps=3 * 4 * 100)
    return model


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_a_custom_class_runs_as_the_built_in_one_with_the_same_density(estimator: str) -> None:
    custom = run(OneUnitPolicy, estimator, {})
    mlp = run("MlpPolicy", estimator, {"net_arch": [1], "ortho_init": False})
    assert custom.dataset().components[-1].policy == "OneUnitPolicy"
    assert np.array_equal(custom.dataset().lengths, mlp.dataset().lengths)
    np.testing.assert_allclose(custom.dataset().actions, mlp.dataset().actions, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(custom.get_policy_params(), mlp.get_policy_params(), rtol=1e-9, atol=1e-12)
    for dense in (True, False):
        custom.dense_scores = mlp.dense_scores = dense
        np.testing.assert_allclose(custom.estimate_gradient(), mlp.estimate_gradient(), rtol=1e-8, atol=1e-10)


def test_datasets_and_checkpoints_of_a_custom_class_round_trip(tmp_path: Path) -> None:
    model = run(OneUnitPolicy, "PDCV", {})
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    data = TrajectoryDataset.load(tmp_path / "data.npz")
    assert {c.policy for c in data.components} == {"OneUnitPolicy"}
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG, sources=data)
    assert isinstance(loaded.policy, OneUnitPolicy)
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
    np.testing.assert_allclose(loaded.estimate_gradient(), model.estimate_gradient(), rtol=1e-12)
    action, _ = loaded.predict(np.array([0.5], dtype=np.float32), deterministic=True)
    expected = OneUnitMap().outputs(model.get_policy_params(), np.array([[0.5]]))
    np.testing.assert_allclose(action, expected[0], rtol=1e-6)


def test_an_unregistered_custom_class_is_named_in_the_error() -> None:
    data = sources("OneUnitPolicy", {})
    del POLICY_DENSITIES["OneUnitPolicy"]
    try:
        with pytest.raises(ValueError, match="behaviour policy 'OneUnitPolicy' has no known density"):
            MISGPOMDP(OneUnitPolicy, LQG, sources=data, seed=0)
    finally:
        register_policy_density("OneUnitPolicy", one_unit_density)
