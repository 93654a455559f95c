"""
Exact resume: the state of every random stream of a run, saved in the model's zip and continued after ``load``
(the action sampler, the action space, the model estimator, each sub-env's ``np_random``).
"""

from typing import TYPE_CHECKING, Any

from sb3_mistransfer.common.seeding import env_stream_states, generator_from_state, generator_state, restore_env_streams
from sb3_mistransfer.common.user_warnings import warn_user

if TYPE_CHECKING:
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP


def stream_states(model: "MISGPOMDP") -> dict[str, Any]:
    """The JSON-able state of every random stream (the ones not restored yet after a ``load`` as they were saved)."""
    pending = model._pending_streams or {}
    states: dict[str, Any] = {
        "policy": generator_state(model._action_rng),
        "action_space": generator_state(model.action_space.np_random),
        "model_estimator": pending.get("model_estimator"),
        "envs": pending.get("envs"),
        "envs_at_episode_start": pending.get("envs_at_episode_start"),
        "mid_episode": pending.get("mid_episode"),
    }
    context = getattr(model.target_model_estimator, "context", None)
    if context is not None and pending.get("model_estimator") is None:
        states["model_estimator"] = generator_state(context.rng)
    if model.env is not None and pending.get("envs") is None:
        states["envs"] = env_stream_states(model.env)
        # A sub-env that ended an episode at the end of the last batch already drew the next initial state
        # (the VecEnv's automatic reset): a resumed run redraws it from the stream as it was before that reset.
        states["envs_at_episode_start"] = getattr(model.env, "episode_start_streams", None)
        states["mid_episode"] = None if model._mid_episode is None else model._mid_episode.tolist()
    return states


def restore_streams(model: "MISGPOMDP", reset_num_timesteps: bool | None = None) -> None:
    """
    Continue the saved streams (from ``load``): the action sampler, action space and model estimator at once,
    the sub-envs at the next ``learn()`` (``reset_num_timesteps`` given), before the env's next reset.
    """
    pending = model._pending_streams
    if pending is None:
        return
    if "policy" in pending:
        model._action_rng = generator_from_state(pending.pop("policy"))
        model.action_space.np_random.bit_generator.state = pending.pop("action_space")
    context = getattr(model.target_model_estimator, "context", None)
    if context is not None and pending.get("model_estimator") is not None:
        # after the estimator's refit on the loaded data: later simulations continue the saved stream
        context.rng.bit_generator.state = pending.pop("model_estimator")
    if reset_num_timesteps is None or model.env is None:
        return
    model._pending_streams = None
    mid_episode = pending.get("mid_episode")
    states = pending.get("envs")
    if not reset_num_timesteps and mid_episode is not None and not any(mid_episode):
        # An uninterrupted run would go on from the observations of those automatic resets, without a reset.
        states = pending.get("envs_at_episode_start")
    if states is None or not restore_env_streams(model.env, states):
        warn_user(
            f"the random streams of the env ({type(model.env).__name__}) could not be restored from the saved "
            "model (saved without an env, a different number of sub-envs, or a VecEnv that does not expose "
            "them): the env is seeded afresh from the run's seed, and learning does not continue exactly as the "
            "uninterrupted run would",
        )
        if model.seed is not None:
            model.env.seed(model._seeds.integer("envs"))
