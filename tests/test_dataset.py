"""TrajectoryDataset / Component / collect_dataset: shapes, metadata, determinism, persistence, validation."""

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import FORMAT_NAME, Component, TrajectoryDataset, collect_dataset

LQG = "mistransfer/LQG1D-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
ARRAYS = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated", "component")
TASKS = [{"A": 0.8, "B": 1.1, "max_episode_steps": 6}, {"A": 1.2, "B": 0.9, "max_episode_steps": 6}]
PARAMS = [[-0.1], [-0.3], [-0.5]]


def component(theta: list[float] | None = None, **kwargs: Any) -> Component:
    fields: dict[str, Any] = {
        "env_id": LQG,
        "task": {"A": 1.0, "B": 1.0},
        "policy": "LinearPolicy",
        "policy_kwargs": {},
        "policy_params": np.array([-0.2] if theta is None else theta),
    }
    fields.update(kwargs)
    return Component(**fields)


def hand_dataset(
    sizes: tuple[int, ...] = (3, 2), horizon: int = 4, obs_dim: int = 1, seed: int = 0, lengths: list[int] | None = None
) -> TrajectoryDataset:
    """Random trajectories (variable lengths) in ``len(sizes)`` components; no env involved."""
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    lengths_array = np.array(lengths) if lengths is not None else rng.integers(1, horizon + 1, size=n)
    comps = [component([0.1 * j] * obs_dim, task={"A": 1.0 + 0.1 * j}) for j in range(len(sizes))]
    return TrajectoryDataset(
        rng.normal(size=(n, horizon, obs_dim)),
        rng.normal(size=(n, horizon, 1)),
        rng.normal(size=(n, horizon)),
        rng.normal(size=(n, horizon, obs_dim)),
        lengths_array,
        lengths_array < horizon,
        lengths_array == horizon,
        np.repeat(np.arange(len(sizes)), sizes),
        comps,
    )


def assert_same(a: TrajectoryDataset, b: TrajectoryDataset) -> None:
    for key in ARRAYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        np.testing.assert_array_equal(x, y, err_msg=key)
    assert [c.to_json() for c in a.components] == [c.to_json() for c in b.components]


@pytest.fixture(scope="module")
def lqg_dataset() -> TrajectoryDataset:
    return collect_dataset(LQG, tasks=TASKS, policy_params=PARAMS, episodes_per_pair=4, seed=3)


# -- collect_dataset ------------------------------------------------------------------------------------------


