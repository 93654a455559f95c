"""
Bad input to MISGPOMDP and its data: every public entry point fails with an error that names the problem, and
a failed call leaves the model and the files on disk as they were.
"""

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, Component, TrajectoryDataset, collect_dataset
from sb3_mistransfer.models.pseudo_likelihood import DeterministicDynamicsWarning

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
ARRAY_KEYS = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated", "component")
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    return collect_dataset(LQG, tasks=[{"A": 0.8, "B": 1.1}], policy_params=[[-0.1], [-0.3]], episodes_per_pair=3, seed=0)


@pytest.fixture(scope="module")
def cartpole_sources() -> TrajectoryDataset:
    return collect_dataset(
        CARTPOLE, tasks=[{"masscart": 0.8}], policy_params=[[0.0, 0.0, 0.0, 0.0]], episodes_per_pair=3, seed=0
    )


def arrays_of(dataset: TrajectoryDataset) -> dict[str, np.ndarray]:
    return {key: getattr(dataset, key).copy() for key in ARRAY_KEYS}


def rebuild(dataset: TrajectoryDataset, components: list[Component] | None = None, **changes: np.ndarray) -> TrajectoryDataset:
    """A dataset with some arrays or components replaced (validated by the constructor)."""
    arrays = arrays_of(dataset) | changes
    return TrajectoryDataset(**arrays, components=dataset.components if components is None else components)


def save_raw(path: Path, arrays: dict[str, np.ndarray], metadata: dict[str, Any]) -> Path:
    """Write an archive in the dataset format without going through TrajectoryDataset (no validation)."""
    np.savez_compressed(path, **arrays, metadata=np.array(json.dumps(metadata)))
    return path


