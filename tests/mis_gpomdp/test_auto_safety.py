"""
``offline_steps="auto"`` on minigolf from ``theta = 0``: the first batch's returns are all equal (twenty short putts,
-20, in every episode), and the trust bound must keep its penalty then. Before the fix its scale, the spread of the
last batch's returns, was 0: the bound was the bare return estimate, ~0 -- better than any real policy's -- for a
candidate whose weights vanish on every stored trajectory, and the line search took 64 times Adam's step (theta
from 0 to 6.4 in every coordinate: every putt overshoots, -100 per episode).
"""

import numpy as np
import pytest

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.experiments.recording import ParameterTracker
from sb3_mistransfer.mis_gpomdp.estimation import StoredData
from sb3_mistransfer.mis_gpomdp.offline import TrustBound

MINIGOLF = "mistransfer/Minigolf-v0"
FEATURES = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
#: the minigolf scenarios' behaviour policies 5/10 and 10/10 of the hole-in-one fit
BEHAVIOURS = [[0.367, 5.900, -6.022, 2.835], [0.734, 11.801, -12.044, 5.670]]
SETTINGS = {
    "estimator": "PDCV", "optimizer": "adam", "learning_rate": 0.1, "adaptive_batch": True, "n_min": 5, "ess_min": 20,
    "policy_kwargs": FEATURES, "seed": 1,
}  # fmt: skip
#: where the line search went before the fix: 64 x Adam's first step of 0.1 per coordinate
FAR = np.full(4, 6.4)


@pytest.fixture(scope="module")
def sources() -> TrajectoryDataset:
    tasks = [{"putter_length": 0.8, "friction": 0.1, "hole_size": 0.12}, {"putter_length": 0.95, "friction": 0.15}]
    return collect_dataset(MINIGOLF, tasks, BEHAVIOURS, episodes_per_pair=10, seed=0, policy_kwargs=FEATURES)


def _first_batch(sources: TrajectoryDataset, offline_steps: object) -> MISGPOMDP:
    model = MISGPOMDP("LinearPolicy", MINIGOLF, sources=sources, offline_steps=offline_steps, **SETTINGS)
    model.learn(10_000, callback=ParameterTracker(max_iterations=1))  # one batch at theta = 0 and its steps
    return model


def test_a_batch_of_equal_returns_keeps_the_penalty(sources: TrajectoryDataset) -> None:
    model = _first_batch(sources, 1)
    buffer = model.trajectory_buffer
    assert buffer is not None
    returns = buffer.raw_rewards[buffer.rows_of(buffer.last_target_component())].sum(axis=1)
    np.testing.assert_array_equal(returns, -20.0)  # the blind spot's condition: no spread in the last batch
    data = StoredData(model.estimator_settings, buffer)
    bound = TrustBound(data, model.policy.density_family(), np.zeros(4), penalty=0.1)
    values, _ = bound.evaluate(np.stack([np.zeros(4), FAR]))
    # the far candidate's weights vanish on the stored data: its estimate is ~0, its divergence astronomical
    assert values[1] < values[0]


def test_auto_does_not_jump_from_a_batch_of_equal_returns(sources: TrajectoryDataset) -> None:
    model = _first_batch(sources, "auto")
    trace = model.offline_trace
    assert trace is not None and trace.final_theta is not None
    assert max(step.step_scale for step in trace.steps if step.accepted) < 64.0
    # the policy's mean putt stays within the action bound (a = 5) everywhere on the course (before: 6.4 at the hole)
    means = model.policy.density_family().mean(trace.final_theta, np.linspace(0.0, 20.0, 41)[:, None])
    assert np.all(means < 5.0)
