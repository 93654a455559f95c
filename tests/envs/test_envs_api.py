"""Registration, checkers, spaces, step contract, validation, determinism and reward functions of every env."""

import importlib
import json
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from envs_testing import (
    ALL_TASKS,
    CARTPOLE,
    CASES,
    DISCRETE_CARTPOLE,
    LQG1D,
    LQR,
    MINIGOLF,
    OTHER_TASKS,
    assert_follows,
    make_unwrapped,
    one_step_outcomes,
    spec_noise,
    spec_probes,
    spec_reward,
    spec_terminal,
    wide_action,
)
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import envs

N_STEP = 1_500
# The paper's action ranges (±8 for LQG, [1e-5, 5] for minigolf) are deliberately not [-1, 1]: both checkers
# recommend a normalised box for these envs only, and nothing else may be emitted (a Discrete space has no range).
ACTION_RANGE_WARNINGS = ("recommend using a symmetric and normalized space", "recommend you to use a symmetric and normalized")
NORMALIZED_ACTIONS = {CARTPOLE, DISCRETE_CARTPOLE}


def test_registration() -> None:
    expected = {LQG1D: 20, LQR: 20, CARTPOLE: 200, DISCRETE_CARTPOLE: 200, MINIGOLF: 20}
    for env_id, steps in expected.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == steps
        assert isinstance(spec.entry_point, str) and spec.entry_point.startswith("envs.")
        assert gym.make(env_id).spec.max_episode_steps == steps
    assert set(envs.__all__) >= {"LQG1DEnv", "LQREnv", "ContinuousCartPoleEnv", "MinigolfEnv", "LQRModel", "MinigolfModel"}
    assert set(envs.__all__) >= {"DiscreteCartPoleEnv", "DiscreteCartPoleModel"}


def test_reimport_does_not_warn() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(envs)
        envs.register_envs()
    assert gym.spec(LQG1D).max_episode_steps == 20


# gymnasium's checker also notes that a gym.make env is wrapped (it recommends checking env.unwrapped).
WRAPPED_WARNING = "is different from the unwrapped version"


@pytest.mark.parametrize("wrapped", [False, True], ids=["unwrapped", "gym.make"])
@pytest.mark.parametrize("checker", [gym_check_env, sb3_check_env], ids=["gymnasium", "sb3"])
def test_env_checkers(case, checker, wrapped) -> None:
    env_id, kwargs = case
    env = gym.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        checker(env if wrapped else env.unwrapped)
    messages = [str(w.message) for w in record]
    expected = ACTION_RANGE_WARNINGS + ((WRAPPED_WARNING,) if wrapped and checker is gym_check_env else ())
    assert [m for m in messages if not any(p in m for p in expected)] == []
    range_warnings = [m for m in messages if any(p in m for p in ACTION_RANGE_WARNINGS)]
    assert (len(range_warnings) == 0) == (env_id in NORMALIZED_ACTIONS)


def test_spaces(case) -> None:
    env = make_unwrapped(case[0], **case[1])
    obs_space, act_space = env.observation_space, env.action_space
    assert obs_space.dtype == np.float64 and np.all(np.isfinite(obs_space.low)) and np.all(np.isfinite(obs_space.high))
    if isinstance(act_space, gym.spaces.Discrete):
        # gymnasium's convention (int64 indices from 0); the model takes one index per row
        assert case[0] == DISCRETE_CARTPOLE and act_space == gym.spaces.Discrete(2) and env.transition_model.act_dim == 1
    else:
        assert act_space.dtype == np.float32 and np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))
        assert env.transition_model.act_dim == act_space.shape[0]
    assert env.transition_model.obs_dim == obs_space.shape[0]
    assert isinstance(env.gamma, float)
    assert env.horizon == gym.spec(case[0]).max_episode_steps


def test_minigolf_spaces() -> None:
    env = make_unwrapped(MINIGOLF)
    assert env.observation_space.shape == (1,) and env.observation_space.high[0] == 20.0
    assert env.observation_space.low[0] < env.transition_model.min_next_position < 0.0
    np.testing.assert_allclose(env.action_space.low, 1e-5)
    np.testing.assert_allclose(env.action_space.high, 5.0)


def test_step_contract(case) -> None:
    env = make_unwrapped(case[0], **case[1])
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float64 and info == {}
    rng = np.random.default_rng(0)
    seen_info, seen_obs = [], []
    for _ in range(5):
        action = wide_action(env.action_space, rng)  # float64 and possibly out of bounds: the env clips
        obs, reward, terminated, truncated, info = env.step(action)
        assert type(reward) is float and type(terminated) is bool and truncated is False
        assert obs.dtype == np.float64 and obs in env.observation_space
        assert all(obs is not o for o in seen_obs) and all(info is not i for i in seen_info)
        seen_obs.append(obs)
        seen_info.append(info)
        obs[:] = 1e3  # mutating the returned obs must not touch the env state
        if terminated:
            env.reset()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(env.action_space.shape, np.nan))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(int(np.prod(env.action_space.shape)) + 1))