def test_collect_dataset_shapes_and_metadata(lqg_dataset: TrajectoryDataset) -> None:
    ds = lqg_dataset
    assert (ds.n_trajectories, ds.n_components, ds.horizon, ds.obs_dim, ds.action_dim) == (24, 6, 6, 1, 1)
    assert ds.observations.shape == ds.next_observations.shape == (24, 6, 1)
    assert ds.actions.shape == (24, 6, 1) and ds.rewards.shape == (24, 6)
    assert ds.observations.dtype == np.float64 and ds.lengths.dtype == np.int64
    np.testing.assert_array_equal(ds.component, np.repeat(np.arange(6), 4))
    np.testing.assert_array_equal(ds.component_sizes, [4] * 6)
    assert np.all(ds.lengths == 6) and np.all(ds.truncated) and not np.any(ds.terminated)
    for j, comp in enumerate(ds.components):
        task, theta = TASKS[j // 3], PARAMS[j % 3]  # task-major, then policies
        assert comp.env_id == LQG and comp.origin == "source" and comp.policy == "LinearPolicy"
        assert comp.task["A"] == task["A"] and comp.task["B"] == task["B"]
        assert "max_episode_steps" not in comp.task
        env = gym.make(LQG, A=task["A"], B=task["B"])
        assert comp.task == env.unwrapped.task  # the full parameter set of the task
        assert comp.info["max_episode_steps"] == 6
        np.testing.assert_array_equal(comp.policy_params, theta)
        assert comp.policy_kwargs["features"] == "identity"
        assert comp.policy_kwargs["log_std_init"] == pytest.approx(0.5 * np.log(0.1))
    summary = ds.summary()
    assert [row["episodes"] for row in summary] == [4] * 6
    assert summary[1]["mean_return"] == pytest.approx(ds.rewards[4:8].sum(axis=1).mean())


def test_collect_dataset_trajectories_are_consistent(lqg_dataset: TrajectoryDataset) -> None:
    ds = lqg_dataset
    # s_{t+1} is the next row's s_t, and the stored rewards are the task's reward function.
    np.testing.assert_array_equal(ds.next_observations[:, :-1], ds.observations[:, 1:])
    for j, comp in enumerate(ds.components):
        rows = ds.rows(j)
        env = gym.make(LQG, A=comp.task["A"], B=comp.task["B"])
        obs, act, nxt = (x[rows].reshape(-1, 1) for x in (ds.observations, ds.actions, ds.next_observations))
        np.testing.assert_allclose(env.unwrapped.reward_fn(obs, act, nxt), ds.rewards[rows].reshape(-1), rtol=1e-12)
        residual = nxt - comp.task["A"] * obs - comp.task["B"] * np.clip(act, -8, 8)
        assert np.abs(residual).max() < 6 * 0.3  # the model noise N(0, 0.3^2)


def test_collect_dataset_stores_unclipped_actions() -> None:
    ds = collect_dataset(LQG, tasks=[{"max_episode_steps": 3}], policy_params=[[-2.5]], episodes_per_pair=6, seed=0)
    assert np.abs(ds.actions).max() > 8.0  # the behaviour density is over the unclipped sample
    first = ds.observations[:, 0, 0]
    policy_noise = ds.actions[:, 0, 0] - (-2.5) * first
    assert np.abs(policy_noise).max() < 6 * np.sqrt(0.1)
    # the dynamics saw the clipped action: s' = clip(s + clip(a) + eps, +-10)
    inside = np.abs(ds.next_observations[:, 0, 0]) < 10.0
    residual = ds.next_observations[:, 0, 0] - first - np.clip(ds.actions[:, 0, 0], -8, 8)
    assert np.abs(residual[inside]).max() < 6 * 0.3


def test_collect_dataset_is_deterministic_by_seed() -> None:
    a = collect_dataset(LQG, tasks=TASKS, policy_params=PARAMS[:2], episodes_per_pair=2, seed=11)
    b = collect_dataset(LQG, tasks=TASKS, policy_params=PARAMS[:2], episodes_per_pair=2, seed=11)
    c = collect_dataset(LQG, tasks=TASKS, policy_params=PARAMS[:2], episodes_per_pair=2, seed=12)
    assert_same(a, b)
    assert not np.array_equal(a.observations, c.observations)
    assert not np.array_equal(a.actions, c.actions)


def test_collect_dataset_polynomial_policy_and_terminal_episodes() -> None:
    kwargs = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
    ds = collect_dataset(MINIGOLF, tasks=[{}], policy_params=[[0.5, 2.0, 0.5, 0.0]], episodes_per_pair=8, seed=1,
                         policy_kwargs=kwargs)  # fmt: skip
    assert ds.components[0].policy_kwargs == {**kwargs, "log_std_init": pytest.approx(0.5 * np.log(0.1))}
    assert ds.horizon == 20
    assert np.any(ds.lengths < 20)
    short = ds.lengths < 20
    assert np.all(ds.terminated[short])
    assert np.all(ds.terminated | ds.truncated)
    mask = ds.mask
    assert np.all(ds.observations[~mask] == 0.0) and np.all(ds.rewards[~mask] == 0.0)
    # a holed / lost shot ends the episode at x' <= 0, which is stored (not the reset state)
    last = ds.next_observations[np.arange(ds.n_trajectories), ds.lengths - 1, 0]
    assert np.all(last[ds.terminated] <= 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"tasks": {"A": 1.0}}, "tasks must be a non-empty list"),
        ({"tasks": []}, "tasks must be a non-empty list"),
        ({"tasks": [{"A": 1.0}, 3]}, r"tasks\[1\]"),
        ({"episodes_per_pair": 0}, "episodes_per_pair"),
        ({"episodes_per_pair": 2.5}, "episodes_per_pair"),
        ({"policy_params": [-0.1, -0.2]}, "list of parameter vectors"),
        ({"policy_params": [[-0.1, 0.3]]}, "2 entries"),
        ({"policy_params": [[np.nan]]}, "finite"),
        ({"policy_params": np.zeros((0, 1))}, "non-empty"),
        ({"policy": "CnnPolicy"}, "no known density"),
    ],
)
def test_collect_dataset_validation(kwargs: dict[str, Any], match: str) -> None:
    arguments: dict[str, Any] = {"tasks": [{"max_episode_steps": 2}], "policy_params": [[-0.1]], "episodes_per_pair": 1}
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=match):
        collect_dataset(LQG, seed=0, **arguments)


