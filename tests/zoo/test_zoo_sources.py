"""The ``sources:`` hyperparameter (validation, resolution, caching) and the shipped zoo configs, in-process.

``sb3_mistransfer.zoo.sources`` does not import ``rl_zoo3``, so these tests run in the pytest process.
"""

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from zoo_testing import CONFIG_DIR

import envs  # noqa: F401
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.zoo import sources as zoo_sources
from sb3_mistransfer.zoo.sources import (
    CACHE_ENV_VAR,
    SourcesSpecError,
    default_cache_dir,
    load_sources,
    parse_kwargs_string,
    parse_sources,
    plan_inline,
)

LQG, CARTPOLE, MINIGOLF = "mistransfer/LQG1D-v0", "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"
_DROP = object()  # small_spec(key=_DROP) removes the key


def small_spec(**changes: Any) -> dict[str, Any]:
    spec: dict[str, Any] = {
        "sampler": {"A": [0.6, 1.4], "B": [0.8, 1.2]},
        "n_tasks": 2,
        "seed": 0,
        "policy_params": [[-0.1], [-0.3]],
        "episodes_per_pair": 2,
    }
    spec.update(changes)
    return {k: v for k, v in spec.items() if v is not _DROP}


@pytest.fixture(autouse=True)
def cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv(CACHE_ENV_VAR, str(folder))
    return folder