def test_step_before_reset_raises() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        envs.LQG1DEnv().step(np.zeros(1))


def test_action_clipping_in_step() -> None:
    env = make_unwrapped(LQG1D, noise_std=0.0)
    for big, clipped in [(np.array([100.0]), 8.0), (np.array([-1e6], dtype=np.float32), -8.0)]:
        env.reset(options={"initial_state": [1.0]})
        obs, reward, *_ = env.step(big)
        assert obs[0] == pytest.approx(1.0 + clipped) and reward == pytest.approx(-0.9 - 0.9 * clipped**2)
    with pytest.raises(ValueError, match="initial_state"):
        env.reset(options={"initial_state": [11.0]})


def test_render(case) -> None:
    env = gym.make(case[0], render_mode="rgb_array", **case[1])
    env.reset(seed=1)
    env.step(env.action_space.sample())
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (100, 400, 3) and frame.std() > 0
    assert "rgb_array" in env.metadata["render_modes"] and env.metadata["render_fps"] > 0
    assert make_unwrapped(case[0], **case[1]).render() is None
    with pytest.raises(ValueError, match="render_mode"):
        type(env.unwrapped)(render_mode="ansi", **case[1])


def _trajectory(env, seed: int, steps: int = 30) -> list[tuple]:
    rng = np.random.default_rng(seed)
    out = [tuple(env.reset(seed=seed)[0])]
    for _ in range(steps):
        obs, reward, terminated, _, _ = env.step(wide_action(env.action_space, rng))
        out.append((*obs, reward, terminated))
        if terminated:
            out.append(tuple(env.reset()[0]))
    return out


def test_seed_determinism(case) -> None:
    env = make_unwrapped(case[0], **case[1])
    first = _trajectory(env, seed=7)
    assert _trajectory(make_unwrapped(case[0], **case[1]), seed=7) == first
    assert _trajectory(env, seed=8) != first


@pytest.mark.parametrize("name", sorted(OTHER_TASKS))
def test_task_round_trip(name) -> None:
    env_id, kwargs = OTHER_TASKS[name]
    env = make_unwrapped(env_id, **kwargs)
    task = env.task
    assert json.loads(json.dumps(task)) == task
    assert set(kwargs) <= set(task)
    for key, value in kwargs.items():
        assert task[key] == value
    rebuilt = make_unwrapped(env_id, **task)
    assert rebuilt.task == task and repr(rebuilt.transition_model) == repr(env.transition_model)
    assert _trajectory(rebuilt, seed=3) == _trajectory(env, seed=3)
    assert make_unwrapped(env_id).task != task
    task["noise_std"] = -1.0  # a copy: the env's task is not mutated
    assert env.task["noise_std"] != -1.0


def test_default_tasks() -> None:
    assert make_unwrapped(LQG1D).task == {
        "A": 1.0,
        "B": 1.0,
        "noise_std": 0.3,
        "max_state": 10.0,
        "max_action": 8.0,
        "initial_state_bound": 10.0,
        "Q": 0.9,
        "R": 0.9,
    }
    lqr = make_unwrapped(LQR).task
    assert lqr["A"] == lqr["B"] == np.eye(2).tolist() and lqr["Q"] == lqr["R"] == (0.9 * np.eye(2)).tolist()
    assert make_unwrapped(CARTPOLE).task == {"masscart": 1.0, "length": 0.5, "noise_std": 0.05, "pseudo_likelihood_std": None}
    assert make_unwrapped(CARTPOLE, pseudo_likelihood_std=0.3).task["noise_std"] == 0.0
    assert make_unwrapped(DISCRETE_CARTPOLE).task == {"masscart": 1.0, "length": 0.5, "noise_std": 0.05}
    assert make_unwrapped(DISCRETE_CARTPOLE).gamma == 0.99
    assert make_unwrapped(MINIGOLF).task == {"putter_length": 1.0, "friction": 0.131, "hole_size": 0.10, "noise_std": 0.3}
    assert make_unwrapped(MINIGOLF).gamma == 1.0 and make_unwrapped(LQG1D).gamma == 0.99 == make_unwrapped(CARTPOLE).gamma


