"""Source recipes of the scenarios and their disk cache."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_mistransfer.experiments.scenarios import (
    CARTPOLE_RANGES,
    CARTPOLE_SOURCE_LEARNER,
    MINIGOLF_POLICIES,
    SCENARIOS,
)
from sb3_mistransfer.experiments.sources import FixedTasks, GPOMDPIterates, SampledTasks, cache_path, load_or_build

REPO = Path(__file__).resolve().parents[2]
LQG = "mistransfer/LQG1D-v0"


def test_sampled_tasks_are_drawn_per_seed_within_their_ranges() -> None:
    recipe = SampledTasks(LQG, {"A": (0.6, 1.4), "B": (0.8, 1.2)}, 5, ((-0.1,), (-0.2,)), 2)
    tasks = recipe.tasks(7)
    assert tasks == recipe.tasks(7) and tasks != recipe.tasks(8) and len(tasks) == 5
    assert all(0.6 <= t["A"] <= 1.4 and 0.8 <= t["B"] <= 1.2 for t in tasks)
    dataset = recipe.build(7)
    assert dataset.n_components == 10 and dataset.n_trajectories == 20
    built = [(c.task["A"], c.task["B"], c.policy_params[0]) for c in dataset.components]
    assert built == [(t["A"], t["B"], g) for t in tasks for g in (-0.1, -0.2)]


def test_cache_is_keyed_by_recipe_and_seed_and_rebuilds_unreadable_files(tmp_path: Path) -> None:
    recipe = FixedTasks(LQG, ({"A": 0.9, "B": 1.0},), ((-0.3,),), 3)
    first, record = load_or_build(recipe, 0, tmp_path)
    assert not record["cached"] and Path(record["path"]).exists() and Path(record["path"]).with_suffix(".json").exists()
    again, record = load_or_build(recipe, 0, tmp_path)
    assert record["cached"]
    np.testing.assert_array_equal(again.observations, first.observations)
    other_seed = cache_path(recipe, 1, tmp_path)
    other_recipe = cache_path(FixedTasks(LQG, ({"A": 0.9, "B": 1.0},), ((-0.3,),), 4), 0, tmp_path)
    assert len({Path(record["path"]), other_seed, other_recipe}) == 3
    Path(record["path"]).write_bytes(b"not an npz archive")
    rebuilt, record = load_or_build(recipe, 0, tmp_path)
    assert not record["cached"]
    np.testing.assert_array_equal(rebuilt.observations, first.observations)  # same seed, same data
    assert list(tmp_path.glob("*.tmp")) == []  # atomic writes leave no temporary file behind


def test_gpomdp_iterates_are_the_learners_parameters_evenly_spaced() -> None:
    learner = {**CARTPOLE_SOURCE_LEARNER, "batch_episodes": 2}
    recipe = GPOMDPIterates("mistransfer/ContinuousCartPole-v0", CARTPOLE_RANGES, 2, 3, 2, 4, learner)
    dataset = recipe.build(5)
    tasks = recipe.tasks(5)
    assert dataset.n_components == 6 and np.all(dataset.component_sizes == 2)
    for k, task in enumerate(tasks):
        components = dataset.components[3 * k : 3 * k + 3]
        assert all(c.task["masscart"] == task["masscart"] and c.task["length"] == task["length"] for c in components)
        params = np.array([c.policy_params for c in components])
        np.testing.assert_array_equal(params[0], np.zeros(4))  # the learner's initial parameters
        assert np.all(np.abs(np.diff(params, axis=0)).sum(axis=1) > 0)  # steps 0, 2, 4: all different
    # The kept iterates are steps 0, 2 and 4 of the learner run with the seed the recipe derives for each task.
    children = np.random.SeedSequence(5).spawn(1 + 2 * 2)
    iterates = recipe.iterates(tasks[1], int(children[3].generate_state(1)[0] >> 1))
    np.testing.assert_array_equal(iterates, [c.policy_params for c in dataset.components[3:]])
    with pytest.raises(ValueError, match="at least n_policies - 1"):
        GPOMDPIterates("mistransfer/ContinuousCartPole-v0", CARTPOLE_RANGES, 2, 10, 2, 5, learner)


def test_minigolf_policies_are_the_zoo_configs_family() -> None:
    config = yaml.safe_load((REPO / "zoo_configs" / "mis_gpomdp.yml").read_text())
    zoo = config["mistransfer/Minigolf-v0"]["sources"]
    assert [tuple(p) for p in zoo["policy_params"]] == list(MINIGOLF_POLICIES)
    recipe = SCENARIOS["minigolf-models"].sources["fixed-policies"]
    assert isinstance(recipe, SampledTasks)
    assert dict(recipe.ranges) == {k: tuple(v) for k, v in zoo["sampler"].items()}
    assert recipe.episodes_per_pair == zoo["episodes_per_pair"] and recipe.n_tasks == zoo["n_tasks"]
