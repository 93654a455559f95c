"""
MISGPOMDP with estimated models end to end: every estimator with every model estimator, convergence to the
ideal-model estimates, an env whose density is hidden, envs without any density, save/load, bad input.
"""

import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import logsumexp

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.estimators import TRANSFER_ESTIMATORS
from sb3_mistransfer.experiments.scenarios import LQG_CANDIDATES
from sb3_mistransfer.models import GPTransitionModel, RKHSModelEstimator
from sb3_mistransfer.models.ideal import CancellingModelEstimator

LQG, CARTPOLE = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0"
GP_LQG = {"rho": 3.0, "lengthscales": [5.0, 5.0]}  # the LQG state change is of order 3 over states of order 10
MODEL_ESTIMATORS: dict[str, tuple[str, dict[str, Any], str]] = {
    "discrete": ("discrete", {"candidates": list(LQG_CANDIDATES)}, "known"),
    "gp": ("gp", GP_LQG, "known"),
    "rkhs": ("rkhs", GP_LQG, "known"),
    "gp-estimated-sources": ("gp", GP_LQG, "estimated"),
    "ideal-estimated-sources": ("ideal", {}, "estimated"),
}


class HiddenDensity(gym.Wrapper):
    """An env whose exact transition model is not exposed (as for any env without a known density)."""

    transition_model = None


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}], [[-0.2], [-0.4]], episodes_per_pair=10, seed=0)


@pytest.fixture(scope="module")
def lqg_history(lqg_sources: TrajectoryDataset) -> TrajectoryDataset:
    """Sources and 16 target batches of 5 episodes at theta = -0.3 (an ideal-model run that does not move)."""
    model = MISGPOMDP(
        LQG,
        sources=lqg_sources,
        estimator="PD-MIS",
        policy_kwargs={"theta_init": [-0.3]},
        learning_rate=0.0,
        adaptive_batch=False,
        batch_episodes=5,
        seed=0,
    )
    model.learn(16 * 5 * 20)
    return model.dataset()


def _learner(variant: str, estimator: str, sources: TrajectoryDataset, seed: int) -> MISGPOMDP:
    name, kwargs, source_models = MODEL_ESTIMATORS[variant]
    return MISGPOMDP(
        LQG,
        sources=sources,
        estimator=estimator,
        model_estimator=name,
        model_estimator_kwargs={**kwargs, "n_sim": 5} if name in ("discrete", "rkhs") else kwargs or None,
        source_models=source_models,
        n_min=3,
        ess_min=6,
        cv_folds=2,
        policy_kwargs={"theta_init": [-0.2]},
        seed=seed,
    )


# The MSE-aware estimator re-draws its simulations when it is rebuilt, so a refit is not expected to be identical.
DETERMINISTIC_FITS = [v for v in MODEL_ESTIMATORS if v != "rkhs"]


@pytest.mark.parametrize("estimator", TRANSFER_ESTIMATORS)
@pytest.mark.parametrize("variant", DETERMINISTIC_FITS)
def test_every_estimator_with_every_model_estimator_matches_a_fit_on_the_learned_data(
    estimator: str, variant: str, lqg_sources: TrajectoryDataset
) -> None:
    # After learn() updated the model estimator batch by batch, the estimate is the one of a learner built from
    # scratch on the same data: the incremental updates and cache columns lose nothing. With the discrete estimator
    # (the true model among its candidates) it is also exactly the ideal model's.
    model = _learner(variant, estimator, lqg_sources, seed=1)
    model.learn(120)
    assert model._n_updates >= 1
    fresh = _learner(variant, estimator, model.dataset(), seed=1)
    fresh.set_policy_params(model.get_policy_params())
    np.testing.assert_allclose(model.estimate_gradient(), fresh.estimate_gradient(), rtol=1e-9, atol=1e-12)
    if variant == "discrete":
        ideal = MISGPOMDP(LQG, sources=model.dataset(), estimator=estimator, cv_folds=2, seed=1)
        ideal.set_policy_params(model.get_policy_params())
        assert model.target_model_estimator.candidates[model.target_model_estimator.chosen] == {"A": 1.0, "B": 1.0}
        np.testing.assert_allclose(model.estimate_gradient(), ideal.estimate_gradient(), rtol=1e-9, atol=1e-12)


