"""
SB3 contract of MISGPOMDP: call forms, callbacks, whole-episode batches, save/load, determinism, batch sizes and
logging. (Learning on cart-pole and minigolf is checked for results elsewhere: the gradient inside ``learn()``
against an independent reference in ``test_unbiased_capped``, exact continuation after ``load`` in ``test_resume``.)

Everything runs a few iterations on small budgets with fixed seeds.
"""

import csv
import math
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, LinearPolicy, TrajectoryDataset, collect_dataset
from sb3_mistransfer.mis_gpomdp import mis_gpomdp as mis_gpomdp_module
from sb3_mistransfer.mis_gpomdp.estimation import estimation_rows

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
LQG_T = 20
TRANSFER_ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV")


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    """4 source components (2 tasks x 2 behaviour gains), 3 episodes each."""
    return collect_dataset(
        LQG,
        tasks=[{"A": 0.8, "B": 1.1}, {"A": 1.2, "B": 0.9}],
        policy_params=[[-0.1], [-0.3]],
        episodes_per_pair=3,
        seed=0,
    )


@pytest.fixture(scope="module")
def cartpole_sources() -> TrajectoryDataset:
    """Cart-pole data from a lighter cart with a shorter pole (episodes terminate early)."""
    return collect_dataset(
        CARTPOLE,
        tasks=[{"masscart": 0.8, "length": 0.4}],
        policy_params=[[0.0, 0.0, 0.0, 0.0], [0.05, 0.1, 0.3, 0.1]],
        episodes_per_pair=3,
        seed=1,
    )


def lqg_model(sources: TrajectoryDataset | None = None, env: Any = LQG, **kwargs: Any) -> MISGPOMDP:
    params: dict[str, Any] = dict(estimator="PDCV", learning_rate=1e-5, n_min=3, ess_min=5, seed=0)
    params.update(kwargs)
    return MISGPOMDP("LinearPolicy", env, sources=sources, **params)


def run_iterations(model: MISGPOMDP, n: int, callback: BaseCallback | None = None) -> MISGPOMDP:
    """
    Exactly ``n`` iterations: a budget of 1 step always completes one whole batch and then stops (an adaptive batch
    is then capped by the budget: ``n_min`` episodes).
    """
    model.learn(1, callback=callback)
    for _ in range(n - 1):
        model.learn(1, callback=callback, reset_num_timesteps=False)
    assert model._n_updates >= n
    return model


class Recorder(BaseCallback):
    """Counts every callback event and records the model's state at the rollout boundaries."""

    def __init__(self, stop_after_calls: int | None = None) -> None:
        super().__init__()
        self.stop_after_calls = stop_after_calls
        self.steps = 0
        self.rollout_starts = 0
        self.rollout_ends = 0
        self.training_starts = 0
        self.training_ends = 0
        self.thetas: list[np.ndarray] = []  # theta at every rollout start (before the batch's update)
        self.iterations: list[dict[str, Any]] = []  # what train() is about to see, at every rollout end
        self.locals_keys: set[str] = set()
        self.step_shapes: list[tuple[Any, ...]] = []

    def _on_training_start(self) -> None:
        self.training_starts += 1

    def _on_training_end(self) -> None:
        self.training_ends += 1

    def _on_rollout_start(self) -> None:
        self.rollout_starts += 1
        self.thetas.append(self.model.get_policy_params())

    def _on_step(self) -> bool:
        self.steps += 1
        self.locals_keys |= set(self.locals)
        n_envs = self.model.n_envs
        new_obs, rewards, dones = self.locals["new_obs"], self.locals["rewards"], self.locals["dones"]
        infos, actions = self.locals["infos"], self.locals["actions"]
        assert np.asarray(new_obs).shape[0] == n_envs
        assert np.asarray(rewards).shape == (n_envs,)
        assert np.asarray(dones).shape == (n_envs,)
        assert len(infos) == n_envs
        assert np.asarray(actions).reshape(n_envs, -1).shape == (n_envs, self.model.action_space.shape[0])
        for done, info in zip(dones, infos, strict=True):
            assert ("terminal_observation" in info) == bool(done)
        return self.stop_after_calls is None or self.n_calls < self.stop_after_calls

    def _on_rollout_end(self) -> None:
        self.rollout_ends += 1
        model = self.model
        buffer = model.trajectory_buffer
        family, theta = model.policy.density_family(), model.get_policy_params()
        record: dict[str, Any] = {
            "theta": theta,
            "batch_episodes": model.batch_size_episodes,
            "n_trajectories": len(buffer),
            "n_components": buffer.n_components,
            "ess": model.effective_sample_size(),
            "grad_norm": float(np.linalg.norm(model.estimate_gradient())),
        }
        if model.estimator in ("MIS", "PD-MIS", "CV", "PDCV"):
            weights = np.exp(buffer.log_mis_weights(family, theta)[:, -1])
            record.update(
                weights_mean=weights.mean(), weights_max=weights.max(), weights_min=weights.min(), weights_var=weights.var()
            )
        self.iterations.append(record)


