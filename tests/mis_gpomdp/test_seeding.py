"""
Seeding: every generator of a run comes from one ``SeedSequence(seed)``, and seeded ``learn()`` stays unbiased.

If the policy sampler and the env were seeded with the same integer they would share one PCG64 stream, and each
action's noise would replay a transition or reset draw the env made a few steps before: actions then correlate
with states and every estimate of a seeded run is biased. The statistical tests below go through ``learn()`` itself
with a different seed per replication, on the first batch of 5 episodes of a small LQG (horizon 5, bounds
inactive) at theta = -0.3, against the closed-form gradient -5.84 (:mod:`mis_gpomdp.monte_carlo`, 4 s.e.).

They are about seeding, whose failure is gross: with the action sampler on the env's stream (the bug, rebuilt in
:func:`first_batch_gradient`) REINFORCE without baseline averages -28.4 over the 400 seeds (z = -9.3), PD-MIS
-17.3 (z = -6.8), GPOMDP -10.5 (z = -4.8). Detectable relative bias (measured with these seeds): REINFORCE
without baseline 1.00, GPOMDP 0.66, PD-MIS 0.80, PDCV with seeded sources (200 seeds) 0.26; the power check
rebuilds the bug on 250 seeds (REINFORCE without baseline: -24.7, z = -6.8). The estimators' own unbiasedness at
10% is tested in ``test_unbiased`` and ``test_unbiased_terminating``.
"""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

import envs  # noqa: F401
from mis_gpomdp.monte_carlo import check
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.distributions import PAPER_LOG_STD
from sb3_mistransfer.common.seeding import STREAMS, RunSeeds

ENV_ID = "mistransfer/LQG1D-v0"
HORIZON = 5
THETA = -0.3
# Bounds far away so that the closed-form gradient is exact (as in transfer_problems.LQG).
INACTIVE = {"max_state": 1e6, "max_action": 1e6, "initial_state_bound": 2.0, "noise_std": 0.5}
N_REPS = 400
#: stated power (measured with these seeds, rounded up): estimator -> detectable relative bias
DETECTABLE = {"REINFORCE": 1.05, "GPOMDP": 0.7, "PD-MIS": 0.85, "PDCV": 0.3}


class FirstGradient(BaseCallback):
    """Records the estimate on the first batch, before the first update changes theta."""

    def __init__(self) -> None:
        super().__init__()
        self.gradient: np.ndarray | None = None

    def _on_rollout_end(self) -> None:
        if self.gradient is None:
            self.gradient = self.model.estimate_gradient()  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return True


def make_env() -> gym.Env:
    return gym.make(ENV_ID, max_episode_steps=HORIZON, **INACTIVE)


def exact_gradient() -> float:
    u = make_env().unwrapped
    return float(u.return_gradient(THETA, float(np.exp(PAPER_LOG_STD)), horizon=HORIZON, gamma=0.99))  # type: ignore[attr-defined]


def first_batch_gradient(seed: int, shared_stream: bool = False, **kwargs: object) -> float:
    """
    The estimate on the first batch of a run seeded with ``seed``.

    :param shared_stream: the bug: draw the actions from the stream of the env's reset seed
    """
    model = MISGPOMDP("LinearPolicy", make_env(), policy_kwargs={"theta_init": [THETA]}, seed=seed, **kwargs)
    if shared_stream:  # the env is reset with the integer seed model._seeds.integer("envs") (+ 0 for the first env)
        model._action_rng = np.random.default_rng(model._seeds.integer("envs"))
    recorder = FirstGradient()
    model.learn(total_timesteps=1, callback=recorder)
    assert recorder.gradient is not None
    return float(recorder.gradient[0])


def test_streams_are_spawned_children_of_one_sequence() -> None:
    seeds = RunSeeds(7)
    draws = {name: seeds.generator(name).standard_normal(8) for name in STREAMS}
    same_integer = np.random.default_rng(7).standard_normal(8)  # what a gym env seeded with 7 draws from
    for name, values in draws.items():
        assert not np.allclose(values, same_integer), f"stream {name} replays default_rng(seed)"
        for other, other_values in draws.items():
            assert other == name or not np.allclose(values, other_values)
    # Reproducible: the same seed gives the same streams; env seeds are integers distinct from the run's seed.
    np.testing.assert_array_equal(RunSeeds(7).generator("policy").standard_normal(8), draws["policy"])
    assert RunSeeds(7).integer("envs") == seeds.integer("envs") != 7


def test_policy_noise_is_not_the_envs_noise() -> None:
    model = MISGPOMDP("LinearPolicy", make_env(), policy_kwargs={"theta_init": [THETA]}, seed=3)
    model.learn(total_timesteps=1)
    buffer = model.trajectory_buffer
    assert buffer is not None
    action_noise = (buffer.actions[:, :, 0] - THETA * buffer.observations[:, :, 0]) / np.exp(PAPER_LOG_STD)
    transition_noise = (buffer.next_observations[:, :, 0] - buffer.observations[:, :, 0] - buffer.actions[:, :, 0]) / 0.5
    # Same-stream seeding made each action noise equal an earlier transition draw: no value may repeat.
    assert not np.any(np.isclose(action_noise.reshape(-1, 1), transition_noise.reshape(1, -1), rtol=0, atol=1e-12))


@pytest.mark.parametrize(
    ("estimator", "kwargs"),
    [
        ("REINFORCE", {"baseline": "none", "batch_episodes": 5}),
        ("GPOMDP", {"batch_episodes": 5}),
        ("PD-MIS", {"n_min": 5, "ess_min": 5}),
    ],
)
def test_seeded_learn_is_unbiased(estimator: str, kwargs: dict) -> None:
    values = np.array([first_batch_gradient(seed, estimator=estimator, **kwargs) for seed in range(N_REPS)])
    result = check(values, exact_gradient())
    assert result.unbiased, result.describe(f"{estimator} over {N_REPS} seeds")
    assert result.detectable <= DETECTABLE[estimator], result.describe(f"{estimator}: less power than stated")


def test_the_check_rejects_an_action_sampler_on_the_envs_stream() -> None:
    # The bug these tests were written for, on 250 of the seeds: the check above must see it.
    values = np.array(
        [first_batch_gradient(seed, True, estimator="REINFORCE", baseline="none", batch_episodes=5) for seed in range(250)]
    )
    assert not check(values, exact_gradient()).unbiased


def test_seeded_learn_with_seeded_sources_is_unbiased() -> None:
    # Sources collected with the same seed as the learner: collect_dataset's streams are spawned too.
    tasks = [{"A": 0.95, "B": 1.05, **INACTIVE}, {"A": 1.05, "B": 0.92, **INACTIVE}]
    values = []
    for seed in range(N_REPS // 2):
        sources = collect_dataset(
            ENV_ID, [{**t, "max_episode_steps": HORIZON} for t in tasks], [[-0.2], [-0.4]], episodes_per_pair=5, seed=seed
        )
        values.append(first_batch_gradient(seed, estimator="PDCV", sources=sources, n_min=5, ess_min=5))
    result = check(np.array(values), exact_gradient())
    assert result.unbiased, result.describe("PDCV with seeded sources")
    assert result.detectable <= DETECTABLE["PDCV"], result.describe("PDCV with seeded sources: less power than stated")
