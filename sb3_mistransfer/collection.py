"""
Collecting source datasets: episodes of behaviour policies in the real environments (``gym.make(env_id, **task)``),
batched over every (task, policy) pair where the env has a batched version (:mod:`envs.vec_env`).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from envs.vec_env import FirstEpisodes, batching_problem
from sb3_mistransfer.common.components import Component
from sb3_mistransfer.common.distributions import (
    PolicyDensity,
    declared_policy_features,
    density_for_spaces,
    with_declared_features,
)
from sb3_mistransfer.common.episodes import EpisodeBatch
from sb3_mistransfer.common.tasks import env_identity
from sb3_mistransfer.common.transitions import env_actions
from sb3_mistransfer.dataset import TrajectoryDataset


def _episode_horizon(env: gym.Env) -> int:
    horizon = env.spec.max_episode_steps if env.spec is not None else None
    if horizon is None or horizon <= 0:
        raise ValueError(
            f"environment {env.spec.id if env.spec else env} has no finite horizon; pass max_episode_steps in the task"
        )
    return int(horizon)


def collect_dataset(
    env_id: str,
    tasks: Sequence[Mapping[str, Any]],
    policy_params: Sequence[Sequence[float]] | np.ndarray,
    episodes_per_pair: int,
    seed: int | None = None,
    policy: str = "LinearPolicy",
    policy_kwargs: Mapping[str, Any] | None = None,
) -> TrajectoryDataset:
    """
    Collect source data: ``episodes_per_pair`` episodes for every (task, behaviour parameters) pair.

    Each pair becomes one component. Episodes are generated in the real environment ``gym.make(env_id, **task)``
    with actions sampled from the behaviour policy's density (clipped to the action space for the env, stored
    unclipped). When the env has a batched version (every ``mistransfer/*`` id, see :mod:`envs.vec_env`), the
    episodes of every (task, policy) pair run at once, as the copies of one :class:`envs.vec_env.FirstEpisodes`:
    the same transitions as ``gym.make(env_id, **task)``, one pass over all tasks per time step.

    Seeding: task ``k`` gets child ``k`` of ``SeedSequence(seed)``, spawned into an env stream and a policy stream.
    Batched: the episodes of the task are copies ``i = p * episodes_per_pair + e`` (policy ``p``, episode ``e``)
    seeded from the env stream (copy ``i`` is reset with ``envs.vec_env.copy_seeds(env_stream, n)[i]``) and one
    generator of the policy stream draws every copy's action noise (one ``(n, action_dim)`` draw per step while any
    episode of the task runs), so the data are those of one ``envs.make_vec_env(env_id, n, env_stream, **task)`` per
    task, whichever tasks share the pass. Otherwise policy ``p`` gets child ``p`` of each
    stream: its episodes run one after the other in one env reset with that env seed, its actions drawn from that
    policy generator. The dataset is reproducible and no two generators share a stream.

    Each component records the task identity of its env (:mod:`sb3_mistransfer.common.tasks`: the env's
    ``gym.make`` kwargs with the entry point's defaults, then its ``task`` attribute), which a learner compares with
    its target's to tell its own dynamics from other tasks.

    :param env_id: gymnasium id (its package must be imported, e.g. ``import envs``)
    :param tasks: ``gym.make`` kwargs per source task (``max_episode_steps`` allowed)
    :param policy_params: flat behaviour parameters theta_j, one row per policy
    :param episodes_per_pair: episodes per (task, policy) pair
    :param seed: random seed
    :param policy: behaviour policy class name
    :param policy_kwargs: its keyword arguments (features, std); a linear policy without feature arguments uses the
        env's declared ``policy_features`` when it has them (minigolf), else the observation itself
    :return: the dataset
    """
    if isinstance(tasks, Mapping) or not isinstance(tasks, Sequence) or len(tasks) == 0:
        raise ValueError("tasks must be a non-empty list of dicts of gym.make kwargs")
    for k, task in enumerate(tasks):
        if not isinstance(task, Mapping):
            raise ValueError(f"tasks[{k}] must be a dict of gym.make kwargs, got {task!r}")
    if int(episodes_per_pair) != episodes_per_pair or episodes_per_pair < 1:
        raise ValueError(f"episodes_per_pair must be a positive integer, got {episodes_per_pair!r}")
    episodes_per_pair = int(episodes_per_pair)
    params = np.asarray(policy_params, dtype=np.float64)
    if params.ndim == 1:
        raise ValueError("policy_params must be a list of parameter vectors, e.g. [[-0.1], [-0.2]]")
    if params.ndim != 2 or params.shape[0] == 0 or not np.all(np.isfinite(params)):
        raise ValueError(f"policy_params must be a non-empty 2-D array of finite values, got shape {params.shape}")
    task_seeds = np.random.SeedSequence(seed).spawn(len(tasks))
    blocks: dict[int, EpisodeBatch] = {}
    components: list[Component] = []
    batched: list[_BatchedTask] = []
    for k, task in enumerate(tasks):
        make_kwargs = dict(task)
        env = gym.make(env_id, **make_kwargs)
        try:
            horizon = _episode_horizon(env)
            obs_space, action_space = env.observation_space, env.action_space
            if not isinstance(obs_space, gym.spaces.Box) or not isinstance(
                action_space, (gym.spaces.Box, gym.spaces.Discrete)
            ):
                raise ValueError(f"{env_id} must have a Box observation space and a Box or Discrete action space")
            kwargs = with_declared_features(policy, policy_kwargs, declared_policy_features(env))
            family = density_for_spaces(policy, kwargs, obs_space, action_space)
            if params.shape[1] != family.n_params:
                raise ValueError(
                    f"policy_params rows have {params.shape[1]} entries but {policy} with {dict(kwargs or {})} on "
                    f"{env_id} has {family.n_params} parameters"
                )
            # The task identity the learner compares with its target's (env.spec kwargs, then a `task` attribute).
            recorded_task = env_identity(env)[1]
            env_seed, policy_seed = task_seeds[k].spawn(2)
            if batching_problem(env) is None:
                batched.append(_BatchedTask(k, make_kwargs, horizon, family, env_seed, policy_seed))
            else:
                blocks[k] = _collect_sequential(env, horizon, family, params, episodes_per_pair, env_seed, policy_seed)
        finally:
            env.close()
        for theta in params:
            components.append(
                Component(
                    env_id=env_id,
                    task=recorded_task,
                    policy=policy,
                    policy_kwargs=family.kwargs(),
                    policy_params=theta,
                    origin="source",
                    info={"max_episode_steps": horizon},
                )
            )
    if batched:
        blocks.update(_collect_batched(env_id, batched, params, episodes_per_pair))
    return _assemble([blocks[k] for k in range(len(tasks))], components, episodes_per_pair)


@dataclass
class _BatchedTask:
    """A task whose episodes run in the batched pass, with its seeds."""

    index: int
    make_kwargs: dict[str, Any]
    horizon: int
    family: PolicyDensity
    env_seed: np.random.SeedSequence
    policy_seed: np.random.SeedSequence


def _collect_batched(
    env_id: str, tasks: list[_BatchedTask], params: np.ndarray, episodes_per_pair: int
) -> dict[int, EpisodeBatch]:
    """
    The episodes of every (task, policy) pair in one batched simulation (:class:`envs.vec_env.FirstEpisodes`): copy
    ``p * episodes_per_pair + e`` of a task runs policy ``p``; each time step samples every task's actions with its
    own policy generator (one ``(n, action_dim)`` draw per task while any of its episodes runs) and steps every
    running copy of every task.
    """
    n = params.shape[0] * episodes_per_pair
    family = tasks[0].family  # the same for every task of the env (its spaces are)
    simulation = FirstEpisodes(env_id, [t.make_kwargs for t in tasks], [n] * len(tasks), [t.env_seed for t in tasks])
    rngs = [np.random.default_rng(t.policy_seed) for t in tasks]
    policy_of_copy = np.repeat(np.arange(params.shape[0]), episodes_per_pair)
    horizon = max(t.horizon for t in tasks)
    total = simulation.n
    block = EpisodeBatch.empty(total, horizon, family.obs_dim, family.action_dim)
    action_shape: tuple[int, ...] = tuple(simulation.action_space.shape or ())
    obs = simulation.reset()
    actions = np.zeros((total, family.action_dim))
    for t in range(horizon):
        running = simulation.running.copy()
        for rng, task_rows in zip(rngs, simulation.rows, strict=True):
            if running[task_rows].any():
                actions[task_rows] = family.sample_per_row(params, policy_of_copy, obs[task_rows], rng)
        clipped = np.clip(actions, simulation.action_low, simulation.action_high).reshape((total, *action_shape))
        # whole columns: the simulation returns zeros for the finished episodes, whose padding stays zero
        next_obs, block.rewards[:, t], terminated, truncated = simulation.step(clipped)
        block.observations[:, t] = np.where(running[:, None], obs, 0.0)
        block.actions[:, t] = np.where(running[:, None], actions, 0.0)
        block.next_observations[:, t] = next_obs
        block.lengths += running
        block.terminated |= terminated
        block.truncated |= truncated
        if not simulation.running.any():
            break
        obs = next_obs
    if simulation.running.any():  # cannot happen: the time limit ends every episode by its task's horizon
        raise RuntimeError(f"{int(simulation.running.sum())} episodes did not end within the horizon {horizon}")
    return {task.index: block.select(rows) for task, rows in zip(tasks, simulation.rows, strict=True)}


def _collect_sequential(
    env: gym.Env,
    horizon: int,
    family: PolicyDensity,
    params: np.ndarray,
    episodes_per_pair: int,
    env_seed: np.random.SeedSequence,
    policy_seed: np.random.SeedSequence,
) -> EpisodeBatch:
    """Episodes one at a time in ``env`` (for envs without a batched version)."""
    n_policies = params.shape[0]
    block = EpisodeBatch.empty(n_policies * episodes_per_pair, horizon, family.obs_dim, family.action_dim)
    for p, (env_child, policy_child) in enumerate(zip(env_seed.spawn(n_policies), policy_seed.spawn(n_policies), strict=True)):
        reset_seed = int(env_child.generate_state(1)[0])
        rng = np.random.default_rng(policy_child)
        for episode in range(episodes_per_pair):
            row = p * episodes_per_pair + episode
            _run_episode(env, family, params[p], rng, reset_seed if episode == 0 else None, block, row)
    return block


def _run_episode(
    env: gym.Env,
    family: PolicyDensity,
    theta: np.ndarray,
    rng: np.random.Generator,
    seed: int | None,
    block: EpisodeBatch,
    row: int,
) -> None:
    obs, _ = env.reset(seed=seed)
    env_action = env_actions(env.action_space)
    sample = family.sampler(theta)
    terminated = truncated = False
    t = 0
    while not (terminated or truncated):
        flat_obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        action = sample(flat_obs[None], rng)[0]
        next_obs, reward, terminated, truncated, _ = env.step(env_action(action))
        block.observations[row, t] = flat_obs
        block.actions[row, t] = action
        block.rewards[row, t] = float(reward)
        block.next_observations[row, t] = np.asarray(next_obs, dtype=np.float64).reshape(-1)
        obs = next_obs
        t += 1
    block.lengths[row] = t
    # As SB3's VecEnvs report it: an episode that terminates at the time limit counts as terminated only.
    block.terminated[row] = bool(terminated)
    block.truncated[row] = bool(truncated) and not terminated


def _assemble(blocks: list[EpisodeBatch], components: list[Component], episodes_per_pair: int) -> TrajectoryDataset:
    """One dataset padded to the longest episode (as ``from_episodes``), components in (task, policy) order."""
    horizon = max(int(b.lengths.max()) for b in blocks)
    component = np.repeat(np.arange(len(components)), episodes_per_pair)
    return TrajectoryDataset.from_batch(EpisodeBatch.concatenate(blocks, horizon), component, components)


__all__ = ["collect_dataset"]
