"""
Statistical properties of the algorithm's estimators on a small LQG transfer problem with an exact gradient.

Each replication draws fresh sources (two tasks that differ from the target in A and B, two behaviour gains that
differ from the current one) and a fresh target batch at the current gain, builds the learner's buffer and calls
``MISGPOMDP.estimate_gradient``. Tolerances are 4 standard errors of the replication mean (fixed seeds).
"""

import numpy as np
import pytest

from mis_gpomdp.unbiased_setup import Problem

N_REPS = 400
TRANSFER = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV"]


@pytest.fixture(scope="module")
def problem() -> Problem:
    return Problem()


@pytest.fixture(scope="module")
def transfer_gradients(problem: Problem) -> dict[str, np.ndarray]:
    return problem.gradients(TRANSFER, N_REPS, seed=0, cv_fit="crossfit", cv_groups="task")


def z_score(values: np.ndarray, exact: float) -> float:
    return float((values.mean() - exact) / (values.std(ddof=1) / np.sqrt(values.shape[0])))


@pytest.mark.parametrize("estimator", TRANSFER)
def test_transfer_estimators_are_unbiased(problem: Problem, transfer_gradients: dict[str, np.ndarray], estimator: str) -> None:
    z = z_score(transfer_gradients[estimator], problem.exact_gradient)
    assert abs(z) < 4.0, (
        f"{estimator}: mean {transfer_gradients[estimator].mean():.3f} vs exact {problem.exact_gradient:.3f} (z={z:.2f})"
    )


def test_per_component_control_variates_are_unbiased(problem: Problem) -> None:
    # The paper's literal choice: one control variate per component.
    gradients = problem.gradients(["CV", "PDCV"], N_REPS, seed=3, cv_fit="crossfit", cv_groups="component")
    for name, values in gradients.items():
        z = z_score(values, problem.exact_gradient)
        assert abs(z) < 4.0, f"{name} with per-component CVs: z={z:.2f}"


def test_insample_control_variates_are_biased_towards_zero(problem: Problem) -> None:
    # Why cross-fitting is the default: coefficients fitted on the averaged data shrink the estimate.
    gradients = problem.gradients(["CV", "PDCV"], N_REPS, seed=1, cv_fit="insample", cv_groups="task")
    problem.model.cv_fit = "crossfit"
    for name, values in gradients.items():
        z = z_score(values, problem.exact_gradient)
        assert z > 2.0, f"in-sample {name} should be visibly biased towards zero here (z={z:.2f})"


@pytest.mark.parametrize("estimator", ["GPOMDP", "REINFORCE"])
def test_on_policy_estimators_are_unbiased(problem: Problem, estimator: str) -> None:
    values = problem.on_policy_gradients(estimator, N_REPS, seed=2)
    z = z_score(values, problem.exact_gradient)
    assert abs(z) < 4.0, f"{estimator}: mean {values.mean():.3f} vs exact {problem.exact_gradient:.3f} (z={z:.2f})"


def paired_variance_gap(better: np.ndarray, worse: np.ndarray) -> tuple[float, float]:
    """Mean and standard error of ``(x - mean x)^2 - (y - mean y)^2`` over paired replications."""
    gap = (better - better.mean()) ** 2 - (worse - worse.mean()) ** 2
    return float(gap.mean()), float(gap.std(ddof=1) / np.sqrt(gap.shape[0]))


@pytest.mark.parametrize(("better", "worse"), [("CV", "MIS"), ("PD-MIS", "MIS"), ("PDCV", "PD-MIS"), ("MIS", "IS")])
def test_variance_ordering(transfer_gradients: dict[str, np.ndarray], better: str, worse: str) -> None:
    mean, se = paired_variance_gap(transfer_gradients[better], transfer_gradients[worse])
    assert mean + 3.0 * se < 0.0, f"Var[{better}] - Var[{worse}] = {mean:.2f} +- {se:.2f} is not clearly negative"
