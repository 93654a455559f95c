"""
Guards of MISGPOMDP: step sizes checked before every step, behaviour-policy metadata checked against the actions,
empty sources, batches within the budget and the ESS cap, the default log interval, VecNormalize.
"""

import dataclasses
import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.behaviour_check import FALSE_ALARM_RATE, BehaviourPolicyMismatchWarning
from sb3_mistransfer.common.distributions import PAPER_LOG_STD, density_family
from sb3_mistransfer.mis_gpomdp import mis_gpomdp as mis_gpomdp_module

LQG = "mistransfer/LQG1D-v0"
LQR = "mistransfer/LQR-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"
LQG_T = 20
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20, "bias": True}


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    """Two tasks x two gains x 10 episodes."""
    return collect_dataset(
        LQG, tasks=[{"A": 0.8, "B": 1.1}, {"A": 1.2}], policy_params=[[-0.1], [-0.3]], episodes_per_pair=10, seed=0
    )


class ThetaRecorder(BaseCallback):
    """theta at every rollout start and the batch size at every rollout end."""

    def __init__(self) -> None:
        super().__init__()
        self.thetas: list[np.ndarray] = []
        self.batches: list[int] = []

    def _on_rollout_start(self) -> None:
        self.thetas.append(self.model.get_policy_params())

    def _on_rollout_end(self) -> None:
        self.batches.append(self.model.batch_size_episodes)

    def _on_step(self) -> bool:
        return True


# -- item 2: step sizes -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1e-5])
def test_a_schedule_that_turns_bad_stops_training_before_the_step(bad: float) -> None:
    def schedule(progress_remaining: float) -> float:
        return 1e-4 if progress_remaining > 0.5 else bad

    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=2, learning_rate=schedule, seed=0)
    recorder = ThetaRecorder()
    with pytest.raises(ValueError, match=r"learning_rate must be a finite number >= 0, got .*progress_remaining=0\.4"):
        model.learn(10 * LQG_T, callback=recorder)  # 5 iterations: progress 0.8, 0.6, then 0.4 is refused
    assert model._n_updates == 2
    assert len(recorder.thetas) == 3
    assert not np.array_equal(recorder.thetas[1], recorder.thetas[0])  # the good steps were taken ...
    np.testing.assert_array_equal(model.get_policy_params(), recorder.thetas[2])  # ... the refused one changed nothing
    assert np.all(np.isfinite(model.policy.theta.detach().numpy()))


# -- item 3: behaviour policy against the actions -----------------------------------------------------------------


def _with_component(dataset: TrajectoryDataset, j: int, **changes: Any) -> TrajectoryDataset:
    tampered = dataset.copy()
    tampered.components[j] = dataclasses.replace(tampered.components[j], **changes)
    return tampered


MISMATCHES = {
    "log_std -50": {
        "policy_kwargs": {"features": "identity", "degree": 1, "scale": 1.0, "bias": False, "log_std_init": -50.0}
    },
    "log_std +5": {"policy_kwargs": {"features": "identity", "degree": 1, "scale": 1.0, "bias": False, "log_std_init": 5.0}},
    "std x 2": {"policy_kwargs": {"log_std_init": PAPER_LOG_STD + math.log(2.0)}},
    "gain off by 0.1": {"policy_params": np.array([-0.4])},
}


