"""
Several optimizer steps per batch (``offline_steps``): one step is the paper's algorithm exactly, every inner
gradient is the estimator at that policy on the same data, the stopping rules hold and use only the data collected
so far, the trust bound is the documented formula, and save/load and the cap keep working.
"""

import csv
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure

import envs  # noqa: F401  (registers the mistransfer/* ids)
from mis_gpomdp.trace_checks import assert_trace_replays
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.mis_gpomdp.estimation import StoredData
from sb3_mistransfer.mis_gpomdp.offline import InnerLoop, TrustBound, offline_settings

LQG = "mistransfer/LQG1D-v0"
SETTINGS: dict[str, Any] = {
    "estimator": "PDCV", "optimizer": "sgd", "learning_rate": 1e-4, "n_min": 5, "ess_min": 20,
    "policy_kwargs": {"theta_init": [-0.1]}, "seed": 0,
}  # fmt: skip


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    return collect_dataset(
        LQG, [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}], [[-0.2], [-0.4], [-0.6]], episodes_per_pair=10, seed=0
    )


def trust_bound(model: MISGPOMDP, penalty: float) -> TrustBound:
    """The trust bound of the learner's data at its current parameters."""
    data = StoredData(model.estimator_settings, model.trajectory_buffer)
    return TrustBound(data, model.policy.density_family(), model.get_policy_params(), penalty)


class Traces(BaseCallback):
    """The parameters before every batch, the inner loop of every batch and the data it saw."""

    def __init__(self, keep_data: bool = False) -> None:
        super().__init__()
        self.keep_data = keep_data
        self.thetas: list[np.ndarray] = []
        self.traces: list[Any] = []
        self.datasets: list[TrajectoryDataset] = []

    def _on_rollout_start(self) -> None:
        model: Any = self.model
        self.thetas.append(model.get_policy_params())
        if model.offline_trace is not None and len(self.traces) < model._n_updates:
            self.traces.append(model.offline_trace)

    def _on_rollout_end(self) -> None:
        if self.keep_data:
            self.datasets.append(self.model.dataset())  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._on_rollout_start()


def test_one_offline_step_is_the_paper_algorithm(sources: TrajectoryDataset) -> None:
    """``offline_steps=1`` (the default) equals a hand-written loop of one estimated gradient step per batch."""
    model = MISGPOMDP(LQG, sources=sources, **SETTINGS)
    traces = Traces()
    budget = 8 * 5 * 20
    model.learn(budget, callback=traces)
    by_hand = MISGPOMDP(LQG, sources=sources, **SETTINGS)
    _, callback = by_hand._setup_learn(budget)
    thetas = [by_hand.get_policy_params()]
    for _ in range(model._n_updates):
        by_hand._budget_steps = budget - by_hand.num_timesteps  # learn() caps a batch by the remaining budget
        by_hand.collect_rollouts(by_hand.env, callback)  # type: ignore[arg-type]
        gradient = by_hand.estimate_gradient()
        by_hand.policy.optimizer.zero_grad()
        by_hand.policy.set_gradient(gradient)
        by_hand.policy.optimizer.step()
        thetas.append(by_hand.get_policy_params())
    np.testing.assert_array_equal(np.array(traces.thetas), np.array(thetas))
    assert all(trace.n_accepted == 1 and trace.stop == "cap" for trace in traces.traces)


@pytest.mark.parametrize(("steps", "kwargs"), [(5, {}), ("auto", {}), ("auto", {"penalty": 0.3})])
def test_every_inner_gradient_is_the_estimator_at_that_policy(sources: TrajectoryDataset, steps: Any, kwargs: dict) -> None:
    model = MISGPOMDP(LQG, sources=sources, **SETTINGS, offline_steps=steps, offline_kwargs=kwargs or None)
    model.learn(6 * 5 * 20)
    assert_trace_replays(model, rtol=1e-12)


def test_the_ess_floor_ends_the_inner_loop(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **{**SETTINGS, "learning_rate": 3e-4}, offline_steps=20)
    traces = Traces()
    model.learn(10 * 5 * 20, callback=traces)
    stops = {trace.stop for trace in traces.traces}
    assert "ess" in stops, stops  # at this step size some batch runs into the floor before 20 steps
    for trace in traces.traces:
        for k, step in enumerate(trace.steps):
            if k == 0:
                continue  # the usual step is never checked (as without offline steps)
            assert step.ess >= model.ess_min  # a further step starts only from parameters above the floor
        last = trace.steps[-1]
        if trace.stop == "ess" and not last.accepted:
            model.set_policy_params(last.candidate)
            assert model.effective_sample_size() < model.ess_min  # the undone candidate was below the floor
        if trace.stop == "cap":
            assert trace.n_accepted == 20


