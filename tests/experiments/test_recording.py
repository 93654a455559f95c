"""The per-iteration records of a run, against the learner's own buffer, and the exact-gradient reference curve."""

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.experiments.recording import IterationRecorder, ParameterTracker
from sb3_mistransfer.experiments.runs import exact_gradient_rows, lqr_metrics
from sb3_mistransfer.experiments.scenarios import LQR_SAMPLE_REUSE_SCENARIO, LQR_TRANSFER_SCENARIO

ENV = "mistransfer/LQG1D-v0"
STD = float(np.sqrt(0.1))


def _learn(estimator: str, budget: int, **kwargs: object) -> tuple[MISGPOMDP, IterationRecorder]:
    sources = collect_dataset(ENV, [{"A": 0.9, "B": 1.1}, {"A": 1.2, "B": 0.8}], [[-0.2], [-0.5]], 5, seed=1)
    transfer = estimator != "GPOMDP"
    model = MISGPOMDP(
        "LinearPolicy",
        ENV,
        sources=sources if transfer else None,
        estimator=estimator,
        learning_rate=3e-5,
        policy_kwargs={"theta_init": [-0.1]},
        seed=2,
        **kwargs,  # type: ignore[arg-type]
    )
    env = gym.make(ENV)
    recorder = IterationRecorder(budget, lqr_metrics(env, STD), n_source_tasks=2 if transfer else 0)
    model.learn(total_timesteps=10_000, callback=recorder)
    return model, recorder


def test_rows_describe_each_batch_and_step_of_the_learner() -> None:
    model, recorder = _learn("PDCV", budget=23, n_min=4, ess_min=10)
    buffer = model.trajectory_buffer
    assert buffer is not None
    rows = recorder.rows
    target = [j for j, c in enumerate(buffer.components) if c.task_index == 0]
    assert len(rows) == len(target) + 1  # one row per batch and the final parameters
    collected = 0
    for row, j in zip(rows, target, strict=False):
        rows_j = buffer.rows_of(j)
        # The batch of row k was collected with theta_k, after `target_episodes` earlier target episodes.
        assert row["theta_0"] == buffer.components[j].params[0]
        assert row["target_episodes"] == collected and row["batch_episodes"] == rows_j.stop - rows_j.start
        assert row["batch_return"] == pytest.approx(buffer.raw_rewards[rows_j].sum(axis=1).mean())
        shares = [row["share_target"], row["share_source_1"], row["share_source_2"]]
        assert sum(shares) == pytest.approx(1.0) and min(shares) >= 0
        collected += int(row["batch_episodes"])
    assert rows[-2]["target_episodes"] < 23 <= rows[-1]["target_episodes"] == collected
    final = rows[-1]
    assert final["theta_0"] == model.get_policy_params()[0] and np.isnan(final["batch_episodes"]) and np.isnan(final["ess"])
    k_star = gym.make(ENV).unwrapped.optimal_gain()  # type: ignore[attr-defined]
    assert final["distance"] == abs(final["theta_0"] - k_star)
    # The last step's statistics are those of the learner's last weights.
    weights = model.last_weights
    assert weights is not None
    last, w = rows[-2], weights[:, -1]
    assert last["ess"] == model.last_ess and last["n_trajectories"] == len(buffer) == w.shape[0]
    assert (last["weights_mean"], last["weights_max"], last["weights_min"]) == (w.mean(), w.max(), w.min())
    assert last["weights_var"] == pytest.approx(w.var())
    mass = np.bincount(buffer.task_of_rows(), weights=w) / w.sum()
    np.testing.assert_allclose([last["share_target"], last["share_source_1"], last["share_source_2"]], mass)


def test_on_policy_rows_put_all_weight_on_the_last_batch() -> None:
    _, recorder = _learn("GPOMDP", budget=20, batch_episodes=10)
    for row in recorder.rows[:-1]:
        assert row["n_trajectories"] == row["batch_episodes"] == row["ess"] == 10
        assert row["share_target"] == 1.0 and row["weights_var"] == 0.0
    assert [row["target_episodes"] for row in recorder.rows] == [0, 10, 20]


def test_exact_lqr_metrics_match_the_closed_forms() -> None:
    metrics = lqr_metrics(gym.make(ENV), STD)
    assert metrics is not None
    values = metrics(np.array([-0.1]))
    # Reference values of the target task (T = 20, gamma = 0.99, sigma_pi^2 = 0.1): J(-0.1) = -164.76, K* = -0.6152512...
    assert values["expected_return"] == pytest.approx(-164.76, abs=0.01)
    assert values["distance"] == pytest.approx(0.615251245663 - 0.1, abs=1e-10)
    assert lqr_metrics(gym.make("mistransfer/Minigolf-v0"), STD) is None


def test_exact_gradient_curve_is_gradient_ascent_on_the_closed_form() -> None:
    scenario = LQR_TRANSFER_SCENARIO
    variant = scenario.variant("exact-5")
    rows, status, _ = exact_gradient_rows(scenario, variant, budget=500)
    assert status == "ok" and len(rows) == 101 and rows[-1]["target_episodes"] == 500
    env = gym.make(ENV).unwrapped
    theta = -0.1
    for row in rows:
        assert row["theta_0"] == theta and row["target_episodes"] == 5 * row["iteration"]
        theta += 1e-5 * env.return_gradient(theta, STD)  # type: ignore[attr-defined]
    # Measured independently before (exact ascent at lr 1e-5 after 100 steps): |theta - K*| = 0.268.
    assert rows[-1]["distance"] == pytest.approx(0.268, abs=5e-4)
    per_ten, _, _ = exact_gradient_rows(LQR_SAMPLE_REUSE_SCENARIO, LQR_SAMPLE_REUSE_SCENARIO.variant("exact-10"), 40)
    assert [row["target_episodes"] for row in per_ten] == [0, 10, 20, 30, 40]


def test_parameter_tracker_keeps_the_initial_and_every_stepped_parameter() -> None:
    model = MISGPOMDP("LinearPolicy", ENV, estimator="GPOMDP", batch_episodes=4, learning_rate=1e-5, seed=0)
    tracker = ParameterTracker(max_iterations=3)
    model.learn(total_timesteps=10_000, callback=tracker)
    buffer = model.trajectory_buffer
    assert buffer is not None
    assert len(tracker.thetas) == 4 and buffer.n_components == 3  # the batch started after 3 steps was discarded
    for theta, component in zip(tracker.thetas, buffer.components, strict=False):
        np.testing.assert_array_equal(theta, component.params)
    np.testing.assert_array_equal(tracker.thetas[-1], model.get_policy_params())