def _relative_errors(history: TrajectoryDataset, n_sources: int, batches: int, variant: tuple) -> tuple[float, float]:
    """
    Relative L1 errors of the per-decision weights and of the PD-MIS gradient against the ideal target model's.

    The reference uses the same source models as the variant: with estimated sources it is the ideal target model
    with the same estimated source models, whose own error comes from the source data and does not shrink as target
    data grow.
    """
    data = history.select_components(list(range(n_sources + batches)))
    theta = np.array([-0.35])
    name, kwargs, source_models = variant
    sources = {
        "sources": data,
        "estimator": "PD-MIS",
        "source_models": source_models,
        "source_model_kwargs": GP_LQG if source_models == "estimated" else None,
        "seed": 0,
    }
    ideal = MISGPOMDP(LQG, **sources)
    estimated = MISGPOMDP(LQG, model_estimator=name, model_estimator_kwargs=kwargs, **sources)
    family = ideal.policy.density_family()
    w_ideal = np.exp(ideal.trajectory_buffer.log_mis_weights(family, theta))
    w_est = np.exp(estimated.trajectory_buffer.log_mis_weights(family, theta))
    ideal.set_policy_params(theta)
    estimated.set_policy_params(theta)
    g_ideal, g_est = ideal.estimate_gradient(), estimated.estimate_gradient()
    return float(np.abs(w_est - w_ideal).sum() / w_ideal.sum()), float(np.abs(g_est - g_ideal).sum() / np.abs(g_ideal).sum())


def _nearby_task(offset: float, source_models: str) -> tuple[str, dict[str, Any], str]:
    """A variant whose target model is the exact model of the task ``A = 1 + offset`` (a single discrete candidate)."""
    return ("discrete", {"candidates": [{"A": 1.0 + offset, "B": 1.0}]}, source_models)


@pytest.mark.parametrize(
    "variant",
    [
        ("discrete", {"candidates": list(LQG_CANDIDATES)}, "known"),
        ("gp", {**GP_LQG, "max_gp_samples": 2000}, "known"),
        ("rkhs", {**GP_LQG, "max_gp_samples": 2000, "n_sim": 50, "max_points": 1000}, "known"),
        ("gp", {**GP_LQG, "max_gp_samples": 2000}, "estimated"),
    ],
    ids=["discrete", "gp", "rkhs", "gp-estimated-sources"],
)
def test_estimates_approach_the_ideal_ones_as_target_data_grow(
    variant: tuple, lqg_sources: TrajectoryDataset, lqg_history: TrajectoryDataset
) -> None:
    # max_gp_samples above the data size: with the paper's cap of the most recent transitions the GP stops covering
    # the states of older trajectories, and its error there stops shrinking (docs/model_estimators.md).
    errors = [_relative_errors(lqg_history, lqg_sources.n_components, k, variant) for k in (1, 4, 16)]
    weight_errors, gradient_errors = zip(*errors, strict=True)
    if variant[0] == "discrete":  # the posterior is on the true candidate after one batch: exactly the ideal weights
        np.testing.assert_allclose(weight_errors, 0.0, atol=1e-12)
        return
    # Converging: each refit on more target data is closer to the ideal weights, and after 16 batches the estimated
    # model is better than knowing the target's dynamics up to a small error: its weights are closer to the ideal
    # ones than those of the exact model of a task 2% away (A = 1.02), its gradient closer than that of a task 5% away.
    wrong_weights, _ = _relative_errors(lqg_history, lqg_sources.n_components, 16, _nearby_task(0.02, variant[2]))
    _, wrong_gradient = _relative_errors(lqg_history, lqg_sources.n_components, 16, _nearby_task(0.05, variant[2]))
    assert weight_errors[0] > weight_errors[1] > weight_errors[2]
    assert weight_errors[2] < wrong_weights, (weight_errors, wrong_weights)
    assert gradient_errors[2] < min(gradient_errors[0], wrong_gradient), (gradient_errors, wrong_gradient)


