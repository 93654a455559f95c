"""
Smoke-test sizes: the same scenario with tiny source datasets and cheap model estimators, to check in seconds that
every variant runs end to end (``run SCENARIO --smoke``). Its numbers mean nothing; its results folder is marked
as such and cannot be mixed with a full-size one.
"""

from dataclasses import replace
from typing import Any

from sb3_mistransfer.experiments.scenarios import Scenario, Variant
from sb3_mistransfer.experiments.sources import FixedTasks, GPOMDPIterates, SampledTasks, SourceRecipe

#: caps applied to model-estimator kwargs in smoke mode
SMOKE_MODEL_CAPS = {"n_sim": 2, "max_gp_samples": 50}


def smoke_recipe(recipe: SourceRecipe) -> SourceRecipe:
    """:return: the recipe with 2 tasks, 2 behaviour policies (the first and last) and 2 episodes per pair."""
    ends = (recipe.policy_params[0], recipe.policy_params[-1]) if hasattr(recipe, "policy_params") else ()
    if isinstance(recipe, SampledTasks):
        return replace(recipe, n_tasks=2, policy_params=ends, episodes_per_pair=2)
    if isinstance(recipe, FixedTasks):
        return replace(recipe, task_list=recipe.task_list[:2], policy_params=ends, episodes_per_pair=2)
    if isinstance(recipe, GPOMDPIterates):
        learner = {**recipe.learner, "batch_episodes": 2}
        return replace(recipe, n_tasks=2, n_policies=2, iterations=1, episodes_per_policy=2, learner=learner)
    raise TypeError(f"no smoke-test size for {type(recipe).__name__}")


def _smoke_variant(variant: Variant) -> Variant:
    kwargs = variant.params.get("model_estimator_kwargs")
    if not isinstance(kwargs, dict):
        return variant
    capped: dict[str, Any] = {k: min(v, SMOKE_MODEL_CAPS[k]) if k in SMOKE_MODEL_CAPS else v for k, v in kwargs.items()}
    return replace(variant, params={**variant.params, "model_estimator_kwargs": capped})


def smoke_scenario(scenario: Scenario) -> Scenario:
    """:return: ``scenario`` with smoke-test sources and model-estimator caps."""
    return replace(
        scenario,
        sources={key: smoke_recipe(recipe) for key, recipe in scenario.sources.items()},
        variants=tuple(_smoke_variant(v) for v in scenario.variants),
    )


__all__ = ["smoke_recipe", "smoke_scenario"]
