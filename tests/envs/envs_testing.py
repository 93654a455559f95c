"""Shared cases and numerical helpers of the env tests.

This directory is deliberately not a package (no ``__init__.py``): a ``tests/envs`` package would shadow the
real ``envs`` package under pytest's default import mode. Pytest puts this directory on ``sys.path``, so the
test modules import this file as ``envs_testing`` (a name no other test directory uses).
"""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from scipy import stats

import envs  # noqa: F401  (registers the ids)

LQG1D = "mistransfer/LQG1D-v0"
LQR = "mistransfer/LQR-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
DISCRETE_CARTPOLE = "mistransfer/DiscreteCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"

#: name -> (id, kwargs): every env flavour the checkers and the generic tests run on
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (LQG1D, {}),
    "lqr": (LQR, {}),
    "cartpole": (CARTPOLE, {}),
    "cartpole_pseudo": (CARTPOLE, {"pseudo_likelihood_std": 0.3}),
    "discrete_cartpole": (DISCRETE_CARTPOLE, {}),
    "minigolf": (MINIGOLF, {}),
}

#: name -> (id, kwargs) of non-default tasks (every parameter changed)
OTHER_TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (
        LQG1D,
        {
            "A": 0.8,
            "B": 1.2,
            "noise_std": 0.5,
            "max_state": 5.0,
            "max_action": 3.0,
            "initial_state_bound": 4.0,
            "Q": 1.5,
            "R": 0.3,
        },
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
    "discrete_cartpole": (DISCRETE_CARTPOLE, {"masscart": 0.8, "length": 0.3, "noise_std": 0.1}),
    "minigolf": (MINIGOLF, {"putter_length": 0.7, "friction": 0.196, "hole_size": 0.15, "noise_std": 0.2}),
}

#: every (id, kwargs) above, named "default_<case>" / "other_<case>"
ALL_TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    **{f"default_{k}": v for k, v in CASES.items()},
    **{f"other_{k}": v for k, v in OTHER_TASKS.items()},
}

#: (state, unclipped action) probes per family: near the state bounds, with out-of-range actions, mid-range.
#: LQG states are written for the default bound 10 and scaled to the task's ``max_state`` by ``probes``.
#: Discrete actions are action indices in a float array of width 1, as the learners' buffers store them.
PROBES: dict[str, list[tuple[list[float], list[float]]]] = {
    "lqg1d": [([9.0], [0.5]), ([0.5], [20.0]), ([-3.0], [-0.7])],
    # the action dimension is filled in by ``probes`` (2 for the default task, 1 for the other)
    "lqr": [([9.2, -9.6], [0.4]), ([0.0, 1.0], [12.0]), ([-2.0, 3.0], [-0.3])],
    "cartpole": [([0.1, -0.5, 0.05, 0.8], [0.3]), ([-1.0, 1.2, -0.15, -1.5], [-3.0]), ([0.0, 0.0, 0.0, 0.0], [1.0])],
    "discrete_cartpole": [([0.1, -0.5, 0.05, 0.8], [1.0]), ([-1.0, 1.2, -0.15, -1.5], [0.0]), ([0.0, 0.0, 0.0, 0.0], [1.0])],
    "minigolf": [([10.0], [2.0]), ([15.0], [7.0]), ([0.5], [0.4])],
}


def family(name: str) -> str:
    """
    :param name: a key of ``ALL_TASKS``/``CASES``
    :return: the key of ``PROBES`` (the longest one in ``name``: "discrete_cartpole", not "cartpole")
    """
    matches = [fam for fam in PROBES if fam in name]
    if not matches:
        raise KeyError(name)
    return max(matches, key=len)


def probes(name: str, env: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    Probe (state, action) pairs for one task, shaped for its spaces.

    :param name: a key of ``ALL_TASKS`` or ``CASES``
    :param env: the unwrapped env of that task
    :return: list of float64 ``(state, action)``
    """
    fam = family(name)
    scale = env.transition_model.max_state / 10.0 if fam in ("lqg1d", "lqr") else 1.0
    out = []
    for state, action in PROBES[fam]:
        s = scale * np.array(state, dtype=np.float64)
        if isinstance(env.action_space, gym.spaces.Discrete):
            a = np.array(action, dtype=np.float64)
        else:
            act_dim = env.action_space.shape[0]
            a = np.resize(np.array(action, dtype=np.float64), act_dim) * np.linspace(1.0, -1.0, act_dim)
        out.append((s, a))
    return out


def make_unwrapped(env_id: str, **kwargs: Any) -> Any:
    """
    :param env_id: registered id
    :param kwargs: task parameters
    :return: ``gym.make(env_id, **kwargs).unwrapped``
    """
    return gym.make(env_id, **kwargs).unwrapped


def wide_action(space: gym.spaces.Box | gym.spaces.Discrete, rng: np.random.Generator) -> Any:
    """
    :param space: action space
    :param rng: generator
    :return: a float64 action uniform on the box widened by its width on both sides (so often out of bounds); for a
        ``Discrete`` space a uniform action index as a numpy integer (gymnasium's convention; there is no "out of
        bounds" to clip, invalid indices are refused and tested apart)
    """
    if isinstance(space, gym.spaces.Discrete):
        return space.start + rng.integers(space.n)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    width = high - low
    return rng.uniform(low - width, high + width)


def gauss_legendre_rule(edges: np.ndarray, nodes: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """
    Composite Gauss-Legendre rule.

    :param edges: increasing interval edges
    :param nodes: nodes per interval
    :return: ``(points, weights)``, flat
    """
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = edges[:-1, None], edges[1:, None]
    return (0.5 * (hi - lo) * x + 0.5 * (hi + lo)).ravel(), (0.5 * (hi - lo) * w).ravel()


def integrate_intervals(f: Callable[[np.ndarray], np.ndarray], edges: np.ndarray, nodes: int = 32) -> np.ndarray:
    """
    :param f: vectorised integrand
    :param edges: increasing interval edges
    :param nodes: Gauss-Legendre nodes per interval
    :return: the integral of ``f`` over each ``[edges[i], edges[i + 1]]``
    """
    pts, wts = gauss_legendre_rule(edges, nodes)
    return (f(pts) * wts).reshape(len(edges) - 1, nodes).sum(axis=1)


def one_step_outcomes(env: Any, state: np.ndarray, action: np.ndarray, n: int, seed: int) -> np.ndarray:
    """
    Draw next states of the real env from a fixed ``(state, action)`` via ``reset(options=...)`` + ``step``.

    :param env: unwrapped env
    :param state: start state
    :param action: action given to ``step``
    :param n: number of draws
    :param seed: seed of the first reset (the later resets continue its stream)
    :return: ``(n, obs_dim)``
    """
    out = np.empty((n, state.shape[0]))
    env.reset(seed=seed, options={"initial_state": state})
    for i in range(n):
        env.reset(options={"initial_state": state})
        out[i] = env.step(action)[0]
    return out


def chi2_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """
    Pearson chi-square goodness of fit.

    :param counts: observed counts per cell
    :param probs: model probabilities per cell (must sum to 1 up to quadrature error)
    :return: p-value
    """
    counts = np.asarray(counts, dtype=np.float64)
    expected = np.asarray(probs, dtype=np.float64) * counts.sum()
    assert expected.min() >= 5.0, "every cell needs >= 5 expected counts for the chi-square approximation"
    return float(stats.chisquare(counts, expected * counts.sum() / expected.sum()).pvalue)
