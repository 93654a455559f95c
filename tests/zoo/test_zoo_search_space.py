"""The ``-optimize`` search space samples only configurations that MISGPOMDP accepts (no rl_zoo3 in this process)."""

from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import optuna  # rl_zoo3's dependency: the test extra installs it
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.config import validate_hyperparameters
from sb3_mistransfer.zoo.search_space import SEARCH_SPACE, make_sampler, search_ranges

N_SEEDS = 60
#: (algo, configured hyperparameters): the shipped configs' estimators and the settings that restrict the space
CONFIGS: dict[str, tuple[str, dict[str, Any]]] = {
    "defaults": ("mis_gpomdp", {}),
    "pdcv-crossfit": ("mis_gpomdp", {"estimator": "PDCV", "cv_fit": "crossfit"}),
    "cv-crossfit": ("mis_gpomdp", {"estimator": "cv"}),
    "pdcv-insample": ("mis_gpomdp", {"estimator": "PDCV", "cv_fit": "insample"}),
    "pd-mis": ("mis_gpomdp", {"estimator": "PD-MIS"}),
    "is": ("mis_gpomdp", {"estimator": "IS"}),
    "pdcv-fixed-batch": ("mis_gpomdp", {"estimator": "PDCV", "adaptive_batch": False}),
    "pdcv-capped": ("mis_gpomdp", {"estimator": "PDCV", "max_trajectories": 12, "max_batch_episodes": 6}),
    "mis-capped": ("mis_gpomdp", {"estimator": "MIS", "max_trajectories": 7}),
    "gpomdp": ("gpomdp", {"estimator": "GPOMDP"}),
    "gpomdp-default": ("gpomdp", {}),
    "reinforce-capped": ("gpomdp", {"estimator": "REINFORCE", "max_trajectories": 8}),
}


@pytest.fixture(autouse=True)
def _quiet_optuna() -> Iterator[None]:
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # one "A new study created" line per study otherwise
    yield
    optuna.logging.set_verbosity(verbosity)


def _samples(algo: str, config: dict[str, Any], sampler_class: type) -> list[dict[str, Any]]:
    sample = make_sampler(algo, config)
    samples = []
    for seed in range(N_SEEDS):
        study = optuna.create_study(sampler=sampler_class(seed=seed), direction="maximize")
        for _ in range(2):  # a trial after one result too: TPE's first trials are random, later ones are not
            trial = study.ask()
            samples.append(sample(trial, 1, 1, {}))
            study.tell(trial, 0.0)
    return samples


def _configured(algo: str, config: dict[str, Any]) -> dict[str, Any]:
    return {"estimator": "GPOMDP", **config} if algo == "gpomdp" else dict(config)


@pytest.mark.parametrize("sampler_class", [optuna.samplers.RandomSampler, optuna.samplers.TPESampler])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_sampled_configuration_passes_validation(name: str, sampler_class: type) -> None:
    algo, config = CONFIGS[name]
    for sampled in _samples(algo, config, sampler_class):
        model = MISGPOMDP("LinearPolicy", None, **_configured(algo, config), **sampled, _init_setup_model=False)
        validate_hyperparameters(model)  # what every MISGPOMDP runs at construction: raises on an invalid one


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_a_sampled_configuration_builds_a_model(name: str) -> None:
    algo, config = CONFIGS[name]
    sampled = _samples(algo, config, optuna.samplers.RandomSampler)[0]
    MISGPOMDP("LinearPolicy", gym.make("mistransfer/LQG1D-v0"), **_configured(algo, config), **sampled)


def test_the_space_is_narrowed_only_as_far_as_validation_needs() -> None:
    adaptive = ("defaults", "pdcv-crossfit", "cv-crossfit", "pdcv-insample", "pd-mis", "is", "pdcv-capped", "mis-capped")
    n_min = {name: [s["n_min"] for s in _samples(*CONFIGS[name], optuna.samplers.RandomSampler)] for name in adaptive}
    assert min(n_min["pdcv-crossfit"]) == min(n_min["cv-crossfit"]) == min(n_min["defaults"]) == 2
    assert min(n_min["pdcv-insample"]) == min(n_min["pd-mis"]) == min(n_min["is"]) == 1
    assert max(n_min["pdcv-crossfit"]) == 10
    assert max(n_min["pdcv-capped"]) == 6  # max_batch_episodes
    assert max(n_min["mis-capped"]) == 7  # max_trajectories
    capped = _samples(*CONFIGS["mis-capped"], optuna.samplers.RandomSampler)
    assert max(s["ess_min"] for s in capped) <= 7.0
    reinforce = _samples(*CONFIGS["reinforce-capped"], optuna.samplers.RandomSampler)
    assert {s["batch_episodes"] for s in reinforce} == set(range(2, 9))


def test_each_run_samples_what_it_uses() -> None:
    assert set(search_ranges("mis_gpomdp", {})) == {"learning_rate", "n_min", "ess_min", "offline_steps"}
    fixed = {"learning_rate", "batch_episodes", "offline_steps"}
    assert set(search_ranges("mis_gpomdp", {"adaptive_batch": False})) == fixed
    assert set(search_ranges("gpomdp", {})) == {"learning_rate", "batch_episodes"}  # each batch used once
    assert set(search_ranges("gpomdp", {"estimator": "REINFORCE"})) == {"learning_rate", "batch_episodes"}
    assert set(SEARCH_SPACE) == {"learning_rate", "n_min", "ess_min", "batch_episodes", "offline_steps"}


def test_a_configuration_without_valid_values_fails_before_the_study() -> None:
    with pytest.raises(ValueError, match=r"no valid n_min in the search range \[1, 10\].*estimator='PDCV'.*\[2, 1\]"):
        make_sampler("mis_gpomdp", {"max_trajectories": 1})