class EpisodeTracker(BaseCallback):
    """
    Follows every sub-env's episodes during a rollout (starting state, unclipped actions, length, termination) and
    checks, at its end, that the new component holds exactly the first ``q_i`` episodes of every sub-env ``i``,
    each whole, with balanced quotas (``max q_i - min q_i <= 1``, ``sum q_i = n_0``).
    """

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon
        self.batches: list[int] = []
        self.quotas: list[list[int]] = []

    def _on_rollout_start(self) -> None:
        n_envs = self.model.n_envs
        start = np.asarray(self.model._last_obs, dtype=np.float64).reshape(n_envs, -1)
        self.starts = [start[i].copy() for i in range(n_envs)]
        self.actions: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
        self.finished: list[list[tuple[Any, ...]]] = [[] for _ in range(n_envs)]

    def _on_step(self) -> bool:
        n_envs = self.model.n_envs
        new_obs = np.asarray(self.locals["new_obs"], dtype=np.float64).reshape(n_envs, -1)
        actions = np.asarray(self.locals["actions"], dtype=np.float64).reshape(n_envs, -1)  # as sampled (unclipped)
        for i, done in enumerate(self.locals["dones"]):
            self.actions[i].append(actions[i].copy())
            if done:
                terminated = not self.locals["infos"][i].get("TimeLimit.truncated", False)
                episode = (tuple(self.starts[i].tolist()), len(self.actions[i]), terminated)
                self.finished[i].append((*episode, np.concatenate(self.actions[i]).tolist()))
                self.starts[i], self.actions[i] = new_obs[i].copy(), []
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        n_envs, n_0 = model.n_envs, model.batch_size_episodes
        data = model.trajectory_buffer.to_dataset()
        rows = data.rows(data.n_components - 1)
        assert data.components[-1].origin == "target"
        assert rows.shape[0] == n_0, "the new component must hold exactly n_0 episodes"
        origin = {}  # episode -> (sub-env, index of the episode in that sub-env)
        for i in range(n_envs):
            for k, (start, length, terminated, actions) in enumerate(self.finished[i]):
                origin[(start, length, terminated, tuple(actions))] = (i, k)
        taken: list[list[int]] = [[] for _ in range(n_envs)]
        for r in rows:
            length = int(data.lengths[r])
            key = (
                tuple(data.observations[r, 0].tolist()),
                length,
                bool(data.terminated[r]),
                tuple(data.actions[r, :length].reshape(-1).tolist()),
            )
            assert key in origin, "a stored trajectory is not a whole episode of a sub-env (or its actions were clipped)"
            i, k = origin.pop(key)
            taken[i].append(k)
            assert data.terminated[r] or length == self.horizon, "an episode must end terminated or at the horizon"
            assert data.terminated[r] != data.truncated[r]
            # consecutive steps chain: s_{t+1} is the next observation of step t
            np.testing.assert_array_equal(data.observations[r, 1:length], data.next_observations[r, : length - 1])
        quotas = [len(t) for t in taken]
        for i in range(n_envs):
            assert sorted(taken[i]) == list(range(quotas[i])), f"sub-env {i}: not its first {quotas[i]} episodes"
        assert sum(quotas) == n_0
        assert max(quotas) - min(quotas) <= 1, f"unbalanced per-env quotas {quotas}"
        self.batches.append(n_0)
        self.quotas.append(quotas)


# -- call forms ---------------------------------------------------------------------------------------------------


def test_both_call_forms_build_the_same_model(lqg_sources: TrajectoryDataset) -> None:
    kwargs: dict[str, Any] = dict(sources=lqg_sources, estimator="PDCV", learning_rate=1e-5, n_min=3, ess_min=5, seed=0)
    sb3_form = MISGPOMDP("LinearPolicy", LQG, **kwargs)
    user_forms = [
        MISGPOMDP(LQG, **kwargs),
        MISGPOMDP(gym.make(LQG), **kwargs),
        MISGPOMDP(DummyVecEnv([lambda: gym.make(LQG)]), **kwargs),
        MISGPOMDP(env=LQG, **kwargs),
        MISGPOMDP(LinearPolicy, LQG, **kwargs),
    ]
    run_iterations(sb3_form, 2)
    for model in user_forms:
        assert model.policy_class is LinearPolicy
        assert isinstance(model.policy, LinearPolicy)
        assert model.observation_space == sb3_form.observation_space
        assert model.trajectory_buffer.n_components == lqg_sources.n_components
        run_iterations(model, 2)
        np.testing.assert_array_equal(model.get_policy_params(), sb3_form.get_policy_params())


def test_learn_returns_the_model_for_chaining() -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=3, seed=0).learn(total_timesteps=60)
    assert isinstance(model, MISGPOMDP)
    assert model._n_updates == 1
    assert model.num_timesteps == 60