BAD_KWARGS = [
    (LQG1D, {"A": float("nan")}, "A"),
    (LQG1D, {"B": float("inf")}, "B"),
    (LQG1D, {"A": "one"}, "A"),
    (LQG1D, {"noise_std": -0.1}, "noise_std"),
    (LQG1D, {"max_state": 0.0}, "max_state"),
    (LQG1D, {"max_action": -1.0}, "max_action"),
    (LQG1D, {"initial_state_bound": -1.0}, "initial_state_bound"),
    (LQG1D, {"initial_state_bound": 11.0}, "initial_state_bound"),
    (LQG1D, {"Q": -0.5}, "Q"),
    (LQG1D, {"R": 0.0}, "R"),
    (LQR, {"A": [[1.0, 0.0]]}, "A"),
    (LQR, {"A": [1.0, 2.0]}, "A"),
    (LQR, {"B": [[1.0], [1.0], [1.0]]}, "B"),
    (LQR, {"B": [[1.0, float("nan")], [0.0, 1.0]]}, "B"),
    (LQR, {"Q": [[1.0, 0.5], [0.0, 1.0]]}, "Q"),
    (LQR, {"Q": [[-1.0, 0.0], [0.0, 1.0]]}, "Q"),
    (LQR, {"R": [[1.0]]}, "R"),
    (LQR, {"R": [[0.0, 0.0], [0.0, 1.0]]}, "R"),
    (LQR, {"noise_std": float("nan")}, "noise_std"),
    (LQR, {"max_state": -2.0}, "max_state"),
    (CARTPOLE, {"masscart": 0.0}, "masscart"),
    (CARTPOLE, {"masscart": -1.0}, "masscart"),
    (CARTPOLE, {"length": 0.0}, "length"),
    (CARTPOLE, {"length": float("nan")}, "length"),
    (CARTPOLE, {"noise_std": -0.01}, "noise_std"),
    (CARTPOLE, {"pseudo_likelihood_std": 0.0}, "pseudo_likelihood_std"),
    (CARTPOLE, {"pseudo_likelihood_std": -0.3}, "pseudo_likelihood_std"),
    (CARTPOLE, {"pseudo_likelihood_std": 0.3, "noise_std": 0.05}, "noise_std"),
    (DISCRETE_CARTPOLE, {"masscart": 0.0}, "masscart"),
    (DISCRETE_CARTPOLE, {"length": float("nan")}, "length"),
    (DISCRETE_CARTPOLE, {"length": [0.5, 0.6]}, "length"),
    (DISCRETE_CARTPOLE, {"noise_std": -0.01}, "noise_std"),
    (DISCRETE_CARTPOLE, {"noise_std": None}, "noise_std"),
    (MINIGOLF, {"putter_length": 0.0}, "putter_length"),
    (MINIGOLF, {"putter_length": float("inf")}, "putter_length"),
    (MINIGOLF, {"friction": -0.1}, "friction"),
    (MINIGOLF, {"friction": 0.0}, "friction"),
    (MINIGOLF, {"hole_size": 0.03}, "hole_size"),
    (MINIGOLF, {"hole_size": float("nan")}, "hole_size"),
    (MINIGOLF, {"noise_std": -0.3}, "noise_std"),
    (MINIGOLF, {"putter_length": 4.0, "friction": 0.1}, "putter_length"),  # would roll past the observation bound
    (MINIGOLF, {"putter_length": 1.0, "friction": 0.005}, "friction"),
]


@pytest.mark.parametrize(("env_id", "kwargs", "name"), BAD_KWARGS)
def test_validation(env_id, kwargs, name) -> None:
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        gym.make(env_id, **kwargs)