def test_an_env_with_a_hidden_density_gives_results_close_to_the_ideal_ones(
    lqg_sources: TrajectoryDataset, lqg_history: TrajectoryDataset
) -> None:
    hidden = HiddenDensity(gym.make(LQG))
    with pytest.raises(ValueError, match=r"model_estimator='ideal' needs the exact transition density.*'gp'.*'rkhs'"):
        MISGPOMDP(hidden, sources=lqg_sources)
    data = lqg_history.select_components(list(range(lqg_sources.n_components + 8)))  # sources and 8 target batches
    model = MISGPOMDP(
        hidden,
        sources=data,  # the target batches are recognised as the hidden env's own task
        estimator="PD-MIS",
        model_estimator="gp",
        model_estimator_kwargs={**GP_LQG, "max_gp_samples": 1000},
        seed=0,
    )
    assert model._target.model is None and model._target.key == MISGPOMDP(LQG)._target.key
    assert model.trajectory_buffer.task_of_rows().tolist().count(0) == 40
    ideal = MISGPOMDP(LQG, sources=data, estimator="PD-MIS", seed=0)
    nearby = MISGPOMDP(LQG, sources=data, estimator="PD-MIS", model_estimator="discrete", seed=0,
                       model_estimator_kwargs={"candidates": [{"A": 1.05, "B": 1.0}]})  # fmt: skip
    for learner in (model, ideal, nearby):
        learner.set_policy_params(np.array([-0.35]))
    g_hidden, g_ideal, g_nearby = model.estimate_gradient(), ideal.estimate_gradient(), nearby.estimate_gradient()
    # closer to the ideal estimate than the estimate with the exact model of a task 5% away (A = 1.05)
    assert abs(g_hidden[0] - g_ideal[0]) < abs(g_nearby[0] - g_ideal[0]), (g_hidden, g_ideal, g_nearby)
    model.learn(200)  # and it learns on the hidden-density env
    assert np.isfinite(model.get_policy_params()).all()


# -- envs without any density: task identity and sample reuse ---------------------------------------------------------


def test_sources_of_another_task_without_a_density_are_refused_naming_both_tasks() -> None:
    sources = collect_dataset("Pendulum-v1", [{"g": 10.0}], [[0.0, -1.0, -0.5]], episodes_per_pair=2, seed=0)
    target = gym.make("Pendulum-v1", g=2.0)
    with pytest.raises(ValueError, match=r"Pendulum-v1 \{'g': 2.0\}.*Pendulum-v1 \{'g': 10.0\}.*model_estimator='gp'"):
        MISGPOMDP(target, sources=sources)
    with pytest.raises(
        ValueError,
        match=r"source task Pendulum-v1 \{'g': 10.0\} differs from the target task "
        r"Pendulum-v1 \{'g': 2.0\}.*source_models='estimated'",
    ):
        MISGPOMDP(target, sources=sources, model_estimator="gp")