def test_default_budget_matches_its_formula(lqg_sources: TrajectoryDataset) -> None:
    adaptive = lqg_model(lqg_sources, n_min=4)
    fixed = lqg_model(estimator="GPOMDP", batch_episodes=6)
    assert adaptive.default_total_timesteps() == mis_gpomdp_module.DEFAULT_ITERATIONS * 4 * LQG_T
    assert fixed.default_total_timesteps() == mis_gpomdp_module.DEFAULT_ITERATIONS * 6 * LQG_T


@pytest.mark.parametrize("estimator", ["GPOMDP", "PDCV"])
def test_learn_without_budget_runs_the_default(monkeypatch: pytest.MonkeyPatch, estimator: str) -> None:
    monkeypatch.setattr(mis_gpomdp_module, "DEFAULT_ITERATIONS", 3)
    model = lqg_model(estimator=estimator, batch_episodes=4, n_min=4, ess_min=4)
    default = model.default_total_timesteps()
    assert default == 3 * 4 * LQG_T
    assert model.learn() is model
    assert model.num_timesteps >= default
    # LQG episodes always last T steps and the first batch is n_min: at least one, at most 3 iterations
    assert 1 <= model._n_updates <= 3
    if estimator == "GPOMDP":  # fixed batches: exactly the 3 default iterations
        assert model.num_timesteps == default
        assert model._n_updates == 3


# -- callbacks ------------------------------------------------------------------------------------------------------


def test_eval_callback(tmp_path: Path) -> None:
    eval_env = Monitor(gym.make(LQG))
    callback = EvalCallback(
        eval_env, eval_freq=40, n_eval_episodes=2, log_path=str(tmp_path), best_model_save_path=str(tmp_path), verbose=0
    )
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, learning_rate=1e-4, seed=0)
    model.learn(200, callback=callback)
    assert callback.evaluations_timesteps == [40, 80, 120, 160, 200]
    results = np.load(tmp_path / "evaluations.npz")["results"]
    assert results.shape == (5, 2)
    assert np.all(np.isfinite(results))
    assert np.isfinite(callback.last_mean_reward)
    best = MISGPOMDP.load(tmp_path / "best_model.zip")
    assert np.all(np.isfinite(best.get_policy_params()))
    # Evaluation uses the eval env and the deterministic policy: training is not perturbed.
    reference = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, learning_rate=1e-4, seed=0).learn(200)
    np.testing.assert_array_equal(model.get_policy_params(), reference.get_policy_params())


def test_checkpoint_callback_files_load(tmp_path: Path) -> None:
    checkpoints = CheckpointCallback(save_freq=50, save_path=str(tmp_path), name_prefix="mis")
    recorder = Recorder()
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, learning_rate=1e-4, seed=0)
    model.learn(300, callback=CallbackList([checkpoints, recorder]))  # 3 iterations of 100 steps
    files = sorted(tmp_path.glob("mis_*_steps.zip"), key=lambda p: int(p.stem.split("_")[1]))
    assert [int(p.stem.split("_")[1]) for p in files] == [50, 100, 150, 200, 250, 300]
    assert len(recorder.thetas) == 3
    for path in files:
        steps = int(path.stem.split("_")[1])
        loaded = MISGPOMDP.load(path)
        assert loaded.num_timesteps == steps
        # saved during collection of iteration k (k = ceil(steps / 100)), i.e. before that iteration's update
        iteration = math.ceil(steps / 100) - 1
        np.testing.assert_array_equal(loaded.get_policy_params(), recorder.thetas[iteration])
        assert loaded._n_updates == iteration


def test_stop_training_on_max_episodes() -> None:
    stop = StopTrainingOnMaxEpisodes(max_episodes=12)
    recorder = Recorder()
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, seed=0)
    assert model.learn(10_000, callback=CallbackList([stop, recorder])) is model
    assert stop.n_episodes == 12
    assert model.num_timesteps == 12 * LQG_T
    assert model._n_updates == 2  # the third batch (episodes 11-15) was interrupted and discarded
    # Both finished batches are stored (one data path for every estimator); GPOMDP estimates from the last one.
    assert model.trajectory_buffer.component_sizes.tolist() == [5, 5]
    assert model.dataset_size() == 10
    assert recorder.rollout_starts == 3
    assert recorder.rollout_ends == 2
    assert recorder.training_ends == 1


@pytest.mark.parametrize("n_envs", [1, 2])
def test_step_callback_sees_every_env_step(lqg_sources: TrajectoryDataset, n_envs: int) -> None:
    env = make_vec_env(LQG, n_envs=n_envs, seed=0)
    model = lqg_model(lqg_sources, env=env)
    recorder = Recorder()
    model.learn(300, callback=recorder)
    assert model.n_envs == n_envs
    assert recorder.steps == recorder.n_calls
    assert recorder.steps * n_envs == model.num_timesteps
    assert recorder.training_starts == recorder.training_ends == 1
    assert recorder.rollout_starts == recorder.rollout_ends == model._n_updates >= 1
    assert {"new_obs", "rewards", "dones", "infos", "actions"} <= recorder.locals_keys


