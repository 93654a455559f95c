"""
Batched simulation (``envs.make_vec_env``): SB3's VecEnv contract, step-for-step equality with SB3's
``DummyVecEnv`` over ``Monitor(gym.make(...))`` seeded the same way, the same transition and episode distributions
as the gymnasium env (two-sample tests with independent seeds), seeding, attributes and errors.
"""

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import ALL_TASKS, CARTPOLE, CASES, DISCRETE_CARTPOLE, LQG1D, LQR, MINIGOLF, probes
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy import stats
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import envs
from envs import LQG1DModel, MisTransferVecEnv, make_vec_env
from envs.vec_env import batching_problem, copy_seeds
from sb3_mistransfer.mis_gpomdp.target import describe_target

#: family-wise level of each test function's two-sample tests (Bonferroni over the tests it runs)
ALPHA = 1e-3


def random_actions(rng: np.random.Generator, n: int, space: gym.spaces.Box | gym.spaces.Discrete) -> np.ndarray:
    """
    Actions well beyond the bounds too (the dynamics must clip them as the single env does); for a ``Discrete`` space
    uniform int64 indices of shape ``(n,)``, as SB3's algorithms pass them.
    """
    if isinstance(space, gym.spaces.Discrete):
        return space.start + rng.integers(space.n, size=n)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    centre, half = (low + high) / 2.0, (high - low) / 2.0
    return (centre + 1.5 * half * rng.uniform(-1.0, 1.0, size=(n, *space.shape))).astype(np.float32)


def seeded_dummy(env_id: str, task: dict[str, Any], seeds: list[int]) -> DummyVecEnv:
    """SB3's DummyVecEnv over Monitor(gym.make) whose sub-env i is reset with ``seeds[i]``."""
    dummy = DummyVecEnv([lambda: Monitor(gym.make(env_id, **task)) for _ in seeds])
    dummy._seeds = list(seeds)
    return dummy


# -- exact equality with DummyVecEnv --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ALL_TASKS))
def test_copies_step_exactly_like_seeded_dummy_vec_env(name: str) -> None:
    env_id, task = ALL_TASKS[name]
    n = 4
    venv = make_vec_env(env_id, n_envs=n, **task)
    dummy = seeded_dummy(env_id, task, list(venv.seed(11)))
    np.testing.assert_array_equal(venv.reset(), dummy.reset())
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(120):
        actions = random_actions(rng, n, venv.action_space)
        obs, rewards, dones, infos = venv.step(actions)
        obs_d, rewards_d, dones_d, infos_d = dummy.step(actions)
        np.testing.assert_array_equal(obs, obs_d)
        assert obs.dtype == obs_d.dtype and obs.shape == obs_d.shape
        # DummyVecEnv rounds rewards to float32; ours are the float64 values it rounded.
        assert rewards.dtype == np.float64
        np.testing.assert_array_equal(rewards.astype(np.float32), rewards_d)
        np.testing.assert_array_equal(dones, dones_d)
        for info, info_d in zip(infos, infos_d, strict=True):
            assert list(info) == list(info_d)
            assert info["TimeLimit.truncated"] == info_d["TimeLimit.truncated"]
            if "terminal_observation" in info:
                np.testing.assert_array_equal(info["terminal_observation"], info_d["terminal_observation"])
            if "episode" in info:
                episodes += 1
                assert info["episode"]["l"] == info_d["episode"]["l"]
                assert info["episode"]["r"] == pytest.approx(info_d["episode"]["r"], abs=1e-6)
    assert episodes >= n, "the run must cover episode ends and auto-resets"


def test_time_limit_and_terminal_at_the_same_step() -> None:
    """An episode that terminates on its last allowed step is terminated, not time-limited (as DummyVecEnv)."""
    venv = make_vec_env(MINIGOLF, n_envs=2, seed=0, max_episode_steps=1)
    venv.set_options([{"initial_state": [0.5]}, {"initial_state": [19.0]}])
    venv.reset()
    _, _, dones, infos = venv.step(np.array([[5.0], [1e-5]], dtype=np.float32))
    assert dones.tolist() == [True, True]
    assert infos[0]["TimeLimit.truncated"] is False  # holed or lost: terminal
    assert infos[1]["TimeLimit.truncated"] is True  # still short of the hole: cut by the limit


