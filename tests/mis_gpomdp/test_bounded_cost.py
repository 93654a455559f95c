"""
MISGPOMDP with a cap on the stored data (``max_trajectories`` / ``max_components``).

Without a reached cap a run is bit-for-bit the uncapped one; with it, the learner's buffer is exactly the buffer a
fresh learner builds from the kept data, every estimator agrees with it, GPOMDP (which uses the last batch only)
learns exactly as without a cap, the cap survives save/load and eviction is logged.
"""

import csv
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")
SETTINGS: dict[str, Any] = {
    "estimator": "PDCV", "optimizer": "sgd", "learning_rate": 1e-4, "n_min": 3, "ess_min": 8, "seed": 3,
}  # fmt: skip


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    """6 source components (2 tasks x 3 behaviour gains), 3 episodes each."""
    return collect_dataset(
        LQG, tasks=[{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}], policy_params=[[-0.2], [-0.3], [-0.5]],
        episodes_per_pair=3, seed=0,
    )  # fmt: skip


class Trace(BaseCallback):
    """Parameters and buffer sizes after every iteration."""

    def __init__(self) -> None:
        super().__init__()
        self.thetas: list[np.ndarray] = []
        self.sizes: list[tuple[int, int]] = []

    def _on_rollout_start(self) -> None:
        self.thetas.append(self.model.get_policy_params().copy())  # type: ignore[attr-defined]

    def _on_rollout_end(self) -> None:
        buffer = self.model.trajectory_buffer  # type: ignore[attr-defined]
        self.sizes.append((len(buffer), buffer.n_components))

    def _on_step(self) -> bool:
        return True


def run(sources: TrajectoryDataset | None, iterations: int = 12, **kwargs: Any) -> tuple[MISGPOMDP, Trace]:
    model = MISGPOMDP("LinearPolicy", LQG, sources=sources, **{**SETTINGS, **kwargs})
    trace = Trace()
    model.learn(total_timesteps=iterations * 3 * 20, callback=trace)
    return model, trace


@pytest.mark.parametrize("estimator", ["PDCV", "MIS", "GPOMDP"])
def test_a_cap_that_is_not_reached_changes_nothing(sources: TrajectoryDataset, estimator: str) -> None:
    plain, plain_trace = run(sources if estimator != "GPOMDP" else None, estimator=estimator)
    capped, capped_trace = run(
        sources if estimator != "GPOMDP" else None, estimator=estimator, max_trajectories=10_000, max_components=1_000
    )
    assert capped.trajectory_buffer.n_evicted_components == 0
    np.testing.assert_array_equal(np.array(capped_trace.thetas), np.array(plain_trace.thetas))
    np.testing.assert_array_equal(capped.get_policy_params(), plain.get_policy_params())
    assert capped_trace.sizes == plain_trace.sizes
    np.testing.assert_array_equal(capped.estimate_gradient(), plain.estimate_gradient())
    assert capped.effective_sample_size() == plain.effective_sample_size()


@pytest.mark.filterwarnings("ignore:the cap .* evicted")  # the smallest cap evicts sources at construction
@pytest.mark.parametrize(
    "cap", [{"max_components": 8}, {"max_trajectories": 30}, {"max_trajectories": 12, "max_components": 4}]
)
def test_a_capped_learner_equals_a_fresh_learner_on_the_kept_data(sources: TrajectoryDataset, cap: dict) -> None:
    model, trace = run(sources, iterations=15, **cap)
    buffer = model.trajectory_buffer
    assert buffer.n_evicted_components > 0
    for n, m in trace.sizes:
        assert n <= cap.get("max_trajectories", n) and m <= cap.get("max_components", m)
    fresh = MISGPOMDP("LinearPolicy", LQG, sources=model.dataset(), **SETTINGS)
    fresh.set_policy_params(model.get_policy_params())
    assert [c.meta.to_json() for c in fresh.trajectory_buffer.components] == [c.meta.to_json() for c in buffer.components]
    assert buffer.components[-1].meta.origin == "target"  # the current batch is kept
    for estimator in ESTIMATORS:
        model.estimator = fresh.estimator = estimator
        np.testing.assert_allclose(model.estimate_gradient(), fresh.estimate_gradient(), rtol=1e-9, err_msg=estimator)
        if estimator not in ("GPOMDP", "REINFORCE"):
            assert model.effective_sample_size() == pytest.approx(fresh.effective_sample_size(), rel=1e-9)
            assert model.next_batch_size() == fresh.next_batch_size()


def test_past_batches_go_before_the_sources(sources: TrajectoryDataset) -> None:
    model, _ = run(sources, iterations=10, max_components=sources.n_components + 2)
    origins = [c.meta.origin for c in model.trajectory_buffer.components]
    assert origins == ["source"] * sources.n_components + ["target"] * 2
    iterations = [c.meta.info["iteration"] for c in model.trajectory_buffer.components[-2:]]
    assert iterations == [model._n_updates - 2, model._n_updates - 1]  # the two most recent batches