def test_callback_stopping_on_first_call_discards_the_batch(lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources)
    stopper = Recorder(stop_after_calls=1)
    assert model.learn(1_000, callback=stopper) is model
    assert stopper.n_calls == 1
    assert stopper.rollout_starts == 1
    assert stopper.rollout_ends == 0
    assert stopper.training_ends == 1
    assert model.num_timesteps == 1
    assert model._n_updates == 0
    assert model.trajectory_buffer.n_components == lqg_sources.n_components
    assert len(model.trajectory_buffer) == lqg_sources.n_trajectories
    np.testing.assert_array_equal(model.get_policy_params(), [0.0])
    # Training continues afterwards with fresh, whole episodes.
    tracker = EpisodeTracker(LQG_T)
    model.learn(1, callback=tracker, reset_num_timesteps=False)
    assert model._n_updates == 1
    assert model.trajectory_buffer.n_components == lqg_sources.n_components + 1
    assert tracker.batches == [model.batch_size_episodes]


def test_callback_stopping_mid_batch_then_resuming_starts_fresh_episodes(lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources, adaptive_batch=False, batch_episodes=5)
    model.learn(1_000, callback=Recorder(stop_after_calls=2 * LQG_T + 7))  # 2 whole episodes, then 7 steps
    assert model._n_updates == 0
    assert model.num_timesteps == 2 * LQG_T + 7
    assert model.trajectory_buffer.n_components == lqg_sources.n_components  # the 2 finished episodes are dropped too
    assert len(model.trajectory_buffer) == lqg_sources.n_trajectories
    tracker = EpisodeTracker(LQG_T)
    model.learn(1, callback=tracker, reset_num_timesteps=False)
    assert tracker.batches == [model.batch_size_episodes]
    assert np.all(model.trajectory_buffer.lengths[lqg_sources.n_trajectories :] == LQG_T)


