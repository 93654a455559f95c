"""The cache contract of the buffer: adding a target batch evaluates densities on the new rows only (known models)."""

import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.distributions import GaussianDensity


class RowCounter:
    """Wraps a transition model and records how many transitions each ``log_prob`` call evaluates."""

    def __init__(self, model) -> None:  # type: ignore[no-untyped-def]
        self.model = model
        self.rows: list[int] = []

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        self.rows.append(int(obs.shape[0]))
        return self.model.log_prob(obs, actions, next_obs)


def test_an_iteration_adds_one_column_and_n0_rows(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    sources = collect_dataset(
        "mistransfer/LQG1D-v0", [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.95}], [[-0.2], [-0.4]], episodes_per_pair=4, seed=0
    )
    model = MISGPOMDP("mistransfer/LQG1D-v0", sources=sources, estimator="PDCV", n_min=3, ess_min=2, seed=0)
    buffer = model.trajectory_buffer
    assert buffer is not None
    counters = [RowCounter(task.model) for task in buffer.tasks]
    for task, counter in zip(buffer.tasks, counters, strict=True):
        task.model = counter  # type: ignore[assignment]
    evaluated_policies: list[int] = []
    for comp in buffer.components:
        original = comp.family.log_prob_many

        def counting(thetas, obs, actions, original=original):  # type: ignore[no-untyped-def]
            evaluated_policies.append(int(np.asarray(thetas).shape[0]))
            return original(thetas, obs, actions)

        monkeypatch.setattr(comp.family, "log_prob_many", counting)

    n_before, m_before = len(buffer), buffer.n_components
    model.learn(total_timesteps=1)  # exactly one iteration
    n_new = len(buffer) - n_before
    assert n_new == model.batch_size_episodes == 3
    assert buffer.n_components == m_before + 1
    horizon = buffer.horizon
    # Every task model (target and both sources) saw exactly the n0 * T new transitions, nothing recomputed.
    for counter in counters:
        assert counter.rows == [n_new * horizon], counter.rows
    # The new rows were scored under all earlier components in one vectorised call.
    assert evaluated_policies == [m_before]
    # The cached weights still equal a recomputation from scratch.
    rebuilt = MISGPOMDP("mistransfer/LQG1D-v0", sources=model.dataset(), estimator="PDCV", n_min=3, ess_min=2, seed=0)
    rebuilt.set_policy_params(model.get_policy_params())
    assert rebuilt.trajectory_buffer is not None
    family, theta = model.policy.density_family(), model.get_policy_params()
    np.testing.assert_allclose(
        buffer.log_mis_weights(family, theta), rebuilt.trajectory_buffer.log_mis_weights(family, theta), rtol=0, atol=1e-10
    )
    assert gym.make("mistransfer/LQG1D-v0").unwrapped.task == buffer.components[-1].meta.task


def test_the_current_policy_is_evaluated_once_per_row_and_iteration(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """
    The batch drawn at theta is a mixture component at theta, and theta is the policy whose weights the ESS rule and
    the gradient need: its prefix on the stored rows is computed once (the ESS rule, before the batch), extended to
    the new rows, and shared by the mixture's new column and the gradient step.
    """
    sources = collect_dataset(
        "mistransfer/LQG1D-v0", [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.95}], [[-0.2], [-0.4]], episodes_per_pair=4, seed=0
    )
    model = MISGPOMDP("mistransfer/LQG1D-v0", sources=sources, estimator="PDCV", n_min=3, ess_min=2, seed=0)
    buffer = model.trajectory_buffer
    assert buffer is not None and buffer.mixture is not None
    model.learn(total_timesteps=1)
    cache = buffer.policy_cache._prefix
    original = cache.compute
    computed: list[int] = []

    def counting(family, params, rows):  # type: ignore[no-untyped-def]
        computed.append(rows.stop - rows.start)
        return original(family, params, rows)

    cache.compute = counting  # type: ignore[method-assign]
    many_rows: list[int] = []
    original_many = GaussianDensity.log_prob_many

    def counting_many(self, thetas, obs, actions):  # type: ignore[no-untyped-def]
        many_rows.append(int(np.asarray(obs).shape[0]))
        return original_many(self, thetas, obs, actions)

    monkeypatch.setattr(GaussianDensity, "log_prob_many", counting_many)
    n_before = len(buffer)
    model.learn(total_timesteps=1, reset_num_timesteps=False)  # one more iteration
    n_new = len(buffer) - n_before
    assert n_new == 3
    assert computed == [n_before, n_new], computed  # the old rows once, then the new ones
    assert many_rows == [n_new], many_rows  # the mixture scored only the new rows itself (under earlier components)
    family, theta = model.policy.density_family(), buffer.components[-1].params
    # the shared prefix is the one a fresh evaluation gives
    fresh = buffer.mixture._policy_prefix(family, theta, slice(0, len(buffer)))
    np.testing.assert_allclose(buffer.policy_cache.prefix(family, theta), fresh, rtol=0, atol=1e-12)
