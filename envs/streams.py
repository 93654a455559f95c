"""Per-copy random streams for batched simulation.

A batched env keeps one numpy generator per copy. :class:`CopyStreams` looks like the part of
``np.random.Generator`` the transition models and initial-state samplers use (``standard_normal``, ``random``,
``uniform``), but row ``k`` of every draw comes from generator ``k`` and only from it, drawn exactly as a single env
would draw it from its own ``np_random``. So copy ``k`` of a batch consumes its stream in the same order as a lone
env seeded the same way, and no two copies ever share draws.
"""

import math
from collections.abc import Sequence

import numpy as np


class CopyStreams:
    """
    One generator per row of a batch draw.

    :param generators: ``generators[k]`` draws row ``k``
    """

    def __init__(self, generators: Sequence[np.random.Generator]) -> None:
        self.generators = list(generators)

    def __len__(self) -> int:
        return len(self.generators)

    def _rows(self, size: int | tuple[int, ...]) -> tuple[int, tuple[int, ...]]:
        shape = (size,) if isinstance(size, (int, np.integer)) else tuple(int(s) for s in size)
        if len(shape) == 0 or shape[0] != len(self.generators):
            raise ValueError(f"a batch draw needs one row per stream ({len(self.generators)}), got size {size}")
        return shape[0], shape[1:]

    def standard_normal(self, size: int | tuple[int, ...]) -> np.ndarray:
        """
        :param size: ``(n_rows, ...)``
        :return: float64 standard normals; row ``k`` from generator ``k``
        """
        n, rest = self._rows(size)
        if math.prod(rest) == 1:  # one value per row: a plain float is the cheapest draw
            values = np.fromiter((generator.standard_normal() for generator in self.generators), np.float64, n)
            return values.reshape((n, *rest))
        out = np.empty((n, *rest))
        for k, generator in enumerate(self.generators):
            generator.standard_normal(out=out[k].reshape(rest))
        return out

    def random(self, size: int | tuple[int, ...]) -> np.ndarray:
        """
        :param size: ``(n_rows, ...)``
        :return: float64 uniforms on ``[0, 1)``; row ``k`` from generator ``k``
        """
        n, rest = self._rows(size)
        if math.prod(rest) == 1:
            return np.fromiter((generator.random() for generator in self.generators), np.float64, n).reshape((n, *rest))
        out = np.empty((n, *rest))
        for k, generator in enumerate(self.generators):
            generator.random(out=out[k].reshape(rest))
        return out

    def uniform(self, low: float, high: float, size: int | tuple[int, ...]) -> np.ndarray:
        """
        :param low: lower bound
        :param high: upper bound
        :param size: ``(n_rows, ...)``
        :return: float64 uniforms on ``[low, high)``; row ``k`` from generator ``k``
        """
        n, rest = self._rows(size)
        out = np.empty((n, *rest))
        for k, generator in enumerate(self.generators):
            out[k] = generator.uniform(low, high, size=rest)
        return out


#: what transition models and initial-state samplers draw from: one generator, or one per batch row
RandomSource = np.random.Generator | CopyStreams