def raw_contents(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as archive:
        contents = {key: archive[key] for key in archive.files}
    return {k: v for k, v in contents.items() if k != "metadata"}, json.loads(str(contents["metadata"]))


# -- configuration --------------------------------------------------------------------------------------------------

CONFIG_ERRORS: list[tuple[dict[str, Any], type[Exception], str]] = [
    ({"estimator": "NES"}, ValueError, r"unknown estimator 'NES'"),
    ({"estimator": 3}, TypeError, r"estimator must be a string"),
    ({"optimizer": "rmsprop"}, ValueError, r"unknown optimizer 'rmsprop'"),
    ({"optimizer": 3}, ValueError, r"unknown optimizer 3"),
    (
        {"optimizer": "adam", "policy_kwargs": {"optimizer_class": th.optim.SGD}},
        ValueError,
        r"optimizer='adam' conflicts with policy_kwargs\['optimizer_class'\]=SGD",
    ),
    ({"policy_kwargs": {"optimizer_class": "RMSprop"}}, TypeError, r"optimizer_class'\] must be a torch.optim.Optimizer"),
    ({"policy_kwargs": [("features", "identity")]}, TypeError, r"policy_kwargs must be a dict, got list"),
    ({"cv_fit": "bootstrap"}, ValueError, r"unknown cv_fit 'bootstrap'"),
    ({"cv_groups": "policy"}, ValueError, r"unknown cv_groups 'policy'"),
    ({"baseline": "mean"}, ValueError, r"unknown baseline 'mean'"),
    ({"n_min": 0}, ValueError, r"n_min must be a positive integer, got 0"),
    ({"n_min": -2}, ValueError, r"n_min must be a positive integer"),
    ({"n_min": 2.5}, ValueError, r"n_min must be a positive integer, got 2.5"),
    ({"n_min": True}, ValueError, r"n_min must be a positive integer, got True"),
    ({"ess_min": 0}, ValueError, r"ess_min must be a positive number, got 0"),
    ({"ess_min": -1.5}, ValueError, r"ess_min must be a positive number, got -1.5"),
    ({"ess_min": math.nan}, ValueError, r"ess_min must be a positive number, got nan"),
    ({"ess_min": math.inf}, ValueError, r"ess_min must be a positive number, got inf"),
    ({"ess_min": "20"}, ValueError, r"ess_min must be a positive number, got '20'"),
    ({"batch_episodes": 0, "estimator": "GPOMDP"}, ValueError, r"batch_episodes must be a positive integer"),
    ({"cv_folds": 0}, ValueError, r"cv_folds must be a positive integer"),
    ({"gamma": 1.5}, ValueError, r"gamma must be a number in \[0, 1\], got 1.5"),
    ({"gamma": math.nan}, ValueError, r"gamma must be a number in \[0, 1\], got nan"),
    ({"gamma": "0.9"}, ValueError, r"gamma must be a number in \[0, 1\], got '0.9'"),
    ({"model_estimator": "kernel-magic"}, ValueError, r"unknown model_estimator 'kernel-magic'"),
    ({"model_estimator": "kernel-magic", "estimator": "REINFORCE"}, ValueError, r"unknown model_estimator"),
    ({"model_estimator": 3}, TypeError, r"model_estimator must be a name or a ModelEstimator instance"),
    ({"source_models": "guessed"}, ValueError, r"unknown source_models 'guessed'"),
    ({"adaptive_batch": True, "estimator": "GPOMDP"}, ValueError, r"adaptive_batch=True needs importance weights"),
    ({"horizon": 30}, ValueError, r"horizon 30 exceeds the env's time limit 20"),
    ({"horizon": 0}, ValueError, r"horizon must be a positive integer, got 0"),
    ({"horizon": 12.5}, ValueError, r"horizon must be a positive integer, got 12.5"),
    ({"horizon": True}, ValueError, r"horizon must be a positive integer, got True"),
    # combinations that used to fail only some iterations later
    ({"n_min": 1}, ValueError, r"n_min=1 with estimator='PDCV' and cv_fit='crossfit'.*n_min >= 2 or cv_fit='insample'"),
    ({"n_min": 1, "estimator": "CV"}, ValueError, r"n_min=1 with estimator='CV' and cv_fit='crossfit'"),
    (
        {"adaptive_batch": False, "batch_episodes": 1},
        ValueError,
        r"batch_episodes=1 with estimator='PDCV' and cv_fit='crossfit'",
    ),
    ({"cv_folds": 1}, ValueError, r"cv_fit='crossfit' needs cv_folds >= 2, got cv_folds=1"),
    ({"n_min": 30, "max_batch_episodes": 20}, ValueError, r"n_min=30 exceeds max_batch_episodes=20"),
    ({"max_batch_episodes": 0}, ValueError, r"max_batch_episodes must be a positive integer, got 0"),
    ({"adaptive_batch": "yes"}, ValueError, r"adaptive_batch must be True, False or None, got 'yes'"),
    # non-finite or negative step sizes (a float or a schedule's initial value)
    ({"learning_rate": math.nan}, ValueError, r"learning_rate must be a finite number >= 0, got nan"),
    ({"learning_rate": math.inf}, ValueError, r"learning_rate must be a finite number >= 0, got inf"),
    ({"learning_rate": -1e-3}, ValueError, r"learning_rate must be a finite number >= 0, got -0.001"),
    ({"learning_rate": "1e-3"}, ValueError, r"learning_rate must be a finite number >= 0, got '1e-3'"),
    (
        {"learning_rate": lambda progress: math.nan},
        ValueError,
        r"learning_rate must be a finite number >= 0, got nan \(the schedule's value at progress_remaining=1\)",
    ),
    ({"policy_kwargs": {"theta_init": [0.1, 0.2]}}, ValueError, r"theta_init must hold 1 finite values"),
    ({"policy_kwargs": {"theta_init": [math.nan]}}, ValueError, r"theta_init must hold 1 finite values"),
    ({"policy_kwargs": {"features": "rbf"}}, ValueError, r"unknown features 'rbf'"),
    ({"policy_kwargs": {"features": "polynomial", "degree": 0}}, ValueError, r"polynomial features need an integer degree"),
    ({"policy_kwargs": {"scale": -1.0}}, ValueError, r"feature scale must be a positive finite number"),
    ({"policy_kwargs": {"log_std_init": math.nan}}, ValueError, r"log_std_init must be finite"),
    ({"policy_kwargs": {"colour": "red"}}, TypeError, r"colour"),
]


@pytest.mark.parametrize(("kwargs", "error", "match"), CONFIG_ERRORS, ids=[m for _, _, m in CONFIG_ERRORS])
def test_bad_configuration(kwargs: dict[str, Any], error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        MISGPOMDP(LQG, **kwargs)


def test_unknown_policy() -> None:
    with pytest.raises(ValueError, match=r"unknown policy 'CnnPolicy'; expected one of \['LinearPolicy', 'MlpPolicy'\]"):
        MISGPOMDP("CnnPolicy", LQG)


def test_no_environment() -> None:
    with pytest.raises(ValueError, match=r"needs an environment"):
        MISGPOMDP()
    with pytest.raises(ValueError, match=r"needs an environment"):
        MISGPOMDP("LinearPolicy")


def test_vec_normalize_is_refused() -> None:
    with pytest.raises(ValueError, match=r"VecNormalize"):
        MISGPOMDP(VecNormalize(DummyVecEnv([lambda: gym.make(LQG)])))


def test_policy_parameters_of_the_wrong_size() -> None:
    model = MISGPOMDP(LQG, seed=0)
    with pytest.raises(ValueError, match=r"expected 1 finite policy parameters, got 2"):
        model.set_policy_params([0.1, 0.2])
    with pytest.raises(ValueError, match=r"expected 1 finite policy parameters"):
        model.set_policy_params([math.inf])
    np.testing.assert_array_equal(model.get_policy_params(), [0.0])  # unchanged


# -- calls that need data or an env ---------------------------------------------------------------------------------


def test_estimates_need_data(tmp_path: Path) -> None:
    model = MISGPOMDP(LQG, seed=0)
    with pytest.raises(ValueError, match=r"no trajectories stored yet"):
        model.estimate_gradient()
    with pytest.raises(ValueError, match=r"no trajectories stored yet"):
        model.save_dataset(tmp_path / "data.npz")
    assert not (tmp_path / "data.npz").exists()
    assert model.effective_sample_size() == 0.0


def test_learn_without_env(tmp_path: Path) -> None:
    MISGPOMDP(LQG, seed=0).save(tmp_path / "agent.zip")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip")
    with pytest.raises(ValueError, match=r"set an environment"):
        loaded.learn(100)


def test_load_with_an_env_of_other_spaces(tmp_path: Path) -> None:
    MISGPOMDP(LQG, seed=0).save(tmp_path / "agent.zip")
    with pytest.raises(ValueError, match=r"[Oo]bservation spaces do not match"):
        MISGPOMDP.load(tmp_path / "agent.zip", env=gym.make(CARTPOLE))


# -- sources --------------------------------------------------------------------------------------------------------


def test_sources_of_another_space(cartpole_sources: TrajectoryDataset) -> None:
    # The spaces themselves are compared (before any model is fitted), both named in the message.
    with pytest.raises(ValueError, match=r"observation space Box.*\(4,\), float64\), the target's is Box.*\(1,\)"):
        MISGPOMDP(LQG, sources=cartpole_sources)


def test_sources_path_that_does_not_exist(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_dataset.npz"
    with pytest.raises(FileNotFoundError, match=r"no_such_dataset\.npz"):
        MISGPOMDP(LQG, sources=missing)
    with pytest.raises(FileNotFoundError, match=r"no_such_dataset\.npz"):
        MISGPOMDP(LQG, sources=str(missing))


@pytest.mark.parametrize(
    "sources", [[1, 2], {"observations": []}, np.zeros((2, 20, 1)), 3.0], ids=["list", "dict", "array", "float"]
)
def test_sources_that_are_not_a_dataset(sources: Any) -> None:
    with pytest.raises(TypeError, match=r"sources must be a TrajectoryDataset or a path to one, got"):
        MISGPOMDP(LQG, sources=sources)


def test_sources_file_that_is_not_a_dataset(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    with pytest.raises(ValueError, match=r"notes\.npz is not a readable TrajectoryDataset archive"):
        MISGPOMDP(LQG, sources=text)
    other = tmp_path / "other.npz"
    np.savez_compressed(other, x=np.zeros(3))
    with pytest.raises(ValueError, match=r"other\.npz is not a TrajectoryDataset archive: missing"):
        MISGPOMDP(LQG, sources=other)
    arrays, metadata = raw_contents(lqg_sources.save(tmp_path / "good.npz"))
    metadata["format"] = "something.else"
    with pytest.raises(ValueError, match=r"is not a TrajectoryDataset archive \(format 'something.else'\)"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "foreign.npz", arrays, metadata))


def test_sources_without_behaviour_parameters(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    arrays, metadata = raw_contents(lqg_sources.save(tmp_path / "good.npz"))
    without = {k: v for k, v in arrays.items() if k != "policy_param_offsets"}
    with pytest.raises(ValueError, match=r"missing policy_params arrays"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "no_offsets.npz", without, metadata))
    offsets = arrays["policy_param_offsets"].copy()
    offsets[2] = offsets[1]  # component 1 gets no parameters
    with pytest.raises(ValueError, match=r"corrupt behaviour parameters"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "empty_theta.npz", {**arrays, "policy_param_offsets": offsets}, metadata))
    # format 1 kept the parameters in the JSON records
    old = {**metadata, "format_version": 1, "components": [c.to_json() for c in lqg_sources.components]}
    del old["components"][1]["policy_params"]
    with pytest.raises(ValueError, match=r"component metadata lacks \['policy_params'\]"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "no_theta.npz", arrays, old))
    old["components"][1]["policy_params"] = None
    with pytest.raises(ValueError, match=r"behaviour policy parameters"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "null_theta.npz", arrays, old))
    with pytest.raises(ValueError, match=r"no behaviour policy parameters"):
        Component(env_id=LQG, task={}, policy="LinearPolicy", policy_kwargs={}, policy_params=None)  # type: ignore[arg-type]