def test_without_a_floor_the_cap_ends_the_inner_loop(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **{**SETTINGS, "ess_min": 1e-9, "n_min": 5}, offline_steps=3)
    traces = Traces()
    model.learn(4 * 5 * 20, callback=traces)
    assert all(trace.stop == "cap" and trace.n_accepted == 3 for trace in traces.traces)


def _bound_by_hand(model: MISGPOMDP, theta: np.ndarray, penalty: float) -> float:
    """
    The trust bound of docs/mis_gpomdp.md written out for a 1-D linear-Gaussian policy of fixed std: PDCV's return
    estimate with in-sample control variates (least squares per time step on the mixture columns and w - 1), minus
    the penalty from the per-trajectory divergence products bounded over the components, scaled by the standard
    deviation of the last batch's returns (at least a tenth of that of every stored return).
    """
    buffer = model.trajectory_buffer
    model.set_policy_params(theta)
    weights = model._weights()
    discounted = buffer.discounted_rewards()
    psi, alpha_groups = buffer.control_variates()
    keep = np.arange(psi.shape[2]) != int(np.argmax(alpha_groups))  # the collinear column
    estimate = 0.0
    for t in range(buffer.horizon):
        y = weights[:, t] * discounted[:, t]
        design = np.column_stack([psi[:, t][:, keep], weights[:, t] - 1.0])
        beta, *_ = np.linalg.lstsq(design, y, rcond=None)
        estimate += float(np.mean(y - design @ beta))
    sigma2 = math.exp(2 * model.policy.get_log_std()[0])
    n = len(buffer)
    inverse = 0.0
    for comp in buffer.components:
        per_trajectory = []
        for i in range(comp.rows.start, comp.rows.stop):
            states = buffer.observations[i, buffer.mask[i], 0]
            per_trajectory.append(np.exp(np.sum((theta[0] - comp.params[0]) ** 2 * states**2 / sigma2)))
        inverse += (comp.size / n) / np.mean(per_trajectory)
    latest = buffer.rows_of(buffer.last_target_component())  # the spread of the batch just collected,
    spread = max(np.std(discounted[latest].sum(axis=1)), 0.1 * np.std(discounted.sum(axis=1)))  # floored by all
    return float(estimate - penalty * spread * math.sqrt((1.0 / inverse) / n))


def test_the_trust_bound_is_the_documented_formula(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **SETTINGS)
    model.learn(3 * 5 * 20)
    bound = trust_bound(model, penalty=0.7)
    for theta in (-0.1, -0.25, -0.45):
        by_hand = _bound_by_hand(model, np.array([theta]), 0.7)
        values, weights = bound.evaluate(np.array([[theta]]))
        assert values[0] == pytest.approx(by_hand, rel=1e-9)
        np.testing.assert_allclose(weights[:, :, 0], model._weights(), rtol=1e-12)
    # several candidates at once: the same values
    values, _ = bound.evaluate(np.array([[-0.1], [-0.25], [-0.45]]))
    np.testing.assert_allclose(values, [_bound_by_hand(model, np.array([t]), 0.7) for t in (-0.1, -0.25, -0.45)], rtol=1e-9)


def test_the_bound_of_a_plain_estimator_uses_the_plain_return_estimate(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **{**SETTINGS, "estimator": "PD-MIS"})
    model.learn(3 * 5 * 20)
    values, weights = trust_bound(model, penalty=0.0).evaluate(np.array([[-0.3]]))
    discounted = model.trajectory_buffer.discounted_rewards()
    assert values[0] == pytest.approx(np.mean(np.sum(weights[:, :, 0] * discounted, axis=1)), rel=1e-12)


def test_auto_steps_only_where_the_bound_improves(sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **SETTINGS, offline_steps="auto", offline_kwargs={"penalty": 0.5})
    traces = Traces()
    model.learn(8 * 5 * 20, callback=traces)
    assert sum(trace.n_accepted for trace in traces.traces) > 0
    for trace in traces.traces:
        assert trace.stop in ("bound", "cap")
        values = [step.bound for step in trace.steps]
        assert all(later > earlier for earlier, later in itertools.pairwise(values))  # each step improves
        if trace.stop == "cap":
            assert trace.n_accepted == 20