# -- same distributions as the gymnasium env (independent seeds) ----------------------------------------------------


def two_sample_p_values(batched: np.ndarray, single: np.ndarray) -> list[float]:
    """
    Per column: two-sample KS (any difference of the distributions) and Brown-Forsythe (a difference of spread,
    where KS has little power). A column constant in both samples must be the same constant.
    """
    p_values = []
    for column in range(batched.shape[1]):
        a, b = batched[:, column], single[:, column]
        if np.ptp(a) == 0.0 and np.ptp(b) == 0.0:
            assert a[0] == b[0]
            continue
        p_values.append(float(stats.ks_2samp(a, b).pvalue))
        p_values.append(float(stats.levene(a, b, center="median").pvalue))
    return p_values


@pytest.mark.parametrize("name", sorted(CASES))
def test_transition_kernel_matches_the_single_env(name: str) -> None:
    """
    From each probe (s, a): 1500 next states from 1500 copies of one batched step vs 1500 single-env steps (another
    seed). Two-sample tests per state component, Bonferroni-corrected to a family-wise level ALPHA. Catches copies
    that share a stream (identical draws), a noise scale off by 20 %, a state or action clipped differently.
    """
    env_id, task = CASES[name]
    n = 1500
    single = gym.make(env_id, **task)
    single.reset(seed=1)
    p_values: list[float] = []
    for state, action in probes(name, single.unwrapped):
        venv = make_vec_env(env_id, n_envs=n, seed=2, **task)
        venv.set_options({"initial_state": state})
        venv.reset()
        batched, _, _, infos = venv.step(np.tile(action, (n, 1)))
        batched = np.array([info.get("terminal_observation", obs) for obs, info in zip(batched, infos, strict=True)])
        assert np.all(np.isfinite(batched))
        if single.unwrapped.transition_model.noise_std > 0:  # the pseudo-likelihood cart-pole steps deterministically
            assert np.unique(batched, axis=0).shape[0] > n // 2, "copies must draw independent noise"
        reference = []
        for _ in range(n):
            single.reset(options={"initial_state": state})
            reference.append(single.step(action)[0])
        p_values += two_sample_p_values(batched, np.array(reference))
    # (the deterministic pseudo-likelihood cart-pole only has constant columns, checked equal)
    assert np.all(np.isfinite(p_values))
    assert not p_values or min(p_values) > ALPHA / len(p_values), p_values


def run_batched_episodes(env_id: str, task: dict[str, Any], theta: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, ...]:
    """First episode of each of ``n`` copies under ``a = theta . phi(s) + N(0, 0.1)``: initial states, returns, lengths."""
    venv = make_vec_env(env_id, n_envs=n, seed=seed, **task)
    rng = np.random.default_rng(seed + 1)
    obs = venv.reset()
    starts = obs.copy()
    returns, lengths, running = np.zeros(n), np.zeros(n, dtype=np.int64), np.ones(n, dtype=bool)
    while running.any():
        actions = policy_action(env_id, theta, obs, rng)
        obs, rewards, dones, _ = venv.step(actions)
        returns += np.where(running, rewards, 0.0)
        lengths += running
        running &= ~dones
    return starts, returns, lengths


def run_single_episodes(env_id: str, task: dict[str, Any], theta: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, ...]:
    env = gym.make(env_id, **task)
    rng = np.random.default_rng(seed + 1)
    starts, returns, lengths = [], np.zeros(n), np.zeros(n, dtype=np.int64)
    for k in range(n):
        obs, _ = env.reset(seed=seed if k == 0 else None)
        starts.append(obs)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy_action(env_id, theta, obs[None], rng)[0])
            returns[k] += reward
            lengths[k] += 1
            done = terminated or truncated
    return np.array(starts), returns, lengths