# -- persistence ----------------------------------------------------------------------------------------------


def test_save_load_round_trip_is_exact(tmp_path: Path, lqg_dataset: TrajectoryDataset) -> None:
    path = lqg_dataset.save(tmp_path / "sources.npz")
    assert path == tmp_path / "sources.npz" and path.exists()
    assert_same(TrajectoryDataset.load(path), lqg_dataset)
    # plain numpy, no pickle: every entry is an ordinary array; the metadata is a JSON string
    with np.load(path, allow_pickle=False) as archive:
        contents = {key: archive[key] for key in archive.files}
    assert set(contents) == {*ARRAYS, "policy_params", "policy_param_offsets", "metadata"}
    metadata = json.loads(str(contents["metadata"]))
    assert metadata["format"] == FORMAT_NAME and metadata["format_version"] == 2
    assert len(metadata["components"]) == lqg_dataset.n_components
    # behaviour parameters are arrays, not JSON lists
    assert all("policy_params" not in record for record in metadata["components"])
    expected = np.concatenate([c.policy_params for c in lqg_dataset.components])
    np.testing.assert_array_equal(contents["policy_params"], expected)
    np.testing.assert_array_equal(contents["policy_param_offsets"], np.arange(lqg_dataset.n_components + 1))
    assert all(contents[key].dtype != object for key in contents)


def _rewrite_archive(path: Path, change: Any) -> None:
    with np.load(path, allow_pickle=False) as archive:
        contents = {key: archive[key] for key in archive.files}
    change(contents)
    np.savez_compressed(path, **contents)


def test_format_1_archives_still_load(tmp_path: Path, lqg_dataset: TrajectoryDataset) -> None:
    path = lqg_dataset.save(tmp_path / "sources.npz")

    def to_format_1(contents: dict[str, np.ndarray]) -> None:
        metadata = json.loads(str(contents["metadata"]))
        metadata["format_version"] = 1
        metadata["components"] = [c.to_json() for c in lqg_dataset.components]
        contents["metadata"] = np.array(json.dumps(metadata))
        del contents["policy_params"], contents["policy_param_offsets"]

    _rewrite_archive(path, to_format_1)
    assert_same(TrajectoryDataset.load(path), lqg_dataset)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda c: c.pop("policy_param_offsets"), "missing policy_params arrays"),
        (lambda c: c.update(policy_param_offsets=c["policy_param_offsets"][:-1]), "corrupt behaviour parameters"),
        (lambda c: c.update(policy_params=c["policy_params"][:-1]), "corrupt behaviour parameters"),
        (lambda c: c.update(policy_param_offsets=c["policy_param_offsets"].astype(np.float64)), "corrupt behaviour"),
    ],
)
def test_corrupt_behaviour_parameters_are_refused(
    tmp_path: Path, lqg_dataset: TrajectoryDataset, change: Any, match: str
) -> None:
    path = lqg_dataset.save(tmp_path / "sources.npz")
    _rewrite_archive(path, change)
    with pytest.raises(ValueError, match=match):
        TrajectoryDataset.load(path)


