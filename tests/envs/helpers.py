"""Shared cases and numerical helpers for the env tests (imported relatively by the test modules)."""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)

LQG1D = "mistransfer/LQG1D-v0"
LQR = "mistransfer/LQR-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"

#: name -> (id, kwargs): every env flavour the checkers and the generic tests run on
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (LQG1D, {}),
    "lqr": (LQR, {}),
    "cartpole": (CARTPOLE, {}),
    "cartpole_pseudo": (CARTPOLE, {"pseudo_likelihood_std": 0.3}),
    "minigolf": (MINIGOLF, {}),
}

#: name -> (id, kwargs) of non-default tasks (every parameter changed)
OTHER_TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (
        LQG1D,
        {"A": 0.8, "B": 1.2, "noise_std": 0.5, "max_state": 5.0, "max_action": 3.0, "initial_state_bound": 4.0, "Q": 1.5, "R": 0.3},
    ),
    "lqr": (
        LQR,
        {
            "A": [[1.0, 0.1], [0.0, 0.9]],
            "B": [[1.0], [0.5]],
            "Q": [[1.0, 0.2], [0.2, 0.5]],
            "R": [[0.4]],
            "noise_std": 0.2,
            "max_state": 6.0,
            "max_action": 2.0,
            "initial_state_bound": 5.0,
        },
    ),
    "cartpole": (CARTPOLE, {"masscart": 0.8, "length": 0.3, "noise_std": 0.1}),
    "cartpole_pseudo": (CARTPOLE, {"masscart": 1.2, "length": 0.7, "pseudo_likelihood_std": 0.2}),
    "minigolf": (MINIGOLF, {"putter_length": 0.7, "friction": 0.196, "hole_size": 0.15, "noise_std": 0.2}),
}


def make_unwrapped(env_id: str, **kwargs: Any) -> Any:
    return gym.make(env_id, **kwargs).unwrapped


def wide_action(space: gym.spaces.Box, rng: np.random.Generator) -> np.ndarray:
    """An action drawn uniformly on the box widened by its width on both sides (so often out of bounds)."""
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    width = high - low
    return rng.uniform(low - width, high + width)


def gauss_legendre(f: Callable[[np.ndarray], np.ndarray], edges: np.ndarray, nodes: int = 32) -> np.ndarray:
    """Integral of a vectorised f over each interval [edges[i], edges[i+1]] (Gauss-Legendre)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = edges[:-1, None], edges[1:, None]
    pts = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    vals = f(pts.ravel()).reshape(pts.shape)
    return (0.5 * (hi - lo) * w * vals).sum(axis=1)


def one_step_outcomes(env: Any, state: np.ndarray, action: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n next states of the real env from a fixed (state, action), via reset(options=...) + step."""
    out = np.empty((n, state.shape[0]))
    env.reset(seed=seed, options={"initial_state": state})
    for i in range(n):
        env.reset(options={"initial_state": state})
        out[i] = env.step(action)[0]
    return out