def policy_action(env_id: str, theta: np.ndarray, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if env_id == DISCRETE_CARTPOLE:  # bang-bang: push right when theta . s plus the same noise is positive
        return (obs @ theta + math.sqrt(0.1) * rng.standard_normal(obs.shape[0]) > 0.0).astype(np.int64)
    if env_id == MINIGOLF:  # the paper's cubic features [1, s/20, (s/20)^2, (s/20)^3]
        s = obs[:, :1] / 20.0
        features = np.concatenate([np.ones_like(s), s, s**2, s**3], axis=1)
    else:
        features = obs
    return features @ theta[:, None] + math.sqrt(0.1) * rng.standard_normal((obs.shape[0], 1))


def length_chi_square_p_value(a: np.ndarray, b: np.ndarray) -> float:
    """Chi-square test of homogeneity of two episode-length samples, length bins merged to >= 10 per bin."""
    values, counts = np.unique(np.concatenate([a, b]), return_counts=True)
    edges, total = [values[0]], 0
    for value, count in zip(values, counts, strict=True):
        total += count
        if total >= 10:
            edges.append(value + 1)
            total = 0
    edges[-1] = values[-1] + 1
    if len(edges) < 3:
        return 1.0 if np.array_equal(np.sort(a), np.sort(b)) else 0.0
    table = np.array([np.histogram(a, edges)[0], np.histogram(b, edges)[0]])
    return float(stats.chi2_contingency(table[:, table.sum(axis=0) > 0]).pvalue)


EPISODE_CASES = {
    "lqg1d": (LQG1D, {}, [-0.4]),
    "lqr": (LQR, {"B": [[1.0], [0.5]]}, [-0.3, -0.2]),
    "cartpole": (CARTPOLE, {}, [0.0, 0.0, 0.0, 0.0]),  # falls after ~10-60 steps
    "discrete_cartpole": (DISCRETE_CARTPOLE, {}, [0.0, 0.0, 0.0, 0.0]),  # coin flips: falls after ~10-50 steps
    "minigolf": (MINIGOLF, {}, [0.2, 2.0, -1.0, 0.5]),  # a mix of short, holed and lost putts
}


@pytest.mark.parametrize("name", sorted(EPISODE_CASES))
def test_episode_distribution_matches_the_single_env(name: str) -> None:
    """
    300 episodes each (batched copies vs one single env, other seeds): KS and Brown-Forsythe on every initial-state
    component, KS on the returns, chi-square on the lengths; Bonferroni over the tests run. Covers termination, truncation and
    the auto-reset (the batched episodes start right after earlier ones ended in other copies).
    """
    env_id, task, theta = EPISODE_CASES[name]
    theta = np.asarray(theta, dtype=np.float64)
    starts_b, returns_b, lengths_b = run_batched_episodes(env_id, task, theta, 300, seed=3)
    starts_s, returns_s, lengths_s = run_single_episodes(env_id, task, theta, 300, seed=4)
    p_values = [*two_sample_p_values(starts_b, starts_s), float(stats.ks_2samp(returns_b, returns_s).pvalue)]
    if len(np.unique(np.concatenate([lengths_b, lengths_s]))) > 1:
        p_values.append(length_chi_square_p_value(lengths_b, lengths_s))
    assert min(p_values) > ALPHA / len(p_values), p_values


# -- the VecEnv contract --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CASES))
def test_reset_and_step_shapes_dtypes_and_infos(name: str) -> None:
    env_id, task = CASES[name]
    n = 5
    venv = make_vec_env(env_id, n_envs=n, seed=0, **task)
    space = venv.observation_space
    obs = venv.reset()
    assert obs.shape == (n, *space.shape) and obs.dtype == space.dtype
    assert all(o in space for o in obs)
    assert venv.reset_infos == [{} for _ in range(n)]
    rng = np.random.default_rng(1)
    saw_done = False
    for _ in range(60):
        obs, rewards, dones, infos = venv.step(random_actions(rng, n, venv.action_space))
        assert obs.shape == (n, *space.shape) and obs.dtype == space.dtype
        assert all(o in space for o in obs)
        assert rewards.shape == (n,) and rewards.dtype == np.float64 and np.all(np.isfinite(rewards))
        assert dones.shape == (n,) and dones.dtype == bool
        assert isinstance(infos, list) and len(infos) == n
        assert len({id(info) for info in infos}) == n
        for done, info in zip(dones, infos, strict=True):
            assert isinstance(info["TimeLimit.truncated"], bool)
            assert ("terminal_observation" in info) == bool(done) == ("episode" in info)
            if done:
                saw_done = True
                assert info["terminal_observation"] in space
                assert set(info["episode"]) == {"r", "l", "t"}
    assert saw_done


def test_returned_arrays_are_never_the_state_buffer() -> None:
    venv = make_vec_env(LQG1D, n_envs=3, seed=0)
    obs = venv.reset()
    obs += 100.0
    state = np.array(venv.get_attr("state"))
    assert np.all(np.abs(state) <= 10.0)
    new_obs = venv.step(np.zeros((3, 1), dtype=np.float32))[0]
    new_obs[:] = 0.0
    assert not np.array_equal(np.array(venv.get_attr("state")).reshape(3, 1), new_obs)


class OneCopy(gym.Env):
    """A gymnasium view of copy 0 of a one-copy VecEnv, so that the gymnasium and SB3 env checkers can run on it."""

    def __init__(self, env_id: str, **task: Any) -> None:
        self.venv = make_vec_env(env_id, n_envs=1, **task)
        self.observation_space = self.venv.observation_space
        self.action_space = self.venv.action_space
        self.spec = self.venv.get_attr("spec")[0]
        self.metadata = self.venv.metadata

    @property
    def _np_random(self) -> np.random.Generator | None:  # type: ignore[override]
        return self.venv.get_attr("np_random", [0])[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self.venv.seed(seed)
        if options:
            self.venv.set_options(options)
        return self.venv.reset()[0], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, rewards, dones, infos = self.venv.step(np.asarray(action)[None])
        truncated = infos[0]["TimeLimit.truncated"]
        if dones[0]:
            obs = infos[0]["terminal_observation"][None]
        return obs[0], float(rewards[0]), bool(dones[0]) and not truncated, truncated, {}


@pytest.mark.parametrize("name", sorted(CASES))
def test_env_checkers_on_one_copy(name: str) -> None:
    env_id, task = CASES[name]
    with warnings.catch_warnings():
        # Our action spaces are not [-1, 1] (LQG, minigolf); the checkers say so and nothing else.
        warnings.filterwarnings("ignore", message=".*(symmetric|normalized|action space).*")
        gym_check_env(OneCopy(env_id, **task), skip_render_check=True)
        sb3_check_env(OneCopy(env_id, **task), warn=True, skip_render_check=True)


def test_attributes_answer_like_dummy_vec_env() -> None:
    """What MISGPOMDP reads (describe_target) and the other task attributes, as DummyVecEnv over gym.make answers them."""
    task = {"masscart": 0.8, "length": 0.4, "max_episode_steps": 50}
    venv = make_vec_env(CARTPOLE, n_envs=3, seed=0, **task)
    dummy = DummyVecEnv([lambda: gym.make(CARTPOLE, **task) for _ in range(3)])
    for name in ("spec", "task", "gamma", "horizon", "render_mode", "metadata"):
        assert venv.get_attr(name) == dummy.get_attr(name), name
    assert venv.get_attr("spec", indices=[1])[0].max_episode_steps == 50
    assert [m.params() for m in venv.get_attr("transition_model")] == [m.params() for m in dummy.get_attr("transition_model")]
    target, target_d = describe_target(venv, None), describe_target(dummy, None)
    assert (target.env_id, target.task, target.key, target.horizon, target.gamma) == (
        target_d.env_id,
        target_d.task,
        target_d.key,
        target_d.horizon,
        target_d.gamma,
    )
    assert target.horizon == 50
    s = np.random.default_rng(0).normal(0.0, 0.05, size=(6, 4))
    a, s2 = np.ones((6, 1)), np.zeros((6, 4))
    np.testing.assert_array_equal(target.reward_fn(s, a, s2), target_d.reward_fn(s, a, s2))  # type: ignore[misc]
    assert venv.has_attr("transition_model") and not venv.has_attr("no_such_attribute")
    with pytest.raises(AttributeError):
        venv.get_attr("no_such_attribute")
    assert venv.get_attr("unwrapped")[0] is venv.get_attr("unwrapped")[2]


def test_per_copy_attributes() -> None:
    venv = make_vec_env(LQG1D, n_envs=3, seed=0)
    assert venv.get_attr("state") == [None, None, None]
    obs = venv.reset()
    np.testing.assert_array_equal(np.array(venv.get_attr("state")), obs)
    generators = venv.get_attr("np_random")
    assert len({id(g) for g in generators}) == 3
    np.testing.assert_array_equal(venv.get_attr("state", indices=[2])[0], obs[2])


def test_set_attr_changes_the_task_of_every_copy() -> None:
    venv = make_vec_env(LQG1D, n_envs=4, seed=0)
    venv.reset()
    venv.set_attr("transition_model", LQG1DModel(A=0.5, B=2.0, noise_std=0.0))
    assert venv.get_attr("transition_model")[3].A == 0.5
    state = np.array(venv.get_attr("state"))
    obs, *_ = venv.step(np.full((4, 1), 0.25, dtype=np.float32))
    np.testing.assert_allclose(obs, 0.5 * state + 2.0 * 0.25, rtol=1e-12)
    venv.set_attr("gamma", 0.5)
    assert venv.get_attr("gamma") == [0.5] * 4
    with pytest.raises(ValueError, match="share one task"):
        venv.set_attr("gamma", 0.9, indices=[0, 1])
    with pytest.raises(ValueError, match="per-copy"):
        venv.set_attr("state", np.zeros(1))


def test_env_method_render_and_images() -> None:
    venv = make_vec_env(CARTPOLE, n_envs=3, seed=0, render_mode="rgb_array")
    single = gym.make(CARTPOLE, render_mode="rgb_array")
    venv.reset()
    state = venv.get_attr("state", indices=[1])[0]
    single.reset(options={"initial_state": state})
    frames = venv.env_method("render")
    assert len(frames) == 3 and frames[0].shape == single.render().shape and frames[0].dtype == np.uint8
    np.testing.assert_array_equal(frames[1], single.render())
    np.testing.assert_array_equal(venv.get_images()[1], frames[1])
    assert venv.render(mode="rgb_array").ndim == 3  # tiled by SB3
    assert make_vec_env(LQG1D, n_envs=2).get_images() == [None, None]
    lqg = make_vec_env(LQG1D, n_envs=2)
    assert lqg.env_method("optimal_gain") == [gym.make(LQG1D).unwrapped.optimal_gain()] * 2
    assert lqg.env_method("expected_return", [-0.3], 0.3, indices=[1]) == [
        gym.make(LQG1D).unwrapped.expected_return([-0.3], 0.3)
    ]
    with pytest.raises(ValueError, match="VecEnv's step"):
        lqg.env_method("step", np.zeros(1))


def test_monitor_statistics_and_vec_monitor() -> None:
    venv = make_vec_env(MINIGOLF, n_envs=4, seed=5)
    assert venv.env_is_wrapped(Monitor) == [True] * 4
    assert venv.env_is_wrapped(gym.wrappers.TimeLimit) == [True] * 4
    assert venv.env_is_wrapped(gym.wrappers.RecordEpisodeStatistics) == [False] * 4
    plain = make_vec_env(MINIGOLF, n_envs=4, seed=5, monitor=False)
    assert plain.env_is_wrapped(Monitor) == [False] * 4
    monitored = VecMonitor(plain)
    venv.reset()
    monitored.reset()
    returns = np.zeros(4)
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(30):
        actions = rng.uniform(0.5, 5.0, size=(4, 1)).astype(np.float32)
        _, rewards, dones, infos = venv.step(actions)
        _, rewards_m, _, infos_m = monitored.step(actions)
        np.testing.assert_array_equal(rewards, rewards_m)
        returns += rewards
        for k in np.flatnonzero(dones):
            assert infos[k]["episode"]["r"] == pytest.approx(returns[k], abs=1e-6)
            assert infos[k]["episode"]["l"] == infos_m[k]["episode"]["l"]
            assert infos[k]["episode"]["r"] == pytest.approx(infos_m[k]["episode"]["r"], abs=1e-4)  # VecMonitor: float32
            returns[k] = 0.0
            ended += 1
    assert ended > 4


# -- seeding ---------------------------------------------------------------------------------------------------------


def test_seed_gives_each_copy_its_own_documented_stream() -> None:
    n = 6
    venv = make_vec_env(MINIGOLF, n_envs=n)
    seeds = venv.seed(7)
    assert list(seeds) == copy_seeds(7, n) and len(set(seeds)) == n
    # Copy i is gym.make(...).reset(seed=seeds[i]): same initial state.
    obs = venv.reset()
    expected = [gym.make(MINIGOLF).reset(seed=s)[0] for s in seeds]
    np.testing.assert_array_equal(obs, np.array(expected))
    # Integers and SeedSequences: spawned children, never seed + i (which would share streams between seeds 7 and 8).
    assert not set(copy_seeds(7, n)) & set(copy_seeds(8, n))
    sequence = np.random.SeedSequence(7)
    assert copy_seeds(np.random.SeedSequence(7), n) == copy_seeds(7, n)
    assert copy_seeds(sequence, n) != copy_seeds(sequence, n), "spawning from a SeedSequence advances it"
    for bad in (-1, 1.5, "7", True):
        with pytest.raises(ValueError, match="seed must be"):
            venv.seed(bad)  # type: ignore[arg-type]


def test_same_seed_same_trajectories_other_seed_or_none_other_ones() -> None:
    def rollout(seed: int | None) -> np.ndarray:
        venv = make_vec_env(CARTPOLE, n_envs=3, seed=seed)
        observations = [venv.reset()]
        for _ in range(40):
            observations.append(venv.step(np.zeros((3, 1), dtype=np.float32))[0])
        return np.array(observations)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))
    assert not np.array_equal(rollout(None), rollout(None))
    unseeded = rollout(None)
    assert not np.array_equal(unseeded[:, 0], unseeded[:, 1])