def test_mlp_and_categorical_behaviours_round_trip(tmp_path: Path) -> None:
    mlp = {"net_arch": [8, 8], "activation_fn": "relu"}
    n_params = 4 * 8 + 8 + 8 * 8 + 8 + 8 + 1
    rng = np.random.default_rng(0)
    params = 0.3 * rng.standard_normal((2, n_params))
    gaussian = collect_dataset(
        "mistransfer/ContinuousCartPole-v0", [{}], params, 3, seed=0, policy="MlpPolicy", policy_kwargs=mlp
    )
    categorical = collect_dataset(
        "mistransfer/DiscreteCartPole-v0", [{}], 0.3 * rng.standard_normal((2, 4 * 8 + 8 + 8 * 8 + 8 + 2 * 8 + 2)), 3,
        seed=0, policy="MlpPolicy", policy_kwargs=mlp,
    )  # fmt: skip
    for ds in (gaussian, categorical):
        loaded = TrajectoryDataset.load(ds.save(tmp_path / "mlp.npz"))
        assert_same(loaded, ds)
        for a, b in zip(loaded.components, ds.components, strict=True):
            assert a.policy == "MlpPolicy" and a.policy_kwargs == b.policy_kwargs
            np.testing.assert_array_equal(a.policy_params, b.policy_params)
    assert categorical.components[0].policy_kwargs["n_actions"] == 2
    assert set(np.unique(categorical.actions[categorical.mask])) <= {0.0, 1.0}
    np.testing.assert_array_equal(gaussian.components[1].policy_params, params[1])


def test_save_appends_suffix_and_round_trips_variable_lengths(tmp_path: Path) -> None:
    ds = hand_dataset(sizes=(3, 4, 2), horizon=5, seed=1)
    assert np.any(ds.lengths < 5)
    path = ds.save(tmp_path / "nested" / "data")
    assert path.name == "data.npz" and path.exists()
    assert_same(TrajectoryDataset.load(tmp_path / "nested" / "data"), ds)
    assert_same(TrajectoryDataset.load(str(path)), ds)


def _directory_listing(path: Path) -> list[str]:
    return sorted(os.listdir(path))


def test_failing_save_leaves_existing_file_intact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    old = hand_dataset(seed=2)
    path = old.save(tmp_path / "data.npz")
    before = path.read_bytes()

    def broken_writer(stream: Any, **arrays: Any) -> None:
        stream.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", broken_writer)
    with pytest.raises(OSError, match="disk full"):
        hand_dataset(seed=3).save(path)
    with pytest.raises(OSError, match="disk full"):
        hand_dataset(seed=3).save(tmp_path / "new.npz")
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert _directory_listing(tmp_path) == ["data.npz"]  # no temporary or partial file left
    assert_same(TrajectoryDataset.load(path), old)


def test_save_into_an_impossible_directory_fails_cleanly(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(OSError):
        hand_dataset().save(blocker / "data.npz")
    assert _directory_listing(tmp_path) == ["a_file"]


def _write_archive(path: Path, arrays: dict[str, Any]) -> Path:
    np.savez(path, **arrays)
    return path


def test_loading_corrupt_or_foreign_files_gives_clear_errors(tmp_path: Path) -> None:
    good = hand_dataset().save(tmp_path / "good.npz")
    raw = good.read_bytes()

    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive at all")
    with pytest.raises(ValueError, match="not a readable TrajectoryDataset"):
        TrajectoryDataset.load(garbage)

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="TrajectoryDataset"):
        TrajectoryDataset.load(truncated)

    foreign = _write_archive(tmp_path / "foreign.npz", {"x": np.arange(3)})
    with pytest.raises(ValueError, match="missing"):
        TrajectoryDataset.load(foreign)

    with np.load(good, allow_pickle=False) as archive:
        arrays = {key: archive[key] for key in archive.files}
    metadata = json.loads(str(arrays["metadata"]))

    def variant(name: str, **changes: Any) -> Path:
        return _write_archive(tmp_path / name, {**arrays, **changes})

    with pytest.raises(ValueError, match="corrupt metadata"):
        TrajectoryDataset.load(variant("bad_json.npz", metadata=np.array("{not json")))
    with pytest.raises(ValueError, match="format"):
        TrajectoryDataset.load(variant("other_format.npz", metadata=np.array(json.dumps({**metadata, "format": "x"}))))
    with pytest.raises(ValueError, match="newer"):
        TrajectoryDataset.load(variant("future.npz", metadata=np.array(json.dumps({**metadata, "format_version": 99}))))
    with pytest.raises(ValueError, match="metadata"):
        TrajectoryDataset.load(variant("list.npz", metadata=np.array(json.dumps([1, 2]))))
    no_components = {key: value for key, value in metadata.items() if key != "components"}
    with pytest.raises(ValueError, match="components"):
        TrajectoryDataset.load(variant("no_components.npz", metadata=np.array(json.dumps(no_components))))
    # a format-1 record without its parameters
    without_theta = {**metadata, "format_version": 1}
    with pytest.raises(ValueError, match="policy_params"):
        TrajectoryDataset.load(variant("no_theta.npz", metadata=np.array(json.dumps(without_theta))))
    with pytest.raises(ValueError, match="shape"):
        TrajectoryDataset.load(variant("bad_shape.npz", lengths=arrays["lengths"][:-1]))
    with pytest.raises(ValueError):  # an object array cannot be read without pickle
        TrajectoryDataset.load(variant("pickled.npz", rewards=np.array([{"a": 1}], dtype=object)))
    with pytest.raises(FileNotFoundError):
        TrajectoryDataset.load(tmp_path / "missing.npz")
    assert zipfile.is_zipfile(good)