def test_the_inner_loop_reads_only_the_data_collected_so_far(sources: TrajectoryDataset) -> None:
    """Replaying an iteration's inner loop on a fresh learner holding exactly that iteration's data gives its steps."""
    settings = {**SETTINGS, "learning_rate": 1e-4}
    model = MISGPOMDP(LQG, sources=sources, **settings, offline_steps="auto", offline_kwargs={"penalty": 0.5})
    traces = Traces(keep_data=True)
    model.learn(10 * 5 * 20, callback=traces)
    assert len(traces.datasets) >= 3
    for k in (0, 2):
        fresh = MISGPOMDP(LQG, sources=traces.datasets[k], **settings)
        fresh.set_policy_params(traces.thetas[k])
        offline = offline_settings("auto", {"penalty": 0.5})
        replay = InnerLoop(fresh.trajectory_buffer, fresh.estimator_settings, fresh.policy, fresh.ess_min, offline).run()
        original = traces.traces[k]
        assert replay.stop == original.stop and len(replay.steps) == len(original.steps)
        for mine, theirs in zip(replay.steps, original.steps, strict=True):
            np.testing.assert_allclose(mine.gradient, theirs.gradient, rtol=1e-10)
            assert mine.step_scale == theirs.step_scale and mine.accepted == theirs.accepted


def test_no_transfer_estimators_refuse_offline_steps() -> None:
    for estimator in ("GPOMDP", "REINFORCE"):
        with pytest.raises(ValueError, match=r"nothing to reuse.*PD-IS.*max_components=1"):
            MISGPOMDP(LQG, estimator=estimator, offline_steps=5)
    MISGPOMDP(LQG, estimator="PD-IS", max_components=1, adaptive_batch=False, offline_steps=5)


@pytest.mark.parametrize(
    ("steps", "kwargs", "match"),
    [
        (0, None, "offline_steps must be a positive integer or 'auto'"),
        ("five", None, "offline_steps"),
        (2.5, None, "offline_steps"),
        (True, None, "offline_steps"),
        (5, {"penalty": 1.0}, "offline_kwargs configure offline_steps='auto'"),
        ("auto", {"penalty": -1.0}, "penalty"),
        ("auto", {"max_steps": 0}, "max_steps"),
        ("auto", {"unknown": 1}, "unknown offline_kwargs"),
    ],
)
def test_bad_offline_settings_are_refused(steps: Any, kwargs: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MISGPOMDP(LQG, offline_steps=steps, offline_kwargs=kwargs)


def test_auto_needs_a_fixed_std() -> None:
    with pytest.raises(ValueError, match="fixed std"):
        MISGPOMDP(LQG, offline_steps="auto", policy_kwargs={"learn_log_std": True})
    MISGPOMDP(LQG, offline_steps=3, policy_kwargs={"learn_log_std": True}).learn(200)


def test_save_load_and_the_cap_with_offline_steps(tmp_path: Path, sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(
        LQG, sources=sources, **SETTINGS, offline_steps="auto", offline_kwargs={"max_steps": 4}, max_trajectories=60
    )
    model.learn(6 * 5 * 20)
    assert len(model.trajectory_buffer) <= 60
    model.save(tmp_path / "agent.zip")
    model.save_dataset(tmp_path / "data.npz")
    loaded = MISGPOMDP.load(tmp_path / "agent.zip", env=LQG, sources=TrajectoryDataset.load(tmp_path / "data.npz"))
    assert (loaded.offline_steps, loaded.offline_kwargs, loaded.max_trajectories) == ("auto", {"max_steps": 4}, 60)
    np.testing.assert_array_equal(loaded.get_policy_params(), model.get_policy_params())
    loaded.learn(3 * 5 * 20, reset_num_timesteps=False)
    assert loaded.offline_trace is not None and loaded.offline_trace.n_accepted <= 4
    assert len(loaded.trajectory_buffer) <= 60


def test_the_return_estimate_and_the_offline_steps_are_logged(tmp_path: Path, sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=sources, **SETTINGS, offline_steps="auto")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(3 * 5 * 20, log_interval=1)
    with open(tmp_path / "progress.csv", newline="") as handle:
        last = list(csv.DictReader(handle))[-1]
    assert last["train/offline_stop"] == model.offline_trace.stop
    assert int(float(last["train/offline_steps"])) == model.offline_trace.n_accepted
    assert math.isfinite(float(last["train/return_estimate"])) and float(last["train/return_se"]) > 0
    assert float(last["train/bound"]) == pytest.approx(model.offline_trace.steps[-1].bound)


def test_estimate_return_of_gpomdp_is_the_last_batch_mean() -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=6, seed=0)
    model.learn(2 * 6 * 20)
    buffer = model.trajectory_buffer
    returns = buffer.discounted_rewards(buffer.rows_of(buffer.last_target_component())).sum(axis=1)
    estimate, error = model.estimate_return()
    assert estimate == pytest.approx(returns.mean()) and error == pytest.approx(returns.std(ddof=1) / math.sqrt(6))