@pytest.mark.parametrize("change", sorted(MISMATCHES))
def test_a_mismatched_component_is_named_in_a_warning(lqg_sources: TrajectoryDataset, change: str) -> None:
    tampered = _with_component(lqg_sources, 3, **MISMATCHES[change])
    with pytest.warns(BehaviourPolicyMismatchWarning, match=r"source component 3 \(mistransfer/LQG1D-v0 .*not explained"):
        MISGPOMDP(LQG, sources=tampered, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", BehaviourPolicyMismatchWarning)  # the untouched components pass
        MISGPOMDP(LQG, sources=tampered.select_components([0, 1, 2]), seed=0)


def test_strict_refuses_a_mismatched_component_and_keeps_the_buffer(lqg_sources: TrajectoryDataset) -> None:
    model = MISGPOMDP(LQG, sources=lqg_sources, seed=0)
    buffer: TrajectoryBuffer = model.trajectory_buffer
    n, components = len(buffer), buffer.n_components
    tampered = _with_component(lqg_sources, 1, **MISMATCHES["log_std -50"])
    with pytest.raises(ValueError, match=r"source component 1 .*not explained by its recorded behaviour policy"):
        buffer.add_dataset(tampered, strict=True)
    assert (len(buffer), buffer.n_components) == (n, components)  # nothing of the dataset was added
    buffer.add_dataset(tampered.select_components([0, 2, 3]), strict=True)
    assert buffer.n_components == components + 3


def test_a_warning_filter_turns_the_check_into_an_error(lqg_sources: TrajectoryDataset) -> None:
    tampered = _with_component(lqg_sources, 0, **MISMATCHES["log_std +5"])
    with warnings.catch_warnings():
        warnings.simplefilter("error", BehaviourPolicyMismatchWarning)
        with pytest.raises(BehaviourPolicyMismatchWarning, match=r"source component 0"):
            MISGPOMDP(LQG, sources=tampered, seed=0)


#: correctly recorded data of every shipped env: (tasks, behaviour parameters, policy kwargs, episodes per pair)
CORRECT_DATA = {
    LQG: ([{"A": 0.9}, {"B": 1.1}], [[-0.1 * k] for k in range(1, 11)], None, 2),
    LQR: ([{}], [[-0.3, 0.0, 0.0, -0.3], [0.1, 0.2, -0.5, 0.0], [0.0, 0.0, 0.0, 0.0], [-0.5, 0.1, 0.1, -0.5]], None, 2),
    CARTPOLE: ([{"masscart": 0.9}], [[0.0, 0.0, 0.0, 0.0], [0.02, 0.1, 0.6, 0.2]], None, 2),
    MINIGOLF: ([{"friction": 0.1}], [[0.5, 1.0, 0.0, 0.0], [0.3, 5.9, -6.0, 2.8]], MINIGOLF_POLICY, 3),
}


def _components(env_id: str, seeds: range) -> list[tuple[Any, ...]]:
    tasks, params, policy_kwargs, episodes = CORRECT_DATA[env_id]
    out = []
    for seed in seeds:
        data = collect_dataset(env_id, tasks, params, episodes, seed=seed, policy_kwargs=policy_kwargs)
        for j, meta in enumerate(data.components):
            rows = data.rows(j)
            family = density_family(meta.policy, meta.policy_kwargs, data.obs_dim, data.action_dim)
            out.append((data, j, family, meta, data.observations[rows], data.actions[rows], data.mask[rows]))
    return out


def _check_calibration(env_id: str, seeds: range) -> None:
    """
    On correct data no component is refused (strict add_dataset), and the test is calibrated: at level 0.05 the
    number of rejections of K independent components is Binomial(K, 0.05); it must lie in that law's central 99.9%.
    """
    components = _components(env_id, seeds)
    rejections = sum(
        f.behaviour_test(m.policy_params, o, a, k, false_alarm_rate=0.05).rejected for _, _, f, m, o, a, k in components
    )
    n = len(components)
    low, high = stats.binom.ppf(0.0005, n, 0.05), stats.binom.isf(0.0005, n, 0.05)
    assert low <= rejections <= high, f"{env_id}: {rejections} of {n} components rejected at level 0.05"
    assert not any(f.behaviour_test(m.policy_params, o, a, k).rejected for _, _, f, m, o, a, k in components), (
        f"correct data of {env_id} flagged at the false-alarm rate {FALSE_ALARM_RATE}"
    )
    # ... and through the public path (a strict add refuses any flagged component)
    for data, _, _, _, _, _, _ in components[:: len(CORRECT_DATA[env_id][1]) * len(CORRECT_DATA[env_id][0])][:5]:
        model = MISGPOMDP(env_id, estimator="PD-MIS", policy_kwargs=CORRECT_DATA[env_id][2], seed=0)
        model.trajectory_buffer.add_dataset(data, strict=True)


@pytest.mark.parametrize(
    ("env_id", "n_seeds"), [(LQG, 10), (LQR, 25), (CARTPOLE, 25), (MINIGOLF, 50)], ids=["lqg", "lqr", "cartpole", "minigolf"]
)
def test_correct_data_of_every_env_passes_the_check(env_id: str, n_seeds: int) -> None:
    _check_calibration(env_id, range(n_seeds))


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [LQG, LQR, CARTPOLE, MINIGOLF])
def test_correct_data_passes_the_check_over_many_seeds(env_id: str) -> None:
    _check_calibration(env_id, range(100, 100 + 250 // len(CORRECT_DATA[env_id][1])))


# -- item 4: empty sources ----------------------------------------------------------------------------------------


def test_empty_sources_warn_that_the_run_is_sample_reuse(lqg_sources: TrajectoryDataset) -> None:
    empty = lqg_sources.select_components([])
    assert len(empty) == 0
    with pytest.warns(UserWarning, match=r"sources is an empty dataset.*plain sample reuse"):
        model = MISGPOMDP(LQG, sources=empty, n_min=3, ess_min=5, seed=0)
    assert len(model.trajectory_buffer) == 0
    model.learn(1)
    assert model.trajectory_buffer.n_components == model.trajectory_buffer.n_target_components == 1


# -- item 5: combinations refused at construction ----------------------------------------------------------------


def test_single_episode_source_components_are_refused_for_crossfit(lqg_sources: TrajectoryDataset) -> None:
    single = collect_dataset(LQG, tasks=[{"A": 0.9}], policy_params=[[-0.2]], episodes_per_pair=1, seed=0)
    with pytest.raises(ValueError, match=r"source components \[0\] have a single trajectory.*cv_fit='insample'"):
        MISGPOMDP(LQG, sources=single, estimator="PDCV")
    MISGPOMDP(LQG, sources=single, estimator="PDCV", cv_fit="insample")  # fine without cross-fitting
    MISGPOMDP(LQG, sources=single, estimator="PD-MIS")  # and without control variates


# -- item 6: budgets and the ESS cap -----------------------------------------------------------------------------


def test_a_large_ess_min_stays_within_the_budget() -> None:
    model = MISGPOMDP(LQG, n_min=5, ess_min=500, seed=0)
    model.learn(300)
    assert model.num_timesteps == 300  # 15 episodes, not the 500 the ESS rule asks for
    model.learn(10, reset_num_timesteps=False)  # 10 more steps: one batch of n_min episodes (90 steps past)
    assert model.num_timesteps == 300 + 5 * LQG_T


@pytest.mark.parametrize(("env_id", "n_envs"), [(LQG, 1), (LQG, 2), (CARTPOLE, 1), (CARTPOLE, 3)])
def test_runs_never_exceed_the_budget_by_more_than_n_min_episodes(env_id: str, n_envs: int) -> None:
    env = DummyVecEnv([lambda: gym.make(env_id)] * n_envs)
    model = MISGPOMDP(env, estimator="PD-MIS", n_min=3, ess_min=40, learning_rate=1e-3, seed=1)
    horizon = model.trajectory_buffer.horizon
    for budget in (1, 137, 1000):
        model.learn(budget)
        # n_min episodes past the budget, and with n_envs sub-envs up to n_envs - 1 more (the steps of sub-envs that
        # wait for the others to finish their quotas of the last batch)
        assert budget <= model.num_timesteps <= budget + (3 + n_envs - 1) * horizon


def test_the_ess_rule_is_used_when_the_budget_allows_it() -> None:
    recorder = ThetaRecorder()
    model = MISGPOMDP(LQG, estimator="PD-MIS", n_min=3, ess_min=17, seed=0)
    model.learn(10_000, callback=recorder)
    assert recorder.batches[0] == 17  # no data yet: max(n_min, ceil(ess_min))
    assert max(recorder.batches) <= 17 and min(recorder.batches) >= 3


def test_the_ess_rule_is_capped_with_a_warning() -> None:
    recorder = ThetaRecorder()
    model = MISGPOMDP(LQG, estimator="PD-MIS", n_min=3, ess_min=1e6, max_batch_episodes=12, seed=0)
    with pytest.warns(UserWarning, match=r"the ESS rule asks for more than max_batch_episodes=12 episodes"):
        model.learn(60 * LQG_T, callback=recorder)
    assert recorder.batches == [12] * 5
    assert model.max_batch_episodes == 12
    default = MISGPOMDP(LQG, seed=0)
    assert default.max_batch_episodes == mis_gpomdp_module.DEFAULT_MAX_BATCH_EPISODES == 1000


def test_the_budget_cap_is_not_saved_with_the_model(tmp_path: Any) -> None:
    model = MISGPOMDP(LQG, n_min=3, ess_min=30, seed=0)
    model.learn(3 * LQG_T)
    assert model._budget_steps is None  # only set while learn() runs
    assert model.next_batch_size() == 30
    model.save(tmp_path / "agent.zip")
    assert MISGPOMDP.load(tmp_path / "agent.zip", env=LQG).next_batch_size() == model.next_batch_size()


# -- item 9: log interval -----------------------------------------------------------------------------------------


class CountingLogger(Logger):
    """Counts dumps and remembers the iterations dumped, writing nothing."""

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.dumped: list[int] = []

    def dump(self, step: int = 0) -> None:
        self.dumped.append(int(self.name_to_value.get("time/iterations", -1)))
        super().dump(step)


@pytest.mark.parametrize(("log_interval", "expected"), [("auto", 25), (1, 100), (10, 10), (None, 0)])
def test_log_tables_per_run(log_interval: Any, expected: int) -> None:
    model = MISGPOMDP(LQG, estimator="GPOMDP", batch_episodes=5, seed=0)  # 100 iterations of 100 steps
    logger = CountingLogger()
    model.set_logger(logger)
    if log_interval == "auto":
        model.learn(10_000)  # the default
    else:
        model.learn(10_000, log_interval=log_interval)
    assert model._n_updates == 100
    assert len(logger.dumped) == expected
    if expected:
        assert logger.dumped[-1] == 100  # the last iteration is always written


def test_auto_log_interval_on_a_terminating_env() -> None:
    # cart-pole episodes are much shorter than the horizon: the tables are spaced in env steps, not iterations
    model = MISGPOMDP(CARTPOLE, estimator="GPOMDP", batch_episodes=2, learning_rate=1e-3, seed=0)
    logger = CountingLogger()
    model.set_logger(logger)
    model.learn(8_000)
    assert model._n_updates > 40  # ~160 steps per iteration
    assert 20 <= len(logger.dumped) <= 25


def test_bad_log_interval() -> None:
    with pytest.raises(ValueError, match=r"log_interval must be 'auto', a positive int or None, got 0"):
        MISGPOMDP(LQG, estimator="GPOMDP", seed=0).learn(100, log_interval=0)


# -- item 10: VecNormalize ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("norm_obs", "norm_reward", "match"),
    [
        (False, True, r"VecNormalize\(norm_reward=True\) rescales the rewards by running statistics"),
        (True, False, r"VecNormalize\(norm_obs=True\) rescales the observations"),
        (True, True, r"VecNormalize\(norm_obs=True, norm_reward=True\) rescales the observations and rewards"),
    ],
)
def test_vec_normalize_names_what_it_changes(norm_obs: bool, norm_reward: bool, match: str) -> None:
    env = VecNormalize(DummyVecEnv([lambda: gym.make(LQG)]), norm_obs=norm_obs, norm_reward=norm_reward)
    with pytest.raises(ValueError, match=match):
        MISGPOMDP(env, seed=0)


def test_vec_normalize_that_changes_nothing_is_accepted() -> None:
    env = VecNormalize(DummyVecEnv([lambda: gym.make(LQG)]), norm_obs=False, norm_reward=False)
    model = MISGPOMDP(env, n_min=3, ess_min=3, seed=0)
    model.learn(1)
    stored = model.trajectory_buffer.rewards[model.trajectory_buffer.mask]
    assert np.all(stored <= 0)  # the raw LQG rewards (normalised rewards would be centred)
