"""A check shared by the offline-step tests: the learner's trace of its inner loop replays exactly."""

import numpy as np
import pytest

from sb3_mistransfer import MISGPOMDP


def assert_trace_replays(model: MISGPOMDP, rtol: float) -> None:
    """
    Every inner step's gradient and ESS are the estimator's at that step's parameters on the same data, and the
    learner ends at the last accepted candidate (the first parameters when no step was accepted).

    :param model: a learner after ``learn()`` with offline steps (its parameters are changed by the check)
    :param rtol: relative tolerance of the recomputed gradients and ESS
    """
    trace = model.offline_trace
    assert trace is not None and trace.steps
    final = model.get_policy_params()
    for step in trace.steps:
        model.set_policy_params(step.theta)
        np.testing.assert_allclose(model.estimate_gradient(), step.gradient, rtol=rtol, atol=1e-12)
        assert model.effective_sample_size() == pytest.approx(step.ess, rel=rtol)
    accepted = [step for step in trace.steps if step.accepted]
    np.testing.assert_array_equal(accepted[-1].candidate if accepted else trace.steps[0].theta, final)