class RaiseAfter(BaseCallback):
    """Raises (as a KeyboardInterrupt would) after ``n`` env steps."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def _on_step(self) -> bool:
        if self.n_calls >= self.n:
            raise RuntimeError("interrupted")
        return True


def test_an_exception_mid_batch_then_resuming_starts_fresh_episodes(lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources, adaptive_batch=False, batch_episodes=5)
    model.learn(1, callback=EpisodeTracker(LQG_T))  # one whole batch: the env then stands between episodes
    with pytest.raises(RuntimeError, match="interrupted"):
        model.learn(1_000, callback=RaiseAfter(LQG_T + 7), reset_num_timesteps=False)  # 1 episode, then 7 steps
    assert model._n_updates == 1
    assert len(model.trajectory_buffer) == lqg_sources.n_trajectories + 5
    tracker = EpisodeTracker(LQG_T)
    model.learn(1, callback=tracker, reset_num_timesteps=False)
    assert tracker.batches == [5]
    assert np.all(model.trajectory_buffer.lengths[lqg_sources.n_trajectories :] == LQG_T)


def test_stored_actions_are_the_unclipped_samples() -> None:
    # theta = -2 on states up to 10 asks for actions up to 20, beyond the action bound 8.
    model = MISGPOMDP(LQG, estimator="PD-MIS", policy_kwargs={"theta_init": [-2.0]}, n_min=4, ess_min=4, seed=0)
    tracker = EpisodeTracker(LQG_T)
    run_iterations(model, 1, callback=tracker)
    actions = model.trajectory_buffer.actions[model.trajectory_buffer.mask]
    assert np.abs(actions).max() > 8.0
    assert tracker.batches == [4]


@pytest.mark.filterwarnings("ignore:rich is experimental")
def test_progress_bar() -> None:
    # tqdm and rich come with the test extra: without them progress_bar=True raises ImportError, and the test fails.
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=3, seed=0)
    assert model.learn(120, progress_bar=True) is model
    assert model.num_timesteps == 120


# -- whole episodes -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "env_id, n_envs, estimator, batch",
    [
        (LQG, 1, "PDCV", None),
        (LQG, 2, "GPOMDP", 7),
        (CARTPOLE, 1, "GPOMDP", 5),
        (CARTPOLE, 2, "GPOMDP", 5),
        (CARTPOLE, 2, "PDCV", None),
        (CARTPOLE, 3, "PD-MIS", None),
    ],
)
def test_every_batch_is_n0_whole_episodes(
    env_id: str,
    n_envs: int,
    estimator: str,
    batch: int | None,
    lqg_sources: TrajectoryDataset,
    cartpole_sources: TrajectoryDataset,
) -> None:
    sources = None if estimator == "GPOMDP" else (lqg_sources if env_id == LQG else cartpole_sources)
    env = make_vec_env(env_id, n_envs=n_envs, seed=3)
    model = MISGPOMDP(
        env,
        sources=sources,
        estimator=estimator,
        batch_episodes=batch or 10,
        n_min=3,
        ess_min=5,
        learning_rate=1e-4 if env_id == LQG else 1e-2,
        seed=3,
    )
    horizon = model.trajectory_buffer.horizon
    tracker = EpisodeTracker(horizon)
    run_iterations(model, 3, callback=tracker)
    assert len(tracker.batches) == 3
    if batch is not None:
        assert tracker.batches == [batch] * 3
    if estimator != "GPOMDP":
        sizes = model.trajectory_buffer.component_sizes
        assert sizes[sources.n_components :].tolist() == tracker.batches
    if env_id == CARTPOLE:  # the test is only meaningful if episodes really end early
        assert np.any(model.trajectory_buffer.lengths < horizon)


# -- save / load ----------------------------------------------------------------------------------------------------

CONFIG_ATTRIBUTES = (
    "estimator",
    "optimizer",
    "adaptive_batch",
    "n_min",
    "ess_min",
    "batch_episodes",
    "model_estimator",
    "source_models",
    "cv_fit",
    "cv_folds",
    "cv_groups",
    "baseline",
    "gamma",
    "horizon",
    "learning_rate",
    "policy_kwargs",
    "seed",
)


def test_save_load_round_trip(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(
        lqg_sources, optimizer="adam", learning_rate=1e-2, cv_fit="insample", cv_groups="component", cv_folds=3, n_min=4
    )
    run_iterations(model, 2)
    agent, data_path = tmp_path / "agent.zip", tmp_path / "data.npz"
    model.save(agent)
    model.save_dataset(data_path)

    # The zip holds no trajectories: they live in the separate dataset file.
    assert os.path.getsize(agent) < 50_000
    saved, params, _ = load_from_zip_file(agent)
    for key in ("trajectory_buffer", "sources", "_batch_history", "target_model_estimator", "_target"):
        assert key not in saved
    assert set(params) == {"policy", "policy.optimizer"}
    dataset = TrajectoryDataset.load(data_path)
    assert dataset.n_trajectories == len(model.trajectory_buffer)
    assert dataset.n_components == lqg_sources.n_components + 2

    loaded = MISGPOMDP.load(agent, env=gym.make(LQG), sources=TrajectoryDataset.load(data_path))
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
    assert loaded.num_timesteps == model.num_timesteps
    assert loaded._n_updates == model._n_updates == 2
    for name in CONFIG_ATTRIBUTES:
        assert getattr(loaded, name) == getattr(model, name), name
    assert isinstance(loaded.policy.optimizer, th.optim.Adam)
    original_state, loaded_state = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert original_state["state"].keys() == loaded_state["state"].keys() and original_state["state"]
    for index, state in original_state["state"].items():
        assert state.keys() == loaded_state["state"][index].keys()
        for key, value in state.items():
            assert th.equal(th.as_tensor(value), th.as_tensor(loaded_state["state"][index][key])), key
    assert loaded_state["param_groups"][0]["lr"] == original_state["param_groups"][0]["lr"]

    # Same data and parameters: the same buffer, weights and gradient.
    buffer, loaded_buffer = model.trajectory_buffer, loaded.trajectory_buffer
    assert len(loaded_buffer) == len(buffer)
    assert loaded_buffer.component_sizes.tolist() == buffer.component_sizes.tolist()
    assert loaded_buffer.n_target_components == buffer.n_target_components == 2
    assert loaded_buffer.target_key == buffer.target_key
    np.testing.assert_allclose(loaded.estimate_gradient(), model.estimate_gradient(), rtol=1e-12)
    assert loaded.effective_sample_size() == pytest.approx(model.effective_sample_size(), rel=1e-12)
    assert loaded.next_batch_size() == model.next_batch_size()

    # And learning continues from there.
    loaded.learn(1, reset_num_timesteps=False)
    assert loaded._n_updates == 3
    assert loaded.num_timesteps > model.num_timesteps
    assert loaded.trajectory_buffer.n_components == buffer.n_components + 1
    assert int(loaded.policy.optimizer.state_dict()["state"][0]["step"]) == 3
    assert np.all(np.isfinite(loaded.get_policy_params()))


def test_load_without_env_predicts(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = run_iterations(lqg_model(lqg_sources, learning_rate=1e-4), 1)
    model.save(tmp_path / "agent")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip")
    assert loaded.env is None
    obs = np.linspace(-10, 10, 9).reshape(-1, 1)
    action, _ = loaded.predict(obs, deterministic=True)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(action, expected)
    np.testing.assert_allclose(action, np.clip(obs * model.get_policy_params()[0], -8, 8))
    single, _ = loaded.predict(np.array([2.0]), deterministic=True)
    assert single.shape == (1,)


def test_load_without_env_then_set_env_adds_the_sources(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = run_iterations(lqg_model(lqg_sources), 1)
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", sources=str(tmp_path / "data.npz"))
    loaded.set_env(gym.make(LQG))
    assert len(loaded.trajectory_buffer) == len(model.trajectory_buffer)
    loaded.learn(1, reset_num_timesteps=False)
    assert loaded.trajectory_buffer.n_components == model.trajectory_buffer.n_components + 1


def test_set_env_same_task_keeps_the_data(lqg_sources: TrajectoryDataset) -> None:
    model = run_iterations(lqg_model(lqg_sources), 2)
    buffer = model.trajectory_buffer
    before = buffer.to_dataset()
    gradient = model.estimate_gradient()
    model.set_env(gym.make(LQG))
    assert model.trajectory_buffer is buffer  # kept as it is: nothing is recomputed
    assert model.trajectory_buffer.target_key == buffer.target_key
    assert len(model.trajectory_buffer) == before.n_trajectories
    assert model.trajectory_buffer.n_target_components == 2
    np.testing.assert_array_equal(model.trajectory_buffer.to_dataset().observations, before.observations)
    np.testing.assert_allclose(model.estimate_gradient(), gradient, rtol=1e-12)
    model.learn(1, reset_num_timesteps=False)
    assert model.trajectory_buffer.n_components == before.n_components + 1
    assert model.trajectory_buffer.n_target_components == 3


def test_set_env_other_task_rebuilds_with_everything_as_sources(lqg_sources: TrajectoryDataset) -> None:
    model = run_iterations(lqg_model(lqg_sources), 2)
    before = model.trajectory_buffer.to_dataset()
    old_key = model.trajectory_buffer.target_key
    model.set_env(gym.make(LQG, A=0.9))
    buffer = model.trajectory_buffer
    assert buffer.target_key != old_key
    assert len(buffer) == before.n_trajectories
    assert buffer.n_components == before.n_components
    assert buffer.n_target_components == 0  # the old target batches are now source data of the new task
    after = buffer.to_dataset()
    np.testing.assert_array_equal(after.observations, before.observations)
    np.testing.assert_array_equal(after.actions, before.actions)
    assert np.all(np.isfinite(model.estimate_gradient()))
    model.learn(1, reset_num_timesteps=False)
    assert model.trajectory_buffer.n_target_components == 1
    assert model.trajectory_buffer.n_components == before.n_components + 1


# -- policy-only save / load ----------------------------------------------------------------------------------------

POLICY_KWARGS = {
    "LinearPolicy": {
        "identity": {},
        "polynomial": {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True},
        "learn_log_std": {"learn_log_std": True, "log_std_init": -0.5},
        "theta_init": {"theta_init": [-0.4]},
    },
    "MlpPolicy": {
        "default": {},
        "relu": {"net_arch": [8, 4], "activation_fn": "relu", "ortho_init": False},
        "learn_log_std": {"net_arch": [8], "learn_log_std": True, "log_std_init": -0.5},
    },
}


def test_every_policy_alias_is_round_tripped() -> None:
    assert set(POLICY_KWARGS) == set(MISGPOMDP.policy_aliases)


@pytest.mark.parametrize(("alias", "kwargs_id"), [(alias, k) for alias in sorted(POLICY_KWARGS) for k in POLICY_KWARGS[alias]])
def test_policy_only_save_load(tmp_path: Path, alias: str, kwargs_id: str) -> None:
    policy_kwargs = POLICY_KWARGS[alias][kwargs_id]
    model = MISGPOMDP(alias, LQG, estimator="GPOMDP", policy_kwargs=dict(policy_kwargs), seed=0)
    policy = model.policy
    n_params = policy.get_params().shape[0]
    policy.set_params(np.linspace(-0.5, 0.3, n_params))
    if policy.learn_log_std:
        with th.no_grad():
            policy.log_std.add_(0.25)
    policy.save(tmp_path / "policy.pth")
    policy_class = MISGPOMDP.policy_aliases[alias]
    loaded = policy_class.load(tmp_path / "policy.pth")
    assert type(loaded) is policy_class
    np.testing.assert_array_equal(loaded.get_params(), policy.get_params())
    np.testing.assert_array_equal(loaded.get_log_std(), policy.get_log_std())
    assert loaded.density_family().kwargs() == policy.density_family().kwargs()
    assert loaded.learn_log_std == policy.learn_log_std
    # a fixed std stays fixed after loading (a buffer, not a trainable parameter)
    assert ("log_std" in dict(loaded.named_parameters())) == policy.learn_log_std

    obs = np.linspace(-10, 10, 11).reshape(-1, 1)
    deterministic, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(deterministic, policy.predict(obs, deterministic=True)[0])
    mean = policy.density_family().mean(policy.get_params(), obs)
    np.testing.assert_allclose(deterministic, np.clip(mean, -8, 8), rtol=1e-6)
    th.manual_seed(7)
    stochastic = loaded.predict(obs)[0]
    th.manual_seed(7)
    np.testing.assert_array_equal(stochastic, policy.predict(obs)[0])

    # The whole model round trip keeps the (learned or fixed) std and theta too.
    model.save(tmp_path / "agent.zip")
    reloaded = MISGPOMDP.load(tmp_path / "agent.zip")
    np.testing.assert_array_equal(reloaded.policy.get_params(), policy.get_params())
    np.testing.assert_array_equal(reloaded.policy.get_log_std(), policy.get_log_std())
    assert ("log_std" in dict(reloaded.policy.named_parameters())) == policy.learn_log_std


# -- determinism ----------------------------------------------------------------------------------------------------


def _trajectory(estimator: str, seed: int, sources: TrajectoryDataset | None) -> tuple[np.ndarray, np.ndarray]:
    model = lqg_model(sources, estimator=estimator, learning_rate=1e-4, seed=seed)
    recorder = Recorder()
    run_iterations(model, 3, callback=recorder)
    thetas = np.array([*recorder.thetas, model.get_policy_params()])
    return thetas, model.trajectory_buffer.to_dataset().actions


@pytest.mark.parametrize("estimator", ["PDCV", "GPOMDP"])
def test_same_seed_same_run_other_seed_other_run(estimator: str, lqg_sources: TrajectoryDataset) -> None:
    sources = lqg_sources if estimator == "PDCV" else None
    thetas, actions = _trajectory(estimator, 5, sources)
    thetas_again, actions_again = _trajectory(estimator, 5, sources)
    assert thetas.shape == (4, 1)
    assert len(np.unique(thetas)) == 4  # theta moved at every iteration
    np.testing.assert_array_equal(thetas, thetas_again)
    np.testing.assert_array_equal(actions, actions_again)
    other_thetas, _ = _trajectory(estimator, 6, sources)
    np.testing.assert_array_equal(other_thetas[0], thetas[0])  # same initial theta...
    assert not np.array_equal(other_thetas[1:], thetas[1:])  # ...then other data, other steps


# -- batch sizes and estimators -------------------------------------------------------------------------------------


@pytest.mark.parametrize("estimator", ["GPOMDP", "REINFORCE"])
def test_no_transfer_estimators_use_a_fixed_batch_of_ten(estimator: str) -> None:
    model = MISGPOMDP(LQG, estimator=estimator, seed=0)
    assert model.adaptive_batch is False
    assert model.batch_episodes == 10
    assert model.next_batch_size() == 10
    run_iterations(model, 2)
    assert model.batch_size_episodes == 10
    # Every batch is stored, but the estimate uses the last batch only: it equals the estimate of a learner that
    # holds nothing but that batch.
    buffer = model.trajectory_buffer
    assert buffer.component_sizes.tolist() == [10, 10]
    assert estimation_rows(model.estimator_settings, buffer) == slice(10, 20)
    last_only = MISGPOMDP(LQG, estimator=estimator, seed=1)
    last_only.load_dataset(model.dataset().select_components([1]))
    last_only.set_policy_params(model.get_policy_params())
    np.testing.assert_allclose(last_only.estimate_gradient(), model.estimate_gradient(), rtol=1e-12)
    assert model.dataset_size() == 20
    assert model.num_timesteps == 2 * 10 * LQG_T


@pytest.mark.parametrize("estimator", TRANSFER_ESTIMATORS)
def test_transfer_estimators_are_adaptive_by_default(estimator: str) -> None:
    model = MISGPOMDP(LQG, estimator=estimator, n_min=4, ess_min=9.5, seed=0)
    assert model.adaptive_batch is True
    assert model.next_batch_size() == 10  # no data yet: max(n_min, ceil(ess_min))


def test_fixed_batch_with_a_transfer_estimator(lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources, adaptive_batch=False, batch_episodes=7)
    run_iterations(model, 2)
    assert model.trajectory_buffer.component_sizes[lqg_sources.n_components :].tolist() == [7, 7]


@pytest.mark.parametrize("estimator", ["GPOMDP", "REINFORCE"])
def test_adaptive_batch_with_a_no_transfer_estimator_raises(estimator: str) -> None:
    with pytest.raises(ValueError, match="adaptive_batch=True needs importance weights"):
        MISGPOMDP(LQG, estimator=estimator, adaptive_batch=True)


def test_sources_are_ignored_with_a_warning_by_gpomdp(lqg_sources: TrajectoryDataset) -> None:
    with pytest.warns(UserWarning, match="sources are ignored"):
        model = MISGPOMDP(LQG, sources=lqg_sources, estimator="GPOMDP")
    assert len(model.trajectory_buffer) == 0


@pytest.mark.parametrize(
    ("name", "canonical"), [("pdcv", "PDCV"), ("pd_mis", "PD-MIS"), ("Pd-Is", "PD-IS"), ("gpomdp", "GPOMDP")]
)
def test_estimator_names_are_case_insensitive(name: str, canonical: str) -> None:
    assert MISGPOMDP(LQG, estimator=name).estimator == canonical


@pytest.mark.parametrize("estimator", TRANSFER_ESTIMATORS)
def test_sample_reuse_without_sources(estimator: str) -> None:
    model = lqg_model(estimator=estimator, learning_rate=1e-4)
    recorder = Recorder()
    model.learn(5 * LQG_T, callback=recorder)  # a budget of 5 episodes: room for the ESS rule's first batch
    run_iterations(model, 2, callback=recorder)
    buffer = model.trajectory_buffer
    assert buffer.n_components == buffer.n_target_components == 3
    assert len(buffer) == sum(r["batch_episodes"] for r in recorder.iterations)
    assert recorder.iterations[0]["batch_episodes"] == 5  # max(n_min=3, ess_min=5) without data
    theta = model.get_policy_params()
    assert np.all(np.isfinite(theta))
    assert not np.array_equal(theta, recorder.thetas[0])
    assert np.all(np.isfinite(model.estimate_gradient()))
    assert 0 < model.effective_sample_size() <= len(buffer) + 1e-9


# -- logging --------------------------------------------------------------------------------------------------------

LOGGED_KEYS = (
    "train/ess",
    "train/batch_episodes",
    "train/weights_mean",
    "train/weights_max",
    "train/weights_min",
    "train/weights_var",
    "train/grad_norm",
    "train/n_trajectories",
    "train/n_components",
    "rollout/ep_rew_mean",
    "train/theta_0",
)


def test_logged_values_belong_to_their_iteration(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources, learning_rate=1e-4)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    recorder = Recorder()
    model.learn(400, callback=recorder, log_interval=1)
    n_iterations = model._n_updates
    assert n_iterations >= 3
    with open(tmp_path / "progress.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == n_iterations
    missing = set(LOGGED_KEYS) - set(rows[0])
    assert not missing, f"keys missing from progress.csv: {sorted(missing)}"
    thetas_after = [*recorder.thetas[1:], model.get_policy_params()]
    data = model.trajectory_buffer.to_dataset()
    returns = data.rewards.sum(axis=1)
    target_rows = np.array([data.components[j].origin == "target" for j in data.component])
    for k, (row, seen) in enumerate(zip(rows, recorder.iterations, strict=True)):
        for key in LOGGED_KEYS:
            assert row[key] != "" and math.isfinite(float(row[key])), (k, key, row[key])
        assert int(float(row["time/iterations"])) == k + 1
        assert int(float(row["train/n_updates"])) == k + 1
        assert int(float(row["train/batch_episodes"])) == seen["batch_episodes"]
        assert int(float(row["train/n_trajectories"])) == seen["n_trajectories"]
        assert int(float(row["train/n_components"])) == seen["n_components"] == lqg_sources.n_components + k + 1
        for key in ("ess", "grad_norm", "weights_mean", "weights_max", "weights_min", "weights_var"):
            assert float(row[f"train/{key}"]) == pytest.approx(seen[key], rel=1e-9, abs=1e-12), (k, key)
        assert float(row["train/theta_0"]) == pytest.approx(thetas_after[k][0], rel=1e-12)
        # the rollout statistics cover the target episodes collected up to this iteration
        collected = target_rows & (np.arange(len(data)) < seen["n_trajectories"])
        assert float(row["rollout/ep_rew_mean"]) == pytest.approx(returns[collected].mean(), rel=1e-6)


class Counter(BaseCallback):
    def _on_step(self) -> bool:
        return True


def test_runs_with_and_without_a_callback_are_the_same(lqg_sources: TrajectoryDataset) -> None:
    """learn() without a callback skips building the per-step locals; nothing else may change."""
    plain = lqg_model(lqg_sources).learn(300)
    counter = Counter()
    observed = lqg_model(lqg_sources).learn(300, callback=counter)
    calls: list[int] = []
    functional = lqg_model(lqg_sources).learn(300, callback=lambda _locals, _globals: calls.append(1) is None)
    np.testing.assert_array_equal(plain.get_policy_params(), observed.get_policy_params())
    np.testing.assert_array_equal(plain.get_policy_params(), functional.get_policy_params())
    assert counter.n_calls == observed.num_timesteps == plain.num_timesteps
    assert len(calls) == functional.num_timesteps


def test_each_task_share_and_effective_size_are_logged(tmp_path: Path, lqg_sources: TrajectoryDataset) -> None:
    model = lqg_model(lqg_sources, learning_rate=1e-4)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300, log_interval=1)
    with open(tmp_path / "progress.csv", newline="") as handle:
        last = list(csv.DictReader(handle))[-1]
    buffer = model.trajectory_buffer
    weights = model.last_weights[:, -1]
    tasks = buffer.task_of_rows()
    assert len(buffer.tasks) == 3  # the target and the two source tasks of lqg_sources
    for j, name in enumerate(["target", "source_1", "source_2"]):
        mine = weights[tasks == j]
        assert float(last[f"train/share_{name}"]) == pytest.approx(mine.sum() / weights.sum(), rel=1e-9)
        assert float(last[f"train/ess_{name}"]) == pytest.approx(mine.sum() ** 2 / np.sum(mine**2), rel=1e-9)
