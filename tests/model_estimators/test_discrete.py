"""The discrete model estimator (paper Section 4.1): posterior, choice by the bound of Theorem 4.1, weights."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import logsumexp
from stable_baselines3.common.logger import configure

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.experiments.scenarios import CARTPOLE_CANDIDATES, LQG_CANDIDATES
from sb3_mistransfer.models import DiscreteModelEstimator, make_task_model

LQG, LQR = "mistransfer/LQG1D-v0", "mistransfer/LQR-v0"
CARTPOLE, MINIGOLF = "mistransfer/ContinuousCartPole-v0", "mistransfer/Minigolf-v0"


def discrete_model(env_id: str, sources: TrajectoryDataset | None, candidates, **kwargs) -> MISGPOMDP:  # type: ignore[no-untyped-def]
    return MISGPOMDP(
        env_id,
        sources=sources,
        estimator="PD-MIS",
        model_estimator="discrete",
        model_estimator_kwargs={"candidates": candidates, **kwargs.pop("estimator_kwargs", {})},
        seed=0,
        **kwargs,
    )


def dense_log_posterior(model: MISGPOMDP) -> np.ndarray:
    """log prior + sum over every stored target transition of log P_h, recomputed from scratch."""
    estimator = model.target_model_estimator
    buffer = model.trajectory_buffer
    rows = buffer.task_of_rows() == 0
    mask = buffer.mask[rows]
    obs, act, nxt = (a[rows][mask] for a in (buffer.observations, buffer.actions, buffer.next_observations))
    log_likelihood = np.array([m.log_prob(obs, act, nxt).sum() for m in estimator.models])
    return np.log(1.0 / len(estimator.models)) + log_likelihood


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.9, "B": 1.1}, {"A": 1.2, "B": 0.9}], [[-0.2], [-0.4]], episodes_per_pair=5, seed=1)


@pytest.fixture(scope="module")
def cartpole_sources() -> TrajectoryDataset:
    return collect_dataset(CARTPOLE, [{"masscart": 0.9, "length": 0.6}], [[0.05, 0.25, 1.5, 0.5]], episodes_per_pair=5, seed=1)


@pytest.mark.parametrize("env_id", [LQG, CARTPOLE])
def test_posterior_concentrates_on_the_true_candidate(
    env_id: str, lqg_sources: TrajectoryDataset, cartpole_sources: TrajectoryDataset, tmp_path: Path
) -> None:
    sources, candidates = (lqg_sources, LQG_CANDIDATES) if env_id == LQG else (cartpole_sources, CARTPOLE_CANDIDATES)
    model = discrete_model(env_id, sources, candidates, n_min=3, ess_min=6)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    estimator = model.target_model_estimator
    assert isinstance(estimator, DiscreteModelEstimator)
    np.testing.assert_allclose(estimator.posterior, 1.0 / 8)  # uniform prior, no target data yet
    model.learn(1)  # one batch (3 to 6 episodes)
    # The true task (candidate 0) gets essentially all the mass after one batch (per-step log-ratios of several nats).
    assert estimator.posterior[0] > 0.999 and estimator.chosen == 0
    log_posterior = dense_log_posterior(model)
    np.testing.assert_allclose(estimator.posterior, np.exp(log_posterior - logsumexp(log_posterior)), atol=1e-12)
    model.learn(1, reset_num_timesteps=False)
    log_posterior = dense_log_posterior(model)  # incremental over batches = recomputed over all target data
    np.testing.assert_allclose(estimator._log_prior + estimator._log_likelihood, log_posterior, rtol=1e-12)
    model.dump_logs()
    logged = (tmp_path / "progress.csv").read_text().splitlines()
    assert "train/model_chosen" in logged[0] and "train/model_posterior_max" in logged[0]


def test_with_wrong_candidates_the_nearest_in_kl_is_chosen_and_used_in_the_weights(lqg_sources: TrajectoryDataset) -> None:
    wrong = [{"A": 1.3, "B": 1.0}, {"A": 0.85, "B": 1.0}, {"A": 1.0, "B": 1.25}, {"A": 1.05, "B": 1.05}]
    model = discrete_model(LQG, lqg_sources, wrong, n_min=5, ess_min=10, policy_kwargs={"theta_init": [-0.3]})
    model.learn(600)
    estimator = model.target_model_estimator
    buffer = model.trajectory_buffer
    rows = buffer.task_of_rows() == 0
    mask = buffer.mask[rows]
    s, a = buffer.observations[rows][mask], np.clip(buffer.actions[rows][mask], -8, 8)
    # KL(true || candidate) summed over the observed target transitions (same noise: squared mean differences).
    kl = [np.sum(((1.0 - c["A"]) * s + (1.0 - c["B"]) * a) ** 2) / (2 * 0.3**2) for c in wrong]
    assert estimator.chosen == int(np.argmin(kl))
    assert estimator.posterior[estimator.chosen] > 0.999

    # The weights are the ideal weights computed with the chosen candidate as the target's model.
    chosen_model = make_task_model(LQG, {**model._target.task, **wrong[estimator.chosen]})
    reference = TrajectoryBuffer(
        buffer.horizon, 1, 1, buffer.gamma, buffer.target_key, chosen_model, lambda c: make_task_model(c.env_id, c.task)
    )
    reference.add_dataset(model.dataset())
    family, theta = model.policy.density_family(), model.get_policy_params()
    np.testing.assert_allclose(buffer.log_mis_weights(family, theta), reference.log_mis_weights(family, theta), atol=1e-9)
    ideal = TrajectoryBuffer(
        buffer.horizon, 1, 1, buffer.gamma, buffer.target_key, model._target.model, lambda c: make_task_model(c.env_id, c.task)
    )
    ideal.add_dataset(model.dataset())
    assert not np.allclose(buffer.log_mis_weights(family, theta), ideal.log_mis_weights(family, theta), atol=1e-3)


def test_before_target_data_the_variance_term_prefers_the_sources_dynamics() -> None:
    # All sources at A = 1.3: the candidate with those dynamics makes the current policy's trajectories look like
    # the source data (small d_2); a far candidate does not.
    sources = collect_dataset(LQG, [{"A": 1.3}], [[-0.3], [-0.5]], episodes_per_pair=10, seed=2)
    model = discrete_model(LQG, sources, [{"A": 0.6}, {"A": 1.3}, {"A": 2.0}], policy_kwargs={"theta_init": [-0.4]})
    estimator = model.target_model_estimator
    assert estimator.chosen == 1
    assert estimator.bound[1] < estimator.bound[0] and estimator.bound[1] < estimator.bound[2]


def test_on_policy_d2_is_one() -> None:
    # One target batch of the current policy, no sources: q_alpha = p, so every simulated p / q_alpha is exactly 1.
    model = discrete_model(LQG, None, [{"A": 1.0}, {"A": 1.1}], adaptive_batch=False, batch_episodes=4, learning_rate=0.0)
    model.learn(1)
    log_d2, kl, alpha_tgt, alpha_0 = model.target_model_estimator.bound_terms(model.trajectory_buffer)
    np.testing.assert_allclose(log_d2, 0.0, atol=1e-12)
    assert alpha_tgt == 1.0 and alpha_0 == 1.0
    assert kl[0, 0] == 0.0 and kl[0, 1] > 0 and kl[1, 0] > 0


def test_candidates_can_be_the_source_tasks() -> None:
    policy = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
    tasks = [{"putter_length": 0.8, "friction": 0.1}, {"putter_length": 1.0, "friction": 0.131}]
    sources = collect_dataset(MINIGOLF, tasks, [[0.2, 3.0, -3.0, 1.4]], episodes_per_pair=5, seed=3, policy_kwargs=policy)
    model = discrete_model(
        MINIGOLF, sources, "sources", estimator_kwargs={"n_sim": 5}, n_min=5, ess_min=10, policy_kwargs=policy
    )
    estimator = model.target_model_estimator
    assert [c["putter_length"] for c in estimator.candidates] == [0.8]  # the second task is the target itself
    model.learn(100)
    assert estimator.chosen == 0 and np.isfinite(model.estimate_gradient()).all()


class LQRModel:
    """A candidate model of the wrong dimension (2-D states)."""

    def __init__(self) -> None:
        self.model = gym.make(LQR).unwrapped.transition_model

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return self.model.log_prob(obs, actions, next_obs)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.model.sample(obs, actions, rng)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"candidates": []}, r"candidates must be a non-empty list"),
        ({"candidates": {"A": 1.0}}, r"candidates must be a non-empty list"),
        ({"candidates": [3.0]}, r"candidates\[0\] must be a dict of task parameters or a model"),
        ({"candidates": "targets"}, r"candidates must be a list of tasks / models or 'sources'"),
        ({"candidates": [{"A": 1.0}], "prior": [0.5, 0.5]}, r"prior must be 1 positive finite numbers"),
        ({"candidates": [{"A": 1.0}], "n_sim": 0}, r"n_sim must be a positive integer"),
        ({"candidates": [{"A": 1.0}], "temperature": 2}, r"unexpected keyword argument 'temperature'"),
        ({"candidates": [{"A": 1.0}, {"C": 2.0}]}, r"candidates\[1\] .*cannot build the task"),
        ({"candidates": [{"A": 1.0}, LQRModel()]}, r"candidates\[1\] LQRModel #1: does not accept observations"),
        ({"candidates": [{"A": 1.0}, {"A": 1.0, "max_state": 0.0}]}, r"candidates\[1\]"),
        ({"candidates": "sources"}, r"candidates='sources' needs source tasks"),
    ],
)
def test_bad_candidates_are_refused_at_construction(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MISGPOMDP(LQG, model_estimator="discrete", model_estimator_kwargs=kwargs)


def test_candidates_with_other_spaces_are_refused() -> None:
    one_d = {"A": [[1.0]], "B": [[1.0]], "Q": [[0.9]], "R": [[0.9]]}  # a 1-D LQR: other spaces than the 2-D target
    with pytest.raises(ValueError, match=r"candidates\[0\] .*: spaces \(1,\) / \(1,\) differ from the target's \(2,\)"):
        MISGPOMDP(LQR, model_estimator="discrete", model_estimator_kwargs={"candidates": [one_d]})


MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}


def test_a_candidate_that_cannot_explain_the_data_is_dropped() -> None:
    # A putter half as long rolls at most a quarter as far: most target transitions have zero density under it. It is
    # the prior's choice before any data (index 0), so the first target batch arrives with zero density under the
    # current target model -- a modelling failure, not corrupt data: the batch is kept and the candidate dropped.
    model = discrete_model(
        MINIGOLF,
        None,
        [{"putter_length": 0.5}, {"putter_length": 1.0}],
        estimator_kwargs={"n_sim": 5},
        n_min=5,
        ess_min=10,
        policy_kwargs={**MINIGOLF_POLICY, "theta_init": [0.5, 8.0, -8.0, 4.0]},
    )
    estimator = model.target_model_estimator
    assert estimator.chosen == 0
    model.learn(100)
    assert estimator.posterior[0] == 0.0 and estimator.chosen == 1
    assert np.isfinite(model.estimate_gradient()).all()


def test_candidates_that_cannot_explain_the_data_are_an_error() -> None:
    model = discrete_model(
        MINIGOLF,
        None,
        [{"putter_length": 0.5}, {"putter_length": 0.4}],
        estimator_kwargs={"n_sim": 5},
        n_min=5,
        ess_min=10,
        policy_kwargs={**MINIGOLF_POLICY, "theta_init": [0.5, 8.0, -8.0, 4.0]},
    )
    with pytest.raises(ValueError, match="every candidate of the discrete model estimator gives zero density"):
        model.learn(100)


def test_the_choice_is_among_the_candidates_the_data_allow(lqg_sources: TrajectoryDataset) -> None:
    model = discrete_model(LQG, lqg_sources, [{"A": 1.0}, {"A": 1.1}, {"A": 0.9}])
    estimator = model.target_model_estimator
    # Candidate 0 has the smallest bound but gave zero density to a target transition: it cannot be the model.
    estimator._log_likelihood = np.array([-np.inf, -10.0, -12.0])
    estimator.bound_terms = lambda buffer: (np.array([-5.0, 0.0, 0.0]), np.zeros((3, 3)), 0.0, 0.0)  # type: ignore[method-assign]
    assert estimator._choose(model.trajectory_buffer) == 1  # equal bounds: the higher posterior
    estimator._log_likelihood = np.array([-1.0, -10.0, -12.0])
    assert estimator._choose(model.trajectory_buffer) == 0