def test_reseeding_and_reset_without_seed() -> None:
    venv = make_vec_env(LQG1D, n_envs=2, seed=1)
    first = venv.reset()
    again = venv.reset()  # continues every copy's stream
    assert not np.array_equal(first, again)
    venv.seed(1)
    np.testing.assert_array_equal(venv.reset(), first)


def test_reset_options() -> None:
    venv = make_vec_env(LQG1D, n_envs=3, seed=0)
    venv.set_options([{"initial_state": [1.5]}, {}, {"initial_state": [-2.0]}])
    obs = venv.reset()
    assert obs[0, 0] == 1.5 and obs[2, 0] == -2.0 and abs(obs[1, 0]) <= 10.0
    assert not np.array_equal(venv.reset()[[0, 2]], obs[[0, 2]]), "options apply to one reset only"
    venv.set_options({"initial_state": [11.0]})
    with pytest.raises(ValueError, match="outside the observation space"):
        venv.reset()


# -- errors ------------------------------------------------------------------------------------------------------------


def test_errors() -> None:
    venv = make_vec_env(LQG1D, n_envs=2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 1)))
    venv.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(2, \*\(1,\)\)"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"finite; copies \[1\]"):
        venv.step(np.array([[0.0], [np.nan]]))
    for n_envs in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="n_envs must be a positive integer"):
            MisTransferVecEnv(LQG1D, n_envs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="task must be a dict"):
        MisTransferVecEnv(LQG1D, 2, task=[("A", 1.0)])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="A must be finite"):
        make_vec_env(LQG1D, n_envs=2, A=float("inf"))
    with pytest.raises(TypeError):
        make_vec_env(LQG1D, n_envs=2, no_such_parameter=1.0)
    with pytest.raises(ValueError, match="Pendulum-v1 has no batched version: PendulumEnv is not a MisTransferEnv"):
        make_vec_env("Pendulum-v1", n_envs=2)


def test_batching_problem() -> None:
    assert batching_problem(gym.make(LQR)) is None
    assert batching_problem(gym.make(MINIGOLF, max_episode_steps=5)) is None
    assert "RecordEpisodeStatistics" in str(batching_problem(gym.wrappers.RecordEpisodeStatistics(gym.make(LQG1D))))

    class Shifted(envs.LQG1DEnv):
        def step(self, action: Any) -> Any:
            return super().step(np.asarray(action) + 1.0)

    assert "overrides step" in str(batching_problem(Shifted()))


def test_lazy_import_keeps_import_envs_light() -> None:
    import subprocess
    import sys

    code = "import sys, envs; assert 'stable_baselines3' not in sys.modules; envs.make_vec_env; print('ok')"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.stdout.strip() == "ok", result.stderr
