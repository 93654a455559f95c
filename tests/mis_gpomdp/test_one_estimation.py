"""
One estimation per (buffer, theta): the trace of an iteration carries what the logger formats, the statistics are
computed only when they are logged, the estimators read only the steps that carry data, and the package's layers.
"""

import ast
import warnings
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3.common.logger import Logger

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.estimators import (
    CONTROL_VARIATE_ESTIMATORS,
    ESTIMATORS,
    NO_TRANSFER_ESTIMATORS,
    PER_DECISION_ESTIMATORS,
    TRANSFER_ESTIMATORS,
)
from sb3_mistransfer.estimators.table import estimator_spec, is_on_policy_estimator
from sb3_mistransfer.mis_gpomdp.estimation import StoredData

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
PACKAGE = Path(__file__).resolve().parents[2] / "sb3_mistransfer"


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}], [[-0.2], [-0.4]], episodes_per_pair=4, seed=1)


def test_the_table_gives_the_former_tuples() -> None:
    assert ESTIMATORS == ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")
    assert PER_DECISION_ESTIMATORS == ("PD-IS", "PD-MIS", "PDCV", "GPOMDP")
    assert TRANSFER_ESTIMATORS == ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV")
    assert NO_TRANSFER_ESTIMATORS == ("GPOMDP", "REINFORCE")
    assert CONTROL_VARIATE_ESTIMATORS == ("CV", "PDCV")
    assert [name for name in ESTIMATORS if estimator_spec(name).own_component] == ["IS", "PD-IS"]
    assert estimator_spec("pd_mis").name == "PD-MIS"
    assert [estimator_spec(name).min_batch_episodes("crossfit") for name in ("CV", "PDCV", "MIS")] == [2, 2, 1]
    assert is_on_policy_estimator("gpomdp") and not is_on_policy_estimator("PDCV") and not is_on_policy_estimator("")


@pytest.mark.parametrize("estimator", ["PDCV", "CV", "PD-MIS"])
def test_the_trace_holds_what_is_logged(sources: TrajectoryDataset, estimator: str) -> None:
    """Each step's return estimate is the estimator's at that step's parameters; none is computed unlogged."""
    settings = {"estimator": estimator, "n_min": 3, "ess_min": 4, "horizon": 8, "seed": 0, "offline_steps": 3}
    model = MISGPOMDP(LQG, sources=sources, optimizer="sgd", learning_rate=1e-5, **settings)
    model.set_logger(Logger(None, []))
    model.learn(2 * 3 * 8, log_interval=None)
    assert model.offline_trace is not None
    assert all(step.expected_return is None for step in model.offline_trace.steps)
    model.learn(2 * 3 * 8, log_interval=1, reset_num_timesteps=False)
    trace = model.offline_trace
    assert trace is not None and trace.steps and trace.final_theta is not None
    np.testing.assert_array_equal(trace.final_theta, model.get_policy_params())
    for step in trace.steps:
        model.set_policy_params(step.theta)
        assert step.expected_return == model.estimate_return()
        np.testing.assert_array_equal(step.gradient, model.estimate_gradient())
        assert step.ess == model.effective_sample_size()


@pytest.mark.parametrize("estimator", ["PDCV", "CV", "PD-MIS", "MIS", "GPOMDP", "REINFORCE"])
def test_the_steps_after_the_longest_episode_add_nothing(estimator: str) -> None:
    """Cart-pole episodes end early: estimates over the first ``steps`` columns equal those over the whole horizon."""
    theta = [0.0, 0.0, 0.5, 0.0]
    transfer = estimator not in NO_TRANSFER_ESTIMATORS
    source = collect_dataset(CARTPOLE, [{"masscart": 1.01, "length": 0.505, "max_episode_steps": 200}], [theta], 6, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = MISGPOMDP(
            CARTPOLE, sources=source if transfer else None, estimator=estimator, n_min=3, batch_episodes=4, horizon=200,
            seed=0, policy_kwargs={"theta_init": theta},
        )  # fmt: skip
        model.learn(3 * 200)
    buffer = model.trajectory_buffer
    family, params = model.policy.density_family(), model.get_policy_params()
    short = StoredData(model.estimator_settings, buffer)
    assert short.steps < buffer.horizon  # the episodes ended early
    full = StoredData(model.estimator_settings, buffer)
    full.steps = buffer.horizon
    np.testing.assert_allclose(short.at(family, params).gradient, full.at(family, params).gradient, rtol=1e-13)
    np.testing.assert_allclose(short.at(family, params).expected_return, full.at(family, params).expected_return, rtol=1e-13)


def test_no_module_under_common_imports_the_dataset_module() -> None:
    for path in sorted((PACKAGE / "common").glob("*.py")):
        tree = ast.parse(path.read_text())
        imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
        imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
        assert not any(name == "sb3_mistransfer.dataset" or name.startswith("envs") for name in imported), path.name


def test_no_helper_takes_the_learner() -> None:
    """Functions of the learner's helper modules take explicit inputs, not the learner (a shim for the former API aside)."""
    for name in ("resume", "offline", "config", "buffer_setup", "iteration_log", "estimation"):
        tree = ast.parse((PACKAGE / "mis_gpomdp" / f"{name}.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and node.name != "validate_hyperparameters":
                annotations = [ast.unparse(arg.annotation) for arg in node.args.args if arg.annotation is not None]
                assert not any("MISGPOMDP" in annotation for annotation in annotations), (name, node.name)
