"""The scenarios hold the paper's settings and, in every one, the fair controls."""

import pytest

from sb3_mistransfer.experiments.runs import exact_settings
from sb3_mistransfer.experiments.scenarios import (
    ADAM_STEP_SIZES,
    LQR_SOURCE_SETS,
    SCENARIOS,
    SGD_STEP_SIZES,
    Scenario,
    Variant,
)
from sb3_mistransfer.experiments.sources import FixedTasks

CURVES = sorted(name for name, s in SCENARIOS.items() if s.kind == "curves")


def _learners(scenario: Scenario) -> list[tuple[Variant, dict]]:
    return [(v, scenario.learner_params(v)) for v in scenario.variants if v.kind == "learner"]


def _steps_per_episode_batch(params: dict) -> int:
    """Episodes per gradient step of a learner once its ESS is met (n_min when adaptive)."""
    return int(params["n_min"] if params.get("adaptive_batch") else params["batch_episodes"])


@pytest.mark.parametrize("name", CURVES)
def test_every_scenario_has_the_fair_controls(name: str) -> None:
    scenario = SCENARIOS[name]
    learners = _learners(scenario)
    mis = [(v, p) for v, p in learners if p["estimator"] != "GPOMDP"]
    gpomdp_batches = {p["batch_episodes"] for v, p in learners if p["estimator"] == "GPOMDP"}
    # The paper's baseline and the one taking as many gradient steps per target episode as the MIS learners.
    assert 10 in gpomdp_batches
    assert {_steps_per_episode_batch(p) for _, p in mis} <= gpomdp_batches
    # Same step size and optimizer for every learner of the same target task.
    targets = {}
    for variant, params in learners:
        key = tuple(sorted(variant.env_kwargs.items()))
        targets.setdefault(key, set()).add((params["learning_rate"], params.get("optimizer", "sgd")))
    assert all(len(settings) == 1 for settings in targets.values()), targets
    # Sample reuse: a learner identical to a transfer learner but without the sources.
    with_sources = [(v, p) for v, p in mis if v.sources is not None]
    if with_sources:
        reuse = [p for v, p in mis if v.sources is None]
        assert any(p == q for _, p in with_sources for q in reuse)
    # LQR: exact-gradient ascent at the learners' step size, one step per n_min episodes.
    if scenario.env_id == "mistransfer/LQG1D-v0":
        exact = [v for v in scenario.variants if v.kind == "exact-gradient"]
        rate = next(iter(targets.values())).pop()[0]
        assert any(v.params["learning_rate"] == rate for v in exact)
        assert {v.params["episodes_per_step"] for v in exact} >= {_steps_per_episode_batch(p) for _, p in mis}
        assert exact_settings(scenario) == {"theta_init": -0.1, "policy_std": pytest.approx(0.1**0.5)}


def test_the_step_size_sweep_covers_every_estimator_at_every_step_size() -> None:
    scenario = SCENARIOS["lqr-step-sizes"]
    assert {1e-5, 3e-5, 1e-4, 3e-4} <= set(SGD_STEP_SIZES) and ADAM_STEP_SIZES
    points = {(v.group, v.params["optimizer"], v.params["learning_rate"]) for v in scenario.variants if v.kind == "learner"}
    groups = {group for group, _, _ in points}
    assert {"PDCV", "PD-MIS", "MIS", "CV", "PD-IS", "PDCV sample reuse", "GPOMDP (batch 10)", "GPOMDP (batch 5)"} == groups
    grid = {("sgd", lr) for lr in SGD_STEP_SIZES} | {("adam", lr) for lr in ADAM_STEP_SIZES}
    assert points == {(group, opt, lr) for group in groups for opt, lr in grid}
    exact = {(v.params["learning_rate"], v.params["episodes_per_step"]) for v in scenario.variants if v.kind != "learner"}
    assert exact == {(lr, n) for lr in SGD_STEP_SIZES for n in (5, 10)}


def test_the_paper_settings() -> None:
    transfer = SCENARIOS["lqr-transfer"].learner_params(SCENARIOS["lqr-transfer"].variant("pdcv"))
    assert (transfer["learning_rate"], transfer["n_min"], transfer["ess_min"], transfer["optimizer"]) == (1e-5, 5, 20, "sgd")
    reuse = SCENARIOS["lqr-sample-reuse"].learner_params(SCENARIOS["lqr-sample-reuse"].variant("pdcv-sr"))
    assert (reuse["learning_rate"], reuse["adaptive_batch"], reuse["batch_episodes"]) == (8e-6, False, 10)
    cartpole = SCENARIOS["cartpole-models"].learner_params(SCENARIOS["cartpole-models"].variant("pd-mis-ideal"))
    assert (cartpole["estimator"], cartpole["learning_rate"], cartpole["n_min"]) == ("PD-MIS", 1e-3, 3)
    minigolf = SCENARIOS["minigolf-models"].learner_params(SCENARIOS["minigolf-models"].variant("pdcv-ideal"))
    assert (minigolf["optimizer"], minigolf["learning_rate"], minigolf["n_min"]) == ("adam", 1e-2, 5)
    assert minigolf["policy_kwargs"] == {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
    distance = SCENARIOS["lqr-source-distance"]
    for name, pairs in LQR_SOURCE_SETS.items():
        recipe = distance.sources[name]
        assert isinstance(recipe, FixedTasks) and [(t["A"], t["B"]) for t in recipe.task_list] == list(pairs)
        assert len(recipe.policy_params) == 8 and recipe.episodes_per_pair == 20
    discrete = SCENARIOS["cartpole-models"].variant("pd-mis-discrete").params["model_estimator_kwargs"]
    assert discrete["candidates"][0] == {"masscart": 1.0, "length": 0.5} and len(discrete["candidates"]) == 8
    for scenario in SCENARIOS.values():
        assert scenario.seeds >= 10 and len({v.key for v in scenario.variants}) == len(scenario.variants)
