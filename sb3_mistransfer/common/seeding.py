"""
One seed per run, spawned into independent generators.

Two generators built from the same integer produce the same stream: an action sampler seeded like the env it acts
in replays the env's transition noise as policy noise, which correlates actions with states and biases every
estimator. Every consumer therefore gets its own child of ``SeedSequence(seed)``.
"""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv

#: consumers of a run's randomness, in spawn order (append only: reordering changes every seeded run)
STREAMS = ("policy", "envs", "action_space", "model_estimator", "source_models")


@dataclass(frozen=True)
class RunSeeds:
    """
    Independent seeds of one run, derived from ``SeedSequence(seed)`` by ``spawn``.

    :param seed: the run's seed (None: fresh entropy for every stream)
    """

    seed: int | None

    def sequence(self, stream: str) -> np.random.SeedSequence:
        """:return: the child sequence of ``stream`` (one of :data:`STREAMS`)."""
        if stream not in STREAMS:
            raise ValueError(f"unknown random stream {stream!r}; expected one of {STREAMS}")
        return np.random.SeedSequence(self.seed).spawn(len(STREAMS))[STREAMS.index(stream)]

    def generator(self, stream: str) -> np.random.Generator:
        """:return: a numpy generator of ``stream``."""
        return np.random.default_rng(self.sequence(stream))

    def integer(self, stream: str) -> int:
        """:return: a 31-bit integer seed derived from ``stream`` (for APIs that take integers, e.g. ``VecEnv.seed``)."""
        return int(self.sequence(stream).generate_state(1)[0] >> 1)


# -- saving and restoring the streams of a run (exact resume after save / load) ----------------------------------------

#: JSON-able state of a numpy generator: ``bit_generator.state`` (integers and the bit generator's name)
GeneratorState = dict[str, Any]


def generator_state(generator: np.random.Generator) -> GeneratorState:
    """:return: the JSON-able state of ``generator`` (its ``bit_generator.state``)."""
    return dict(generator.bit_generator.state)


def generator_from_state(state: GeneratorState) -> np.random.Generator:
    """:return: a new generator that continues exactly where the one ``state`` was taken from stood."""
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def env_stream_states(env: "VecEnv") -> list[GeneratorState | None]:
    """
    :param env: a VecEnv
    :return: the state of every sub-env's ``np_random`` (``None`` where a sub-env has none, e.g. before its first reset)
    """
    generators = env.get_attr("np_random")
    return [generator_state(g) if isinstance(g, np.random.Generator) else None for g in generators]


def restore_env_streams(env: "VecEnv", states: list[GeneratorState | None]) -> bool:
    """
    Put every sub-env's ``np_random`` in the given state, to be used from the next reset on.

    Through ``set_attr`` (in-process and subprocess VecEnvs alike); a VecEnv that refuses it (e.g. a batched one
    whose copies own their streams) gets the states written into the generators it returns, when it has them.

    :param env: a VecEnv with as many sub-envs as ``states``
    :param states: from :func:`env_stream_states`
    :return: whether every stream was restored (if not, the caller seeds the env)
    """
    if len(states) != env.num_envs or any(state is None for state in states):
        return False
    try:
        for index, state in enumerate(states):
            env.set_attr("np_random", generator_from_state(state), indices=[index])  # type: ignore[arg-type]
        return True
    except (AttributeError, ValueError, TypeError):
        generators = env.get_attr("np_random")
        if not all(isinstance(g, np.random.Generator) for g in generators):
            return False
        for generator, state in zip(generators, states, strict=True):
            generator.bit_generator.state = state
        return True