# -- transformations ------------------------------------------------------------------------------------------


def test_merge() -> None:
    a, b, c = hand_dataset((3, 2), horizon=4, seed=4), hand_dataset((1,), horizon=6, seed=5), hand_dataset((2, 2), seed=6)
    merged = a.merge(b, c)
    assert merged.n_trajectories == 10 and merged.n_components == 5 and merged.horizon == 6
    np.testing.assert_array_equal(merged.component, [0, 0, 0, 1, 1, 2, 3, 3, 4, 4])
    np.testing.assert_array_equal(merged.lengths, np.concatenate([a.lengths, b.lengths, c.lengths]))
    np.testing.assert_array_equal(merged.observations[:5, :4], a.observations)
    assert np.all(merged.observations[:5, 4:] == 0.0)
    np.testing.assert_array_equal(merged.rewards[5], b.rewards[0])
    assert [x.to_json() for x in merged.components] == [x.to_json() for x in a.components + b.components + c.components]
    assert_same(TrajectoryDataset.merge(a, b, c), merged)
    with pytest.raises(TypeError, match="TrajectoryDataset"):
        a.merge("not a dataset")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="different spaces"):
        a.merge(hand_dataset(obs_dim=2))


def test_select_components() -> None:
    ds = hand_dataset((3, 2, 4), horizon=5, seed=7)
    sub = ds.select_components([2, 0])
    assert sub.n_components == 2 and sub.n_trajectories == 7
    np.testing.assert_array_equal(sub.component, [0] * 4 + [1] * 3)
    rows = np.concatenate([ds.rows(2), ds.rows(0)])
    for key in ARRAYS[:-1]:
        np.testing.assert_array_equal(getattr(sub, key), getattr(ds, key)[rows])
    assert sub.components[0].to_json() == ds.components[2].to_json()
    assert_same(ds.select_components(range(3)), ds)


def test_with_horizon() -> None:
    ds = hand_dataset((3, 3), horizon=5, seed=8, lengths=[5, 3, 1, 4, 5, 2])
    same = ds.with_horizon(5)
    assert_same(same, ds)
    assert same.observations is not ds.observations
    longer = ds.with_horizon(8)
    assert longer.horizon == 8 and np.all(longer.observations[:, 5:] == 0.0)
    np.testing.assert_array_equal(longer.observations[:, :5], ds.observations)
    np.testing.assert_array_equal(longer.lengths, ds.lengths)
    shorter = ds.with_horizon(3)
    np.testing.assert_array_equal(shorter.lengths, [3, 3, 1, 3, 3, 2])
    cut = ds.lengths > 3
    np.testing.assert_array_equal(shorter.truncated, ds.truncated | cut)
    np.testing.assert_array_equal(shorter.terminated, ds.terminated & ~cut)
    np.testing.assert_array_equal(shorter.actions, ds.actions[:, :3])
    with pytest.raises(ValueError, match="horizon"):
        ds.with_horizon(0)


# -- validation -----------------------------------------------------------------------------------------------


