"""
One seed per run, spawned into independent generators.

Two generators built from the same integer produce the same stream: an action sampler seeded like the env it acts
in replays the env's transition noise as policy noise, which correlates actions with states and biases every
estimator. Every consumer therefore gets its own child of ``SeedSequence(seed)``.
"""

from dataclasses import dataclass

import numpy as np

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