def test_behaviour_parameters_of_the_wrong_size(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    wrong = dataclasses.replace(lqg_sources.components[0], policy_params=np.array([-0.1, 0.5]))
    components = [wrong, *lqg_sources.components[1:]]
    with pytest.raises(ValueError, match=r"behaviour parameters have 2 entries but policy LinearPolicy"):
        rebuild(lqg_sources, components)
    # A dataset whose metadata was changed after validation is caught by the buffer.
    tampered = lqg_sources.copy()
    tampered.components[0] = wrong
    with pytest.raises(ValueError, match=r"behaviour parameters have 2 entries, policy LinearPolicy .* expects 1"):
        MISGPOMDP(LQG, sources=tampered)
    # ... and one written to disk by hand by the loader.
    arrays, metadata = raw_contents(lqg_sources.save(tmp_path / "good.npz"))
    params = np.concatenate([[-0.1, 0.5], arrays["policy_params"][1:]])
    offsets = np.concatenate([[0], arrays["policy_param_offsets"][1:] + 1])
    with pytest.raises(ValueError, match=r"behaviour parameters have 2 entries"):
        MISGPOMDP(
            LQG,
            sources=save_raw(
                tmp_path / "wrong.npz", {**arrays, "policy_params": params, "policy_param_offsets": offsets}, metadata
            ),
        )
    with pytest.raises(ValueError, match=r"policy_params rows have 2 entries but LinearPolicy"):
        collect_dataset(LQG, tasks=[{}], policy_params=[[0.1, 0.2]], episodes_per_pair=1, seed=0)


def test_behaviour_policy_without_a_known_density(lqg_sources: TrajectoryDataset) -> None:
    unknown = dataclasses.replace(lqg_sources.components[0], policy="CnnPolicy")
    with pytest.raises(ValueError, match=r"behaviour policy 'CnnPolicy' has no known density"):
        rebuild(lqg_sources, [unknown, *lqg_sources.components[1:]])


def test_sources_collected_with_a_shorter_horizon() -> None:
    short = collect_dataset(
        LQG, tasks=[{"A": 0.8, "max_episode_steps": 10}], policy_params=[[-0.1]], episodes_per_pair=2, seed=0
    )
    with pytest.raises(ValueError, match=r"collected with horizon 10, shorter than the target horizon 20"):
        MISGPOMDP(LQG, sources=short)


def test_source_task_that_cannot_be_built(lqg_sources: TrajectoryDataset) -> None:
    tampered = lqg_sources.copy()
    tampered.components[0] = dataclasses.replace(tampered.components[0], env_id="mistransfer/NoSuchEnv-v0")
    with pytest.raises(ValueError, match=r"cannot build source task mistransfer/NoSuchEnv-v0"):
        MISGPOMDP(LQG, sources=tampered)


def test_source_task_without_a_density(cartpole_sources: TrajectoryDataset) -> None:
    tampered = cartpole_sources.copy()
    task = {**tampered.components[0].task, "noise_std": 0.0}
    tampered.components[0] = dataclasses.replace(tampered.components[0], task=task)
    with pytest.raises(ValueError, match=r"deterministic.*pseudo_likelihood_std"):
        MISGPOMDP(CARTPOLE, sources=tampered, pseudo_likelihood_std=None)
    # By default its transitions are weighted with the pseudo-likelihood, and the run says so.
    with pytest.warns(DeterministicDynamicsWarning, match="exact model of source task"):
        MISGPOMDP(CARTPOLE, sources=tampered)


@pytest.mark.parametrize("key", ["observations", "next_observations", "actions", "rewards"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values_in_a_dataset(tmp_path: Path, lqg_sources: TrajectoryDataset, key: str, value: float) -> None:
    arrays = arrays_of(lqg_sources)
    arrays[key][1, 3] = value
    with pytest.raises(ValueError, match=rf"{key} contain non-finite values \(first in trajectory 1\)"):
        rebuild(lqg_sources, **{key: arrays[key]})
    # written by hand, then loaded as sources
    good, metadata = raw_contents(lqg_sources.save(tmp_path / "good.npz"))
    with pytest.raises(ValueError, match=rf"{key} contain non-finite values"):
        MISGPOMDP(LQG, sources=save_raw(tmp_path / "bad.npz", {**good, **arrays}, metadata))
    # changed in place after validation: the buffer checks again
    tampered = lqg_sources.copy()
    getattr(tampered, key)[1, 3] = value
    with pytest.raises(ValueError, match=rf"{key} of source component 0 \({LQG} .*\) contain non-finite values"):
        MISGPOMDP(LQG, sources=tampered)


def test_non_finite_values_on_padded_steps_are_ignored(lqg_sources: TrajectoryDataset) -> None:
    arrays = arrays_of(lqg_sources)
    arrays["lengths"][0] = 15
    arrays["observations"][0, 17] = math.nan  # beyond the episode's end: padding, not data
    arrays["truncated"][0] = True
    dataset = rebuild(lqg_sources, **arrays)
    assert dataset.observations[0, 17, 0] == 0.0


def test_cartpole_trajectory_with_an_impossible_position(cartpole_sources: TrajectoryDataset) -> None:
    # Positions are a deterministic function of the previous state: a moved cart has zero density everywhere.
    tampered = cartpole_sources.copy()
    tampered.next_observations[2, 1, 0] += 0.05
    tampered.observations[2, 2, 0] += 0.05
    with pytest.raises(ValueError, match=r"trajectory 2 of component .* has zero density under its own behaviour policy"):
        MISGPOMDP(CARTPOLE, sources=tampered)


def test_minigolf_trajectory_rolling_backwards() -> None:
    sources = collect_dataset(
        MINIGOLF,
        tasks=[{"friction": 0.1}],
        policy_params=[[0.5, 1.0, 0.0, 0.0]],
        episodes_per_pair=3,
        seed=0,
        policy_kwargs=MINIGOLF_POLICY,
    )
    tampered = sources.copy()
    tampered.next_observations[1, 0, 0] = tampered.observations[1, 0, 0] + 1.0  # the ball cannot move away
    with pytest.raises(ValueError, match=r"trajectory 1 of component .* has zero density"):
        MISGPOMDP(MINIGOLF, sources=tampered, policy_kwargs=MINIGOLF_POLICY)


def test_refused_dataset_leaves_the_model_intact(lqg_sources: TrajectoryDataset, cartpole_sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=lqg_sources, n_min=3, ess_min=5, seed=0)
    model.learn(1)
    before = model.trajectory_buffer
    n, gradient = len(before), model.estimate_gradient()
    tampered = lqg_sources.copy()
    tampered.observations[0, 0, 0] = math.nan
    for bad in (cartpole_sources, tampered):
        with pytest.raises(ValueError):
            model.load_dataset(bad)
        assert model.trajectory_buffer is before
        assert len(model.trajectory_buffer) == n
        np.testing.assert_array_equal(model.estimate_gradient(), gradient)
    model.learn(1, reset_num_timesteps=False)  # still usable
    assert model.trajectory_buffer.n_components == lqg_sources.n_components + 2


def test_load_dataset_path_that_does_not_exist(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=lqg_sources, seed=0)
    with pytest.raises(FileNotFoundError, match=r"missing\.npz"):
        model.load_dataset(tmp_path / "missing.npz")
    assert len(model.trajectory_buffer) == lqg_sources.n_trajectories


# -- failing writes -------------------------------------------------------------------------------------------------


def _broken_writer(stream: Any, **arrays: Any) -> None:
    stream.write(b"PK\x03\x04 half an archive")
    raise OSError("disk full")


@pytest.mark.parametrize("estimator", ["PDCV", "GPOMDP"])
def test_failing_save_dataset_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, estimator: str) -> None:
    model = MISGPOMDP(LQG, estimator=estimator, batch_episodes=3, n_min=3, ess_min=3, seed=0)
    model.learn(1)
    path = tmp_path / "data.npz"
    monkeypatch.setattr(np, "savez_compressed", _broken_writer)
    with pytest.raises(OSError, match=r"disk full"):
        model.save_dataset(path)
    assert list(tmp_path.iterdir()) == []  # neither the file nor a temporary


def test_failing_save_dataset_keeps_an_existing_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = MISGPOMDP(LQG, n_min=3, ess_min=3, seed=0)
    model.learn(1)
    path = tmp_path / "data.npz"
    model.save_dataset(path)
    original = path.read_bytes()
    model.learn(1, reset_num_timesteps=False)  # the dataset to be written now differs
    monkeypatch.setattr(np, "savez_compressed", _broken_writer)
    with pytest.raises(OSError, match=r"disk full"):
        model.save_dataset(path)
    assert list(tmp_path.iterdir()) == [path]
    assert path.read_bytes() == original
    monkeypatch.undo()
    assert TrajectoryDataset.load(path).n_components == 1