def _arrays(ds: TrajectoryDataset) -> dict[str, np.ndarray]:
    return {key: getattr(ds, key).copy() for key in ARRAYS}


def test_padding_is_zeroed_and_non_finite_padding_is_allowed() -> None:
    ds = hand_dataset((2,), horizon=4, lengths=[2, 4])
    arrays = _arrays(ds)
    arrays["observations"][0, 3] = np.nan  # a padded step
    arrays["rewards"][0, 2] = np.inf
    clean = TrajectoryDataset(**arrays, components=ds.components)
    assert clean.observations[0, 3, 0] == 0.0 and clean.rewards[0, 2] == 0.0


@pytest.mark.parametrize(
    "key, index, match",
    [
        ("observations", (1, 0, 0), "observations contain non-finite values"),
        ("actions", (2, 0, 0), "actions contain non-finite values"),
        ("next_observations", (0, 0, 0), "next_observations contain non-finite values"),
        ("rewards", (3, 0), "rewards contain non-finite values"),
    ],
)
def test_non_finite_values_are_refused(key: str, index: tuple[int, ...], match: str) -> None:
    ds = hand_dataset()
    arrays = _arrays(ds)
    arrays[key][index] = np.nan
    with pytest.raises(ValueError, match=match):
        TrajectoryDataset(**arrays, components=ds.components)


def test_dataset_validation_names_the_problem() -> None:
    ds = hand_dataset((3, 2), horizon=4)
    arrays = _arrays(ds)
    with pytest.raises(ValueError, match="behaviour parameters have 2 entries"):
        TrajectoryDataset(**arrays, components=[ds.components[0], component([0.1, 0.2])])
    with pytest.raises(ValueError, match=r"episode lengths must lie in \[1, 4\]"):
        TrajectoryDataset(**{**arrays, "lengths": np.array([1, 2, 5, 1, 1])}, components=ds.components)
    with pytest.raises(ValueError, match=r"episode lengths"):
        TrajectoryDataset(**{**arrays, "lengths": np.array([0, 2, 3, 1, 1])}, components=ds.components)
    with pytest.raises(ValueError, match="rewards has shape"):
        TrajectoryDataset(**{**arrays, "rewards": arrays["rewards"][:, :3]}, components=ds.components)
    with pytest.raises(ValueError, match="no trajectories"):
        TrajectoryDataset(**arrays, components=[*ds.components, component()])
    with pytest.raises(ValueError, match="component indices"):
        TrajectoryDataset(**{**arrays, "component": np.array([0, 0, 0, 1, 2])}, components=ds.components)
    with pytest.raises(ValueError, match="no component metadata"):
        TrajectoryDataset(**arrays, components=[])
    with pytest.raises(TypeError, match="Component"):
        TrajectoryDataset(**arrays, components=[ds.components[0], {"env_id": LQG}])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="no known density"):
        TrajectoryDataset(**arrays, components=[ds.components[0], component(policy="CnnPolicy")])


def test_component_validation_names_the_problem() -> None:
    with pytest.raises(ValueError, match="policy_params is None"):
        component(policy_params=None)
    with pytest.raises(ValueError, match="non-empty finite vector"):
        component(policy_params=np.array([]))
    with pytest.raises(ValueError, match="non-empty finite vector"):
        component(policy_params=np.array([np.inf]))
    with pytest.raises(ValueError, match="origin"):
        component(origin="elsewhere")
    with pytest.raises(ValueError, match="env_id"):
        component(env_id="")
    with pytest.raises(ValueError, match="task"):
        component(task=[1.0])
    with pytest.raises(ValueError, match="JSON"):
        component(info={"bad": float("nan")})
    with pytest.raises(ValueError, match=r"lacks \['policy_params'\]"):
        Component.from_json({"env_id": LQG, "task": {}, "policy": "LinearPolicy"})
    comp = component(info={"seed": np.int64(3)}, task={"A": np.float64(0.5)})
    assert Component.from_json(json.loads(json.dumps(comp.to_json()))).to_json() == comp.to_json()
    assert comp.task_key == component(task={"A": 0.5}).task_key != component(task={"A": 0.6}).task_key