def test_gpomdp_learns_exactly_as_without_a_cap() -> None:
    # GPOMDP uses the last batch only, so keeping one component bounds its memory without changing anything.
    plain, plain_trace = run(None, estimator="GPOMDP", batch_episodes=4)
    capped, capped_trace = run(None, estimator="GPOMDP", batch_episodes=4, max_components=1)
    assert capped.trajectory_buffer.n_components == 1 and len(capped.trajectory_buffer) == 4
    assert plain.trajectory_buffer.n_components == len(plain_trace.sizes) > 1
    np.testing.assert_array_equal(np.array(capped_trace.thetas), np.array(plain_trace.thetas))
    np.testing.assert_array_equal(capped.estimate_gradient(), plain.estimate_gradient())


def test_sample_reuse_on_a_terminating_env_with_a_cap() -> None:
    # Cart-pole episodes end early (padded rows): compaction must keep masks, lengths and frozen prefixes aligned.
    settings: dict[str, Any] = {"estimator": "PD-MIS", "learning_rate": 1e-3, "n_min": 3, "ess_min": 5, "seed": 1}
    model = MISGPOMDP("LinearPolicy", gym.make(CARTPOLE, max_episode_steps=40), max_components=3, **settings)
    model.learn(total_timesteps=10 * 3 * 40)
    buffer = model.trajectory_buffer
    assert buffer.n_components == 3 and buffer.n_evicted_components > 0 and np.any(buffer.lengths < 40)
    fresh = MISGPOMDP("LinearPolicy", gym.make(CARTPOLE, max_episode_steps=40), sources=model.dataset(), **settings)
    fresh.set_policy_params(model.get_policy_params())
    np.testing.assert_array_equal(fresh.trajectory_buffer.mask, buffer.mask)
    for estimator in ("PD-MIS", "PDCV", "GPOMDP"):
        model.estimator = fresh.estimator = estimator
        np.testing.assert_allclose(model.estimate_gradient(), fresh.estimate_gradient(), rtol=1e-9, err_msg=estimator)


def test_the_cap_is_saved_and_loaded(tmp_path: Path, sources: TrajectoryDataset) -> None:
    model, _ = run(sources, iterations=6, max_trajectories=25, max_components=9)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=gym.make(LQG), sources=TrajectoryDataset.load(tmp_path / "data.npz"))
    assert (loaded.max_trajectories, loaded.max_components) == (25, 9)
    buffer = loaded.trajectory_buffer
    assert (buffer.max_trajectories, buffer.max_components) == (25, 9)
    assert len(buffer) == len(model.trajectory_buffer) and buffer.n_components == model.trajectory_buffer.n_components
    np.testing.assert_allclose(loaded.estimate_gradient(), model.estimate_gradient(), rtol=1e-9)
    loaded.learn(3 * 20 * 3, reset_num_timesteps=False)
    assert len(loaded.trajectory_buffer) <= 25 and loaded.trajectory_buffer.n_components <= 9


def test_eviction_is_logged(tmp_path: Path, sources: TrajectoryDataset) -> None:
    paper_steps = {"optimizer": "sgd", "learning_rate": 1e-5}  # batches of n_min = 3 at these settings
    model = MISGPOMDP(
        "LinearPolicy", LQG, sources=sources, estimator="PDCV", n_min=3, ess_min=8, seed=0, max_components=7, **paper_steps
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(total_timesteps=5 * 3 * 20)
    with open(tmp_path / "progress.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    evicted = [int(float(row["train/n_evicted_components"])) for row in rows]
    assert evicted == [0, 1, 2, 3, 4][: len(rows)] and len(rows) >= 4  # one past batch per iteration after the first
    trajectories = [int(float(row["train/n_evicted"])) for row in rows]
    assert trajectories[-1] == model.trajectory_buffer.n_evicted_trajectories > 0
    assert all(int(float(row["train/n_components"])) == 7 for row in rows)
    plain = MISGPOMDP("LinearPolicy", LQG, sources=sources, n_min=3, ess_min=8, seed=0, **paper_steps)
    plain.set_logger(configure(str(tmp_path / "plain"), ["csv"]))
    plain.learn(total_timesteps=3 * 20)
    with open(tmp_path / "plain" / "progress.csv", newline="") as handle:
        assert "train/n_evicted" not in next(csv.DictReader(handle))  # without a cap, the logs are unchanged


def test_sources_beyond_the_cap_are_evicted_at_construction(sources: TrajectoryDataset) -> None:
    with pytest.warns(UserWarning, match="evicted 2 of 6 components"):
        model = MISGPOMDP("LinearPolicy", LQG, sources=sources, max_components=4, n_min=3, ess_min=3)
    kept = [c.meta.to_json() for c in model.trajectory_buffer.components]
    assert kept == [c.to_json() for c in sources.components[2:]]  # the oldest sources went first


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_trajectories": 0}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": 1.5}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": "100"}, "max_trajectories must be a positive integer"),
        ({"max_components": -1}, "max_components must be a positive integer"),
        ({"max_components": True}, "max_components must be a positive integer"),
        ({"max_trajectories": 19}, r"max_trajectories=19 is smaller than the largest batch .*ess_min=20"),
        ({"max_trajectories": 6, "n_min": 7, "ess_min": 3}, r"largest batch .*n_min=7.* = 7"),
        ({"estimator": "GPOMDP", "max_trajectories": 9}, r"largest batch .*batch_episodes=10"),
    ],
)
def test_bad_caps_are_refused(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MISGPOMDP("LinearPolicy", LQG, **kwargs)
