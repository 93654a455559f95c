"""
Every VecEnv SB3 ships, as a user builds it with ``make_vec_env``: ``DummyVecEnv``, ``SubprocVecEnv`` (the env's
optional attributes are read through ``has_attr`` first: a missing one in ``get_attr`` kills the worker) and
``VecMonitor`` over it. A subprocess imports nothing of the test module, so its ids are given as
``envs:mistransfer/...`` (gymnasium imports ``envs``, which registers them, before making the env). Given the same
seed the learner sees the same random streams in every kind, so the runs agree: to the last bit between the
subprocess kinds, to float32 rounding against ``DummyVecEnv`` (which keeps rewards in a float32 buffer where a
subprocess VecEnv stacks the env's float64 rewards). ``VecNormalize`` is refused (its running statistics change
stored data), and so is, for the transfer estimators, a wrapper that changes the observations (``VecFrameStack``):
their weights use the transition densities of the env's own observations.
"""

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    SubprocVecEnv,
    VecCheckNan,
    VecEnv,
    VecFrameStack,
    VecMonitor,
    VecNormalize,
)

import envs  # noqa: F401  (registers mistransfer/*)
from sb3_mistransfer import MISGPOMDP, collect_dataset

LQG = "mistransfer/LQG1D-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"

CASES = {
    # env id, estimator, learner settings, source tasks (None: no sources)
    "lqg_pdcv_sources": (LQG, "PDCV", {"n_min": 4, "ess_min": 8, "learning_rate": 1e-2}, [{"A": 0.9, "B": 1.1}]),
    "cartpole_pdmis": (CARTPOLE, "PD-MIS", {"n_min": 4, "ess_min": 8, "learning_rate": 1e-2}, None),
}


def _learn(venv: VecEnv, case: str) -> tuple[np.ndarray, float, int]:
    env_id, estimator, settings, tasks = CASES[case]
    sources = None
    if tasks is not None:
        sources = collect_dataset(env_id, tasks=tasks, policy_params=[[-0.2], [-0.4]], episodes_per_pair=5, seed=1)
    try:
        model = MISGPOMDP(venv, sources=sources, estimator=estimator, seed=3, **settings)
        model.learn(total_timesteps=3 * 4 * model.trajectory_buffer.horizon)  # type: ignore[union-attr]
        return model.get_policy_params(), model.effective_sample_size(), model.dataset_size()
    finally:
        venv.close()


def _vec_env(kind: str, env_id: str) -> VecEnv:
    if kind == "dummy":
        return make_vec_env(env_id, n_envs=2, vec_env_cls=DummyVecEnv)
    if kind == "subproc":
        return make_vec_env(f"envs:{env_id}", n_envs=2, vec_env_cls=SubprocVecEnv)
    if kind == "subproc+vecmonitor":
        # VecMonitor over sub-envs that have a Monitor too: SB3 warns that the statistics are VecMonitor's.
        with pytest.warns(UserWarning, match="already wrapped with a `Monitor`"):
            return VecMonitor(make_vec_env(f"envs:{env_id}", n_envs=2, vec_env_cls=SubprocVecEnv))
    raise AssertionError(kind)


@pytest.mark.parametrize("case", sorted(CASES))
def test_subprocess_vec_env_learns_as_the_in_process_one(case: str) -> None:
    env_id = CASES[case][0]
    in_process = _learn(_vec_env("dummy", env_id), case)
    subprocess = _learn(_vec_env("subproc", env_id), case)
    monitored = _learn(_vec_env("subproc+vecmonitor", env_id), case)
    np.testing.assert_allclose(subprocess[0], in_process[0], rtol=1e-6, atol=0)
    assert subprocess[1] == pytest.approx(in_process[1], rel=1e-6)
    assert subprocess[2] == in_process[2]
    np.testing.assert_array_equal(monitored[0], subprocess[0])
    assert monitored[1:] == subprocess[1:]
    assert not np.array_equal(in_process[0], MISGPOMDP(make_vec_env(env_id, n_envs=2), seed=3).get_policy_params())


def test_subprocess_vec_env_of_a_plain_gymnasium_env() -> None:
    """Pendulum-v1 declares none of the optional attributes the learner asks for: each read must default."""
    venv = make_vec_env("Pendulum-v1", n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = MISGPOMDP(venv, estimator="GPOMDP", batch_episodes=2, seed=0)
        model.learn(total_timesteps=2 * 200)
        assert model.dataset_size() == 2
        assert np.all(np.isfinite(model.get_policy_params()))
    finally:
        venv.close()


def test_vec_normalize_over_a_subprocess_vec_env_is_refused_by_name() -> None:
    venv = VecNormalize(make_vec_env(f"envs:{LQG}", n_envs=2, vec_env_cls=SubprocVecEnv), norm_reward=False)
    try:
        with pytest.raises(ValueError, match=r"VecNormalize\(norm_"):
            MISGPOMDP(venv, estimator="GPOMDP")
    finally:
        venv.close()


@pytest.mark.filterwarnings("ignore:The environment is already wrapped with a `Monitor`")  # SB3's, meant here
@pytest.mark.parametrize("estimator", ["GPOMDP", "PDCV"])
def test_wrappers_that_keep_the_observations_learn_as_the_bare_vec_env(estimator: str) -> None:
    settings = {"estimator": estimator, "n_min": 4, "ess_min": 8, "batch_episodes": 4, "seed": 0}
    bare = MISGPOMDP(make_vec_env(LQG, n_envs=2), **settings).learn(400).get_policy_params()
    for wrap in (lambda v: VecCheckNan(v, raise_exception=True), VecMonitor):
        wrapped = MISGPOMDP(wrap(make_vec_env(LQG, n_envs=2)), **settings).learn(400).get_policy_params()
        np.testing.assert_array_equal(wrapped, bare)


def test_frame_stacking_works_for_gpomdp_and_is_refused_by_name_for_transfer() -> None:
    stacked = MISGPOMDP(VecFrameStack(make_vec_env(LQG, n_envs=2), n_stack=2), estimator="GPOMDP", batch_episodes=4, seed=0)
    stacked.learn(400)
    assert stacked.get_policy_params().shape == (2,)
    with pytest.raises(ValueError, match=r"observations Box.*\(2,\).* are not its sub-envs' .*\(1,\).*VecFrameStack"):
        MISGPOMDP(VecFrameStack(make_vec_env(LQG, n_envs=2), n_stack=2), estimator="PDCV")