def test_same_task_sources_are_sample_reuse() -> None:
    sources = collect_dataset("Pendulum-v1", [{"g": 2.0}], [[0.0, -1.0, -0.5]], episodes_per_pair=3, seed=0)
    model = MISGPOMDP(
        gym.make("Pendulum-v1", g=2.0), sources=sources, estimator="PD-MIS", n_min=2, ess_min=2, learning_rate=0.0, seed=0
    )
    assert isinstance(model.target_model_estimator, CancellingModelEstimator)
    assert model.trajectory_buffer.task_of_rows().max() == 0  # the sources are the target's own task
    model.learn(800)  # two batches of two episodes
    # One task, no density: the dynamics cancel and the weights of the last update (at the unchanged theta) are the
    # balance heuristic of the behaviour policies alone, written out here.
    data = model.dataset()
    assert data.n_components >= 3
    sigma = np.sqrt(0.1)  # LinearPolicy's default std, sigma^2 = 0.1
    mask = np.arange(data.horizon)[None, :] < data.lengths[:, None]

    def log_policy(theta: np.ndarray) -> np.ndarray:
        residual = data.actions[..., 0] - data.observations @ np.asarray(theta, dtype=np.float64)
        step = -0.5 * (residual / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
        return np.cumsum(np.where(mask, step, 0.0), axis=1)

    sizes = np.bincount(data.component)
    behaviour = np.stack([log_policy(c.policy_params) + np.log(n) for c, n in zip(data.components, sizes, strict=True)])
    expected = np.exp(log_policy(model.get_policy_params()) + np.log(len(data)) - logsumexp(behaviour, axis=0))
    np.testing.assert_allclose(model.last_weights, expected, rtol=1e-9)


def test_transfer_on_a_noisy_pendulum_runs_end_to_end() -> None:
    from sb3_mistransfer.examples.noisy_pendulum import ENV_ID, SOURCE_GAINS

    sources = collect_dataset(ENV_ID, [{"g": 8.0}, {"g": 12.0}], SOURCE_GAINS[:2], episodes_per_pair=2, seed=0)
    model = MISGPOMDP(
        gym.make(ENV_ID),
        sources=sources,
        estimator="PD-MIS",
        model_estimator="gp",
        source_models="estimated",
        source_model_kwargs={"max_gp_samples": 300},
        optimizer="adam",
        learning_rate=0.05,
        n_min=3,
        ess_min=6,
        seed=0,
    )
    source_models = [t.model for t in model.trajectory_buffer.tasks[1:]]
    assert len(source_models) == 2 and all(isinstance(m, GPTransitionModel) for m in source_models)
    # Only the angular velocity is modelled (the angle follows from it); its noise is fitted, never read.
    assert all(m.likelihood.coordinates.tolist() == [2] for m in source_models)
    np.testing.assert_allclose([m.noise_std[0] for m in source_models], 0.05, rtol=0.2)
    model.learn(1200)
    assert model._n_updates >= 2 and np.isfinite(model.get_policy_params()).all()


# -- save / load, zoo-style configuration, seeding -------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["discrete", "gp", "rkhs"])
def test_save_load_keeps_the_configuration_and_refits_from_the_dataset(
    variant: str, lqg_sources: TrajectoryDataset, tmp_path: Path
) -> None:
    name, kwargs, _ = MODEL_ESTIMATORS[variant]
    kwargs = {**kwargs, "n_sim": 5} if name != "gp" else kwargs
    model = MISGPOMDP(LQG, sources=lqg_sources, model_estimator=name, model_estimator_kwargs=kwargs, n_min=3, seed=0)
    model.learn(200)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=gym.make(LQG), sources=TrajectoryDataset.load(tmp_path / "data.npz"))
    assert loaded.model_estimator == name and loaded.model_estimator_kwargs == kwargs
    before, after = model.target_model_estimator, loaded.target_model_estimator
    assert type(after) is type(before) and after.config() == before.config()
    buffer = loaded.trajectory_buffer
    rows = slice(0, 50)
    obs, act, nxt = buffer.observations[rows, 0], buffer.actions[rows, 0], buffer.next_observations[rows, 0]
    if variant == "discrete":
        np.testing.assert_allclose(after.posterior, before.posterior, atol=1e-12)
        assert after.chosen == before.chosen
    elif variant == "gp":  # refitted on the same most recent target transitions: the same model
        np.testing.assert_allclose(after.log_prob(obs, act, nxt), before.log_prob(obs, act, nxt), rtol=1e-9)
    else:  # the MSE-aware model is re-solved from fresh simulations: close, not identical
        assert np.all(np.isfinite(after.log_prob(obs, act, nxt)))
    loaded.learn(100, reset_num_timesteps=False)


@pytest.mark.parametrize("variant", ["discrete", "rkhs"])
def test_seeded_runs_with_simulations_are_reproducible(variant: str, lqg_sources: TrajectoryDataset) -> None:
    name, kwargs, _ = MODEL_ESTIMATORS[variant]

    def run() -> np.ndarray:
        model = MISGPOMDP(
            LQG, sources=lqg_sources, model_estimator=name, model_estimator_kwargs={**kwargs, "n_sim": 5}, n_min=3, seed=4
        )
        model.learn(200)
        return model.get_policy_params()

    np.testing.assert_array_equal(run(), run())


def test_rkhs_on_cartpole_runs() -> None:
    sources = collect_dataset(CARTPOLE, [{"masscart": 0.9}], [[0.05, 0.25, 1.5, 0.5]], episodes_per_pair=3, seed=0)
    model = MISGPOMDP(
        CARTPOLE,
        sources=sources,
        estimator="PD-MIS",
        model_estimator="rkhs",
        model_estimator_kwargs={"n_sim": 4, "coefficients": "rebalanced", "max_gp_samples": 100},
        learning_rate=1e-3,
        n_min=2,
        ess_min=4,
        seed=0,
    )
    model.learn(600)
    estimator = model.target_model_estimator
    assert isinstance(estimator, RKHSModelEstimator)
    # Only the velocities are modelled; the positions are simulated with the GP's noise-free prediction.
    assert estimator.likelihood.coordinates.tolist() == [1, 3]
    assert np.isfinite(model.estimate_gradient()).all()