@pytest.fixture
def no_collection(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("collect_dataset must not be called")

    monkeypatch.setattr(zoo_sources, "collect_dataset", refuse)


BROKEN: dict[str, tuple[Any, str]] = {
    "unknown-key": (small_spec(n_task=3), "sources.n_task: unknown key (did you mean 'n_tasks'?)"),
    "missing-policy-params": (small_spec(policy_params=_DROP), "sources.policy_params: missing"),
    "missing-episodes": (small_spec(episodes_per_pair=_DROP), "sources.episodes_per_pair: missing"),
    "missing-path": ("does/not/exist.npz", "sources: dataset file 'does/not/exist.npz' does not exist"),
    "tasks-and-sampler": (small_spec(tasks=[{"A": 1.0}]), "sources: give exactly one of 'tasks'"),
    "no-tasks": (small_spec(sampler=_DROP, n_tasks=_DROP), "sources: give exactly one of 'tasks'"),
    "sampler-without-n_tasks": (small_spec(n_tasks=_DROP), "sources.n_tasks: missing"),
    "n_tasks-with-tasks": (small_spec(sampler=_DROP, tasks=[{"A": 1.0}]), "sources.n_tasks: only used with 'sampler'"),
    "reversed-range": (small_spec(sampler={"A": [1.4, 0.6]}), "sources.sampler.A: low 1.4 is larger than high 0.6"),
    "range-not-a-pair": (small_spec(sampler={"A": 0.6}), "sources.sampler.A: expected [low, high]"),
    "unknown-sampled-kwarg": (small_spec(sampler={"C": [0.0, 1.0]}), "unexpected keyword argument 'C'"),
    "unknown-task-kwarg": (
        small_spec(sampler=_DROP, n_tasks=_DROP, tasks=[{"A": 0.9}, {"masscart": 1.0}]),
        "sources.tasks[1]: mistransfer/LQG1D-v0 does not accept",
    ),
    "invalid-task-value": (
        small_spec(sampler=_DROP, n_tasks=_DROP, tasks=[{"noise_std": -1.0}]),
        "sources.tasks[0]: invalid task",
    ),
    "clash-with-task_kwargs": (small_spec(task_kwargs={"A": 1.0}), "sources.sampler.A: also set in sources.task_kwargs"),
    "row-length": (small_spec(policy_params=[[-0.1, 0.2]]), "sources.policy_params[0]: has 2 entries but LinearPolicy"),
    "non-finite-param": (
        small_spec(policy_params=[[-0.1], [float("nan")]]),
        "sources.policy_params[1]: expected a finite number",
    ),
    "empty-params": (small_spec(policy_params=[]), "sources.policy_params: expected a non-empty list"),
    "zero-episodes": (small_spec(episodes_per_pair=0), "sources.episodes_per_pair: expected a positive integer"),
    "bool-episodes": (small_spec(episodes_per_pair=True), "sources.episodes_per_pair: expected a positive integer"),
    "bad-env-id": (small_spec(env_id="mistransfer/LQG-v0"), "sources.env_id: 'mistransfer/LQG-v0' is not a registered"),
    "bad-policy": (small_spec(policy="CnnPolicy"), "sources.policy: behaviour policy 'CnnPolicy' has no known density"),
    "bad-policy-kwargs": (small_spec(policy_kwargs="dict(features='poly')"), "sources.policy_kwargs: unknown features 'poly'"),
    "unparsable-policy-kwargs": (
        small_spec(policy_kwargs="dict(features=__import__('os'))"),
        "sources.policy_kwargs: cannot parse",
    ),
    "negative-seed": (small_spec(seed=-1), "sources.seed: expected a non-negative integer or null"),
    "cache-not-bool": (small_spec(cache="yes"), "sources.cache: expected true or false"),
    "not-a-spec": (3, "sources: expected a dataset path, an inline spec"),
    "empty-list": ([], "sources: empty list"),
    "bad-second-entry": ([small_spec(), small_spec(n_task=1)], "sources[1].n_task: unknown key"),
}


@pytest.mark.parametrize("name", sorted(BROKEN))
@pytest.mark.usefixtures("no_collection")
def test_broken_spec_names_the_key(name: str) -> None:
    value, message = BROKEN[name]
    with pytest.raises(SourcesSpecError) as error:
        load_sources(value, LQG, run_seed=0)
    assert message in str(error.value)
    assert isinstance(error.value, ValueError)


def test_spec_is_built_once_then_loaded_from_cache(
    cache_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    first = load_sources(small_spec(), LQG)
    assert first is not None and first.n_trajectories == 2 * 2 * 2 and first.n_components == 4
    [npz] = cache_dir.glob("*.npz")
    assert npz.name.startswith("mistransfer-LQG1D-v0-")
    sidecar = json.loads(npz.with_suffix(".json").read_text())
    assert len(sidecar["tasks"]) == 2 and sidecar["episodes_per_pair"] == 2
    assert not list(cache_dir.glob(".*"))  # no temporary file left behind
    monkeypatch.setattr(zoo_sources, "collect_dataset", lambda *a, **k: pytest.fail("rebuilt instead of loading"))
    capsys.readouterr()
    second = load_sources(small_spec(), LQG)
    assert "from cache" in capsys.readouterr().out
    assert second is not None
    np.testing.assert_array_equal(first.observations, second.observations)
    np.testing.assert_array_equal(first.actions, second.actions)
    assert [c.task for c in first.components] == [c.task for c in second.components]


def test_corrupt_cache_file_is_rebuilt(cache_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = plan_inline(small_spec(), LQG)
    plan.cache_path.parent.mkdir(parents=True)
    plan.cache_path.write_bytes(b"not an archive")
    dataset = load_sources(small_spec(), LQG)
    assert dataset is not None and dataset.n_trajectories == 8
    assert "rebuilding" in capsys.readouterr().out
    assert zoo_sources.TrajectoryDataset.load(plan.cache_path).n_trajectories == 8


def test_cache_location_and_opt_out(tmp_path: Path, cache_dir: Path) -> None:
    assert default_cache_dir() == cache_dir
    own = tmp_path / "own"
    load_sources(small_spec(cache_dir=str(own)), LQG)
    assert len(list(own.glob("*.npz"))) == 1 and not cache_dir.exists()
    load_sources(small_spec(cache=False), LQG)
    assert not cache_dir.exists()


def test_default_cache_dir_without_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(CACHE_ENV_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "sb3_mistransfer" / "sources"


def test_cache_key_is_the_resolved_spec() -> None:
    base = plan_inline(small_spec(), LQG)
    # the same dataset written differently: explicit defaults, the flat form of one-parameter policies
    same = plan_inline(small_spec(policy_params=[-0.1, -0.3], policy_kwargs={"features": "identity", "bias": False}), LQG)
    assert same.key == base.key
    explicit_tasks = plan_inline(small_spec(sampler=_DROP, n_tasks=_DROP, tasks=base.tasks), LQG)
    assert explicit_tasks.key == base.key
    for changes in (
        {"seed": 1},
        {"episodes_per_pair": 3},
        {"n_tasks": 3},
        {"policy_params": [[-0.1]]},
        {"task_kwargs": {"noise_std": 0.2}},
        {"policy_kwargs": {"log_std_init": -1.0}},
    ):
        assert plan_inline(small_spec(**changes), LQG).key != base.key, changes


def test_sampler_draws_uniform_tasks_from_the_seed() -> None:
    plan = plan_inline(small_spec(n_tasks=50, task_kwargs={"noise_std": 0.2}), LQG)
    a = np.array([task["A"] for task in plan.tasks])
    b = np.array([task["B"] for task in plan.tasks])
    assert np.all((0.6 <= a) & (a <= 1.4)) and np.all((0.8 <= b) & (b <= 1.2))
    assert a.std() > 0.1 and all(task["noise_std"] == 0.2 for task in plan.tasks)
    assert plan_inline(small_spec(n_tasks=50), LQG).tasks[0]["A"] == plan.tasks[0]["A"]
    assert plan_inline(small_spec(n_tasks=50, seed=1), LQG).tasks[0]["A"] != plan.tasks[0]["A"]


def test_null_seed_is_the_run_seed() -> None:
    assert plan_inline(small_spec(seed=None), LQG, run_seed=7).seed == 7
    assert plan_inline(small_spec(seed=None), LQG, run_seed=7).key == plan_inline(small_spec(seed=7), LQG).key
    assert plan_inline(small_spec(seed=_DROP), LQG, run_seed=7).seed == 0
    with pytest.raises(SourcesSpecError, match=r"sources\.seed: null"):
        plan_inline(small_spec(seed=None), LQG)


def test_null_means_not_given() -> None:
    # what -params sources.sampler:None sources.n_tasks:None sources.tasks:"[...]" produces
    plan = plan_inline(small_spec(sampler=None, n_tasks=None, tasks=[{"A": 0.9}], policy_kwargs=None, cache_dir=None), LQG)
    assert (
        plan.tasks == [{"A": 0.9}]
        and plan.key == plan_inline(small_spec(sampler=_DROP, n_tasks=_DROP, tasks=[{"A": 0.9}]), LQG).key
    )


def test_behaviour_kwargs_default_to_the_algorithm_density() -> None:
    policy_kwargs = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True, "theta_init": [0.0] * 4}
    spec = {"tasks": [{}], "policy_params": [[0.1, 1.0, -1.0, 0.5]], "episodes_per_pair": 1}
    plan = plan_inline(spec, MINIGOLF, policy_kwargs=policy_kwargs)
    assert plan.policy_kwargs["features"] == "polynomial" and "theta_init" not in plan.policy_kwargs
    with pytest.raises(SourcesSpecError, match=r"sources\.policy_params\[0\]: has 4 entries"):
        plan_inline(spec, MINIGOLF)  # identity features on minigolf: one parameter
    dataset = load_sources(spec, MINIGOLF, policy_kwargs=policy_kwargs)
    assert dataset is not None and dataset.components[0].policy_kwargs["features"] == "polynomial"


def test_behaviours_inherit_only_the_kwargs_of_their_own_class() -> None:
    mlp_learner = {"net_arch": [4], "activation_fn": "relu", "log_std_init": -1.0, "theta_init": [0.0] * 13}
    linear = plan_inline(small_spec(), LQG, policy_kwargs=mlp_learner)  # linear behaviours of an MLP learner
    assert linear.policy == "LinearPolicy" and linear.policy_kwargs["log_std_init"] == -1.0
    assert "net_arch" not in linear.policy_kwargs and "activation_fn" not in linear.policy_kwargs
    network = plan_inline(small_spec(policy="MlpPolicy", policy_params=[[0.1] * 13]), LQG, policy_kwargs=mlp_learner)
    assert network.policy_kwargs["net_arch"] == [4] and network.policy_kwargs["activation_fn"] == "relu"
    with pytest.raises(SourcesSpecError, match=r"sources\.policy_params\[0\]: has 1 entries but MlpPolicy"):
        plan_inline(small_spec(policy="MlpPolicy"), LQG, policy_kwargs=mlp_learner)


def test_paths_and_lists_are_merged(tmp_path: Path) -> None:
    saved = collect_dataset(LQG, tasks=[{"A": 0.9}], policy_params=[[-0.2]], episodes_per_pair=3, seed=1)
    path = saved.save(tmp_path / "saved")
    for value in (str(path), str(tmp_path / "saved"), path):
        dataset = load_sources(value, LQG)
        assert dataset is not None and dataset.n_trajectories == 3
    merged = load_sources([str(path), small_spec()], LQG)
    assert merged is not None and merged.n_trajectories == 3 + 8 and merged.n_components == 1 + 4
    assert [where for where, _ in parse_sources([str(path), small_spec()], LQG)] == ["sources[0]", "sources[1]"]
    assert load_sources(None, LQG) is None
    (tmp_path / "garbage.npz").write_bytes(b"nope")
    with pytest.raises(SourcesSpecError, match=r"sources: cannot read dataset"):
        load_sources(str(tmp_path / "garbage.npz"), LQG)


@pytest.mark.usefixtures("no_collection")
def test_an_entry_is_never_built_before_all_are_validated() -> None:
    with pytest.raises(SourcesSpecError, match=r"sources\[1\]\.episodes_per_pair"):
        load_sources([small_spec(), small_spec(episodes_per_pair=-2)], LQG)


def test_parse_kwargs_string() -> None:
    assert parse_kwargs_string("dict(features='polynomial', degree=3, theta_init=[0.0, -1e-1])", "k") == {
        "features": "polynomial",
        "degree": 3,
        "theta_init": [0.0, -0.1],
    }
    assert parse_kwargs_string("{'bias': True}", "k") == {"bias": True}
    for bad in ("dict(a=b)", "[1, 2]", "dict(**x)", "dict(1)", "dict(a="):
        with pytest.raises(SourcesSpecError, match=r"^k: "):
            parse_kwargs_string(bad, "k")


# -- the shipped configs ---------------------------------------------------------------------------------------

#: Table 1 of the paper (Section 6, Appendix D): optimizer, step, batches, source sizes per env
PAPER = {
    LQG: {
        "optimizer": "sgd",
        "learning_rate": 1e-5,
        "n_min": 5,
        "ess_min": 20,
        "estimator": "PDCV",
        "tasks": 5,
        "policies": 8,
        "episodes": 20,
        "ranges": {"A": (0.6, 1.4), "B": (0.8, 1.2)},
    },
    CARTPOLE: {
        "optimizer": "sgd",
        "learning_rate": 1e-3,
        "n_min": 3,
        "ess_min": 20,
        "estimator": "PD-MIS",
        "tasks": 5,
        "policies": 10,
        "episodes": 10,
        "ranges": {"masscart": (0.8, 1.2), "length": (0.3, 0.7)},
    },
    MINIGOLF: {
        "optimizer": "adam",
        "learning_rate": 1e-2,
        "n_min": 5,
        "ess_min": 20,
        "estimator": "PDCV",
        "tasks": 5,
        "policies": 10,
        "episodes": 40,
        "ranges": {"putter_length": (0.7, 1.0), "friction": (0.065, 0.196), "hole_size": (0.10, 0.15)},
    },
}


def _config(algo: str) -> dict[str, Any]:
    with open(CONFIG_DIR / f"{algo}.yml") as stream:
        return yaml.safe_load(stream)


def _constructor_kwargs(entry: dict[str, Any]) -> dict[str, Any]:
    kwargs = {k: v for k, v in entry.items() if k not in ("n_timesteps", "sources")}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = parse_kwargs_string(kwargs["policy_kwargs"], "policy_kwargs")
    return kwargs


@pytest.mark.parametrize("env_id", sorted(PAPER))
def test_mis_gpomdp_config_matches_the_paper(env_id: str) -> None:
    entry, paper = _config("mis_gpomdp")[env_id], PAPER[env_id]
    for key in ("optimizer", "learning_rate", "n_min", "ess_min", "estimator"):
        assert entry[key] == paper[key], key
    assert entry["adaptive_batch"] is True and entry["model_estimator"] == "ideal"
    assert isinstance(entry["learning_rate"], float) and isinstance(entry["n_timesteps"], float | int)
    plan = plan_inline(entry["sources"], env_id, run_seed=0, policy_kwargs=entry.get("policy_kwargs"))
    assert (len(plan.tasks), len(plan.policy_params), plan.episodes_per_pair) == (
        paper["tasks"],
        paper["policies"],
        paper["episodes"],
    )
    for name, (low, high) in paper["ranges"].items():
        assert entry["sources"]["sampler"][name] == [low, high]
        assert all(low <= task[name] <= high for task in plan.tasks)
    assert entry["sources"]["seed"] is None  # tasks re-sampled in every run, as in the paper
    model = MISGPOMDP(env=gym.make(env_id), **_constructor_kwargs(entry))  # every key is a constructor argument
    if env_id == LQG:
        np.testing.assert_allclose(model.get_policy_params(), [-0.1])
        np.testing.assert_allclose(plan.policy_params, [[-0.1 * k] for k in range(1, 9)])
    if env_id == MINIGOLF:
        assert model.policy_kwargs == {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
        assert model.get_policy_params().shape == (4,)
    if env_id == CARTPOLE:
        assert model.get_policy_params().shape == (4,) and plan.policy_kwargs["bias"] is False


@pytest.mark.parametrize("env_id", sorted(PAPER))
def test_gpomdp_config_matches_the_paper(env_id: str) -> None:
    entry, transfer = _config("gpomdp")[env_id], _config("mis_gpomdp")[env_id]
    assert entry["estimator"] == "GPOMDP" and entry["batch_episodes"] == 10 and "sources" not in entry
    for key in ("optimizer", "learning_rate", "n_timesteps"):
        assert entry[key] == transfer[key], key
    model = MISGPOMDP(env=gym.make(env_id), **_constructor_kwargs(entry))
    reference = MISGPOMDP(env=gym.make(env_id), **_constructor_kwargs(transfer))
    np.testing.assert_array_equal(model.get_policy_params(), reference.get_policy_params())  # same theta_0
    assert model.policy_kwargs == reference.policy_kwargs
    assert not model.adaptive_batch