@pytest.mark.parametrize("name", sorted(OTHER_TASKS) + ["default_" + n for n in sorted(CASES)])
def test_rewards_and_terminations_follow_the_paper(name) -> None:
    # step, reward_fn and is_terminal against the paper's formulas written out in envs_testing (not envs' code)
    env_id, kwargs = OTHER_TASKS[name] if name in OTHER_TASKS else CASES[name.removeprefix("default_")]
    env = make_unwrapped(env_id, **kwargs)
    rng = np.random.default_rng(11)
    rows = []
    env.reset(seed=11)
    for step in range(400):
        state = env.state
        action = wide_action(env.action_space, rng)
        obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((state, action, obs, reward, terminated))
        if terminated or truncated or step % 20 == 19:
            env.reset()
    s, a, s2, r, term = (np.array(col) for col in zip(*rows, strict=True))
    expected_reward, expected_terminal = spec_reward(env_id, env.task, s, a, s2), spec_terminal(env_id, s2)
    np.testing.assert_allclose(r, expected_reward, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(term, expected_terminal)
    np.testing.assert_allclose(env.reward_fn(s, a, s2), expected_reward, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(env.is_terminal(s2), expected_terminal)
    assert env.reward_fn(s, a, s2).shape == (len(rows),) and env.is_terminal(s2).dtype == bool
    if env_id == MINIGOLF:  # short and holed shots occurred (and lost ones in the default task's small hole)
        assert {-1.0, 0.0} <= set(r.tolist()) and (-100.0 in r) == (name == "default_minigolf")
    if env_id == CARTPOLE:
        assert term.any() and not term.all()


@pytest.mark.parametrize("name", sorted(ALL_TASKS))
def test_step_follows_the_paper_dynamics(name) -> None:
    # The noise read back from step's outcomes with the paper's dynamics (envs_testing) has the paper's law, and the
    # deterministic coordinates are exactly the paper's.
    env_id, kwargs = ALL_TASKS[name]
    env = make_unwrapped(env_id, **kwargs)
    for i, (state, action) in enumerate(spec_probes(name, env)):
        outcomes = one_step_outcomes(env, state, action, N_STEP, seed=300 + i)
        states, actions = np.tile(state, (N_STEP, 1)), np.tile(action, (N_STEP, 1))
        noise, residual, law = spec_noise(env_id, env.task, states, actions, outcomes)
        np.testing.assert_allclose(residual, 0.0, atol=1e-12)
        assert_follows(noise, law, (name, state.tolist(), action.tolist()))


def test_models_are_picklable_and_shape_checked(case) -> None:
    env = make_unwrapped(case[0], **case[1])
    model = env.transition_model
    clone = pickle.loads(pickle.dumps(model))
    obs = np.stack([env.observation_space.sample() * 0.01 for _ in range(6)])
    act = np.stack([env.action_space.sample() for _ in range(6)])
    nxt = model.sample(obs, act, np.random.default_rng(0))
    np.testing.assert_array_equal(clone.log_prob(obs, act, nxt), model.log_prob(obs, act, nxt))
    assert model.log_prob(obs, act, nxt).shape == (6,) and np.all(np.isfinite(model.log_prob(obs, act, nxt)))
    assert model.mean(obs, act).shape == obs.shape
    assert not any(isinstance(v, gym.Env) for v in vars(model).values())
    with pytest.raises(ValueError, match="next_obs"):
        model.log_prob(obs, act, nxt[:-1])
    with pytest.raises(ValueError, match="actions"):
        model.mean(obs, act.reshape(6, -1)[:, :0])  # (a Discrete space samples (6,) indices; the model takes both)
    with pytest.raises(ValueError, match="obs"):
        model.mean(obs[0], act)


def test_model_attributes() -> None:
    assert make_unwrapped(LQG1D, A=0.9, B=1.1).transition_model.A == 0.9
    m = make_unwrapped(LQG1D, A=0.9, B=1.1).transition_model
    assert (m.A, m.B, m.noise_std, m.max_state, m.max_action) == (0.9, 1.1, 0.3, 10.0, 8.0)
    lqr = make_unwrapped(LQR, **OTHER_TASKS["lqr"][1]).transition_model
    np.testing.assert_array_equal(lqr.A, OTHER_TASKS["lqr"][1]["A"])
    np.testing.assert_array_equal(lqr.B, [[1.0], [0.5]])
    cp = make_unwrapped(CARTPOLE, masscart=0.9, length=0.4).transition_model
    assert (cp.masscart, cp.length, cp.noise_std, cp.pseudo_likelihood_std) == (0.9, 0.4, 0.05, None)
    dcp = make_unwrapped(DISCRETE_CARTPOLE, masscart=0.9, length=0.4, noise_std=0.1).transition_model
    assert (dcp.masscart, dcp.length, dcp.noise_std, dcp.force_mag) == (0.9, 0.4, 0.1, 10.0)
    assert dcp.params() == {"masscart": 0.9, "length": 0.4, "noise_std": 0.1}
    assert repr(dcp) == "DiscreteCartPoleModel(masscart=0.9, length=0.4, noise_std=0.1)"
    mg = make_unwrapped(MINIGOLF, putter_length=0.8, friction=0.1).transition_model
    assert (mg.putter_length, mg.friction, mg.noise_std) == (0.8, 0.1, 0.3)
    assert envs.LQG1DModel(A=0.9, B=1.1).params() == m.params()


def test_horizon_without_registry() -> None:
    assert envs.LQG1DEnv().horizon == 20 and envs.ContinuousCartPoleEnv().horizon == 200
    assert envs.DiscreteCartPoleEnv().horizon == 200
