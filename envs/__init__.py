"""Environments of the MIS transfer paper; importing this package registers the ``mistransfer/*`` ids.

``envs.make_vec_env`` (batched simulation as a Stable-Baselines3 VecEnv, :mod:`envs.vec_env`) is imported on first
use, so that ``import envs`` stays as light as gymnasium (SB3 brings torch).
"""

from typing import TYPE_CHECKING, Any

import gymnasium

from envs.cartpole import CartPoleModel, ContinuousCartPoleEnv, DiscreteCartPoleEnv, DiscreteCartPoleModel
from envs.common import MisTransferEnv, TransitionModel
from envs.lqg import LQG1DEnv, LQG1DModel, LQREnv, LQRModel
from envs.minigolf import MinigolfEnv, MinigolfModel
from envs.streams import CopyStreams

if TYPE_CHECKING:
    from envs.vec_env import MisTransferVecEnv, make_vec_env

_LAZY = ("MisTransferVecEnv", "make_vec_env")

#: marks this package as sb3_mistransfer's (``envs`` is a common top-level name; sb3_mistransfer checks it on import)
MISTRANSFER_ENVS = True

#: id -> (string entry point, max_episode_steps); string entry points keep SubprocVecEnv workers importable
ENV_IDS: dict[str, tuple[str, int]] = {
    "mistransfer/LQG1D-v0": ("envs.lqg:LQG1DEnv", 20),
    "mistransfer/LQR-v0": ("envs.lqg:LQREnv", 20),
    "mistransfer/ContinuousCartPole-v0": ("envs.cartpole:ContinuousCartPoleEnv", 200),
    "mistransfer/DiscreteCartPole-v0": ("envs.cartpole:DiscreteCartPoleEnv", 200),
    "mistransfer/Minigolf-v0": ("envs.minigolf:MinigolfEnv", 20),
}


def register_envs() -> None:
    """Register every id once (a second call, e.g. after a module reload, is a silent no-op)."""
    for env_id, (entry_point, max_episode_steps) in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)


register_envs()


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from envs import vec_env

        return getattr(vec_env, name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = [
    "ENV_IDS",
    "CartPoleModel",
    "ContinuousCartPoleEnv",
    "CopyStreams",
    "DiscreteCartPoleEnv",
    "DiscreteCartPoleModel",
    "LQG1DEnv",
    "LQG1DModel",
    "LQREnv",
    "LQRModel",
    "MinigolfEnv",
    "MinigolfModel",
    "MisTransferEnv",
    "MisTransferVecEnv",
    "TransitionModel",
    "make_vec_env",
    "register_envs",
]
