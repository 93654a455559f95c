"""
Exact resume: the state of every random stream of a run, saved in the model's zip and continued after ``load``
(the action sampler, the action space, the model estimator, each sub-env's ``np_random``).
"""

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_mistransfer.common.seeding import (
    RunSeeds,
    env_stream_states,
    generator_from_state,
    generator_state,
    restore_env_streams,
)
from sb3_mistransfer.common.user_warnings import warn_user


def stream_states(
    pending: dict[str, Any] | None,
    action_rng: np.random.Generator,
    action_space: spaces.Space,
    model_estimator: Any,
    env: VecEnv | None,
    mid_episode: np.ndarray | None,
) -> dict[str, Any]:
    """
    The JSON-able state of every random stream (the ones not restored yet after a ``load`` as they were saved).

    :param pending: the saved streams ``load`` has not put back yet (None: all were)
    :param action_rng: the policy sampler's generator
    :param action_space: the run's action space (its ``np_random``)
    :param model_estimator: the target-model estimator (its ``context.rng``, when it has one) or None
    :param env: the run's VecEnv (each sub-env's ``np_random``) or None
    :param mid_episode: which sub-envs stand inside an episode (None: unknown, the next batch resets)
    :return: the states, by stream
    """
    pending = pending or {}
    states: dict[str, Any] = {
        "policy": generator_state(action_rng),
        "action_space": generator_state(action_space.np_random),
        "model_estimator": pending.get("model_estimator"),
        "envs": pending.get("envs"),
        "envs_at_episode_start": pending.get("envs_at_episode_start"),
        "mid_episode": pending.get("mid_episode"),
    }
    context = getattr(model_estimator, "context", None)
    if context is not None and pending.get("model_estimator") is None:
        states["model_estimator"] = generator_state(context.rng)
    if env is not None and pending.get("envs") is None:
        states["envs"] = env_stream_states(env)
        # A sub-env that ended an episode at the end of the last batch already drew the next initial state
        # (the VecEnv's automatic reset): a resumed run redraws it from the stream as it was before that reset.
        states["envs_at_episode_start"] = getattr(env, "episode_start_streams", None)
        states["mid_episode"] = None if mid_episode is None else mid_episode.tolist()
    return states


def restore_streams(
    pending: dict[str, Any],
    action_rng: np.random.Generator,
    action_space: spaces.Space,
    model_estimator: Any,
    env: VecEnv | None,
    seeds: RunSeeds,
    seed: int | None,
    reset_num_timesteps: bool | None = None,
) -> tuple[np.random.Generator, dict[str, Any] | None]:
    """
    Continue the saved streams (from ``load``): the action sampler, action space and model estimator at once,
    the sub-envs at the next ``learn()`` (``reset_num_timesteps`` given), before the env's next reset.

    :param pending: the saved streams not restored yet (restored ones are taken out)
    :param action_rng: the policy sampler's generator (replaced by the saved one)
    :param action_space: the action space (its ``np_random`` is set)
    :param model_estimator: the target-model estimator (its ``context.rng`` is set) or None
    :param env: the VecEnv (each sub-env's ``np_random`` is set) or None
    :param seeds: the run's seeds (the env is seeded afresh from them when its streams cannot be restored)
    :param seed: the run's seed (None: the env is not seeded)
    :param reset_num_timesteps: ``learn()``'s argument; None outside ``learn()`` (the sub-envs wait)
    :return: the policy sampler's generator and what is still pending (None once the sub-envs were handled)
    """
    if "policy" in pending:
        action_rng = generator_from_state(pending.pop("policy"))
        action_space.np_random.bit_generator.state = pending.pop("action_space")
    context = getattr(model_estimator, "context", None)
    if context is not None and pending.get("model_estimator") is not None:
        # after the estimator's refit on the loaded data: later simulations continue the saved stream
        context.rng.bit_generator.state = pending.pop("model_estimator")
    if reset_num_timesteps is None or env is None:
        return action_rng, pending
    mid_episode = pending.get("mid_episode")
    states = pending.get("envs")
    if not reset_num_timesteps and mid_episode is not None and not any(mid_episode):
        # An uninterrupted run would go on from the observations of those automatic resets, without a reset.
        states = pending.get("envs_at_episode_start")
    if states is None or not restore_env_streams(env, states):
        warn_user(
            f"the random streams of the env ({type(env).__name__}) could not be restored from the saved "
            "model (saved without an env, a different number of sub-envs, or a VecEnv that does not expose "
            "them): the env is seeded afresh from the run's seed, and learning does not continue exactly as the "
            "uninterrupted run would",
        )
        if seed is not None:
            env.seed(seeds.integer("envs"))
    return action_rng, None
