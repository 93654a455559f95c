"""
The control-variate fit of problems that share all design columns but one (PDCV: every coordinate of step t shares
the control variates of step t) equals the general fit of the full designs, degenerate designs included.
"""

import numpy as np
import pytest

from sb3_mistransfer.estimators.control_variates import fit_residual_means, fit_shared_design_residual_means

#: what makes a design degenerate (the general fit's minimum-norm solution and rank cutoff must be reproduced)
DEGENERACIES = ["none", "zero shared column", "zero own column", "own in the shared span", "collinear shared", "half zero"]


def problem(seed: int, degeneracy: str) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    n, batches, problems, k = 30, 3, 4, 3
    component = np.repeat(np.arange(3), [8, 10, 12])
    shared = rng.normal(size=(batches, n, k)) * np.exp(3 * rng.normal(size=(batches, 1, k)))  # scales far apart
    own = rng.normal(size=(batches, problems, n)) * np.exp(3 * rng.normal(size=(batches, problems, 1)))
    targets = own * rng.normal(size=(batches, 1, n)) + shared[:, None, :, 0] + rng.normal(size=(batches, problems, n))
    if degeneracy == "zero shared column":
        shared[:, :, 0] = 0.0
    elif degeneracy == "zero own column":
        own[:, 0] = 0.0
    elif degeneracy == "own in the shared span":
        own[:, 0] = 2.0 * shared[:, :, 0] - shared[:, :, 1]
    elif degeneracy == "collinear shared":
        shared[:, :, 1] = -3.0 * shared[:, :, 0]
    elif degeneracy == "half zero":
        own[:, :, : n // 2] = 0.0
    return targets, shared, own, component, np.bincount(component) / n


@pytest.mark.parametrize("fit", ["crossfit", "insample"])
@pytest.mark.parametrize("degeneracy", DEGENERACIES)
def test_the_shared_fit_equals_the_general_fit(degeneracy: str, fit: str) -> None:
    for seed in range(5):
        targets, shared, own, component, alpha = problem(seed, degeneracy)
        batches, problems, n = targets.shape
        full = np.concatenate(
            [np.broadcast_to(shared[:, None], (batches, problems, *shared.shape[1:])), own[..., None]], axis=3
        )
        general = fit_residual_means(targets.reshape(-1, n), full.reshape(batches * problems, n, -1), component, alpha, fit, 4)
        shared_fit = fit_shared_design_residual_means(targets, shared, own, component, alpha, fit, 4)
        np.testing.assert_allclose(
            shared_fit, general.reshape(batches, problems), rtol=1e-10, atol=1e-12 * np.abs(targets).max()
        )


def test_without_shared_columns_it_is_a_one_column_regression() -> None:
    targets, _, own, component, alpha = problem(0, "none")
    empty = np.zeros((targets.shape[0], targets.shape[2], 0))
    by_hand = targets - (np.sum(own * targets, axis=2) / np.sum(own * own, axis=2))[..., None] * own
    means = np.stack([by_hand[..., component == j].mean(axis=-1) for j in range(3)], axis=-1) @ alpha
    np.testing.assert_allclose(fit_shared_design_residual_means(targets, empty, own, component, alpha, "insample"), means)


def test_bad_fits_and_empty_data_are_refused() -> None:
    targets, shared, own, component, alpha = problem(0, "none")
    with pytest.raises(ValueError, match="unknown cv_fit"):
        fit_shared_design_residual_means(targets, shared, own, component, alpha, "bogus")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="zero trajectories"):
        fit_shared_design_residual_means(targets[..., :0], shared[:, :0], own[..., :0], component[:0], alpha)


@pytest.mark.parametrize("problems", [1, 2])
def test_few_problems_per_block_use_the_general_solver(problems: int) -> None:
    targets, shared, own, component, alpha = problem(3, "none")
    targets, own = targets[:, :problems], own[:, :problems]
    batches, _, n = targets.shape
    full = np.concatenate([np.broadcast_to(shared[:, None], (batches, problems, *shared.shape[1:])), own[..., None]], axis=3)
    general = fit_residual_means(targets.reshape(-1, n), full.reshape(batches * problems, n, -1), component, alpha)
    np.testing.assert_array_equal(
        fit_shared_design_residual_means(targets, shared, own, component, alpha), general.reshape(batches, -1)
    )