# -- bad input: clear errors before any training --------------------------------------------------------------------

BAD_INPUT: list[tuple[dict[str, Any], type[Exception], str]] = [
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"max_gp_samples": 0}},
        ValueError,
        r"max_gp_samples must be a positive integer, got 0",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"max_gp_samples": 2.5}},
        ValueError,
        r"max_gp_samples must be a positive integer",
    ),
    (
        {"model_estimator": "rkhs", "model_estimator_kwargs": {"max_gp_samples": True}},
        ValueError,
        r"max_gp_samples must be a positive integer",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"kernel": "rbf"}},
        ValueError,
        r"model_estimator_kwargs of 'gp':.*'kernel'",
    ),
    (
        {"model_estimator": "rkhs", "model_estimator_kwargs": {"lambda": 1.0}},
        ValueError,
        r"model_estimator_kwargs of 'rkhs':.*'lambda'",
    ),
    ({"model_estimator": "gp", "model_estimator_kwargs": {"rho": -1.0}}, ValueError, r"rho must be a positive number"),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"noise_std": 0.0}},
        ValueError,
        r"noise_std must be a positive number",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"likelihood": "laplace"}},
        ValueError,
        r"unknown likelihood 'laplace'",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"fit_hyperparameters": "yes"}},
        ValueError,
        r"fit_hyperparameters must be",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"lengthscales": [1.0, 1.0, 1.0]}},
        ValueError,
        r"lengthscales has 3 values but the GP inputs",
    ),
    (
        {"model_estimator": "gp", "model_estimator_kwargs": {"stochastic_coordinates": [3]}},
        ValueError,
        r"stochastic_coordinates \(3,\) are not indices",
    ),
    ({"model_estimator": "gp", "model_estimator_kwargs": [1, 2]}, TypeError, r"model_estimator_kwargs must be a dict"),
    (
        {"model_estimator": "discrete", "model_estimator_kwargs": {"candidates": []}},
        ValueError,
        r"candidates must be a non-empty list",
    ),
    ({"source_models": "estimated", "source_model_kwargs": {"depth": 3}}, ValueError, r"source_model_kwargs: .*'depth'"),
    (
        {"source_models": "estimated", "source_model_kwargs": {"max_gp_samples": 0}},
        ValueError,
        r"max_gp_samples must be a positive",
    ),
    (
        {"source_model_kwargs": {"max_gp_samples": 10}},
        ValueError,
        r"source_model_kwargs is only used with source_models='estimated'",
    ),
]


@pytest.mark.parametrize(("kwargs", "error", "match"), BAD_INPUT, ids=[m for _, _, m in BAD_INPUT])
def test_bad_model_estimation_input(kwargs: dict[str, Any], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        MISGPOMDP(LQG, **kwargs)


def test_no_warning_for_a_clean_estimated_run(lqg_sources: TrajectoryDataset) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = MISGPOMDP(LQG, sources=lqg_sources, model_estimator="rkhs", model_estimator_kwargs={"n_sim": 5}, seed=0)
        model.learn(100)


def test_the_gp_trains_on_the_most_recent_target_transitions(lqg_sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(
        LQG, sources=lqg_sources, model_estimator="gp", model_estimator_kwargs={"max_gp_samples": 70}, n_min=3, seed=0
    )
    model.learn(300)
    buffer = model.trajectory_buffer
    rows = buffer.task_of_rows() == 0
    mask = buffer.mask[rows]
    recent = np.concatenate([buffer.observations[rows][mask], np.clip(buffer.actions[rows][mask], -8, 8)], axis=1)[-70:]
    np.testing.assert_array_equal(model.target_model_estimator.gp_model.gp.inputs, recent)


def test_bad_source_model_settings_fail_before_training(lqg_sources: TrajectoryDataset) -> None:
    with pytest.raises(ValueError, match=r"lengthscales has 3 values but the GP inputs \(observation, action\) have 2"):
        MISGPOMDP(LQG, sources=lqg_sources, source_models="estimated", source_model_kwargs={"lengthscales": [1.0, 2.0, 3.0]})
